"""Paper-protocol numbers, one preset per environment (appendix D.1), overridable everywhere."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import persim_gym

RANK_CHOICES = (3, 5, 10, 15, 20, 30)
LR_SCHEDULES = ("step", "cosine")


@dataclass(frozen=True)
class ModelPreset:
    """Architecture and training of the tensor dynamics model for one environment.

    ``state_hidden``: hidden widths of the state factor g_v; ``action_hidden``: of the action
    factor g_w for continuous actions (discrete actions use a linear layer on the one-hot).

    Schedule: the paper's ``epochs`` (300), but never fewer than ``steps`` gradient steps, so
    that a small dataset (few agents) gets as many updates as a large one; ``epochs`` given alone
    to :meth:`override` fixes the epoch count (``steps`` becomes 1). ``lr_schedule="step"`` halves
    the learning rate at the schedule's midpoint (the paper's 150 of 300 epochs); ``"cosine"``
    warms up linearly over the first 2 % of the steps, then decays to zero on a cosine.
    Validation runs after every epoch on a ``val_fraction`` hold-out (``val_steps``: its
    open-loop horizon) and the best epoch's weights are kept; with ``patience`` training also
    stops once validation has not improved for that many epochs (default ``None``: never; the
    hold-out of small datasets is noisy, and rollouts kept improving after it plateaued).
    ``val_fraction=0`` trains on every transition for the whole schedule and keeps the last weights.
    """

    rank: int
    """tensor rank r (agent x state x action factors)"""
    state_hidden: tuple[int, ...]
    action_hidden: tuple[int, ...]
    batch_size: int
    """transitions per gradient step"""
    steps: int
    epochs: int = 300
    """epochs (the paper's 300, or more to reach the gradient-step floor; alone: exactly this many)"""
    ensemble: int = 5
    """members M, each trained on its own shuffle of the data"""
    lr: float = 1e-3
    """Adam learning rate"""
    lr_schedule: str = "step"
    """step: halved at the midpoint (the paper's); cosine: 2 % linear warm-up, then a cosine to zero"""
    val_fraction: float = 0.2
    """hold-out fraction for choosing the best epoch (0 trains on everything for the whole schedule)"""
    patience: int | None = None
    """stop after this many epochs without validation improvement (unset: never)"""
    loss_steps: int = 1
    """open-loop steps per training sample: the loss averages the errors of a K-step rollout from a
    data state, each step fed the model's own prediction (1: the paper's one-step loss; K costs K
    times the arithmetic of a one-step epoch)"""
    val_steps: int = 1
    """open-loop steps of the validation error: with K > 1 the hold-out is whole stretches of K
    consecutive transitions of an episode, scored by the error of the state each member predicts
    K steps open-loop (the quantity planning depends on); 1: one-step error on random transitions"""
    snapshots: int = 1
    """cosine cycles of the schedule, each member's weights kept at the end of every cycle as a
    member of the simulator (a snapshot ensemble: ensemble x snapshots members for the
    arithmetic of ensemble; needs the cosine schedule, no hold-out, and epochs a multiple)"""
    bf16: bool = False            # bf16 autocast where fast (hardware.training_bf16); validation fp32
    known_constraints: bool = True  # the family's known rule: kept out of training, applied to predictions
    wrap_angles: bool = True      # the networks see the family's free angles wrapped into [-pi, pi)
    extra: dict[str, Any] = field(default_factory=dict)

    def override(self, **changes: Any) -> "ModelPreset":
        """A copy with the given fields changed (``None`` values are ignored)."""
        new = checked_replace(self, changes, "preset field",
                              ("rank", "batch_size", "steps", "ensemble", "epochs", "loss_steps",
                               "val_steps", "snapshots"))
        if new.patience is not None and (isinstance(new.patience, bool)
                                         or not isinstance(new.patience, int) or new.patience < 0):
            raise ValueError(f"patience must be a non-negative integer (0 or None: never stop "
                             f"early), got {new.patience!r}")
        if new.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"lr_schedule must be one of {', '.join(LR_SCHEDULES)}, got "
                             f"{new.lr_schedule!r}")
        if not 0.0 <= new.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {new.val_fraction!r}")
        # asked for together, patience would be ignored (a saved preset re-checked at load is not
        # asked: an older model trained so still loads)
        asked = {k for k, v in changes.items() if v is not None}
        if new.patience and new.val_fraction == 0 and {"patience", "val_fraction"} & asked:
            raise ValueError(f"--patience {new.patience} stops on the validation error, and val_fraction 0 "
                             f"holds no validation set out; give --val-fraction > 0 or no --patience")
        if new.val_steps > 1 and new.val_fraction == 0 and {"val_steps", "val_fraction"} & asked:
            raise ValueError(f"--val-steps {new.val_steps} sets the validation error, and val_fraction 0 "
                             f"holds no validation set out; give --val-fraction > 0 or no --val-steps")
        if new.snapshots > 1 and (new.lr_schedule != "cosine" or new.val_fraction > 0) \
                and {"snapshots", "lr_schedule", "val_fraction"} & asked:
            raise ValueError(f"--snapshots {new.snapshots} keeps each cosine cycle's last weights: give "
                             f"--lr-schedule cosine and --val-fraction 0 (got {new.lr_schedule}, "
                             f"{new.val_fraction:g})")
        return new

    @property
    def members(self) -> int:
        """Members of the trained simulator: ``ensemble`` trained, each kept ``snapshots`` times."""
        return self.ensemble * self.snapshots

    def record(self) -> dict[str, Any]:
        """The fields as a model's files record them; a field newer than saved models
        (:data:`LATER_FIELDS`) is left out at its default, so that their records stay true."""
        out = asdict(self)
        for name, default in LATER_FIELDS.items():
            if out[name] == default:
                del out[name]
        return out

    def planned_epochs(self, batches_per_epoch: int) -> int:
        """Epochs of the schedule for a training set of ``batches_per_epoch`` batches."""
        return max(self.epochs, math.ceil(self.steps / batches_per_epoch))

    def lr_factor(self, step: int, total_steps: int) -> float:
        """The learning rate's multiplier at gradient step ``step`` of ``total_steps``."""
        if self.lr_schedule == "step":
            return 1.0 if step < total_steps // 2 else 0.5
        if self.snapshots > 1:   # the same cosine in every cycle (whole epochs: train_ensemble)
            cycle = max(1, total_steps // self.snapshots)
            step, total_steps = step % cycle, cycle
        warm = max(1, total_steps // 50)
        if step < warm:
            return (step + 1) / warm
        return 0.5 * (1.0 + math.cos(math.pi * min(1.0, (step - warm) / max(1, total_steps - warm))))

    def planned_patience(self, epochs: int) -> int | None:
        """Epochs without improvement that stop training (``None``: never)."""
        if self.val_fraction == 0 or not self.patience:
            return None
        return self.patience


#: preset fields added after models were first saved, with the default an older model trained under
LATER_FIELDS: dict[str, Any] = {"loss_steps": 1, "val_steps": 1, "snapshots": 1}


def checked_replace(preset: Any, changes: dict[str, Any], what: str, positive: tuple[str, ...]) -> Any:
    """``dataclasses.replace`` for a training preset: ``None`` values ignored, ``epochs`` alone
    fixes the epoch count (``steps`` becomes 1), unknown names refused (``what`` names them in the
    error), the ``positive`` fields checked to be positive integers and ``lr`` positive."""
    changes = {k: v for k, v in changes.items() if v is not None}
    if "epochs" in changes and "steps" not in changes:
        changes["steps"] = 1  # a fixed epoch count
    fields = preset.__dataclass_fields__
    unknown = set(changes) - set(fields)
    if unknown:
        raise ValueError(f"unknown {what}(s) {sorted(unknown)}; known: {', '.join(fields)}")
    new = replace(preset, **changes)
    for name in positive:
        v = getattr(new, name)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{name} must be a positive integer, got {v!r}")
    # a positive lr up to 1e6 (Adam's steps are lr-sized: 1e300 began training to diverge at the
    # first batch); one still too large for the data ends in TrainingDiverged, which says so
    if isinstance(new.lr, bool) or not isinstance(new.lr, (int, float)) or not 0 < new.lr <= 1e6:
        raise ValueError(f"lr must be a finite number > 0 and at most 1e6, got {new.lr!r}")
    for name in ("state_hidden", "action_hidden"):
        if name in fields:
            v = getattr(new, name)
            if not isinstance(v, (tuple, list)) or not all(
                    type(w) is int and 1 <= w <= 65536 for w in v) or (name == "state_hidden" and not v):
                raise ValueError(f"{name} must be a{' non-empty' if name == 'state_hidden' else ''} "
                                 f"tuple of layer widths (integers in 1..65536), got {v!r}")
    return new


#: each family's simulator preset (its ``Family.model`` fields over the appendix's defaults)
PRESETS: dict[str, ModelPreset] = {f.env_id: ModelPreset(**f.model) for f in persim_gym.families()}
#: the paper's schedule (appendix D.1): ``persim train --epochs 300``, ``preset(..., epochs=300)``
PAPER_EPOCHS = 300


def preset(env_id: str, **overrides: Any) -> ModelPreset:
    """The preset of ``env_id`` with ``overrides`` applied."""
    return PRESETS[persim_gym.family(env_id).env_id].override(**overrides)
