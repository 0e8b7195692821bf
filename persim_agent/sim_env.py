"""``PersonalizedSim-v0``: a Gymnasium env whose dynamics are one agent's learned simulator, so
that any Gymnasium algorithm can train inside it.

    env = gym.make("PersonalizedSim-v0", model="runs/cartpole-random", unit=3)

Spaces, reward, termination and time limit are those of the real env; the start state is drawn
from the real env's initial-state distribution (``start="env"``), from the dataset's episode starts
(``start="dataset"``), or, for short MBPO-style rollouts branched from real data, from any state
of this unit's own trajectory (``"unit"``) or of the whole dataset (``"all"``); ``horizon`` cuts
episodes after that many steps (default: the real env's limit). Each episode steps with one
ensemble member drawn at reset (``member="random"``) or with the ensemble mean (``member="mean"``). ``uncertainty_penalty=lambda``
subtracts lambda x ensemble disagreement (MOPO-style) from the reward; ``max_disagreement``
truncates the episode when the disagreement exceeds it; only then (or with ``member="mean"``) does
a step run every member and report ``info["disagreement"]``, otherwise it runs just the episode's
own member (``bf16=True``: under bfloat16 autocast). Observations are always finite and
clipped into the observation space. All randomness comes from ``reset(seed=...)``. ``env_id``
(optional) must name the model's environment. ``params={...}`` instead of ``unit`` runs an agent
that contributed no data, its factor given by the covariate map saved as ``latent.pt`` in the
model directory (``persim_agent.latent``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

import persim_gym
from persim_agent.simulator import PersonalizedSimulator


def _load(model: str | Path | PersonalizedSimulator, device: str) -> PersonalizedSimulator:
    return model if isinstance(model, PersonalizedSimulator) else PersonalizedSimulator.load(model, device)


#: where episodes start: the real env's initial states, the dataset's episode starts, any state
#: of this unit's own trajectory, or any state of the dataset (the last two: MBPO-style branching)
START_MODES = ("env", "dataset", "unit", "all")


class _SimCore:
    """What the single and the vector env share: checked options, starts, one batched step."""

    def __init__(self, model, unit, member, start, uncertainty_penalty, max_disagreement, device,
                 env_id=None, params=None, bf16=False, horizon=None):
        self.sim = _load(model, device)
        self.bf16 = bool(bf16)
        if env_id is not None and persim_gym.family(env_id).env_id != self.sim.env_id:
            raise ValueError(f"model is a simulator of {self.sim.env_id}, not of {env_id}")
        if (unit is None) == (params is None):
            raise ValueError("give exactly one of unit (a training unit's id) or params (an unseen "
                             "agent's parameters, mapped to a factor by the model's latent.pt)")
        if params is not None:
            from persim_agent.latent import CovariateMap, add_agent

            if isinstance(model, PersonalizedSimulator):
                raise ValueError("params needs a model directory holding latent.pt, not a simulator object")
            unit = add_agent(self.sim, params, CovariateMap.load(model, self.sim)(params))
        self.sim.check_units([unit])
        if member not in ("random", "mean"):
            raise ValueError(f"member must be 'random' or 'mean', got {member!r}")
        if start not in START_MODES:
            raise ValueError(f"start must be one of {', '.join(START_MODES)}, got {start!r}")
        if params is not None and start != "env":
            raise ValueError(f"start={start!r} needs dataset states; an unseen agent has none, use start='env'")
        if horizon is not None and (isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1):
            raise ValueError(f"horizon must be a positive integer or None, got {horizon!r}")
        if not (isinstance(uncertainty_penalty, (int, float)) and uncertainty_penalty >= 0):
            raise ValueError(f"uncertainty_penalty must be a number >= 0, got {uncertainty_penalty!r}")
        if max_disagreement is not None and not max_disagreement > 0:
            raise ValueError(f"max_disagreement must be > 0 or None, got {max_disagreement!r}")
        self.unit, self.member, self.start = int(unit), member, start
        self.penalty, self.max_disagreement = float(uncertainty_penalty), max_disagreement
        self.family = persim_gym.family(self.sim.env_id)
        self.params = self.family.validate(self.sim.units[self.unit])
        self.real = gym.make(self.sim.env_id, **self.params)
        self.observation_space = self.real.observation_space
        self.action_space = self.real.action_space
        self.max_episode_steps = horizon or self.family.max_episode_steps
        self._starts: np.ndarray | None = None

    def initial_states(self, rng: np.random.Generator, n: int) -> np.ndarray:
        if self.start != "env":
            if self._starts is None:
                from persim_gym.datasets import load_transitions

                data = load_transitions(self.sim.dataset_id)
                pick = {"dataset": data.episode_start, "unit": data.unit == self.unit,
                        "all": np.ones(len(data), bool)}[self.start]
                self._starts = data.obs[pick]
            return self._starts[rng.integers(len(self._starts), size=n)].astype(np.float64)
        return np.stack([self.real.reset(seed=int(rng.integers(2**31)))[0] for _ in range(n)])

    def check_actions(self, actions: Any, n: int) -> np.ndarray:
        a = np.asarray(actions)
        want = (n, *self.action_space.shape)
        if isinstance(self.action_space, gym.spaces.Discrete):
            ok = a.shape == want[:1] and a.dtype.kind in "iu" and ((a >= 0) & (a < self.action_space.n)).all()
            allowed = f"integers in 0..{self.action_space.n - 1}"
        else:
            ok = a.shape == want and np.isfinite(a).all() and \
                ((a >= self.action_space.low) & (a <= self.action_space.high)).all()
            allowed = f"arrays in [{self.action_space.low.min():g}, {self.action_space.high.max():g}]"
        if not ok:
            raise ValueError(f"action must be {allowed} of shape {want[1:] if n == 1 else want}, got {actions!r}")
        return a

    @property
    def needs_all_members(self) -> bool:
        """Whether a step must run every member: the ensemble mean, a penalty or halting."""
        return self.member == "mean" or self.penalty > 0 or self.max_disagreement is not None

    @torch.no_grad()
    def step(self, obs: np.ndarray, actions: np.ndarray, members: np.ndarray):
        """One batched step: obs (N, D), actions (N, ...), members (N,) with -1 meaning the mean.
        Without a need for all members (:attr:`needs_all_members`) only each env's own member
        runs and the disagreement is not computed (``None``)."""
        if not self.needs_all_members:
            return self._step_own_members(obs, actions, members)
        preds = self.sim.predict(np.full(len(obs), self.unit), obs, actions)  # (M, N, D)
        mean = preds.mean(0)
        chosen = np.where((members < 0)[:, None], mean, preds[np.maximum(members, 0), np.arange(len(obs))])
        nxt = np.nan_to_num(chosen.astype(np.float64), nan=0.0, posinf=0.0, neginf=0.0)
        nxt = np.clip(nxt, self.observation_space.low, self.observation_space.high)
        reward = np.asarray(self.family.reward(obs, actions, nxt), dtype=np.float64)
        terminated = np.asarray(self.family.terminated(obs, actions, nxt), dtype=bool)
        disagreement = np.linalg.norm(preds - mean, axis=-1).max(0) if self.sim.members > 1 else np.zeros(len(obs))
        reward = reward - self.penalty * disagreement
        too_uncertain = (disagreement > self.max_disagreement) if self.max_disagreement else np.zeros(len(obs), bool)
        return nxt, reward, terminated, too_uncertain, disagreement

    def _step_own_members(self, obs: np.ndarray, actions: np.ndarray, members: np.ndarray):
        sim = self.sim
        s = torch.as_tensor(obs, dtype=torch.float32, device=sim.device)
        a = sim.actions_tensor(actions, (len(obs),))
        unit = torch.full((len(obs),), self.unit, dtype=torch.long, device=sim.device)
        with torch.autocast(sim.device.type, dtype=torch.bfloat16, enabled=self.bf16):
            nxt = sim.step_members_tensor(torch.as_tensor(members, device=sim.device), unit, s, a)
        nxt = torch.nan_to_num(nxt.float(), nan=0.0, posinf=0.0, neginf=0.0)
        reward = self.family.reward(s, a, nxt).double().cpu().numpy()
        terminated = self.family.terminated(s, a, nxt).cpu().numpy().astype(bool)
        return nxt.double().cpu().numpy(), reward, terminated, np.zeros(len(obs), bool), None


class PersonalizedSimEnv(gym.Env):
    """The learned simulator of one unit as a Gymnasium env (see the module docstring)."""

    metadata = {"render_modes": []}

    def __init__(self, model: str | Path | PersonalizedSimulator, unit: int | None = None,
                 member: str = "random", start: str = "env", uncertainty_penalty: float = 0.0,
                 max_disagreement: float | None = None, device: str = "cpu", env_id: str | None = None,
                 params: dict[str, float] | None = None, bf16: bool = False, horizon: int | None = None):
        self.core = _SimCore(model, unit, member, start, uncertainty_penalty, max_disagreement, device,
                             env_id, params, bf16, horizon)
        self.observation_space = self.core.observation_space
        self.action_space = self.core.action_space
        self.params = self.core.params
        self._obs: np.ndarray | None = None
        self._member = -1
        self._t = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._obs = self.core.initial_states(self.np_random, 1)[0]
        self._member = -1 if self.core.member == "mean" else int(self.np_random.integers(self.core.sim.members))
        self._t = 0
        return self._obs.astype(self.observation_space.dtype), {"member": self._member}

    def step(self, action: Any):
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        a = self.core.check_actions(np.asarray(action)[None], 1)
        nxt, r, term, unsure, dis = self.core.step(self._obs[None], a, np.array([self._member]))
        self._obs = nxt[0]
        self._t += 1
        truncated = bool(unsure[0]) or self._t >= self.core.max_episode_steps
        info = {} if dis is None else {"disagreement": float(dis[0])}
        return (self._obs.astype(self.observation_space.dtype), float(r[0]), bool(term[0]), truncated, info)


class PersonalizedSimVectorEnv(VectorEnv):
    """``gym.make_vec("PersonalizedSim-v0", num_envs=N, model=..., unit=...)``: N episodes of the
    same unit's simulator stepped as one batch (autoreset: next step)."""

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int, model: str | Path | PersonalizedSimulator, unit: int | None = None,
                 member: str = "random", start: str = "env", uncertainty_penalty: float = 0.0,
                 max_disagreement: float | None = None, device: str = "cpu", env_id: str | None = None,
                 params: dict[str, float] | None = None, max_episode_steps: int | None = None,
                 bf16: bool = False, horizon: int | None = None):
        self.core = _SimCore(model, unit, member, start, uncertainty_penalty, max_disagreement, device,
                             env_id, params, bf16, horizon or max_episode_steps)
        self.num_envs = int(num_envs)
        self.single_observation_space = self.core.observation_space
        self.single_action_space = self.core.action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.max_episode_steps = self.core.max_episode_steps
        self._obs = np.zeros((self.num_envs, self.single_observation_space.shape[0]))
        self._members = np.full(self.num_envs, -1)
        self._t = np.zeros(self.num_envs, dtype=np.int64)
        self._done = np.zeros(self.num_envs, dtype=bool)

    def _new_episodes(self, idx: np.ndarray) -> None:
        self._obs[idx] = self.core.initial_states(self.np_random, len(idx))
        if self.core.member == "random":
            self._members[idx] = self.np_random.integers(self.core.sim.members, size=len(idx))
        self._t[idx] = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._new_episodes(np.arange(self.num_envs))
        self._done[:] = False
        return self._obs.astype(self.single_observation_space.dtype), {}

    def step(self, actions: Any):
        a = self.core.check_actions(actions, self.num_envs)
        nxt, r, term, unsure, dis = self.core.step(self._obs, a, self._members)
        self._obs = nxt
        self._t += 1
        trunc = unsure | (self._t >= self.max_episode_steps)
        if self._done.any():
            idx = np.flatnonzero(self._done)
            self._new_episodes(idx)
            r[idx], term[idx], trunc[idx] = 0.0, False, False
        self._done = term | trunc
        return (self._obs.astype(self.single_observation_space.dtype), r, term, trunc,
                {} if dis is None else {"disagreement": dis})
