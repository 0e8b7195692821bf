"""Model-predictive control: planners that score whole populations of action sequences at once.

A planner asks an *evaluator* for the returns of K candidate sequences from the current state;
evaluators exist for a learned simulator (all members x candidates x horizon as batched tensor
operations) and for the real environment (the state cloned into a K-env vector env). Returns use
the env family's own reward and termination functions. Several agents planning in the same learned
simulator (a fleet, or many evaluation episodes) can decide together with :func:`plan_together`:
their rounds run in lockstep, every round's populations scored in one batch.
"""

from __future__ import annotations

import collections
import dataclasses
import math
from collections.abc import Callable, Generator, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol

import gymnasium as gym
import numpy as np
import torch

import persim_gym
from persim_agent.simulator import PersonalizedSimulator, members_disagreement


class Evaluator(Protocol):
    """Scores candidate action sequences from a start state set by :meth:`set_start`."""

    action_space: gym.Space

    def set_start(self, obs: np.ndarray, state: np.ndarray | None = None) -> None: ...

    def returns(self, actions: np.ndarray) -> np.ndarray: ...


class SimulatorEvaluator:
    """Returns under a learned simulator for one unit, averaged over the ensemble members.

    ``propagation="members"``: each member rolls its own predictions forward;
    ``"mean"``: every member steps from the ensemble-mean state (the published CEM setting).
    ``shaping(states)`` (states of shape (M, K, H, D)) is added to the score if given.
    ``uncertainty_penalty`` λ > 0 scores each step's reward minus λ times the members'
    disagreement there (:func:`~persim_agent.simulator.members_disagreement`, as
    ``PersonalizedSim-v0`` measures it): pessimism that keeps plans where the members agree,
    MOPO's penalty applied to planning.
    ``bf16=True`` runs the networks in bfloat16 with weights cast once (states and returns stay
    float32): 2-3x faster HalfCheetah planning on CPUs with AMX (``benchmarks/bench_mpc.py``).
    The networks are frozen when the evaluator is made: training the simulator afterwards does
    not reach it.
    """

    def __init__(self, sim: PersonalizedSimulator, unit: int, propagation: str = "members",
                 shaping: Callable[[Any], Any] | None = None, bf16: bool = False,
                 uncertainty_penalty: float = 0.0):
        if propagation not in ("members", "mean"):
            raise ValueError(f"propagation must be 'members' or 'mean', got {propagation!r}")
        if not (np.isfinite(uncertainty_penalty) and uncertainty_penalty >= 0):
            raise ValueError(f"uncertainty_penalty must be a finite number >= 0, got {uncertainty_penalty!r}")
        self.penalty = float(uncertainty_penalty)
        self.bf16 = bool(bf16)
        sim.check_units([unit])
        self.sim, self.unit, self.propagation, self.shaping = sim, int(unit), propagation, shaping
        self.family = persim_gym.family(sim.env_id)
        self.action_space = gym.make(sim.env_id).action_space
        self._dynamics = sim.frozen(self.bf16)
        self._start: torch.Tensor | None = None          # (E, D)
        self._units: torch.Tensor | None = None          # (E,)
        self._batched = False
        self._past: collections.deque = collections.deque(maxlen=sim.context_steps)

    def set_start(self, obs: np.ndarray, state: np.ndarray | None = None) -> None:
        """The state plans start from, for this evaluator's unit: ``returns`` then scores
        sequences (K, H, ...) -> (K,)."""
        self._start = self.sim.states_tensor(np.asarray(obs)[None])
        self._units = torch.full((1,), self.unit, dtype=torch.long, device=self.sim.device)
        self._batched = False

    def set_starts(self, obs: np.ndarray, units: Any) -> None:
        """E problems at once: start states (E, D) of units (E,) (any of the simulator's);
        ``returns`` then scores sequences (E, K, H, ...) -> (E, K) in one batch."""
        if self._past.maxlen:
            raise ValueError(f"a {self.sim.kind} simulator reads one agent's recent past; plan its "
                             f"agents one at a time")
        self._start = self.sim.states_tensor(obs)
        self._units = self.sim.units_tensor(units, len(self._start))
        self._batched = True

    def observe(self, obs: Any, action: Any, next_obs: Any) -> None:
        """A real transition of the agent (models that read its recent past, CaDM, update their
        context from the last ``sim.context_steps``; others ignore it)."""
        if self._past.maxlen:
            self._past.append((np.asarray(obs, dtype=np.float64), np.asarray(action),
                               np.asarray(next_obs, dtype=np.float64)))
            self._dynamics.observe([np.stack(x) for x in zip(*self._past)])

    def forget(self) -> None:
        """A new episode: no past transitions."""
        if self._past.maxlen:
            self._past.clear()
            self._dynamics.observe(None)

    @torch.no_grad()
    def returns(self, actions: np.ndarray) -> np.ndarray:
        """Returns of sequences (K, H, ...) from :meth:`set_start`'s state -> (K,), or of
        (E, K, H, ...) from :meth:`set_starts`' -> (E, K)."""
        actions = np.asarray(actions)
        if not self._batched:
            actions = actions[None]
        e, k, h = actions.shape[:3]
        if e != len(self._start):
            raise ValueError(f"actions must hold sequences for the {len(self._start)} starts set, "
                             f"got {e}")
        m, n = self.sim.members, e * k                                     # n rows: (problem, candidate)
        a = self.sim.actions_tensor(actions.reshape(n, *actions.shape[2:]), (n, h))
        unit = self._units.repeat_interleave(k * h).expand(m, n * h)
        # the agent x action factors of every step in one batch; only the state factor is sequential
        a_all = a.unsqueeze(0).expand(m, *a.shape)                        # (M, N, H, ...)
        uw = self._dynamics.factors(unit, a_all.reshape(m, n * h, *a.shape[2:])).view(m, n, h, -1)
        s = self._start.repeat_interleave(k, 0).expand(m, n, -1)
        path, spread = [s], []
        for t in range(h):
            s = self._dynamics.step(s, uw[:, :, t])
            if self.penalty:
                spread.append(members_disagreement(s))                     # (N,)
            if self.propagation == "mean":
                s = s.mean(0, keepdim=True).expand_as(s)
            path.append(s)
        states = torch.stack(path, 2)                                      # (M, N, H + 1, D)
        # rewards and terminations of the whole horizon in one call each (not once per step);
        # a step counts while no earlier step of its sequence terminated
        before, after = states[:, :, :-1], states[:, :, 1:]
        reward = self.family.reward(before, a_all, after)
        ended = self.family.terminated(before, a_all, after).float()
        alive = torch.cumprod(torch.cat([torch.ones_like(ended[..., :1]), 1 - ended[..., :-1]], -1), -1)
        if self.penalty:
            reward = reward - self.penalty * torch.stack(spread, -1)       # (N, H), every member
        score = (alive * reward).sum(-1).mean(0)
        if self.shaping is not None:
            score = score + self.shaping(after).mean(0)
        score = score.view(e, -1).cpu().numpy()
        return score if self._batched else score[0]


class TrueEnvEvaluator:
    """Returns under the real environment of one agent: the current simulator state is cloned into
    every sub-env of a K-env vector env (the upper reference of Tables 9-11)."""

    def __init__(self, env_id: str, params: dict[str, float], num_candidates: int,
                 shaping: Callable[[Any], Any] | None = None):
        self.family = persim_gym.family(env_id)
        self.env_id, self.k, self.shaping = self.family.env_id, num_candidates, shaping
        self.vec = gym.make_vec(self.env_id, num_envs=num_candidates, **params)
        self.vec.reset(seed=0)
        self.action_space = self.vec.single_action_space
        self._state: np.ndarray | None = None
        self._obs: np.ndarray | None = None

    def set_start(self, obs: np.ndarray, state: np.ndarray | None = None) -> None:
        self._obs = np.asarray(obs, dtype=np.float64)
        self._state = self._obs if state is None else np.asarray(state, dtype=np.float64)

    def _clone(self) -> None:
        if hasattr(self.vec, "set_state"):
            self.vec.set_state(self._state)
        else:  # a SyncVectorEnv of MuJoCo envs (only those used are stepped, see returns)
            for env in self.vec.envs:
                env.unwrapped.set_state(self._state)

    def returns(self, actions: np.ndarray) -> np.ndarray:
        k, h = actions.shape[:2]
        if not 0 < k <= self.k:
            raise ValueError(f"this evaluator holds up to {self.k} candidates, got {k} sequences")
        self._clone()
        obs = np.broadcast_to(self._obs, (k, self._obs.shape[0]))
        total, alive, path = np.zeros(k), np.ones(k, dtype=bool), []
        pad = np.zeros((self.k - k, *actions.shape[2:]), dtype=actions.dtype)
        for t in range(h):
            if hasattr(self.vec, "get_state"):  # a numpy vector env steps all of its sub-envs
                self.vec.step(np.concatenate([actions[:, t], pad]))
                nxt = self.vec.get_state()[:k]
            else:
                nxt = np.stack([env.unwrapped.step(a)[0] for env, a in zip(self.vec.envs[:k], actions[:, t])])
            total += alive * self.family.reward(obs, actions[:, t], nxt)
            alive &= ~np.asarray(self.family.terminated(obs, actions[:, t], nxt))
            path.append(nxt)
            obs = nxt
        if self.shaping is not None:
            total = total + self.shaping(np.stack(path, 1))
        return total


class _Planner:
    """One decision is a few rounds, each scoring one population of sequences: ``rounds(space)``
    is a generator that yields a round's sequences, is sent their returns, and returns the
    action; :func:`plan_together` runs several planners' rounds in lockstep. ``settings`` holds
    its frozen settings (:class:`RandomShootingSettings`, :class:`CEMSettings`, ...)."""

    settings: Any

    @property
    def horizon(self) -> int:
        return self.settings.horizon

    @property
    def sequences_per_step(self) -> int:
        return self.settings.sequences_per_step

    @property
    def max_sequences(self) -> int:
        return self.settings.max_sequences

    def rounds(self, space: gym.Space) -> Generator[np.ndarray, np.ndarray, Any]:
        raise NotImplementedError

    def __call__(self, evaluator: Evaluator) -> Any:
        """The action to take from the evaluator's start state."""
        plan = self.rounds(evaluator.action_space)
        seqs = next(plan)
        while True:
            try:
                seqs = plan.send(evaluator.returns(seqs))
            except StopIteration as done:
                return done.value


def plan_together(planners: Sequence[_Planner], evaluator: SimulatorEvaluator) -> list[Any]:
    """One decision for each of E problems set by ``evaluator.set_starts`` (planner i plans for
    start i): the planners' rounds run in lockstep and each round's E populations are scored in
    one batch, so that a fleet's decisions cost a fraction of one at a time (fewer, larger matmuls).
    Each planner keeps its own random stream and warm start, so the actions are those of deciding
    one at a time up to the rounding of the batched matmuls, which can differ with the batch's size
    (bf16 above all): a near-tie between two candidates can then go the other way, and from there
    an episode runs differently. The planners need equal settings."""
    if not getattr(evaluator, "_batched", False):
        raise ValueError("plan_together needs a SimulatorEvaluator whose starts were set by "
                         "set_starts(obs, units)")
    if len(planners) != len(evaluator._start):
        raise ValueError(f"planners: one per start set ({len(evaluator._start)}), got {len(planners)}")
    plans = [p.rounds(evaluator.action_space) for p in planners]
    seqs = [next(p) for p in plans]
    while True:
        if len({x.shape for x in seqs}) != 1:
            raise ValueError(f"planners in lockstep need the same settings; their populations "
                             f"have shapes {sorted({x.shape for x in seqs})}")
        returns = evaluator.returns(np.stack(seqs))
        seqs, actions = [], []
        for p, r in zip(plans, returns):
            try:
                seqs.append(p.send(r))
            except StopIteration as done:
                actions.append(done.value)
        if actions:
            if seqs:
                raise ValueError("planners in lockstep need the same settings; their rounds differ")
            return actions


def _start(previous_mean: np.ndarray | None, space: gym.spaces.Box, horizon: int, init_std: float
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Bounds, and the sampling mean (the previous plan shifted by one step, or mid-range) and
    std of a CEM-style planner's first round: ``(low, high, mean, std)``."""
    low, high = space.low.astype(np.float64), space.high.astype(np.float64)
    shape = (horizon, *space.shape)
    if previous_mean is None:
        mean = np.broadcast_to((low + high) / 2, shape).copy()
    else:
        mean = np.concatenate([previous_mean[1:], previous_mean[-1:]])
    return low, high, mean, np.full(shape, init_std)


def _refit(mean: np.ndarray, std: np.ndarray, elites: np.ndarray, alpha: float
           ) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std moved to the elites' with smoothing ``alpha`` (the weight kept on the old)."""
    return (alpha * mean + (1 - alpha) * elites.mean(0), alpha * std + (1 - alpha) * elites.std(0))


def _positive_int(owner: str, name: str, value: Any, minimum: int = 1) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{owner}.{name} must be an integer >= {minimum}, got {value!r}")


def _number(owner: str, name: str, value: Any, low: float, high: float, high_open: bool = False) -> None:
    """Refuse a setting that is no finite number in its range, naming the field and its flag."""
    ok = (not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)
          and low <= value and (value < high if high_open else value <= high))
    if not ok:
        raise ValueError(f"{owner}.{name} (--{name.replace('_', '-')}) must be a finite number in "
                         f"[{low:g}, {high:g}{')' if high_open else ']'}, got {value!r}")


@dataclass(frozen=True)
class RandomShootingSettings:
    """Random shooting: uniform random discrete action sequences, the best one's first action
    taken; the previous best plan, shifted by one step, is always a candidate. The paper's planner
    for discrete actions (1000 x 50)."""

    name: ClassVar[str] = "random-shooting"

    candidates: int = 1000
    """action sequences sampled per round (random shooting has one round)"""
    horizon: int = 50
    """steps each sequence looks ahead"""

    def __post_init__(self) -> None:
        _positive_int(type(self).__name__, "candidates", self.candidates)
        _positive_int(type(self).__name__, "horizon", self.horizon)

    @property
    def sequences_per_step(self) -> int:
        """Action sequences one decision scores (all rounds)."""
        return self.candidates

    @property
    def max_sequences(self) -> int:
        """The most sequences one round asks an evaluator to score."""
        return self.candidates

    def build(self, seed: int = 0) -> "RandomShooting":
        return RandomShooting(self, seed)


@dataclass(frozen=True)
class CEMSettings:
    """Cross-entropy method for box actions: 1 + ``iterations`` rounds of ``candidates`` Gaussian
    samples (out-of-bounds samples redrawn), refit to the ``elites`` best with smoothing
    ``alpha``; the mean is warm-started from the previous plan shifted by one step. The action
    taken is the mean of the final elites' first action. The paper's settings for box actions."""

    name: ClassVar[str] = "cem"

    candidates: int = 200
    """Gaussian action sequences sampled per round"""
    horizon: int = 30
    """steps each sequence looks ahead"""
    elites: int | None = None
    """best sequences the distribution is refit to (default: candidates // 4, the paper's 50 of 200)"""
    iterations: int = 5
    """refinement rounds after the first"""
    alpha: float = 0.1
    """weight kept on the old mean and std at each refit"""
    init_std: float = 0.5
    """standard deviation of the first round's samples"""

    def __post_init__(self) -> None:
        owner = type(self).__name__
        _positive_int(owner, "candidates", self.candidates)
        _positive_int(owner, "horizon", self.horizon)
        _positive_int(owner, "iterations", self.iterations, minimum=self._min_iterations)
        if self.elites is None:
            object.__setattr__(self, "elites", max(1, self.candidates // 4))
        _positive_int(owner, "elites", self.elites)
        if not self.elites < self.candidates:
            raise ValueError(f"{owner}.elites must be in 1..candidates-1 ({self.candidates - 1}), got "
                             f"{self.elites}: with every candidate an elite the returns are ignored")
        _number(owner, "alpha", self.alpha, 0.0, 1.0, high_open=True)
        _number(owner, "init_std", self.init_std, 0.0, 1e3)   # actions lie in [-1, 1]-sized boxes

    _min_iterations: ClassVar[int] = 0

    @property
    def sequences_per_step(self) -> int:
        """Action sequences one decision scores (all rounds)."""
        return self.candidates * (1 + self.iterations)

    @property
    def max_sequences(self) -> int:
        """The most sequences one round asks an evaluator to score."""
        return self.candidates

    def build(self, seed: int = 0) -> "CEM":
        return CEM(self, seed)


@dataclass(frozen=True)
class ICEMSettings(CEMSettings):
    """Improved cross-entropy method (Pinneri et al. 2020, "Sample-efficient Cross-Entropy Method
    for Real-time Planning"), defaults of its authors' HalfCheetah settings (107 sequences per
    step; the paper's CEM: 1,200). Every step: ``iterations`` rounds; round i samples
    ``max(2 * elites, candidates / decay**i)`` sequences of colored noise (exponent ``beta``)
    around the mean, clipped to the bounds; a ``keep_elites`` fraction of the last round's elites
    joins the next round, and at the next step joins its first round shifted by one step; the last
    round also scores the mean itself. The first action of the last round's best sequence is
    taken (as its authors' controller does)."""

    name: ClassVar[str] = "icem"
    _min_iterations: ClassVar[int] = 1

    candidates: int = 40
    """colored-noise action sequences sampled in the first round"""
    iterations: int = 3
    """rounds per decision"""
    decay: float = 1.25
    """each round samples 1/decay as many sequences as the one before"""
    keep_elites: float = 0.3
    """fraction of a round's elites carried into the next round and, shifted, the next step"""
    beta: float = 0.25
    """colored-noise exponent: power falls as 1/f**beta along time (0: white noise)"""

    def __post_init__(self) -> None:
        super().__post_init__()
        owner = type(self).__name__
        _number(owner, "decay", self.decay, 1.0, 1e3)
        _number(owner, "keep_elites", self.keep_elites, 0.0, 1.0)
        _number(owner, "beta", self.beta, 0.0, 10.0)          # iCEM's authors use 0-4

    def population(self, i: int) -> int:
        """Sampled sequences in round ``i`` (kept elites and the mean come on top)."""
        try:
            shrink = self.decay ** i
        except OverflowError:   # --decay 1000 --iterations 200: the floor, not a traceback
            shrink = math.inf
        return max(2 * self.elites, int(self.candidates / shrink))

    @property
    def kept(self) -> int:
        """Elites carried into the next round (and, shifted, into the next step)."""
        return int(np.ceil(self.keep_elites * self.elites))

    @property
    def max_sequences(self) -> int:
        return self.candidates + self.kept + 1

    @property
    def sequences_per_step(self) -> int:
        """Action sequences one decision scores (all rounds, kept elites and the mean included)."""
        return sum(self.population(i) for i in range(self.iterations)) + self.kept * self.iterations + 1

    def build(self, seed: int = 0) -> "ICEM":
        return ICEM(self, seed)


#: the planners' settings by the name a command line or result file gives them
PLANNER_SETTINGS: dict[str, type] = {c.name: c for c in (RandomShootingSettings, CEMSettings, ICEMSettings)}
PlannerSettings = RandomShootingSettings | CEMSettings | ICEMSettings


def planner_settings(discrete: bool, optimizer: str | None = None, **fields: Any) -> PlannerSettings:
    """The settings of the planner for the action space with ``fields`` given (``None`` values
    left at their defaults): discrete actions are planned by random shooting, box actions by
    ``optimizer`` ``"cem"`` (default) or ``"icem"``. A field the chosen planner lacks is refused."""
    if optimizer is None:
        optimizer = "random-shooting" if discrete else "cem"
    if optimizer not in PLANNER_SETTINGS:
        raise ValueError(f"optimizer must be one of {', '.join(PLANNER_SETTINGS)}, got {optimizer!r}")
    if discrete != (optimizer == "random-shooting"):
        raise ValueError(f"{'discrete' if discrete else 'box'} actions are planned by "
                         f"{'random-shooting' if discrete else 'cem or icem'}, not {optimizer}")
    cls = PLANNER_SETTINGS[optimizer]
    given = {k: v for k, v in fields.items() if v is not None}
    unknown = sorted(set(given) - {f.name for f in dataclasses.fields(cls)})
    if unknown:
        raise ValueError(f"{', '.join(unknown)}: not a setting of {optimizer} (its settings: "
                         f"{', '.join(f.name for f in dataclasses.fields(cls))})")
    return cls(**given)


class RandomShooting(_Planner):
    """Plans with :class:`RandomShootingSettings` (``settings``, or the fields as keywords)."""

    def __init__(self, settings: RandomShootingSettings | None = None, seed: int = 0, **fields: Any):
        self.settings = settings or RandomShootingSettings(**fields)
        self.rng = np.random.default_rng(seed)
        self.plan: np.ndarray | None = None

    def reset(self) -> None:
        self.plan = None

    def rounds(self, space: gym.Space) -> Generator[np.ndarray, np.ndarray, Any]:
        n, s = int(space.n), self.settings
        seqs = self.rng.integers(n, size=(s.candidates, s.horizon))
        if self.plan is not None:
            seqs[0] = np.r_[self.plan[1:], self.rng.integers(n)]
        best = int(np.argmax((yield seqs)))
        self.plan = seqs[best]
        return self.plan[0]


class CEM(_Planner):
    """Plans with :class:`CEMSettings` (``settings``, or the fields as keywords)."""

    def __init__(self, settings: CEMSettings | None = None, seed: int = 0, **fields: Any):
        self.settings = settings or CEMSettings(**fields)
        self.rng = np.random.default_rng(seed)
        self.mean: np.ndarray | None = None

    def reset(self) -> None:
        self.mean = None

    def _sample(self, mean: np.ndarray, std: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
        x = mean + std * self.rng.standard_normal((self.settings.candidates, *mean.shape))
        for _ in range(10):
            bad = (x < low) | (x > high)
            if not bad.any():
                break
            x = np.where(bad, mean + std * self.rng.standard_normal(x.shape), x)
        return np.clip(x, low, high)

    def rounds(self, space: gym.Space) -> Generator[np.ndarray, np.ndarray, np.ndarray]:
        s = self.settings
        low, high, mean, std = _start(self.mean, space, s.horizon, s.init_std)
        for _ in range(1 + s.iterations):
            seqs = self._sample(mean, std, low, high)
            elites = seqs[np.argsort((yield seqs.astype(space.dtype)))[-s.elites:]]
            mean, std = _refit(mean, std, elites, s.alpha)
        self.mean = mean
        return elites[:, 0].mean(0).astype(space.dtype)


def colored_noise(beta: float, shape: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
    """Gaussian noise of unit variance whose power spectrum along the last axis falls as
    ``1 / f**beta`` (0: white, 1: pink, 2: red/Brownian): random amplitudes shaped in the
    frequency domain, back by an inverse real FFT, scaled by the expected standard deviation."""
    n = shape[-1]
    f = np.fft.rfftfreq(n)
    f[0] = f[1] if n > 1 else 1.0                       # no infinite power at frequency 0
    scale = f ** (-beta / 2.0)
    coef = rng.standard_normal((*shape[:-1], len(f), 2)) * scale[:, None]
    coef[..., 0, 1] = 0.0                               # the mean term is real
    coef[..., 0, 0] *= np.sqrt(2.0)
    if n % 2 == 0:                                      # so is the Nyquist term
        coef[..., -1, 1] = 0.0
        coef[..., -1, 0] *= np.sqrt(2.0)
    x = np.fft.irfft(coef[..., 0] + 1j * coef[..., 1], n=n)
    # variance of each x_t: (2 s_0^2 + 4 sum of the paired terms' s_k^2 + 2 s_nyquist^2) / n^2
    paired = scale[1:-1] if n % 2 == 0 else scale[1:]
    var = 2 * scale[0] ** 2 + 4 * (paired ** 2).sum() + (2 * scale[-1] ** 2 if n % 2 == 0 else 0.0)
    return x / (np.sqrt(var) / n)


class ICEM(_Planner):
    """Plans with :class:`ICEMSettings` (``settings``, or the fields as keywords). ``prior``, set
    before a decision (:class:`MPCAgent`'s ``guide`` does), is an action sequence of the horizon
    that becomes that decision's first sampling mean and one of its first round's candidates
    (policy-guided iCEM); it is used once."""

    def __init__(self, settings: ICEMSettings | None = None, seed: int = 0, **fields: Any):
        self.settings = settings or ICEMSettings(**fields)
        self.rng = np.random.default_rng(seed)
        self.prior: np.ndarray | None = None
        self.reset()

    def reset(self) -> None:
        self.mean: np.ndarray | None = None
        self._kept: np.ndarray | None = None

    def rounds(self, space: gym.Space) -> Generator[np.ndarray, np.ndarray, np.ndarray]:
        s = self.settings
        low, high, mean, std = _start(self.mean, space, s.horizon, s.init_std)
        prior, self.prior = self.prior, None
        if prior is not None:
            prior = np.asarray(prior, dtype=np.float64)
            if prior.shape != mean.shape:
                raise ValueError(f"prior must be an action sequence of shape {mean.shape}, got {prior.shape}")
            mean = np.clip(prior, low, high)
            prior = mean.copy()
        kept = None
        if self._kept is not None:  # last step's elites, shifted, last action from the sampler
            tail = np.clip(mean[-1] + std[-1] * self.rng.standard_normal((len(self._kept), 1, *space.shape)),
                           low, high)
            kept = np.concatenate([self._kept[:, 1:], tail], 1)
        n_keep = s.kept
        for i in range(s.iterations):
            n = s.population(i)
            # noise along time (axis 1): sample (n, *action_shape, horizon), then move time forward
            noise = np.moveaxis(colored_noise(s.beta, (n, *space.shape, s.horizon), self.rng), -1, 1)
            seqs = [np.clip(mean + std * noise, low, high)]
            if kept is not None and n_keep:
                seqs.append(kept[:n_keep])
            if i == 0 and prior is not None:
                seqs.append(prior[None])
            if i == s.iterations - 1:
                seqs.append(mean[None])
            seqs = np.concatenate(seqs)
            order = np.argsort((yield seqs.astype(space.dtype)))[::-1]
            elites = seqs[order[:s.elites]]
            mean, std = _refit(mean, std, elites, s.alpha)
            kept = elites
        self.mean, self._kept = mean, kept[:n_keep] if n_keep else None
        return elites[0, 0].astype(space.dtype)   # the best sequence of the last round


def policy_guide(sim: PersonalizedSimulator, unit: int, act: Callable[[np.ndarray], Any],
                 horizon: int) -> Callable[[np.ndarray], np.ndarray]:
    """``guide(obs)``: the actions policy ``act`` takes over ``horizon`` steps from ``obs`` inside
    ``unit``'s learned simulator (the members' mean), for :class:`MPCAgent`'s ``guide``."""
    def guide(obs: np.ndarray) -> np.ndarray:
        state, actions = np.asarray(obs, dtype=np.float32), []
        for _ in range(horizon):
            a = np.asarray(act(state))
            actions.append(a)
            state = sim.predict([unit], state[None], a[None]).mean(0)[0]
        return np.stack(actions)
    return guide


class MPCAgent:
    """Plans at every step and acts with the first action of the plan.

    ``MPCAgent(simulator, unit, planner)`` plans inside the learned simulator of ``unit``; pass an
    evaluator instead (e.g. :class:`TrueEnvEvaluator`) to plan with another model. ``guide``
    (iCEM only): ``obs -> action sequence`` whose result seeds each decision's search, e.g.
    :func:`policy_guide`.
    """

    def __init__(self, simulator: PersonalizedSimulator | Evaluator, unit: int | None = None,
                 planner: RandomShooting | CEM | ICEM | None = None,
                 guide: Callable[[np.ndarray], np.ndarray] | None = None, **evaluator_kwargs: Any):
        if isinstance(simulator, PersonalizedSimulator):
            if unit is None:
                raise ValueError("unit is required when planning in a PersonalizedSimulator")
            discrete = simulator.num_actions is not None
            evaluator_kwargs.setdefault("propagation", "members" if discrete else "mean")
            self.evaluator: Evaluator = SimulatorEvaluator(simulator, unit, **evaluator_kwargs)
        else:
            self.evaluator = simulator
        if planner is None:
            discrete = isinstance(self.evaluator.action_space, gym.spaces.Discrete)
            planner = RandomShooting() if discrete else CEM()
        if guide is not None and not isinstance(planner, ICEM):
            raise ValueError(f"guide seeds iCEM's first mean; the planner is {type(planner).__name__}")
        self.planner, self.guide = planner, guide
        self._last: tuple[Any, Any] | None = None

    def reset(self, seed: Any = None) -> None:
        """A new episode: the planner forgets its warm start and, given ``seed`` (anything
        ``np.random.default_rng`` takes), restarts its random stream from it."""
        self.planner.reset()
        if seed is not None:
            self.planner.rng = np.random.default_rng(seed)
        self._last = None
        if hasattr(self.evaluator, "forget"):
            self.evaluator.forget()

    def act(self, obs: np.ndarray, state: np.ndarray | None = None) -> Any:
        """The first action of the plan from ``obs``; the transition since the last call is
        shown to the evaluator (``observe``) when it reads the agent's recent past."""
        if self._last is not None and hasattr(self.evaluator, "observe"):
            self.evaluator.observe(*self._last, obs)
        self.evaluator.set_start(obs, state)
        if self.guide is not None:
            self.planner.prior = self.guide(obs)
        action = self.planner(self.evaluator)
        self._last = (np.array(obs, copy=True), action)
        return action
