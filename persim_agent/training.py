"""Training the ensemble (Algorithm 1): all members in one batched model and one optimiser,
each member with its own initialisation and its own shuffling of the training transitions."""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import hashlib
import io
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from persim_agent.hardware import training_bf16, warn_slow_bf16
from persim_agent.model import TensorDynamicsModel
from persim_agent.presets import ModelPreset
from persim_gym import family
from persim_gym.datasets import Transitions
from persim_core.files import digest_matches, load_weights, read_regular_file, save_with_digest


class TrainingDiverged(FloatingPointError):
    """A loss became NaN or infinite."""


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C or SIGTERM during training; the last finished epoch is saved in ``checkpoint``."""

    def __init__(self, epoch: int, checkpoint: Path | None, resume: str = "the same command with --resume"):
        self.epoch, self.checkpoint = epoch, checkpoint
        super().__init__(f"training interrupted in epoch {epoch + 1}" + (
            f"; epochs 1-{epoch} are saved in {checkpoint}: run {resume}" if checkpoint and epoch else ""))


@dataclass
class Normaliser:
    """z-scores states (and continuous actions are left as they are); deltas are divided by their
    standard deviation only, so that a low-rank delta stays low-rank."""

    state_mean: np.ndarray
    state_std: np.ndarray
    delta_std: np.ndarray

    @classmethod
    def fit(cls, obs: np.ndarray, next_obs: np.ndarray, inputs: np.ndarray | None = None) -> "Normaliser":
        """From transitions; ``inputs``: the states as the networks see them (default ``obs``)."""
        floor = lambda s: np.where(s > 1e-8, s, 1.0)  # noqa: E731
        inputs = obs if inputs is None else inputs
        return cls(inputs.mean(0), floor(inputs.std(0)), floor((next_obs - obs).std(0)))

    def tensors(self, device: torch.device | str) -> tuple[torch.Tensor, ...]:
        return tuple(torch.as_tensor(x, dtype=torch.float32, device=device)
                     for x in (self.state_mean, self.state_std, self.delta_std))


@dataclass
class TrainingHistory:
    """Per-epoch losses and what the schedule did (``best_epoch`` holds the weights kept)."""

    train_loss: list[float] = field(default_factory=list)
    val_loss: list[float] = field(default_factory=list)       # mean over members
    val_loss_members: list[list[float]] = field(default_factory=list)
    best_epoch: int = 0
    seconds: float | None = 0.0   # wall time (None: read back from a checkpoint, which keeps none)
    planned_epochs: int = 0
    batches_per_epoch: int = 0
    steps: int = 0                # gradient steps taken (per member)
    stopped_early: bool = False
    excluded: int = 0             # transitions left out as shaped by the family's known rule
    bf16: bool | None = None      # trained under bf16 autocast (None: not recorded, the preset's)

    def used_bf16(self, preset_bf16: bool) -> bool:
        """Whether training ran under bf16 autocast (histories from before this was recorded:
        the preset's ``bf16``, which training then always applied)."""
        return preset_bf16 if self.bf16 is None else self.bf16

    @property
    def epochs(self) -> int:
        """Epochs actually trained."""
        return len(self.train_loss)

    @property
    def best_val(self) -> float:
        """Validation MSE (normalised) of the weights kept; NaN without a hold-out."""
        return self.val_loss[self.best_epoch] if self.val_loss else float("nan")


def split_indices(n: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A random ``val_fraction`` of the transitions (drawn across all trajectories) for validation."""
    perm = np.random.default_rng([seed, 7]).permutation(n)
    n_val = max(1, int(round(val_fraction * n)))
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


def split_windows(data: Transitions, val_fraction: float, k: int, seed: int
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Episodes cut into consecutive stretches of ``k`` transitions (each one's ``next_obs`` the
    next one's ``obs``); a random ``val_fraction`` of the stretches held out. Returns the training
    transitions and the held-out stretches' first transitions (each begins ``k`` held out)."""
    n = len(data)
    if k > n:
        raise ValueError(f"val_steps={k} is more than the dataset's {n} transitions; use a smaller one")
    ends = np.append(np.asarray(data.episode_start)[1:], n)
    starts = np.concatenate([np.arange(s, e - k + 1, k) for s, e in zip(data.episode_start, ends)]
                            or [np.arange(0)]).astype(int)
    link = np.append(_continues(data), False)
    whole = np.array([link[s:s + k - 1].all() for s in starts], bool) if len(starts) else starts.astype(bool)
    starts = starts[whole]
    if not len(starts):
        raise ValueError(f"val_steps={k}: the dataset's episodes hold no {k} consecutive transitions; use "
                         f"a smaller one")
    rng = np.random.default_rng(seed)
    val = np.sort(rng.choice(starts, max(1, int(round(val_fraction * n / k))), replace=False)
                  if val_fraction * n / k < len(starts) else starts)
    held = np.zeros(n, bool)
    held[(val[:, None] + np.arange(k)).ravel()] = True
    return np.flatnonzero(~held), val


def build_model(data: Transitions, preset: ModelPreset, pooled: bool, seed: int,
                num_actions: int | None) -> TensorDynamicsModel:
    return TensorDynamicsModel(
        num_units=len(data.units), state_dim=data.obs.shape[1], rank=preset.rank,
        state_hidden=preset.state_hidden, num_actions=num_actions,
        action_dim=None if num_actions else data.action.shape[1],
        action_hidden=preset.action_hidden, members=preset.ensemble, pooled=pooled, seed=seed)


def train_ensemble(data: Transitions, preset: ModelPreset, *, pooled: bool = False, seed: int = 0,
                   num_actions: int | None = None, device: str = "cpu", progress: bool = True,
                   checkpoint: str | Path | None = None, resume: bool = False,
                   tensorboard: str | Path | None = None
                   ) -> tuple[TensorDynamicsModel, Normaliser, TrainingHistory]:
    """Fit ``preset.ensemble`` members on ``data``: MSE on normalised deltas, Adam, the schedule
    of :class:`ModelPreset` (300 epochs or a gradient-step floor, its learning-rate schedule, the
    hold-out's best epoch kept, optional early stopping); transitions shaped by the family's known
    rule are left out.

    With ``checkpoint`` the whole training state (weights, optimiser, schedule, shuffling
    generator, best weights so far) is written there atomically after every epoch; Ctrl-C or
    SIGTERM then raises :class:`TrainingInterrupted`, and ``resume=True`` continues from the file
    to the same weights an uninterrupted run gives (same data, settings and threads).

    ``tensorboard``: a directory for a TensorBoard log of each epoch's losses and learning rate,
    written by SB3's logger (needs ``pip install persim[tensorboard]``)."""
    t0 = time.perf_counter()
    for name in ("obs", "next_obs", "action"):
        arr = np.asarray(getattr(data, name), dtype=np.float64)
        if not np.isfinite(arr).all():
            row = int(np.argwhere(~np.isfinite(arr))[0][0])
            raise ValueError(f"the dataset's {name} holds non-finite values (first at transition "
                             f"{row}); clean the data before training")
    torch.manual_seed(seed)
    dev = torch.device(device)
    k_val = preset.val_steps
    if preset.val_fraction > 0 and k_val > 1:   # held-out stretches, val_idx their first transitions
        train_idx, val_idx = split_windows(data, preset.val_fraction, k_val, seed)
    elif preset.val_fraction > 0:
        train_idx, val_idx = split_indices(len(data), preset.val_fraction, seed)
        if len(train_idx) == 0:
            raise ValueError(f"val_fraction={preset.val_fraction:g} leaves none of the dataset's "
                             f"{len(data)} transitions to train on; use a smaller one (0.2 is usual)")
    else:
        train_idx, val_idx = np.arange(len(data)), np.arange(0)
    fam = family(data.env_id)
    hit = fam.constraint_hit
    if preset.known_constraints and hit is not None:  # transitions a known rule shaped
        shaped = np.asarray(hit(data.obs, data.next_obs), dtype=bool)
        train_idx = train_idx[~shaped[train_idx]]
        # a held-out stretch is scored open-loop through its steps: one a rule shaped is left out
        keep = (~shaped[val_idx] if k_val == 1 or not len(val_idx) else
                ~shaped[val_idx[:, None] + np.arange(k_val)].any(axis=1))
        val_idx = val_idx[keep]
        excluded = int(shaped.sum())
    else:
        excluded = 0
    seen = fam.wrap_angles(data.obs) if preset.wrap_angles else data.obs  # as the networks see them
    norm = Normaliser.fit(data.obs[train_idx], data.next_obs[train_idx], seen[train_idx])
    mean, std, dstd = norm.tensors(dev)
    obs = torch.as_tensor(data.obs, dtype=torch.float32, device=dev)
    x_all = (torch.as_tensor(seen, dtype=torch.float32, device=dev) - mean) / std
    y_all = (torch.as_tensor(data.next_obs, dtype=torch.float32, device=dev) - obs) / dstd
    a_all = torch.as_tensor(data.action, device=dev)
    a_all = a_all.long() if num_actions else a_all.float()
    u_all = torch.as_tensor(data.unit, dtype=torch.long, device=dev)

    model = build_model(data, preset, pooled, seed, num_actions).to(dev)
    m, bs, k_steps = preset.ensemble, preset.batch_size, preset.loss_steps
    nobs = torch.as_tensor(data.next_obs, dtype=torch.float32, device=dev)
    wrap = fam.wrap_angles if preset.wrap_angles else (lambda s: s)
    if k_steps > 1:   # samples are the first steps of K-step stretches of training transitions
        train_idx = rollout_starts(data, train_idx, k_steps)
    tr = torch.as_tensor(train_idx, device=dev)
    va = torch.as_tensor(val_idx, device=dev)
    n_batches = max(1, math.ceil(len(tr) / bs))
    epochs = preset.planned_epochs(n_batches)
    if epochs % preset.snapshots:
        fit = preset.snapshots * max(1, epochs // preset.snapshots)
        raise ValueError(f"snapshots={preset.snapshots} cycles need a whole number of epochs each, and "
                         f"epochs={epochs} is not a multiple of {preset.snapshots} (give --epochs {fit})")
    cycle_epochs = epochs // preset.snapshots
    patience = preset.planned_patience(epochs)
    total_steps = epochs * n_batches
    opt = torch.optim.Adam(model.parameters(), lr=preset.lr, fused=True)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: preset.lr_factor(step, total_steps))
    gen = torch.Generator(device="cpu").manual_seed(seed + 1)
    hist = TrainingHistory(planned_epochs=epochs, batches_per_epoch=n_batches, excluded=excluded,
                           bf16=training_bf16(preset.bf16, dev))
    best, best_state, since_best = math.inf, None, 0
    snaps: list[dict[str, torch.Tensor]] = []   # each finished cycle's weights (snapshots > 1)

    checkpoint = Path(checkpoint) if checkpoint is not None else None
    fingerprint = _fingerprint(data, preset, pooled, seed) if checkpoint is not None else ""
    start = 0
    if resume:
        start, best, best_state, since_best, seconds, snaps = _restore(
            checkpoint, fingerprint, model, opt, sched, gen, hist, preset.snapshots, cycle_epochs)
        t0 -= seconds
        idx = tr[:min(len(tr), bs)].unsqueeze(0).expand(m, -1)
        _check_resumed_predicts(checkpoint, model, best_state, (u_all[idx], x_all[idx], a_all[idx]))
        # a resumed run keeps the precision it started in (the same weights as an uninterrupted
        # run), and says so where that is emulated bf16
        hist.bf16 = hist.used_bf16(preset.bf16)
        if hist.bf16:
            warn_slow_bf16(dev)
    log = tensorboard_logger(tensorboard)
    bar = tqdm(range(start, epochs), desc=f"train {'pooled' if pooled else 'persim'}",
               unit="epoch", disable=not progress, initial=start, total=epochs)
    epoch = start
    try:
        for epoch in bar:
            model.train()
            # each member its own permutation of the training transitions
            order = torch.stack([torch.randperm(len(tr), generator=gen) for _ in range(m)]).to(dev)
            total = 0.0
            for b in range(n_batches):
                idx = tr[order[:, b * bs:(b + 1) * bs]]  # (M, B)
                if k_steps == 1:
                    with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=hist.bf16):
                        pred = model(u_all[idx], x_all[idx], a_all[idx])
                    loss = (pred.float() - y_all[idx]).pow(2).mean()
                else:
                    loss = _rollout_loss(model, idx, k_steps, u_all, a_all, obs, nobs, wrap,
                                         (mean, std, dstd), hist.bf16)
                if not torch.isfinite(loss):
                    raise TrainingDiverged(
                        f"training loss became {loss.item()} at epoch {epoch + 1}, batch {b + 1}; lower "
                        f"the learning rate (lr={preset.lr:g}) or check the dataset for non-finite values")
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                sched.step()
                total += loss.item()
            hist.train_loss.append(total / n_batches)
            hist.steps = (epoch + 1) * n_batches
            if not len(va):
                hist.best_epoch = epoch
                bar.set_postfix(train=f"{hist.train_loss[-1]:.4g}")
            else:
                val = (validation_loss(model, u_all[va], x_all[va], a_all[va], y_all[va]) if k_val == 1
                       else open_loop_validation(model, va, k_val, u_all, a_all, obs, nobs, wrap,
                                                 (mean, std, dstd)))
                if not np.isfinite(val).all():
                    raise TrainingDiverged(f"validation loss became non-finite at epoch {epoch + 1}: {val}")
                hist.val_loss.append(float(val.mean()))
                hist.val_loss_members.append([float(v) for v in val])
                bar.set_postfix(train=f"{hist.train_loss[-1]:.4g}", val=f"{hist.val_loss[-1]:.4g}")
                if hist.val_loss[-1] < best:
                    best, hist.best_epoch, since_best = hist.val_loss[-1], epoch, 0
                    best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
                else:
                    since_best += 1
            if log is not None:
                log.record("train/loss", hist.train_loss[-1])
                if len(va):
                    log.record("val/loss", hist.val_loss[-1])
                log.record("train/learning_rate", sched.get_last_lr()[0])
                log.dump(hist.steps)
            if preset.snapshots > 1 and (epoch + 1) % cycle_epochs == 0 and epoch + 1 < epochs:
                snaps.append({k: v.detach().clone() for k, v in model.state_dict().items()})
            if checkpoint is not None:
                _save_state(checkpoint, fingerprint, epoch + 1, model, opt, sched, gen, hist, best,
                            best_state, since_best, time.perf_counter() - t0, snaps)
            if patience is not None and since_best >= patience:
                hist.stopped_early = True
                break
    except KeyboardInterrupt:
        raise TrainingInterrupted(epoch, checkpoint) from None
    finally:
        if log is not None:
            log.close()
    if best_state is not None:
        model.load_state_dict(best_state)
    if snaps:
        model = _snapshot_ensemble(data, preset, pooled, seed, num_actions,
                                   [*snaps, model.state_dict()]).to(dev)
    model.eval()
    hist.seconds = time.perf_counter() - t0
    return model, norm, hist


def _snapshot_ensemble(data: Transitions, preset: ModelPreset, pooled: bool, seed: int,
                       num_actions: int | None, states: list[dict[str, torch.Tensor]]) -> TensorDynamicsModel:
    """One model of ``preset.members`` members: the trained members' weights at the end of each
    cycle, cycle by cycle (every weight holds its members along its first dimension)."""
    model = build_model(data, dataclasses.replace(preset, ensemble=preset.members, snapshots=1), pooled, seed,
                        num_actions)
    model.load_state_dict({k: torch.cat([st[k] for st in states]) for k in states[0]})
    return model


def _continues(data: Transitions) -> np.ndarray:
    """For each transition but the last, whether the next one continues it: the same unit's
    episode, not ended, its ``next_obs`` the next one's ``obs``."""
    return ((data.unit[1:] == data.unit[:-1]) & ~np.asarray(data.terminated[:-1], bool)
            & ~np.asarray(data.truncated[:-1], bool) & (data.next_obs[:-1] == data.obs[1:]).all(axis=1))


def rollout_starts(data: Transitions, train_idx: np.ndarray, k: int) -> np.ndarray:
    """The transitions of ``train_idx`` that begin ``k`` consecutive training transitions of one
    episode (each one's ``next_obs`` the following one's ``obs``, no termination or truncation
    before the last); refused where there are none."""
    n = len(data)
    if k > n:
        raise ValueError(f"loss_steps={k} is more than the dataset's {n} transitions; use a smaller one")
    train = np.zeros(n, bool)
    train[train_idx] = True
    link = _continues(data)
    ok = train.copy()
    for j in range(1, k):
        ok[:n - j] &= link[j - 1:n - 1] & train[j:]
        ok[n - j:] = False
    starts = np.flatnonzero(ok)
    if not len(starts):
        raise ValueError(f"loss_steps={k}: the dataset holds no {k} consecutive training transitions of "
                         f"one episode; use a smaller one")
    return starts


def _rollout_loss(model: TensorDynamicsModel, idx: torch.Tensor, k: int, unit: torch.Tensor,
                  action: torch.Tensor, obs: torch.Tensor, next_obs: torch.Tensor, wrap,
                  norm: tuple[torch.Tensor, ...], bf16: bool) -> torch.Tensor:
    """Mean over ``k`` open-loop steps from the data states ``obs[idx]`` of the normalised error of
    each predicted next state, the model's own prediction fed to the next step (gradients through
    the whole rollout); its first step is the one-step loss."""
    mean, std, dstd = norm
    state = obs[idx]
    total = 0.0
    for j in range(k):
        with torch.autocast(idx.device.type, dtype=torch.bfloat16, enabled=bf16):
            delta = model(unit[idx], (wrap(state) - mean) / std, action[idx + j]).float()
        total = total + (delta - (next_obs[idx + j] - state) / dstd).pow(2).mean()
        state = state + delta * dstd
    return total / k


def tensorboard_logger(directory: str | Path | None) -> Any:
    """SB3's logger writing TensorBoard event files under ``directory`` (``None``: no log). A
    write the operating system refuses (a full disk) is one error naming ``directory``, at the
    next record, dump or close; the writer thread's own traceback is not printed."""
    if directory is None:
        return None
    check_tensorboard("--tensorboard")
    import threading

    from stable_baselines3.common.logger import Logger, TensorBoardOutputFormat

    from persim_core.files import WriteFailed

    directory = Path(directory)

    @contextlib.contextmanager
    def named():
        try:
            yield
        except OSError as e:
            raise WriteFailed(f"could not write the TensorBoard log in {directory} "
                              f"({e.strerror or e})") from None

    class Output(TensorBoardOutputFormat):
        def write(self, *args: Any, **kwargs: Any) -> None:
            with named():
                super().write(*args, **kwargs)

        def close(self) -> None:
            with named():
                super().close()

    if not getattr(threading.excepthook, "persim", False):
        previous = threading.excepthook

        def hook(args: Any) -> None:   # tensorboard raises it again in the caller's thread
            writer = type(args.thread).__name__ == "_AsyncWriterThread"
            if not (writer and isinstance(args.exc_value, OSError)):
                previous(args)
        hook.persim = True
        threading.excepthook = hook
    with named():
        directory.mkdir(parents=True, exist_ok=True)
        return Logger(str(directory), [Output(str(directory))])


def check_tensorboard(flag: str) -> None:
    """Refuse ``flag`` in one line where the ``tensorboard`` package is missing."""
    import importlib.util
    if importlib.util.find_spec("tensorboard") is None:
        raise ValueError(f"{flag} needs the tensorboard package: pip install 'persim[tensorboard]'")


def _fingerprint(data: Transitions, preset: ModelPreset, pooled: bool, seed: int) -> str:
    """What a checkpoint must have been trained on to be resumed: data, settings, seed."""
    h = hashlib.sha256(repr((preset.record(), pooled, seed, data.env_id)).encode())
    for arr in (data.obs, data.action, data.next_obs, data.unit):
        h.update(np.ascontiguousarray(arr).tobytes())
    return h.hexdigest()


def _save_state(file: Path, fingerprint: str, epochs_done: int, model, opt, sched, gen, hist,
                best, best_state, since_best, seconds, snapshots) -> None:
    state = {"fingerprint": fingerprint, "epochs_done": epochs_done,
             "model": model.state_dict(), "optimizer": opt.state_dict(),
             "scheduler": sched.state_dict(), "generator": gen.get_state(),
             "history": dataclasses.asdict(hist), "best": best, "best_state": best_state,
             "since_best": since_best, "seconds": seconds, "snapshots": snapshots}
    save_with_digest(file, state)


def check_optimizer_state(file: Path, saved: object, opt: torch.optim.Optimizer) -> None:
    """Refuse an optimizer state that does not fit ``opt``'s parameters (Adam's moments of another
    shape or dtype, other groups): torch would load it and then fail inside its kernels, up to a
    segmentation fault."""
    params = [p for group in opt.param_groups for p in group["params"]]
    own = opt.state_dict()["param_groups"]
    try:
        groups, state = saved["param_groups"], saved["state"]
        ok = (isinstance(groups, list) and len(groups) == len(own)
              and all(isinstance(g, dict) and g.get("params") == o["params"] for g, o in zip(groups, own))
              and isinstance(state, dict) and set(state) <= set(range(len(params))))
        for i, s in state.items() if ok else ():
            p = params[i]
            ok = ok and isinstance(s, dict) and all(
                isinstance(s.get(k), torch.Tensor) and s[k].shape == p.shape and s[k].dtype == p.dtype
                and bool(torch.isfinite(s[k]).all()) for k in ("exp_avg", "exp_avg_sq")) \
                and bool((s["exp_avg_sq"] >= 0).all())   # a mean of squares
            step = s.get("step") if isinstance(s, dict) else None
            ok = ok and isinstance(step, torch.Tensor) and step.numel() == 1 and bool(torch.isfinite(step))
        ok = ok and all(_adam_settings_possible(g) for g in groups)
    except (KeyError, TypeError, AttributeError):
        ok = False
    if not ok:
        raise ValueError(f"--resume: {file} holds an optimizer state that does not fit this model "
                         f"(Adam's moments of other shapes or types, or settings no Adam has); train "
                         f"without --resume")


def _adam_settings_possible(group: dict) -> bool:
    """betas in [0, 1) and eps > 0 where the group has them (lr and the rest: :func:`_check_like`)."""
    betas, eps = group.get("betas", (0.0, 0.0)), group.get("eps", 1.0)
    return (isinstance(betas, (list, tuple)) and len(betas) == 2 and all(_finite(b) and b < 1 for b in betas)
            and _finite(eps) and eps > 0)


def _restore(file: Path | None, fingerprint: str, model, opt, sched, gen, hist, snapshots: int = 1,
             cycle_epochs: int = 1):
    if file is None or not file.exists():
        raise FileNotFoundError(f"--resume: no training checkpoint at {file}; train without --resume")
    data = read_regular_file(file, "--resume: training checkpoint")
    try:
        st = load_weights(io.BytesIO(data))
    except Exception as e:  # torch raises several types (a ValueError among them) for damaged files
        raise ValueError(f"--resume: {file} is damaged or truncated ({type(e).__name__}); train "
                         f"without --resume") from None
    try:
        if st["fingerprint"] != fingerprint:
            raise ValueError(f"--resume: {file} was written for other data or settings; train "
                             f"without --resume (or with the settings of the interrupted run)")
        if not digest_matches(st):
            raise ValueError(f"--resume: {file} was changed after it was written (its digest does "
                             f"not match; or it is from an older persim); train without --resume")
        _check_state(file, st, hist.planned_epochs)
        check_optimizer_state(file, st["optimizer"], opt)
        _check_like(file, st["optimizer"]["param_groups"], opt.state_dict()["param_groups"],
                    "optimizer.param_groups")
        _check_like(file, st["scheduler"], sched.state_dict(), "scheduler")
        _check_scheduler(file, st, sched, hist.batches_per_epoch)
        snaps = st.get("snapshots", [])   # absent from checkpoints older than snapshot ensembles
        own = model.state_dict()
        kept = min(st["epochs_done"] // cycle_epochs, snapshots - 1)
        if not (isinstance(snaps, list) and len(snaps) == kept and all(
                isinstance(w, dict) and set(w) == set(own) and all(
                    torch.is_tensor(w[k]) and w[k].shape == v.shape and w[k].dtype == v.dtype
                    and bool(torch.isfinite(w[k]).all()) for k, v in own.items()) for w in snaps)):
            raise ValueError(f"--resume: {file} holds snapshots that {st['epochs_done']} epochs of this "
                             f"training cannot have kept; train without --resume")
        model.load_state_dict(st["model"])
        opt.load_state_dict(st["optimizer"])
        sched.load_state_dict(st["scheduler"])
        gen.set_state(st["generator"])
    except ValueError:
        raise
    except Exception as e:  # torch raises several types for damaged files
        raise ValueError(f"--resume: {file} is damaged ({type(e).__name__}); train without "
                         f"--resume") from None
    hist.bf16 = None   # unless the checkpoint records it (older ones do not)
    for k, v in st["history"].items():
        setattr(hist, k, v)
    return st["epochs_done"], st["best"], st["best_state"], st["since_best"], st["seconds"], snaps


def _check_scheduler(file: Path, st: dict, sched, batches_per_epoch: int) -> None:
    """The learning-rate schedule is this training's own, at the step its epochs reached: a crafted
    ``last_epoch`` or ``base_lrs`` would train on at another rate."""
    saved, steps = st["scheduler"], st["epochs_done"] * batches_per_epoch
    for key, want in (("last_epoch", steps), ("_step_count", steps + 1),
                      ("base_lrs", sched.state_dict()["base_lrs"])):
        if saved[key] != want:
            raise ValueError(f"--resume: {file} holds scheduler.{key} = {saved[key]!r:.40}, but "
                             f"{st['epochs_done']} epochs of this training reach {want!r:.40}; train "
                             f"without --resume")
    if st["history"].get("batches_per_epoch", batches_per_epoch) != batches_per_epoch:
        raise ValueError(f"--resume: {file} holds history.batches_per_epoch = "
                         f"{st['history']['batches_per_epoch']}, but this training has "
                         f"{batches_per_epoch}; train without --resume")


def _check_resumed_predicts(file: Path, model: torch.nn.Module, best_state: dict | None,
                            batch: tuple) -> None:
    """The resumed weights (and the best epoch's) predict finite deltas on a batch of the data:
    weights that are finite but beyond float32's range (3e38) would train on to NaN."""
    with torch.no_grad():
        for state in (None, best_state):
            net = model
            if state is not None:
                net = copy.deepcopy(model)
                try:
                    net.load_state_dict(state)
                except (RuntimeError, TypeError, AttributeError) as e:
                    raise ValueError(f"--resume: {file} holds a best epoch's weights of another "
                                     f"model ({type(e).__name__}); train without --resume") from None
            if not bool(torch.isfinite(net(*batch)).all()):
                raise ValueError(f"--resume: {file} holds weights whose predictions are not finite "
                                 f"(beyond float32's range); train without --resume")


def _unlike(saved: object, own: object, at: str) -> tuple[str, object] | None:
    """The first place (and its value) where ``saved`` lacks ``own``'s structure (dict keys, list
    lengths, value types) or holds a number not finite and >= 0 (an optimizer's or scheduler's
    state: rates, betas, counters); ``None`` where it has it."""
    if isinstance(own, dict):
        if not isinstance(saved, dict) or set(saved) != set(own):
            return at, saved
        return next(filter(None, (_unlike(saved[k], own[k], f"{at}.{k}") for k in own)), None)
    if isinstance(own, (list, tuple)):
        if type(saved) is not type(own) or len(saved) != len(own):
            return at, saved
        return next(filter(None, (_unlike(s, o, f"{at}[{i}]") for i, (s, o) in enumerate(zip(saved, own)))),
                    None)
    if type(own) in (int, float):
        return None if _finite(saved) else (at, saved)
    return None if type(saved) is type(own) else (at, saved)


def _check_like(file: Path, saved: object, own: object, at: str) -> None:
    """Refuse a saved state ``at`` not of the structure of this training's own (:func:`_unlike`)."""
    bad = _unlike(saved, own, at)
    if bad is not None:
        raise ValueError(f"--resume: {file} holds {bad[0]} = {bad[1]!r:.40} ({type(bad[1]).__name__}); "
                         f"it must be as this training's own (its keys, types, finite numbers >= 0); "
                         f"train without --resume")


def _count(v: object) -> bool:
    return type(v) is int and v >= 0


def _finite(v: object) -> bool:
    return type(v) in (int, float) and math.isfinite(v) and v >= 0


#: a training state's history fields besides the losses: what each must be, and its check
_HISTORY_FIELDS = {
    **{k: ("an int >= 0", _count) for k in ("best_epoch", "planned_epochs", "batches_per_epoch",
                                            "steps", "excluded")},
    **{k: ("a list of numbers", lambda v: isinstance(v, list) and all(type(x) in (int, float) for x in v))
       for k in ("train_loss", "val_loss")},
    "val_loss_members": ("a list of lists of numbers", lambda v: isinstance(v, list) and all(
        isinstance(row, list) and all(type(x) in (int, float) for x in row) for row in v)),
    "stopped_early": ("a bool", lambda v: type(v) is bool),
    "bf16": ("a bool or None", lambda v: v is None or type(v) is bool),
    "seconds": ("a finite number >= 0 or None", lambda v: v is None or _finite(v))}


def history_problem(history: dict) -> str | None:
    """What is wrong with a saved history's fields (``"history.best_epoch = 'x' (str); it must
    be an int >= 0"``), or ``None`` when each is of the type training writes."""
    for k, (allowed, ok) in _HISTORY_FIELDS.items():
        if k in history and not ok(history[k]):
            return f"history.{k} = {history[k]!r:.40} ({type(history[k]).__name__}); it must be {allowed}"
    val, best = history.get("val_loss", []), history.get("best_epoch", 0)
    if val and best >= len(val):
        return f"history.best_epoch = {best}; it must be below the {len(val)} epochs of history.val_loss"
    return None


def _check_state(file: Path, st: dict, epochs: int) -> None:
    """The counters and weights of a training state are ones a training could have written."""
    done, since = st["epochs_done"], st["since_best"]
    if not (isinstance(done, int) and 0 < done <= epochs and isinstance(since, int) and 0 <= since < done):
        raise ValueError(f"--resume: {file} holds impossible counters (epochs_done {done!r} of "
                         f"{epochs}, since_best {since!r}); train without --resume")
    history = st["history"]
    if not isinstance(history, dict) or set(history) - set(TrainingHistory.__dataclass_fields__) \
            or not all(isinstance(history.get(k), list)
                       for k in ("train_loss", "val_loss", "val_loss_members")) \
            or len(history["train_loss"]) != done or not all(
                isinstance(x, (int, float)) for k in ("train_loss", "val_loss") for x in history[k]):
        raise ValueError(f"--resume: {file} holds no history of its {done} epochs; train without --resume")
    problem = history_problem(history)
    if problem:
        raise ValueError(f"--resume: {file} holds {problem}; train without --resume")
    if history.get("planned_epochs", epochs) != epochs:
        raise ValueError(f"--resume: {file} holds history.planned_epochs = {history['planned_epochs']}, "
                         f"but this training plans {epochs} epochs; train without --resume")
    if not isinstance(st["best"], float) or math.isnan(st["best"]) or st["best"] < 0 \
            or not _finite(st["seconds"]):   # best: a mean squared error (inf before the first)
        raise ValueError(f"--resume: {file} holds an impossible best loss or time; train without --resume")
    if not all(torch.isfinite(v).all() for w in (st["model"], st["best_state"] or {})
               for v in w.values() if torch.is_tensor(v) and v.is_floating_point()):
        raise ValueError(f"--resume: {file} holds non-finite weights; train without --resume")


@torch.no_grad()
def open_loop_validation(model: TensorDynamicsModel, starts: torch.Tensor, k: int, unit: torch.Tensor,
                         action: torch.Tensor, obs: torch.Tensor, next_obs: torch.Tensor, wrap,
                         norm: tuple[torch.Tensor, ...], chunk: int = 8192) -> np.ndarray:
    """Per-member mean squared error, in units of the data's state spread, of the states each
    member predicts along ``k``-step open-loop rollouts from the held-out stretches' first states
    ``obs[starts]`` (each step fed the member's own prediction, in float32)."""
    model.eval()
    mean, std, dstd = norm
    m = model.members
    sums = torch.zeros(m, device=obs.device)
    spread = next_obs.std(0).clamp_min(1e-6)
    for i in range(0, len(starts), chunk):
        idx = starts[i:i + chunk].unsqueeze(0).expand(m, -1)   # (M, W)
        state = obs[idx]
        for j in range(k):
            state = state + model(unit[idx], (wrap(state) - mean) / std, action[idx + j]) * dstd
            sums += ((state - next_obs[idx + j]) / spread).pow(2).mean(-1).sum(-1)
    model.train()
    return (sums / (len(starts) * k)).cpu().numpy()


@torch.no_grad()
def validation_loss(model: TensorDynamicsModel, unit: torch.Tensor, x: torch.Tensor,
                    action: torch.Tensor, y: torch.Tensor, chunk: int = 65536) -> np.ndarray:
    """Per-member MSE on normalised deltas of the held-out transitions."""
    model.eval()
    m = model.members
    sums = torch.zeros(m, device=x.device)
    for i in range(0, len(x), chunk):
        sl = slice(i, i + chunk)
        rep = lambda t: t[sl].unsqueeze(0).expand(m, *t[sl].shape)  # noqa: E731
        pred = model(rep(unit), rep(x), rep(action))
        sums += (pred - rep(y)).pow(2).mean(-1).sum(-1)
    model.train()
    return (sums / len(x)).cpu().numpy()
