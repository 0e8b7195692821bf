"""Long-horizon prediction (appendix F.1): roll the simulator open loop from a state the real
agent reached under the unseen test policy, given the true actions, and compare the ensemble mean
with the real trajectory.

Two protocols (:func:`protocol`):

- ``paper``: what the published code measured (AbdullahO/PerSim ``run.py``,
  ``test_simulators_ens``). Its DQN test policies of MountainCar and CartPole acted uniformly at
  random 90 % of the time (``Family.paper_test_epsilon``); HalfCheetah's TD3 acted
  deterministically. It scored the 51 states after steps 10..60, the first a one-step prediction
  from the true state after 9 steps, the rest open loop: here warm-up 9, horizon 51. Episodes
  that end before the first scored state would have crashed its R² (sklearn on zero samples), so
  the tables it produced hold none; here they are dropped and counted.
- ``clean``: the test policy acts as trained (no random actions), warm-up 10, horizon 50: the
  stricter measure, on states a competent agent visits.

Episodes that terminate inside the scored window are NaN-padded after the terminal state, and the
metrics ignore the padding (as ``np.nanmean`` did there).
"""

from __future__ import annotations

import uuid
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from persim_agent.simulator import PersonalizedSimulator
from persim_gym import family
from persim_core import paper
from persim_core.backend import forget, resolve_backend, run_tasks, worker_cached
from persim_core.files import check_memory, env_bytes, save_figure_atomic
from persim_gym.policies import SHORT_NAMES, load_policy

PROTOCOLS = ("paper", "clean")


@dataclass(frozen=True)
class PredictionProtocol:
    """How prediction is scored: ``warmup`` true steps reach the start state, the model then
    predicts ``horizon`` states open loop; the test policy's action is replaced by a uniform
    random one with probability ``test_epsilon``."""

    name: str
    warmup: int
    horizon: int
    test_epsilon: float

    def __post_init__(self) -> None:
        for k in ("warmup", "horizon"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{k} must be a positive integer, got {v!r}")
        if not 0.0 <= self.test_epsilon <= 1.0:
            raise ValueError(f"test_epsilon must be in [0, 1], got {self.test_epsilon!r}")


def protocol(name: str, env_id: str, test_epsilon: float | None = None,
             horizon: int | None = None) -> PredictionProtocol:
    """The ``paper`` or ``clean`` protocol of ``env_id``; ``test_epsilon`` / ``horizon`` override
    the protocol's values (a custom protocol keeps the name with ``+custom``)."""
    if name not in PROTOCOLS:
        raise ValueError(f"protocol must be one of {', '.join(PROTOCOLS)}, got {name!r}")
    fam = family(env_id)
    base = (PredictionProtocol("paper", 9, 51, fam.paper_test_epsilon) if name == "paper"
            else PredictionProtocol("clean", 10, 50, 0.0))
    eps = base.test_epsilon if test_epsilon is None else float(test_epsilon)
    h = base.horizon if horizon is None else horizon
    if isinstance(h, int) and not isinstance(h, bool) and base.warmup + h > fam.max_episode_steps:
        raise ValueError(f"scored steps (--scored-steps, horizon) must be at most "
                         f"{fam.max_episode_steps - base.warmup}: {env_id}'s episodes end at "
                         f"{fam.max_episode_steps} steps, {base.warmup} of them the warm-up; got {h}")
    custom = eps != base.test_epsilon or h != base.horizon
    return PredictionProtocol(name + ("+custom" if custom else ""), base.warmup, h, eps)


@dataclass
class UnitPrediction:
    unit: int
    params: dict[str, float]
    rmse: float           # mean over episodes of the per-episode RMSE
    r2_median: float      # median over episodes of the variance-weighted R^2
    episodes: int         # episodes scored
    dropped: int          # episodes that ended before the first scored state
    true: np.ndarray      # (episodes, horizon, D), NaN after an early termination
    pred: np.ndarray      # (episodes, horizon, D) ensemble mean


def collect_test_trajectories(env_id: str, params: dict[str, float], episodes: int, warmup: int,
                              horizon: int, seed: int, policy: Any = None, epsilon: float = 0.0,
                              history: bool = False) -> tuple[np.ndarray, ...]:
    """Real trajectories of the test policy, all episodes stepped as one vector env: start states
    (E, D) after ``warmup`` steps, actions (E, H, ...) and true states (E, H, D), NaN after the
    terminal state. With probability ``epsilon`` an action is replaced by a uniform random one,
    drawn from the episode's own generator (seeded by ``(seed, episode)``), at every step.
    Episodes that end before the first scored state are dropped. With ``history`` a fourth item
    holds the warm-up transitions ``(obs (E, W, D), actions (E, W, ...), next_obs (E, W, D))``
    for models that read the agent's recent past (CaDM)."""
    if not 0.0 <= epsilon <= 1.0:
        raise ValueError(f"epsilon must be in [0, 1], got {epsilon!r}")
    policy = policy or load_policy(env_id, "test")
    env = gym.make_vec(env_id, num_envs=episodes, **params)
    space = env.single_action_space
    rngs = [np.random.default_rng([seed, e]) for e in range(episodes)]
    obs, _ = env.reset(seed=seed)
    alive = np.ones(episodes, dtype=bool)
    states, actions, first = [], [], np.asarray(obs, dtype=np.float64)
    for t in range(warmup + horizon):
        a, _ = policy.predict(obs, deterministic=True)
        if epsilon > 0:
            a = np.array(a, copy=True)
            for e, rng in enumerate(rngs):
                if rng.random() < epsilon:
                    a[e] = (rng.integers(space.n) if isinstance(space, gym.spaces.Discrete)
                            else rng.uniform(space.low, space.high).astype(a.dtype))
        obs, _, term, trunc, _ = env.step(a)
        actions.append(a)
        states.append(np.where(alive[:, None], np.asarray(obs, dtype=np.float64), np.nan))
        alive &= ~(term | trunc)
    env.close()
    states = np.stack(states, 1)  # (E, warmup + H, D); states[:, t] follows action t
    # the start state must be live (not terminal) so that a first scored state exists
    keep = ~np.isnan(states[:, warmup]).any(-1)
    acts = np.stack(actions, 1)[keep]
    out = (states[keep, warmup - 1], acts[:, warmup:], states[keep, warmup:])
    if not history:
        return out
    before = np.concatenate([first[:, None], states[:, :warmup - 1]], 1)[keep]
    return (*out, (before, acts[:, :warmup], states[keep, :warmup]))


def rmse_and_r2(true: np.ndarray, pred: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-episode RMSE (pooled over dims and steps) and variance-weighted R^2 (time points as
    samples, sklearn's ``r2_score(..., multioutput="variance_weighted")``), ignoring NaN-padded
    steps. Shapes (E, H, D) -> (E,), (E,); RMSE is NaN without a valid step, R^2 with fewer
    than two."""
    valid = ~np.isnan(true).any(-1)                       # (E, H)
    err = np.where(valid[..., None], pred - true, 0.0) ** 2
    n = valid.sum(1)
    with np.errstate(divide="ignore", invalid="ignore"):
        rmse = np.where(n > 0, np.sqrt(err.sum((1, 2)) / (n * true.shape[-1])), np.nan)
        mean = np.where(valid[..., None], true, 0.0).sum(1) / n[:, None]
        tot = (np.where(valid[..., None], true - mean[:, None], 0.0) ** 2).sum((1, 2))
        r2 = np.where((tot > 0) & (n > 1), 1.0 - err.sum((1, 2)) / tot, np.nan)
    return rmse, r2


def evaluate_prediction(sim: PersonalizedSimulator, units: Sequence[int] | None = None,
                        episodes: int = 200, seed: int = 0, progress: bool = True,
                        protocol_: PredictionProtocol | str = "paper", backend: str | None = None,
                        address: str | None = None) -> list[UnitPrediction]:
    """The F.1 protocol for each unit (default: units 0-4, the test agents); ``protocol_`` is a
    :class:`PredictionProtocol` or the name of one (``paper``, the default, or ``clean``). Each
    unit is one task seeded by (seed, unit) alone: ``backend="ray"`` gives the serial result."""
    proto = protocol(protocol_, sim.env_id) if isinstance(protocol_, str) else protocol_
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be a positive integer, got {episodes!r}")
    units = list(range(5)) if units is None else list(units)
    sim.check_units(units)  # clear error for an unknown unit before any work
    one = prediction_bytes_per_episode(sim, proto)
    check_memory("scored_steps", f"{proto.horizon} (one episode)", one)   # a long horizon alone
    check_memory("episodes", f"{episodes} of {proto.horizon} scored steps", episodes * one)
    backend, address = resolve_backend(backend, address)
    _test_policy(sim.env_id)  # a missing test policy fails here (and serial tasks reuse it)
    shared = {"sim": sim if backend == "serial" else sim.to_bytes(), "token": uuid.uuid4().hex,
              "episodes": episodes, "seed": seed, "protocol": proto}
    try:
        return run_tasks(_predict_unit, [(u,) for u in units], shared, backend, address,
                         desc=f"predict ({proto.name})", progress=progress)
    finally:
        forget(shared["token"])


def prediction_bytes_per_episode(sim: PersonalizedSimulator, proto: PredictionProtocol) -> int:
    """What one test episode of a unit holds at once (a low estimate): its real env, its true
    states (float64, about four copies: the steps, the masked, the stacked and the kept ones) and
    the members' predictions over the horizon (float64, about three copies)."""
    d = sim.state_dim
    return (env_bytes(family(sim.env_id).entry_point, d) + 4 * 8 * (proto.warmup + proto.horizon) * d
            + 3 * 8 * sim.members * (proto.horizon + 1) * d)


def _test_policy(env_id: str) -> Any:
    return worker_cached(("test-policy", env_id), lambda: load_policy(env_id, "test"))


def _predict_unit(shared: dict[str, Any], u: int) -> UnitPrediction:
    sim = shared["sim"]
    if not isinstance(sim, PersonalizedSimulator):  # bytes on a Ray worker
        sim = worker_cached(("sim", shared["token"]),
                            lambda: PersonalizedSimulator.from_bytes(shared["sim"]))
    proto, episodes = shared["protocol"], shared["episodes"]
    policy = _test_policy(sim.env_id)
    params = sim.units[u]
    starts, acts, true, *past = collect_test_trajectories(
        sim.env_id, params, episodes, proto.warmup, proto.horizon, shared["seed"] + 100_000 * u,
        policy, proto.test_epsilon, history=sim.context_steps > 0)
    if not len(starts):
        raise ValueError(f"every one of the {episodes} test episodes of unit {u} ended within "
                         f"the {proto.warmup}-step warm-up; nothing to score")
    if sim.num_actions is not None:
        acts = acts.astype(np.int64)
    context = {"history": past[0]} if past else {}   # CaDM: the context of the warm-up
    pred = sim.rollout(np.full(len(starts), u), starts, acts, **context)[:, :, 1:].mean(0)
    rmse, r2 = rmse_and_r2(true, pred)
    return UnitPrediction(u, params, float(np.nanmean(rmse)), float(np.nanmedian(r2)),
                          len(starts), episodes - len(starts), true, pred)


def paper_prediction(env_id: str, dataset_policy: str | None, params: dict[str, float],
                     kind: str = "persim") -> dict[str, float] | None:
    """The paper's RMSE / R^2 (Tables 6-8) of the method behind model ``kind`` (PerSim, or a
    CaDM variant; see ``persim_core.paper.METHODS``) when ``params`` is a published test agent."""
    if dataset_policy is None or kind not in paper.METHODS:
        return None
    i = paper.test_agent_index(env_id, params, dict(family(env_id).defaults))
    if i is None:
        return None
    cell = paper.lookup("prediction", env_id, dataset_policy, paper.METHODS[kind])
    return cell[i] if cell else None


def plot_predictions(results: Sequence[UnitPrediction], env_id: str, file: str | Path,
                     episode: int = 0, max_dims: int = 6, title: str = "") -> Path:
    """Figure-4-style picture: predicted vs true state per dimension for each unit given."""
    import matplotlib.pyplot as plt

    fig = prediction_figure(results, env_id, episode, max_dims, title)
    file = save_figure_atomic(fig, file)
    plt.close(fig)
    return file


def prediction_figure(results: Sequence[UnitPrediction], env_id: str, episode: int = 0, max_dims: int = 6,
                      title: str = "") -> Any:
    """The matplotlib figure :func:`plot_predictions` saves."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = min(results[0].true.shape[-1], max_dims)
    names = family(env_id).state_names
    fig, axes = plt.subplots(len(results), d, figsize=(2.6 * d, 2.2 * len(results)), squeeze=False)
    for row, res in zip(axes, results):
        for j, ax in enumerate(row):
            ax.plot(res.true[episode, :, j], color="black", label="true")
            ax.plot(res.pred[episode, :, j], color="tab:red", ls="--", label="PerSim")
            ax.set_title(f"unit {res.unit} · {names[j] if j < len(names) else f'dim {j}'}", fontsize=8)
            ax.tick_params(labelsize=7)
        row[0].set_ylabel(", ".join(f"{k}={v:g}" for k, v in res.params.items()), fontsize=7)
    axes[0][0].legend(fontsize=7)
    fig.suptitle(title or f"{env_id}: 50-step open-loop prediction vs truth", fontsize=9)
    fig.supxlabel("steps after the start state", fontsize=8)
    fig.tight_layout()
    return fig


def dataset_policy_of(sim: PersonalizedSimulator) -> str | None:
    """``random``/``pure``/... when the simulator was trained on a default-named persim dataset."""
    ds = sim.dataset_id or ""
    short = SHORT_NAMES.get(sim.env_id)
    if ds.startswith(f"persim/{short}/") and ds.endswith("-v0"):
        return ds[len(f"persim/{short}/"):-3]
    return None


def linear_r2(x: np.ndarray, y: np.ndarray) -> float:
    """R^2 of the least-squares affine fit of ``y`` on ``x``."""
    xx = np.c_[x, np.ones(len(x))]
    coef, *_ = np.linalg.lstsq(xx, y, rcond=None)
    return float(1 - ((xx @ coef - y) ** 2).sum() / ((y - y.mean()) ** 2).sum())


def plot_agent_factors(sim: PersonalizedSimulator, file: str | Path, member: int = 0
                       ) -> tuple[Path, dict[str, float], float]:
    """PCA of the learned agent factors coloured by each covariate (appendix F.3). Returns the
    file, the linear R^2 of each covariate from the factors, and the variance share of 2 PCs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from persim_agent.latent import unit_factors
    from persim_gym import family

    u = unit_factors(sim)[member].cpu().numpy()
    c = u - u.mean(0)
    _, sv, vt = np.linalg.svd(c, full_matrices=False)
    xy = c @ vt[:2].T
    covs = family(sim.env_id).covariates
    r2 = {name: linear_r2(u, np.array([unit[name] for unit in sim.units])) for name in covs}
    fig, axes = plt.subplots(1, len(covs), figsize=(4 * len(covs), 3.4), squeeze=False)
    for ax, name in zip(axes[0], covs):
        sc = ax.scatter(xy[:, 0], xy[:, 1], c=[unit[name] for unit in sim.units], s=8, cmap="viridis")
        fig.colorbar(sc, ax=ax, label=name)
        ax.set_xlabel("PC 1")
        ax.set_ylabel("PC 2")
        ax.set_title(f"coloured by {name} (linear R² from factors {r2[name]:.2f})", fontsize=8)
    fig.suptitle(f"{sim.env_id}: learned agent factors of {len(sim.units)} units "
                 f"({sim.dataset_id}, rank {sim.preset.rank})", fontsize=9)
    fig.tight_layout()
    file = save_figure_atomic(fig, file)
    plt.close(fig)
    return file, r2, float((sv[:2] ** 2).sum() / (sv ** 2).sum())
