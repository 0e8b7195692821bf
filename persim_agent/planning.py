"""Model-predictive control: planners that score whole populations of action sequences at once.

A planner asks an *evaluator* for the returns of K candidate sequences from the current state;
evaluators exist for a learned simulator (all members x candidates x horizon as batched tensor
operations) and for the real environment (the state cloned into a K-env vector env). Returns use
the env family's own reward and termination functions.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
import torch

import persim_gym
from persim_agent.simulator import PersonalizedSimulator


class Evaluator(Protocol):
    """Scores candidate action sequences from a start state set by :meth:`set_start`."""

    action_space: gym.Space

    def set_start(self, obs: np.ndarray, state: np.ndarray | None = None) -> None: ...

    def returns(self, actions: np.ndarray) -> np.ndarray: ...


def position_bonus(weight: float = 1.0) -> Callable[[Any], Any]:
    """MountainCar planning shaping: ``weight`` times the highest position reached on the path.

    The true reward (-1 per step) gives random shooting nothing to rank until a sequence reaches
    the flag; the published planner adds this bonus. It is used only to rank plans, never reported.
    """
    return lambda states: weight * states[..., 0].amax(-1) if isinstance(states, torch.Tensor) \
        else weight * states[..., 0].max(-1)


class SimulatorEvaluator:
    """Returns under a learned simulator for one unit, averaged over the ensemble members.

    ``propagation="members"``: each member rolls its own predictions forward;
    ``"mean"``: every member steps from the ensemble-mean state (the published CEM setting).
    ``shaping(states)`` (states of shape (M, K, H, D)) is added to the score if given.
    ``bf16=True`` runs the networks in bfloat16 (states and returns stay float32): about 3x faster
    for HalfCheetah-sized models on CPUs with AMX, slower for the tiny CartPole networks.
    """

    def __init__(self, sim: PersonalizedSimulator, unit: int, propagation: str = "members",
                 shaping: Callable[[Any], Any] | None = None, bf16: bool = False):
        if propagation not in ("members", "mean"):
            raise ValueError(f"propagation must be 'members' or 'mean', got {propagation!r}")
        self.bf16 = bool(bf16)
        sim.check_units([unit])
        self.sim, self.unit, self.propagation, self.shaping = sim, int(unit), propagation, shaping
        self.family = persim_gym.family(sim.env_id)
        self.action_space = gym.make(sim.env_id).action_space
        self._start: torch.Tensor | None = None

    def set_start(self, obs: np.ndarray, state: np.ndarray | None = None) -> None:
        self._start = self.sim.states_tensor(np.asarray(obs)[None])[0]

    @torch.no_grad()
    def returns(self, actions: np.ndarray) -> np.ndarray:
        with torch.autocast(self.sim.device.type, dtype=torch.bfloat16, enabled=self.bf16):
            return self._returns(actions)

    def _returns(self, actions: np.ndarray) -> np.ndarray:
        k, h = actions.shape[:2]
        m = self.sim.members
        a = self.sim.actions_tensor(actions, (k, h))
        s = self._start.expand(m, k, -1)
        unit = torch.full((m, k), self.unit, dtype=torch.long, device=self.sim.device)
        total = torch.zeros(m, k, device=self.sim.device)
        alive = torch.ones(m, k, device=self.sim.device)
        path = []
        for t in range(h):
            at = a[:, t].unsqueeze(0).expand(m, *a[:, t].shape)
            nxt = self.sim.step_tensor(unit, s, at)
            if self.propagation == "mean":
                nxt = nxt.mean(0, keepdim=True).expand_as(nxt)
            total += alive * self.family.reward(s, at, nxt)
            alive = alive * ~self.family.terminated(s, at, nxt)
            path.append(nxt)
            s = nxt
        score = total.mean(0)
        if self.shaping is not None:
            score = score + self.shaping(torch.stack(path, 2)).mean(0)
        return score.float().cpu().numpy()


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
        else:  # a SyncVectorEnv of MuJoCo envs
            for env in self.vec.envs:
                env.unwrapped.set_state(self._state)

    def returns(self, actions: np.ndarray) -> np.ndarray:
        k, h = actions.shape[:2]
        if k != self.k:
            raise ValueError(f"this evaluator holds {self.k} candidates, got {k} sequences")
        self._clone()
        obs = np.broadcast_to(self._obs, (k, self._obs.shape[0]))
        total, alive, path = np.zeros(k), np.ones(k, dtype=bool), []
        for t in range(h):
            if hasattr(self.vec, "get_state"):
                self.vec.step(actions[:, t])
                nxt = self.vec.get_state()
            else:
                nxt = np.stack([env.unwrapped.step(a)[0] for env, a in zip(self.vec.envs, actions[:, t])])
            total += alive * self.family.reward(obs, actions[:, t], nxt)
            alive &= ~np.asarray(self.family.terminated(obs, actions[:, t], nxt))
            path.append(nxt)
            obs = nxt
        if self.shaping is not None:
            total = total + self.shaping(np.stack(path, 1))
        return total


@dataclass
class RandomShooting:
    """Uniform random discrete sequences; the previous best plan, shifted, is always a candidate."""

    num_sequences: int = 1000
    horizon: int = 50
    seed: int = 0

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng(self.seed)
        self.plan: np.ndarray | None = None

    def reset(self) -> None:
        self.plan = None

    def __call__(self, evaluator: Evaluator) -> Any:
        n = int(evaluator.action_space.n)
        seqs = self.rng.integers(n, size=(self.num_sequences, self.horizon))
        if self.plan is not None:
            seqs[0] = np.r_[self.plan[1:], self.rng.integers(n)]
        best = int(np.argmax(evaluator.returns(seqs)))
        self.plan = seqs[best]
        return self.plan[0]


@dataclass
class CEM:
    """Cross-entropy method for box actions: 1 + ``iterations`` rounds of ``num_candidates``
    Gaussian samples (out-of-bounds samples redrawn), refit to the ``num_elites`` best with
    smoothing ``alpha``; the mean is warm-started from the previous plan shifted by one step.
    The action taken is the mean of the final elites' first action."""

    num_candidates: int = 200
    horizon: int = 30
    num_elites: int = 50
    iterations: int = 5
    alpha: float = 0.1
    init_std: float = 0.5
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0 < self.num_elites < self.num_candidates:
            raise ValueError(f"num_elites must be in 1..num_candidates-1 ({self.num_candidates - 1}), "
                             f"got {self.num_elites}: with every candidate an elite the returns are ignored")
        self.rng = np.random.default_rng(self.seed)
        self.mean: np.ndarray | None = None

    def reset(self) -> None:
        self.mean = None

    def _sample(self, mean: np.ndarray, std: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
        x = mean + std * self.rng.standard_normal((self.num_candidates, *mean.shape))
        for _ in range(10):
            bad = (x < low) | (x > high)
            if not bad.any():
                break
            x = np.where(bad, mean + std * self.rng.standard_normal(x.shape), x)
        return np.clip(x, low, high)

    def __call__(self, evaluator: Evaluator) -> np.ndarray:
        space = evaluator.action_space
        low, high = space.low.astype(np.float64), space.high.astype(np.float64)
        shape = (self.horizon, *space.shape)
        if self.mean is None:
            mean = np.broadcast_to((low + high) / 2, shape).copy()
        else:
            mean = np.concatenate([self.mean[1:], self.mean[-1:]])
        std = np.full(shape, self.init_std)
        for _ in range(1 + self.iterations):
            seqs = self._sample(mean, std, low, high)
            elites = seqs[np.argsort(evaluator.returns(seqs.astype(space.dtype)))[-self.num_elites:]]
            mean = self.alpha * mean + (1 - self.alpha) * elites.mean(0)
            std = self.alpha * std + (1 - self.alpha) * elites.std(0)
        self.mean = mean
        return elites[:, 0].mean(0).astype(space.dtype)


class MPCAgent:
    """Plans at every step and acts with the first action of the plan.

    ``MPCAgent(simulator, unit, planner)`` plans inside the learned simulator of ``unit``; pass an
    evaluator instead (e.g. :class:`TrueEnvEvaluator`) to plan with another model.
    """

    def __init__(self, simulator: PersonalizedSimulator | Evaluator, unit: int | None = None,
                 planner: RandomShooting | CEM | None = None, **evaluator_kwargs: Any):
        if isinstance(simulator, PersonalizedSimulator):
            if unit is None:
                raise ValueError("unit is required when planning in a PersonalizedSimulator")
            discrete = simulator.num_actions is not None
            evaluator_kwargs.setdefault("propagation", "members" if discrete else "mean")
            self.evaluator: Evaluator = SimulatorEvaluator(simulator, unit, **evaluator_kwargs)
        else:
            self.evaluator = simulator
        if planner is None:
            planner = RandomShooting() if isinstance(self.evaluator.action_space, gym.spaces.Discrete) else CEM()
        self.planner = planner

    def reset(self) -> None:
        self.planner.reset()

    def act(self, obs: np.ndarray, state: np.ndarray | None = None) -> Any:
        self.evaluator.set_start(obs, state)
        return self.planner(self.evaluator)
