"""One-call Python faces of the CLI's pipeline steps."""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import persim_gym
from persim_agent import cadm
from persim_agent.kinds import MODEL_KINDS, check_kind
from persim_agent.presets import RANK_CHOICES, preset
from persim_agent.simulator import PersonalizedSimulator, check_device
from persim_agent.training import TrainingInterrupted, train_ensemble
from persim_core.backend import resolve_backend, run_tasks
from persim_gym.datasets import Transitions, load_transitions


TRAINING_CHECKPOINT = "training-checkpoint.pt"


def fit(data: Transitions, kind: str = "persim", seed: int = 0, device: str = "cpu",
        progress: bool = True, dataset_id: str | None = None, checkpoint: str | Path | None = None,
        resume: bool = False, tensorboard: str | Path | None = None, **overrides
        ) -> PersonalizedSimulator:
    """Train a simulator on loaded transitions; ``kind``: ``persim``, ``pooled``, or the CaDM
    baselines ``cadm`` / ``cadm-pets`` (:mod:`persim_agent.cadm`); ``overrides`` change preset
    fields; ``checkpoint``/``resume``/``tensorboard`` as in
    :func:`~persim_agent.training.train_ensemble` (persim and pooled only: CaDM trains without
    an epoch checkpoint or log)."""
    check_kind(kind)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if MODEL_KINDS[kind] is cadm.CaDMSimulator:
        if resume or tensorboard:
            raise ValueError(f"--{'resume' if resume else 'tensorboard'} applies to persim and "
                             f"pooled training, not CaDM")
        return _recorded(cadm.fit(data, kind, seed, device, progress, dataset_id, **overrides), data)
    space = gym.make(data.env_id).action_space
    num_actions = int(space.n) if isinstance(space, gym.spaces.Discrete) else None
    check_device(device)
    p = preset(data.env_id, **overrides)
    model, norm, hist = train_ensemble(data, p, pooled=kind == "pooled", seed=seed,
                                       num_actions=num_actions, device=device, progress=progress,
                                       checkpoint=checkpoint, resume=resume,
                                       tensorboard=tensorboard)
    return _recorded(PersonalizedSimulator(data.env_id, model, norm, data.units, p, kind, dataset_id,
                                           hist, device), data)


def _recorded(sim: PersonalizedSimulator, data: Transitions) -> PersonalizedSimulator:
    """``sim`` recording the recipe and arrays' hash of the dataset it names (a rebuild or an edit
    under it is then refused for starts and scales)."""
    if sim.dataset_id is not None:
        sim.dataset_recipe, sim.dataset_sha256 = data.recipe_sha256, data.sha256
    return sim


def fit_all(jobs: Sequence[dict[str, Any]], data: Transitions | None = None,
            backend: str | None = None, address: str | None = None,
            desc: str = "fits") -> list[PersonalizedSimulator]:
    """``[fit(**job) for job in jobs]`` as independent tasks (each job: :func:`fit`'s keyword
    arguments; ``data`` given here is shared by every job, else each job names its own). On
    ``backend="ray"`` each fit trains in a worker with one torch thread and comes back as bytes:
    the same weights as a serial run with one torch thread (training is seeded) on a machine of
    the same bf16 ability (:func:`~persim_agent.hardware.training_bf16`)."""
    backend, address = resolve_backend(backend, address)
    tasks = [(dict(job), backend != "serial") for job in jobs]
    out = run_tasks(_fit_task, tasks, data, backend, address, desc=desc)
    return [PersonalizedSimulator.from_bytes(o) if isinstance(o, bytes) else o for o in out]


def _fit_task(data: Transitions | None, job: dict[str, Any], as_bytes: bool) -> Any:
    if data is not None:
        job["data"] = data
    sim = fit(progress=False, **job)
    return sim.to_bytes() if as_bytes else sim


def choose_rank(data: Transitions, kind: str = "persim", seed: int = 0, device: str = "cpu",
                ranks: tuple[int, ...] = RANK_CHOICES, backend: str | None = None,
                address: str | None = None, **overrides) -> tuple[int, dict[int, float]]:
    """The rank with the lowest validation error (mean over members at the best epoch); one
    fit per rank, as tasks on ``backend`` (see :func:`fit_all`)."""
    jobs = [{"kind": kind, "seed": seed, "device": device, **overrides, "rank": r} for r in ranks]
    sims = fit_all(jobs, data, backend, address, desc="select rank")
    scores = {r: float(np.min(sim.history.val_loss)) for r, sim in zip(ranks, sims)}
    return min(scores, key=scores.get), scores


def check_ensemble_memory(dataset_id: str, kind: str = "persim", **overrides: Any) -> None:
    """Refuse an ensemble of ``kind`` (``ensemble`` members, of ``rank`` for persim and pooled;
    the preset's unless overridden) whose weights, gradients and Adam moments, with one batch's
    activations and their gradients, would not fit in memory, from the dataset's metadata alone:
    before its transitions are read."""
    from persim_agent.model import parameters_per_member
    from persim_gym.datasets import load_dataset, persim_metadata
    from persim_core.files import check_memory

    ds = load_dataset(dataset_id)
    meta = persim_metadata(ds)
    space = gym.make(meta["env_id"]).action_space
    discrete = isinstance(space, gym.spaces.Discrete)
    state_dim = len(persim_gym.family(meta["env_id"]).state_names)
    asked = overrides.get("batch_size")
    if asked is not None and asked > int(ds.total_steps):   # every kind: the batch is never larger
        warnings.warn(f"--batch-size {asked} is more than the dataset's {int(ds.total_steps)} transitions: "
                      f"each gradient step takes all of them", stacklevel=2)
    if MODEL_KINDS[check_kind(kind)] is cadm.CaDMSimulator:
        cadm.check_members_memory(state_dim, int(space.n) if discrete else int(np.prod(space.shape)),
                                  cadm.preset(kind, **overrides))
        return
    p = preset(meta["env_id"], **overrides)
    units = len(meta["units"])
    params = parameters_per_member(
        units, state_dim, p.rank, p.state_hidden,
        int(space.n) if discrete else None, None if discrete else int(np.prod(space.shape)),
        p.action_hidden)
    # per sample: every layer's output and its gradient (float32), the inputs and the deltas
    widths = sum(p.state_hidden) + state_dim * p.rank + sum(p.action_hidden) + p.rank + 4 * state_dim
    batch = min(p.batch_size, int(ds.total_steps))    # the batch is never larger than the data
    need = p.ensemble * (16 * params + 2 * 4 * batch * widths * p.loss_steps)   # a K-step rollout keeps K
    need += 2 * 4 * params * p.ensemble * (p.snapshots - 1)   # each cycle's weights, kept and then joined
    if overrides.get("snapshots") is not None:
        check_memory("snapshots", f"{p.snapshots} ({p.ensemble} members each, {p.members} in all)", need)
    if overrides.get("loss_steps") is not None and overrides.get("ensemble") is None:
        check_memory("loss_steps", f"{p.loss_steps} ({p.ensemble} members, batch {batch})", need)
    if overrides.get("rank") is not None and overrides.get("ensemble") is None:   # the rank asked for
        check_memory("rank", f"{p.rank} ({p.ensemble} members, {units} units)", need)
    check_memory("ensemble", f"{p.ensemble} (members of rank {p.rank}, batch {batch}, {units} units)", need)


def check_model_place(flag: str, out: Path, advice: str | None = None) -> None:
    """Refuse a model's folder ``out`` holding a policy, there or one folder below (a zip with its
    card, or an interrupted policy training's state), or another tool's ``simulator.json``: a
    policy is refused in a model's folder, and this is the same rule from the model's side.
    ``advice`` replaces the default "give a model a directory of its own (...)"."""
    found = [z for z in (*out.glob("*.zip"), *out.glob("*/*.zip")) if z.with_suffix(".json").is_file()]
    found += [*out.glob("*.ckpt.json"), *out.glob("*/*.ckpt.json")]   # an interrupted policy training
    if found:
        what = "a zip and its card" if found[0].suffix == ".zip" else "an interrupted policy training's state"
        advice = advice or f"give a model a directory of its own (e.g. {out / 'model'})"
        raise ValueError(f"{flag} {out} holds the policy {found[0]} ({what}); move it away, or {advice}")
    if (out / "simulator.json").exists() and not (out / "simulator.pt").exists():
        raise FileExistsError(f"{flag} {out} holds a simulator.json but no simulator.pt (another "
                              f"tool's file, e.g. the card of a policy saved as simulator.zip); "
                              f"choose another directory")


def train(dataset_id: str, out: str | Path, kind: str = "persim", seed: int = 0,
          device: str = "cpu", select_rank: bool = False, progress: bool = True,
          resume: bool = False, backend: str | None = None, address: str | None = None,
          tensorboard: str | Path | None = None, **overrides) -> PersonalizedSimulator:
    """``persim train``: load the dataset, (optionally choose the rank,) train, save to ``out``.
    The training state is kept in ``out/training-checkpoint.pt`` after every epoch until the
    simulator is saved; ``resume=True`` continues an interrupted run from it. ``backend`` and
    ``address`` say where the rank selection's fits run (:func:`fit_all`); ``tensorboard``: a
    directory for the final training's TensorBoard log.

    ``overrides`` change the environment's preset (``persim_agent.presets.ModelPreset``): ``rank``,
    ``state_hidden``, ``action_hidden``, ``batch_size``, ``steps`` (a floor of gradient steps),
    ``epochs`` (alone: exactly that many), ``ensemble``, ``lr``, ``lr_schedule``,
    ``val_fraction``, ``patience``, ``bf16``. The default is the paper's schedule, 300 epochs
    (CartPole: minutes on one core; HalfCheetah: hours on a CPU); ``epochs=20`` gives a quick
    first simulator. Torch uses its own thread setting here; the ``persim`` command sets one
    thread (``torch.set_num_threads(1)`` does the same in Python, and is faster on a busy
    machine). ``model=`` is the deprecated spelling of ``kind=`` (one release)."""
    if "model" in overrides:
        warnings.warn("train(model=...) is deprecated; use kind=", DeprecationWarning, stacklevel=2)
        kind = overrides.pop("model")
    check_kind(kind)
    if resume and select_rank:
        raise ValueError("--resume continues one interrupted training; give it without --select-rank")
    if select_rank and MODEL_KINDS[kind] is cadm.CaDMSimulator:
        raise ValueError(f"--select-rank chooses the tensor rank of persim and pooled models; a {kind} "
                         f"model has none")
    if select_rank and overrides.get("rank") is not None:
        raise ValueError(f"--rank {overrides['rank']} and --select-rank: the rank is either given or "
                         f"chosen; give one of them")
    checkpoint = Path(out) / TRAINING_CHECKPOINT
    check_ensemble_memory(dataset_id, kind, **overrides)
    data = load_transitions(dataset_id)
    if select_rank:
        rank, scores = choose_rank(data, kind, seed, device, backend=backend, address=address,
                                   **overrides)
        print("validation MSE by rank: " + ", ".join(f"r={r}: {v:.4g}" for r, v in scores.items())
              + f" -> rank {rank}")
        overrides["rank"] = rank
    try:
        sim = fit(data, kind, seed, device, progress, dataset_id, checkpoint, resume, tensorboard,
                  **overrides)
    except TrainingInterrupted as e:   # the rank is chosen: resuming names it
        if not select_rank:
            raise
        raise TrainingInterrupted(e.epoch, e.checkpoint, f"the same command with --rank {overrides['rank']} "
                                  f"--resume in place of --select-rank") from None
    sim.save(out)
    checkpoint.unlink(missing_ok=True)
    return sim
