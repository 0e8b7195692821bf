"""``PersonalizedSimulator``: a trained ensemble with its normalisation, unit table and env id;
one-step prediction and open-loop rollouts for any units, and checked, atomic checkpoints."""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import math
import os
import warnings
from pathlib import Path
from collections.abc import Callable, Mapping
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import torch

import persim_gym
from persim_agent.hardware import warn_slow_bf16
from persim_agent.model import TensorDynamicsModel
from persim_agent.presets import ModelPreset
from persim_agent.training import Normaliser, TrainingHistory, history_problem
from persim_core.files import (is_sha256, json_text, keep_as_evidence, load_weights, read_json_file,
                               read_regular_file, torch_bytes, write_together)

FORMAT_VERSION = 1
#: the largest weight magnitude a simulator may hold (training's stay below 10)
WEIGHT_LIMIT = 1e4
CHECKPOINT_NAME = "simulator.pt"
SUMMARY_NAME = "simulator.json"
LOSSES_NAME = "training.csv"
_KEYS = ("env_id", "kind", "dataset_id", "state_dim", "action_shape", "num_actions", "units",
         "preset", "normaliser", "history", "state_dict")


class CheckpointError(ValueError):
    """A checkpoint that is missing, truncated, corrupt or of another format, env or shape."""


def check_device(device: str) -> torch.device:
    """``device`` as a torch device, or a clear error when it is unknown, absent here, or of a kind
    this project does not run on (``meta``, ``mps``, ... : only ``cpu`` and ``cuda[:N]``)."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        dev = None
    if dev is None or dev.type not in ("cpu", "cuda"):
        raise ValueError(f"device must be 'cpu' or 'cuda[:N]', got {device!r}") from None
    if dev.type == "cuda" and dev.index is not None and torch.cuda.is_available() \
            and dev.index >= torch.cuda.device_count():
        raise ValueError(f"device {device!r} asked for but this machine has {torch.cuda.device_count()} "
                         f"CUDA device(s); use cuda:0 to cuda:{torch.cuda.device_count() - 1} or 'cpu'")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device!r} asked for but CUDA is not available here; use 'cpu'")
    return dev


def members_disagreement(preds: Any) -> Any:
    """The ensemble's disagreement: the largest member's L2 distance from the members' mean,
    (M, ..., D) -> (...), numpy or torch (MOReL's halting, MOPO's penalty, the planner's)."""
    if isinstance(preds, torch.Tensor):
        return (preds - preds.mean(0)).norm(dim=-1).amax(0)
    return np.linalg.norm(preds - preds.mean(0), axis=-1).max(0)


class PersonalizedSimulator:
    """One simulator per unit of the training data, all in one ensemble.

    ``units`` is the unit table (parameter dict per unit id), ``kind`` ``"persim"`` or
    ``"pooled"``. Arrays in and out are raw (unnormalised) numpy; batched work runs on ``device``.
    """

    #: the model kinds this class builds (``persim_agent.kinds.MODEL_KINDS`` lists every kind)
    KINDS: ClassVar[tuple[str, ...]] = ("persim", "pooled")
    #: the persim version that wrote the weights (this one, for a model trained here)
    package_version: str = persim_gym.__version__
    #: where ``load(repair=True)`` kept the summary it replaced (``None``: it kept none)
    replaced_summary: Path | None = None
    #: real transitions of the agent's recent past its predictions condition on: none here (the
    #: unit's factor says who the agent is); CaDM (``persim_agent.cadm``) reads 10
    context_steps = 0
    #: the ``recipe_sha256`` and arrays' ``sha256`` of the dataset it was trained on
    #: (``persim_agent.api.fit`` sets them; None for a model of an older persim, and the recipe for
    #: combined transitions): a dataset rebuilt or edited under it is refused for starts and scales
    dataset_recipe: str | None = None
    dataset_sha256: str | None = None

    def __init__(self, env_id: str, model: TensorDynamicsModel, normaliser: Normaliser,
                 units: list[dict[str, float]], preset: ModelPreset, kind: str = "persim",
                 dataset_id: str | None = None, history: TrainingHistory | None = None,
                 device: str = "cpu"):
        self.env_id = persim_gym.family(env_id).env_id
        self.model, self.normaliser, self.units = model, normaliser, units
        self.trained_units = len(units)   # the dataset's; persim_agent.latent may add agents after
        self.preset, self.kind, self.dataset_id = preset, kind, dataset_id
        self.history = history or TrainingHistory()
        probe = gym.make(self.env_id)
        space = probe.action_space
        self.num_actions = int(space.n) if isinstance(space, gym.spaces.Discrete) else None
        self.action_shape = space.shape
        self._bounds = (probe.observation_space.low, probe.observation_space.high)
        self.state_dim = model.state_dim
        fam = persim_gym.family(self.env_id)
        self._rule = fam.known_constraint if preset.known_constraints else None
        self._wrap = fam.wrap_angles if preset.wrap_angles and fam.angles else None
        self.to(device)

    # ------------------------------------------------------------------ device
    def to(self, device: str) -> "PersonalizedSimulator":
        self.device = check_device(device)
        self.model.to(self.device)
        self._mean, self._std, self._dstd = self.normaliser.tensors(self.device)
        self._low, self._high = (torch.as_tensor(b, dtype=torch.float32, device=self.device)
                                 for b in self._bounds)
        return self

    @property
    def members(self) -> int:
        return self.model.members

    # ------------------------------------------------------------------ checks
    def check_units(self, units: Any) -> None:
        """A clear error naming the first unit id this simulator does not have."""
        u = np.atleast_1d(np.asarray(units))
        self.units_tensor(u, len(u))

    def units_tensor(self, units: Any, n: int) -> torch.Tensor:
        """Unit ids (a scalar broadcast to ``n``, or ``n`` integers) as a long tensor, checked."""
        u = np.broadcast_to(np.asarray(units), (n,)) if np.ndim(units) == 0 else np.asarray(units)
        if u.shape != (n,) or u.dtype.kind not in "iu":
            what = "an integer unit id" if n == 1 else f"an integer or {n} integer unit ids"
            count = f" ({u.size} ids for {n} states)" if u.dtype.kind in "iu" and u.size != n else ""
            raise ValueError(f"units must be {what} (0..{len(self.units) - 1}), got "
                             f"{np.asarray(units).tolist()!r}{count}")
        if (u < 0).any() or (u >= len(self.units)).any():
            bad = u[(u < 0) | (u >= len(self.units))][0]
            raise ValueError(f"unknown unit {int(bad)}: this simulator has units 0..{len(self.units) - 1}")
        return torch.as_tensor(u, dtype=torch.long, device=self.device)

    def states_tensor(self, obs: Any) -> torch.Tensor:
        """Raw states (batch, D) as a float tensor on the device, shape checked."""
        s = torch.as_tensor(np.asarray(obs), dtype=torch.float32, device=self.device)
        if s.ndim != 2 or s.shape[1] != self.state_dim:
            raise ValueError(f"obs must have shape (batch, {self.state_dim}), got {tuple(s.shape)}")
        if not bool(torch.isfinite(s).all()):   # NaN states gave NaN rollouts without a word
            row = int(torch.nonzero(~torch.isfinite(s))[0, 0])
            raise ValueError(f"obs must be finite numbers; row {row} is not")
        return s

    def actions_tensor(self, actions: Any, lead: tuple[int, ...]) -> torch.Tensor:
        """Actions of shape ``lead + action_shape`` as a tensor, checked against the space."""
        a = np.asarray(actions)
        want = lead + tuple(self.action_shape)
        if a.shape != want:
            raise ValueError(f"actions must have shape {want}, got {a.shape}")
        if self.num_actions is not None:
            if a.dtype.kind not in "iu" or (a < 0).any() or (a >= self.num_actions).any():
                raise ValueError(f"actions must be integers in 0..{self.num_actions - 1}")
            return torch.as_tensor(a, dtype=torch.long, device=self.device)
        return torch.as_tensor(a, dtype=torch.float32, device=self.device)

    def network_states(self, states: torch.Tensor) -> torch.Tensor:
        """Raw states with the family's free angles wrapped (``preset.wrap_angles``), before
        normalisation."""
        return states if self._wrap is None else self._wrap(states)

    def normalised_states(self, states: torch.Tensor) -> torch.Tensor:
        """Raw states as the networks see them (angles wrapped, the training normaliser's units)."""
        return (self.network_states(states) - self._mean) / self._std

    def normalised_deltas(self, states: torch.Tensor, next_states: torch.Tensor) -> torch.Tensor:
        """State changes in the units the networks predict them (their training targets)."""
        return (next_states - states) / self._dstd

    # ------------------------------------------------------------------ prediction
    def step_tensor(self, unit: torch.Tensor, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Raw next states (M, B, D) from raw states (M, B, D) (planners use :meth:`frozen`).

        Predictions are clipped into the env's observation space, a known constraint of every
        agent (MountainCar's position and speed limits, say), so that open-loop rollouts cannot
        run away to states the system can never reach, and the family's ``known_constraint``
        is applied (``preset.known_constraints``)."""
        return self.next_states(state, self.model(unit, self.normalised_states(state), action))

    def next_states(self, state: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
        """Raw next states from raw states and normalised predicted changes, clipped into the
        observation space and the family's known rule applied."""
        return self._constrain(torch.clamp(state + delta * self._dstd, self._low, self._high))

    def frozen(self, bf16: bool = False) -> "FrozenDynamics":
        """An inference-only copy of the networks for planners and the learned env (see
        :class:`FrozenDynamics`); bfloat16 weights with ``bf16`` (fast only where
        :func:`~persim_agent.hardware.fast_bf16`; a warning says so elsewhere)."""
        if bf16:
            warn_slow_bf16(self.device)
        return FrozenDynamics(self, torch.bfloat16 if bf16 else torch.float32)

    def _constrain(self, nxt: torch.Tensor) -> torch.Tensor:
        """The family's known rule (e.g. MountainCar's wall), when this simulator uses it."""
        return nxt if self._rule is None else self._rule(nxt)

    @torch.no_grad()
    def predict(self, units: Any, obs: Any, actions: Any) -> np.ndarray:
        """One step for each member: next states of shape (M, B, D)."""
        s = self.states_tensor(obs)
        b = s.shape[0]
        u, a = self.units_tensor(units, b), self.actions_tensor(actions, (b,))
        m = self.members
        rep = lambda t: t.unsqueeze(0).expand(m, *t.shape)  # noqa: E731
        return self.step_tensor(rep(u), rep(s), rep(a)).cpu().numpy()

    @torch.no_grad()
    def rollout(self, units: Any, obs0: Any, actions: Any) -> np.ndarray:
        """Open-loop rollouts: every member feeds back its own predictions.

        ``obs0`` (B, D), ``actions`` (B, H, ...) -> states (M, B, H + 1, D), including ``obs0``.
        """
        s = self.states_tensor(obs0)
        b = s.shape[0]
        a_np = np.asarray(actions)
        if a_np.ndim < 2 or a_np.shape[0] != b:
            tail = f", {self.action_shape[0]}" if self.action_shape else ""
            raise ValueError(f"actions must have shape ({b}, horizon{tail}), got {a_np.shape}")
        h = a_np.shape[1]
        u, a = self.units_tensor(units, b), self.actions_tensor(a_np, (b, h))
        m = self.members
        state = s.unsqueeze(0).expand(m, b, self.state_dim).contiguous()
        uu = u.unsqueeze(0).expand(m, b)
        out = [state]
        for t in range(h):
            state = self.step_tensor(uu, state, a[:, t].unsqueeze(0).expand(m, *a[:, t].shape))
            out.append(state)
        return torch.stack(out, dim=2).cpu().numpy()

    def training_transitions(self):
        """The transitions of the dataset this model was trained on (``dataset_id``), for starts
        and disagreement scales; refused when that dataset's agents are no longer the model's
        (rebuilt under it with another count, unit table, policy, seed or behaviour-policy files,
        or on another kind of CPU: its unit numbers name other agents, or its transitions are
        others; a model of an older persim, which records neither hash, is checked by its units
        alone)."""
        from persim_gym.datasets import load_transitions

        if self.dataset_id is None:
            raise ValueError("the model names no dataset; pass the transitions it was trained on")
        data = load_transitions(self.dataset_id)
        n = len(data.units)
        if n != self.trained_units or [dict(u) for u in data.units] != [dict(u) for u in self.units[:n]]:
            raise ValueError(f"dataset {self.dataset_id!r} holds other agents than this model was trained "
                             f"on (rebuilt after the training?); retrain the model on it, or rebuild it "
                             f"as it was")
        if self.dataset_recipe is not None and data.recipe_sha256 != self.dataset_recipe:
            raise ValueError(f"dataset {self.dataset_id!r} was rebuilt after this model was trained on "
                             f"it (its recipe_sha256 is {str(data.recipe_sha256)[:12]}…, the model's "
                             f"{self.dataset_recipe[:12]}…: another policy or seed); retrain the model "
                             f"on it, or rebuild it as it was")
        if self.dataset_sha256 is not None and data.sha256 != self.dataset_sha256:
            raise ValueError(f"dataset {self.dataset_id!r} holds other transitions than this model was "
                             f"trained on (its arrays' sha256 is {str(data.sha256)[:12]}…, the model's "
                             f"{self.dataset_sha256[:12]}…: rebuilt with other behaviour-policy files, "
                             f"on another kind of CPU, or edited); retrain the model on it, or restore "
                             f"the dataset")
        return data

    def training_summary(self) -> dict[str, Any]:
        """What training did: schedule planned and run, weights kept, time (for result files)."""
        h = self.history
        return {"epochs_trained": h.epochs, "epochs_planned": h.planned_epochs,
                "gradient_steps": h.steps, "batches_per_epoch": h.batches_per_epoch,
                "best_epoch": h.best_epoch, "stopped_early": h.stopped_early,
                "val_mse": h.best_val,
                "train_seconds": None if h.seconds is None else round(h.seconds, 1),
                "batch_size": self.preset.batch_size, "rank": self.preset.rank,
                "min_steps": self.preset.steps, "min_epochs": self.preset.epochs,
                "val_fraction": self.preset.val_fraction, "lr": self.preset.lr,
                "lr_schedule": self.preset.lr_schedule,
                "bf16": h.used_bf16(self.preset.bf16),
                "known_constraints": self.preset.known_constraints,
                "wrap_angles": self.preset.wrap_angles,
                "excluded_by_known_constraint": h.excluded,
                "members": self.members}

    # ------------------------------------------------------------------ files
    def save(self, path: str | Path) -> Path:
        """Write ``path/simulator.pt`` (a directory is created; ``path`` may instead name the
        ``.pt`` file, unless a directory of that name is there), ``simulator.json`` and
        ``training.csv`` beside it, all or none: each goes to a temporary name, and the three are
        renamed only once all are written. Returns the checkpoint's path."""
        path = Path(path)
        file = path / CHECKPOINT_NAME if path.suffix != ".pt" or path.is_dir() else path
        file.parent.mkdir(parents=True, exist_ok=True)
        # simulator.pt is the record; simulator.json its readable summary with the weights'
        # SHA-256, which load() checks field by field
        data = self.to_bytes()
        self._weights_sha256 = hashlib.sha256(data).hexdigest()
        self._write_files(file, self._weights_sha256, data)
        return file

    @property
    def weights_sha256(self) -> str:
        """The SHA-256 of the checkpoint these weights were loaded from or saved as (else of the
        one :meth:`save` would write): what files fitted to this simulator record, e.g. ``latent.pt``."""
        if getattr(self, "_weights_sha256", None) is None:
            self._weights_sha256 = hashlib.sha256(self.to_bytes()).hexdigest()
        return self._weights_sha256

    def to_bytes(self) -> bytes:
        """The checkpoint :meth:`save` writes, as bytes (what a Ray worker receives)."""
        # no wall-clock time inside the weights: the same inputs give the same bytes (the seconds
        # live in simulator.json, written beside it)
        history = {**dataclasses.asdict(self.history), "seconds": None}
        payload = {**self._header(), "history": history,
                   "state_dict": {k: v.cpu() for k, v in self.model.state_dict().items()}}
        return torch_bytes(payload)

    def _header(self) -> dict[str, Any]:
        return {
            "format_version": FORMAT_VERSION, "package_version": self.package_version,
            "env_id": self.env_id, "kind": self.kind, "dataset_id": self.dataset_id,
            "state_dim": self.state_dim, "action_shape": list(self.action_shape),
            "num_actions": self.num_actions, "units": self.units,
            **({"dataset_recipe_sha256": self.dataset_recipe} if self.dataset_recipe else {}),
            **({"dataset_sha256": self.dataset_sha256} if self.dataset_sha256 else {}),
            "preset": self.preset.record(),
            "normaliser": {k: v.tolist() for k, v in dataclasses.asdict(self.normaliser).items()}}

    def summary(self, sha256: str) -> dict[str, Any]:
        """What ``simulator.json`` holds: header, training summary, per-epoch losses, the hash of
        the weights file."""
        h = self.history
        return {"weights_sha256": sha256, **self._header(), "training": self.training_summary(),
                "losses": {"train": h.train_loss, "val": h.val_loss}}

    def _write_files(self, file: Path, sha256: str, weights: bytes | None = None) -> None:
        """``simulator.json`` (:meth:`summary`), ``training.csv`` (epoch, train_loss, val_loss:
        one row per epoch, for plotting) and, given ``weights``, ``simulator.pt``: renamed into
        place together once all are written."""
        h = self.history
        val = h.val_loss or [float("nan")] * len(h.train_loss)
        texts = {file.parent / LOSSES_NAME: "epoch,train_loss,val_loss\n" + "".join(
                     f"{i + 1},{t:.6g},{v:.6g}\n" for i, (t, v) in enumerate(zip(h.train_loss, val))),
                 file.parent / SUMMARY_NAME: json_text(self.summary(sha256))}
        write_together({**({file: weights} if weights is not None else {}), **texts})

    @classmethod
    def load(cls, path: str | Path, device: str = "cpu", env_id: str | None = None,
             repair: bool = False, kinds: Mapping[str, type] | None = None) -> "PersonalizedSimulator":
        """Load a checkpoint written by :meth:`save`; refuses a truncated, corrupt or mismatched one
        with a one-line :class:`CheckpointError`. ``env_id`` (optional) must match the file's.

        ``simulator.json`` must agree with ``simulator.pt`` field by field (the weights' SHA-256
        included); a disagreement is refused, and neither file is touched. ``repair=True``
        (``persim check --repair``) instead keeps the old summary as evidence
        (``simulator.json.replaced-<time>[-n]``, never overwritten) and writes one from the
        weights. A missing summary is refused too: the weights cannot be checked without it."""
        check_device(device)   # a device this machine lacks is named, not blamed on the file
        path = Path(path)
        file = path / CHECKPOINT_NAME if path.is_dir() else path
        if repair and file.name != CHECKPOINT_NAME:   # its summary would describe another file
            raise ValueError(f"--repair re-summarises a model folder's {CHECKPOINT_NAME}; {file} is "
                             f"another file (give its folder, or rename it {CHECKPOINT_NAME})")
        try:
            data = read_regular_file(file, "simulator checkpoint")
        except FileNotFoundError:
            raise CheckpointError(f"no simulator checkpoint at {file} (train one with "
                                  f"`persim train`)") from None
        except (OSError, ValueError) as e:
            raise CheckpointError(f"{file} is not a simulator checkpoint persim reads ({e})") from None
        sim = cls.from_bytes(data, device, env_id, origin=file, kinds=kinds)
        sha = hashlib.sha256(data).hexdigest()
        summary_file = file.parent / SUMMARY_NAME
        try:
            recorded = read_json_file(summary_file, SUMMARY_NAME)
            if not isinstance(recorded, dict):
                raise ValueError("not a JSON object")
            problems = summary_differences(sim.summary(sha), recorded)
        except FileNotFoundError:
            problems = [f"no {SUMMARY_NAME}: nothing to check the weights against"]
        except (OSError, ValueError) as e:
            problems = [f"{SUMMARY_NAME} unreadable ({type(e).__name__}: {str(e)[:120]})"]
        if problems and not repair:
            raise CheckpointError(
                f"{file} and {summary_file} disagree ({'; '.join(problems[:3])}"
                f"{'; ...' if len(problems) > 3 else ''}): one was changed after training. "
                f"Retrain, restore both, or if {file.name} holds the weights you trust run "
                f"`persim check --model {file.parent} --repair`")
        if problems:  # the old summary stays as evidence (a hard link), then is replaced
            if os.path.lexists(summary_file) and not (summary_file.is_symlink() or summary_file.is_file()):
                raise CheckpointError(f"{summary_file} is a directory, FIFO or device, not a summary "
                                      f"--repair may replace; remove it, then run --repair again")
            sim.replaced_summary = keep_as_evidence(summary_file)   # None: there was none
            try:
                sim._write_files(file, sha)
            except BaseException:   # the summary is still there, unreplaced: no second copy of it
                if sim.replaced_summary is not None:
                    sim.replaced_summary.unlink(missing_ok=True)
                raise
        else:  # the wall time, which the weights file does not hold
            seconds = (recorded.get("training") or {}).get("train_seconds")
            sim.history.seconds = float(seconds) if isinstance(seconds, (int, float)) else None
        return sim

    @classmethod
    def from_bytes(cls, data: bytes, device: str = "cpu", env_id: str | None = None,
                   origin: str | Path = "checkpoint", kinds: Mapping[str, type] | None = None
                   ) -> "PersonalizedSimulator":
        """:meth:`load` from a checkpoint's bytes (``origin`` names it in errors). ``kinds`` maps
        each model kind accepted to its class (default: this class's :attr:`KINDS`;
        :func:`persim_agent.load_model` passes :data:`persim_agent.kinds.MODEL_KINDS`)."""
        file = origin
        try:
            payload = load_weights(io.BytesIO(data))
        except Exception as e:  # torch raises several types for damaged files
            why = str(e).splitlines()[0][:160] if isinstance(e, ValueError) and str(e) else type(e).__name__
            raise CheckpointError(f"{file} is truncated or corrupt ({why}); retrain or restore it") from None
        if not isinstance(payload, dict) or payload.get("format_version") != FORMAT_VERSION:
            got = payload.get("format_version") if isinstance(payload, dict) else None
            raise CheckpointError(f"{file} has format version {got!r}; this persim reads version "
                                  f"{FORMAT_VERSION}")
        missing = [k for k in _KEYS if k not in payload]
        if missing:
            raise CheckpointError(f"{file} lacks {', '.join(missing)}; it was not written by "
                                  f"PersonalizedSimulator.save")
        try:  # before any gym.make: "module:id" would import the module
            persim_gym.checked_env_id(payload["env_id"], str(file))
        except ValueError as e:
            raise CheckpointError(str(e)) from None
        _check_types(file, payload)
        if env_id is not None and persim_gym.family(env_id).env_id != payload["env_id"]:
            raise CheckpointError(f"{file} is a simulator of {payload['env_id']}, not of {env_id}")
        probe = gym.make(payload["env_id"])
        if (probe.observation_space.shape[0] != payload["state_dim"]
                or list(probe.action_space.shape) != payload["action_shape"]):
            raise CheckpointError(f"{file}: shapes (state {payload['state_dim']}, action "
                                  f"{payload['action_shape']}) do not match {payload['env_id']}")
        space = probe.action_space
        want = int(space.n) if isinstance(space, gym.spaces.Discrete) else None
        if payload["num_actions"] != want:
            raise CheckpointError(f"{file}: field num_actions is {payload['num_actions']!r}, but "
                                  f"{payload['env_id']} has {want if want else 'no'} discrete actions")
        _check_units(file, payload["env_id"], payload["units"])
        _check_finite(file, payload)
        classes = kinds or {kind: cls for kind in cls.KINDS}
        if payload["kind"] not in classes:
            raise CheckpointError(f"{file} holds a {payload['kind']!r} model, not one of "
                                  f"{', '.join(classes)}; load it with persim_agent.load_model")
        try:
            sim = _written_by(classes[payload["kind"]].from_payload(payload, device), payload)
            sim.dataset_recipe = payload.get("dataset_recipe_sha256")
            sim.dataset_sha256 = payload.get("dataset_sha256")
            sim._weights_sha256 = hashlib.sha256(data).hexdigest()
            _check_predicts(file, sim, payload)
            return sim
        except (RuntimeError, TypeError) as e:
            raise CheckpointError(f"{file}: weights do not match the recorded architecture "
                                  f"({str(e).splitlines()[0]})") from None
        except ValueError as e:   # a preset field out of range, or sizes beyond memory
            raise CheckpointError(f"{file}: its recorded architecture is refused: {e}") from None

    @classmethod
    def from_payload(cls, payload: dict[str, Any], device: str = "cpu") -> "PersonalizedSimulator":
        """The simulator of a checked checkpoint payload (see :meth:`from_bytes`)."""
        p = {k: v for k, v in payload["preset"].items() if k in ModelPreset.__dataclass_fields__}
        p.setdefault("steps", 1)  # checkpoints older than the gradient-step floor
        p.setdefault("known_constraints", False)  # ... and than the known-constraint rule
        p.setdefault("wrap_angles", False)  # ... and than wrapped angles
        preset = ModelPreset(**{**p, "state_hidden": tuple(p["state_hidden"]),
                                "action_hidden": tuple(p["action_hidden"])}).override()   # checked
        model = TensorDynamicsModel(
            num_units=len(payload["units"]), state_dim=payload["state_dim"], rank=preset.rank,
            state_hidden=preset.state_hidden, num_actions=payload["num_actions"],
            action_dim=None if payload["num_actions"] else payload["action_shape"][0],
            action_hidden=preset.action_hidden, members=preset.members,
            pooled=payload["kind"] == "pooled")
        model.load_state_dict(payload["state_dict"])
        model.eval()
        norm = Normaliser(**{k: np.asarray(v) for k, v in payload["normaliser"].items()})
        return cls(payload["env_id"], model, norm, payload["units"], preset, payload["kind"],
                   payload["dataset_id"], TrainingHistory(**{
                       k: v for k, v in payload["history"].items()
                       if k in TrainingHistory.__dataclass_fields__}), device)


def _written_by(sim: "PersonalizedSimulator", payload: dict[str, Any]) -> "PersonalizedSimulator":
    """``sim`` with the persim version its checkpoint records (kept when it is saved again)."""
    sim.package_version = str(payload.get("package_version", sim.package_version))
    return sim


#: summary fields the weights file cannot confirm (the wall time)
_UNCHECKED = ("training.train_seconds",)


def summary_differences(expected: Any, recorded: Any, where: str = "") -> list[str]:
    """Where a recorded ``simulator.json`` disagrees with the summary of the weights: one
    ``"field: recorded X, weights say Y"`` per field; a field either side lacks is one too (an
    older persim's summary lacks the newer fields: ``persim check --repair`` re-summarises it);
    NaN equals NaN."""
    if where in _UNCHECKED:
        return []
    if isinstance(expected, dict) and isinstance(recorded, dict):
        at = f"{where}." if where else ""
        out = []
        for k in expected:   # in the summary's order: the weights' SHA-256 first
            if k in recorded:
                out += summary_differences(expected[k], recorded[k], f"{at}{k}")
            elif f"{at}{k}" not in _UNCHECKED:
                out.append(f"{at}{k}: missing")
        return out + [f"{at}{k}: not in the weights' summary" for k in recorded if k not in expected]
    if isinstance(expected, (list, tuple)) and isinstance(recorded, list):
        same = len(expected) == len(recorded) and all(
            not summary_differences(e, r, where) for e, r in zip(expected, recorded))
    else:   # the JSON type too: true is not 1, 4.0 is not 4
        canon = json.loads(json.dumps(expected))
        same = (type(canon) is type(recorded) and canon == recorded) or (
            isinstance(canon, float) and isinstance(recorded, float)
            and math.isnan(canon) and math.isnan(recorded))
    if same:
        return []
    show = lambda v: (s if len(s := json.dumps(v)) <= 40 else s[:36] + "…")  # noqa: E731
    return [f"{where}: recorded {show(recorded)}, weights say {show(expected)}"]


def _is_dict(v: object) -> bool:
    return isinstance(v, dict) and all(isinstance(k, str) for k in v)


#: a checkpoint payload's fields besides its env id and format: what each must be, and its check
_PAYLOAD_FIELDS: dict[str, tuple[str, Callable[[Any], bool]]] = {
    "package_version": ("a string", lambda v: isinstance(v, str)),
    "kind": ("a string", lambda v: isinstance(v, str)),
    "dataset_id": ("a string or None", lambda v: v is None or isinstance(v, str)),
    "dataset_recipe_sha256": ("a SHA-256 hex string", is_sha256),
    "dataset_sha256": ("a SHA-256 hex string", is_sha256),
    "state_dim": ("an int > 0", lambda v: type(v) is int and v > 0),
    "action_shape": ("a list of ints > 0", lambda v: isinstance(v, list) and all(
        type(x) is int and x > 0 for x in v)),
    "num_actions": ("an int > 0 or None", lambda v: v is None or (type(v) is int and v > 0)),
    "units": ("a non-empty list of parameter dicts", lambda v: isinstance(v, list) and bool(v)
              and all(_is_dict(u) for u in v)),
    "preset": ("a dict of preset fields", _is_dict),
    "normaliser": ("a dict of state_mean, state_std and delta_std", lambda v: _is_dict(v)
                   and set(v) == set(Normaliser.__dataclass_fields__)),
    "history": ("a dict of history fields", _is_dict),
    "state_dict": ("a dict of tensors", lambda v: _is_dict(v) and all(map(torch.is_tensor, v.values()))),
}


#: payload fields an older persim did not write
_OPTIONAL = ("package_version", "dataset_recipe_sha256", "dataset_sha256")


def _check_types(file: Path | str, payload: dict[str, Any]) -> None:
    """Each payload field of the type :meth:`PersonalizedSimulator.to_bytes` writes, the
    history's fields included; else one :class:`CheckpointError` naming the file and the field."""
    for k, (allowed, ok) in _PAYLOAD_FIELDS.items():
        if (k in payload or k not in _OPTIONAL) and not ok(payload.get(k)):
            v = payload.get(k)
            raise CheckpointError(f"{file}: field {k} = {v!r:.40} ({type(v).__name__}); it must be "
                                  f"{allowed}; retrain or restore it")
    problem = history_problem(payload["history"])
    if problem:
        raise CheckpointError(f"{file}: field {problem}; retrain or restore it")


def _check_units(file: Path | str, env_id: str, units: list[dict[str, Any]]) -> None:
    """The unit table of a checkpoint: each unit gives every covariate of ``env_id``'s family
    (and maybe some fixed parameters), nothing else, as a finite number in its valid range (what
    ``persim_gym.datasets`` writes); else one :class:`CheckpointError` naming the file and unit."""
    fam = persim_gym.family(env_id)
    names = {p.name for p in fam.params}
    for i, unit in enumerate(units):
        try:
            if not set(fam.covariates) <= set(unit) <= names:
                raise ValueError(f"its keys must include {', '.join(fam.covariates)} and be parameters "
                                 f"of {env_id} ({', '.join(p.name for p in fam.params)})")
            with warnings.catch_warnings():  # units added by persim_agent.latent may lie outside
                warnings.simplefilter("ignore", persim_gym.OutOfTrainingRangeWarning)
                fam.validate(unit)
        except (TypeError, ValueError, OverflowError) as e:
            raise CheckpointError(f"{file}: field units[{i}] = {json.dumps(unit, default=str)[:80]}: "
                                  f"{e}; retrain or restore it") from None


def _check_finite(file: Path, payload: dict[str, Any]) -> None:
    """Refuse weights or a normaliser that would poison every prediction."""
    for key, value in payload["state_dict"].items():
        if not torch.is_tensor(value) or not torch.isfinite(value).all():
            raise CheckpointError(f"{file}: weight {key} holds non-finite values (NaN or inf); "
                                  f"retrain the simulator")
        if value.is_floating_point() and value.numel() and float(value.abs().max()) > WEIGHT_LIMIT:
            # finite, but it overflows float32 on some states the probe at the mean may not meet
            raise CheckpointError(f"{file}: weight {key} reaches {float(value.abs().max()):.3g}, beyond "
                                  f"{WEIGHT_LIMIT:g} (trained simulators' weights stay below 10); retrain "
                                  f"the simulator")
    norm = payload["normaliser"]
    for key in ("state_mean", "state_std", "delta_std"):
        try:
            with np.errstate(over="ignore"):   # the model computes in float32: check it there
                v = np.asarray(norm[key], dtype=float).astype(np.float32)
        except (TypeError, ValueError, OverflowError):
            v = np.full(1, np.nan)
        if v.shape != (payload["state_dim"],) or not np.isfinite(v).all() or (
                key != "state_mean" and (v <= 0).any()):
            raise CheckpointError(f"{file}: field normaliser {key} must be {payload['state_dim']} "
                                  f"finite values{' > 0' if key != 'state_mean' else ''}, got "
                                  f"{json.dumps(norm[key], default=str)[:60]}")


def _check_predicts(file: Path, sim: "PersonalizedSimulator", payload: dict[str, Any]) -> None:
    """One step of every unit and member from the data's mean state: weights or a normaliser that
    are finite in float64 but overflow or vanish in float32 give NaN or inf here."""
    n = len(payload["units"])
    mean = np.tile(np.asarray(payload["normaliser"]["state_mean"], dtype=np.float32), (n, 1))
    action = np.zeros(n, dtype=np.int64) if payload["num_actions"] else \
        np.zeros((n, payload["action_shape"][0]), dtype=np.float32)
    with torch.no_grad():
        probe = sim.predict(np.arange(n), mean, action)
    if not np.isfinite(probe).all():
        raise CheckpointError(f"{file}: its predictions are not finite (weights or normaliser beyond "
                              f"float32's range); retrain the simulator")


class FrozenDynamics:
    """A simulator's networks frozen for inference, weights cast once (autocast would cast each
    weight again at every call): the hot path of planners and of ``PersonalizedSim-v0``. Raw
    float32 states in and out, clipped into the observation space and the family's known rule
    applied, as :meth:`PersonalizedSimulator.step_tensor` does. Training the simulator later
    does not reach a frozen copy; make a new one."""

    def __init__(self, sim: PersonalizedSimulator, dtype: torch.dtype):
        self.sim = sim
        self._factors, self._combine = sim.model.frozen(dtype, sim._mean, sim._std, sim._dstd)
        self._groups: tuple[torch.Tensor, ...] | None = None   # step_members' last grouping

    @torch.no_grad()
    def factors(self, unit: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The agent x action factors u * w for unit ids (M, B) and actions (M, B, ...)."""
        return self._factors(unit, action)

    @torch.no_grad()
    def step(self, state: torch.Tensor, uw: torch.Tensor) -> torch.Tensor:
        """Next states (M, B, D) from states (M, B, D) and :meth:`factors`."""
        sim = self.sim
        delta = self._combine(sim.network_states(state), uw)
        return sim._constrain(torch.clamp(state + delta, sim._low, sim._high))

    @torch.no_grad()
    def step_members(self, members: torch.Tensor, unit: torch.Tensor, state: torch.Tensor,
                     action: torch.Tensor) -> torch.Tensor:
        """Next states (B, D) where row i is predicted by member ``members[i]`` alone: the rows
        are grouped by member into one (M, rows, D) batch, so a step costs one batched matmul
        per layer at 1/M of the whole ensemble's work."""
        if self._groups is None or not torch.equal(self._groups[0], members):
            self._groups = (members.clone(), *self._grouping(members))   # kept until members change
        _, grid, order, group, slot = self._groups
        nxt = self.step(state[grid], self.factors(unit[grid], action[grid]))
        out = torch.empty_like(state)
        out[order] = nxt[group, slot]
        return out

    def _grouping(self, members: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``(grid, order, group, slot)``: ``grid`` (M, width) the rows of each member's group
        (padded with row 0), and row ``order[i]``'s place in it, ``(group[i], slot[i])``."""
        m, b = self.sim.members, len(members)
        counts = torch.bincount(members, minlength=m)
        order = torch.argsort(members, stable=True)
        group = members[order]
        slot = torch.arange(b, device=members.device) - (torch.cumsum(counts, 0) - counts)[group]
        grid = torch.zeros(m, int(counts.max()), dtype=torch.long, device=members.device)
        grid[group, slot] = order
        return grid, order, group, slot
