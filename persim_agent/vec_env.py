"""``SimVecEnv``: thousands of episodes of learned simulators stepped as one torch batch, as a
stable-baselines3 ``VecEnv``, so that SB3 trains on cheap batched samples:

    venv = SimVecEnv("runs/pendulum-random", units=range(10, 20), num_envs=1024)
    PPO("MlpPolicy", venv).learn(10_000_000)

Each episode simulates one unit of the model's dataset: episode starts take ``units`` in turn
(``assign="cycle"``: with fewer sub-envs than units, every unit still gets its episodes) or draw
one at random (``"sample"``). The options are
those of ``PersonalizedSim-v0`` (``persim_agent.sim_env``): ``start`` (``"env"``: the real env's
initial states, drawn from a pool of ``start_pool`` real resets per unit made once; ``"dataset"``,
``"unit"``, ``"all"``: dataset states, for MBPO-style branched rollouts), ``horizon`` (episode cut,
default the real env's limit), ``member`` (``"random"``: one member per episode, ``"mean"``),
``uncertainty_penalty`` (MOPO), ``max_disagreement`` and ``halt_penalty`` (MOReL halting).
Box actions follow ``PersonalizedSim-v0``'s rule (:func:`~persim_agent.sim_env.check_reward`):
clipped into the action space for the dynamics, charged as given by the reward, and refused before
the state moves where the reward (float32, SB3's) then overflows. Episodes reset in the same step,
SB3's way: a finished sub-env's info holds ``terminal_observation`` and ``TimeLimit.truncated`` (a
cut episode, so that SB3 bootstraps).

``shaping=w`` adds ``w * (shaping_gamma * phi(s') - phi(s))`` to the reward, ``phi`` the family's
``potential`` (MountainCar: height plus speed squared; potential-based, so the optimal policy
stays the real reward's; ``phi`` of a terminal state is 0). It is training reward only: every
return persim reports comes from the real env.

``standardise=True`` gives policies their observations standardised with the simulator's own
state statistics (its training data's mean and spread; HalfCheetah's root angle wrapped first),
fixed, so that the same transform serves the real env (:func:`policy_observation`): MountainCar's
velocity (±0.07) otherwise barely reaches a network.

``agent_features=True`` appends the unit's agent factor (mean over members, standardised over the
model's units) to each observation: one agent-conditioned policy for many agents
(:func:`agent_feature_table` gives the same vector for evaluating on the real env, and for an agent
outside the data through ``latent.pt``).

Torch runs with ``threads`` threads (default 1) while the batch steps. All randomness comes from
:meth:`seed` (or ``seed=``).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.vec_env import VecEnv

import persim_gym
from persim_agent.sim_env import (DISAGREEMENT_CAP, _load, _torch_threads, check_disagreement_used,
                                  check_num_envs_memory, check_reward, check_sim_options)
from persim_agent.simulator import PersonalizedSimulator, members_disagreement


#: how sub-envs get their unit: in turn over ``units``, or drawn anew at each episode start
ASSIGN_MODES = ("cycle", "sample")


def agent_feature_table(sim: PersonalizedSimulator, units: Iterable[int] | None = None,
                        base_units: int | None = None) -> np.ndarray:
    """The agent factor of each of ``units`` (all by default) as policy input, (U, r) float32:
    the mean over members of ``u``, standardised with the mean and spread of units
    ``0 .. base_units - 1`` (default: all; give the dataset's unit count when units were added
    from ``latent.pt`` since, so that features are scaled as in training)."""
    if sim.kind != "persim":
        raise ValueError(f"agent features need a persim model (agent factors), not a {sim.kind} one")
    m = sim.model
    table = (m.unit_table + m.unit_bias).detach().float().mean(0).cpu().numpy()   # (units, r)
    base = table[:base_units]
    mean, std = base.mean(0), base.std(0) + 1e-6
    idx = np.arange(len(table)) if units is None else np.asarray(list(units), dtype=np.int64)
    return ((table[idx] - mean) / std).astype(np.float32)


def policy_observation(sim: PersonalizedSimulator, states: torch.Tensor) -> torch.Tensor:
    """States standardised as the simulator's networks see them (``standardise=True``)."""
    return sim.normalised_states(torch.as_tensor(states, dtype=torch.float32))


class SimVecEnv(VecEnv):
    """Learned simulators of ``units`` as one SB3 ``VecEnv`` of ``num_envs`` sub-envs (see the
    module docstring)."""

    def __init__(self, model: str | Path | PersonalizedSimulator, units: int | Sequence[int],
                 num_envs: int = 1024, assign: str = "cycle", member: str = "random",
                 start: str = "env", horizon: int | None = None, uncertainty_penalty: float = 0.0,
                 max_disagreement: float | None = None, halt_penalty: float = 0.0,
                 agent_features: bool = False, standardise: bool = False, shaping: float = 0.0,
                 shaping_gamma: float = 0.99, device: str = "cpu", bf16: bool = False,
                 threads: int | None = 1, start_pool: int = 256, seed: int | None = None):
        self.sim = sim = _load(model, device)
        units = [units] if isinstance(units, (int, np.integer)) else list(units)
        if not units:
            raise ValueError("units must name at least one unit of the model")
        sim.check_units(units)
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        check_num_envs_memory(sim, num_envs)   # SB3's per-env lists and each env's batched states
        if assign not in ASSIGN_MODES:
            raise ValueError(f"assign must be one of {', '.join(ASSIGN_MODES)}, got {assign!r}")
        if isinstance(start_pool, bool) or not isinstance(start_pool, int) or not 1 <= start_pool <= 10**5:
            raise ValueError(f"start_pool must be an integer in 1..100,000 (real resets per unit, made "
                             f"once), got {start_pool!r}")
        for name, value in (("bf16", bf16), ("standardise", standardise), ("agent_features", agent_features)):
            if not isinstance(value, bool):   # "no" would turn it on
                raise ValueError(f"{name} must be True or False, got {value!r}")
        check_sim_options(member, start, horizon, uncertainty_penalty, max_disagreement, halt_penalty,
                          threads)
        check_disagreement_used(sim.members, uncertainty_penalty, max_disagreement)
        if isinstance(shaping, bool) or not (isinstance(shaping, (int, float)) and 0 <= shaping < 1e6):
            raise ValueError(f"shaping must be a number in [0, 1e6), got {shaping!r}")
        if not (isinstance(shaping_gamma, (int, float)) and 0 < shaping_gamma <= 1):
            raise ValueError(f"shaping_gamma must be in (0, 1], got {shaping_gamma!r}")
        self.units = np.asarray(units, dtype=np.int64)
        self.assign, self.member, self.start = assign, member, start
        self.penalty, self.max_disagreement = float(uncertainty_penalty), max_disagreement
        self.halt_penalty, self.threads, self.bf16 = float(halt_penalty), threads, bf16
        self.family = persim_gym.family(sim.env_id)
        if shaping and self.family.potential is None:
            raise ValueError(f"shaping: {sim.env_id} defines no potential (Family.potential) to shape with")
        self.shaping, self.shaping_gamma = float(shaping), float(shaping_gamma)
        self.max_episode_steps = horizon or self.family.max_episode_steps
        self.start_pool = start_pool
        self.render_mode = None
        probe = gym.make(sim.env_id)
        obs_space, act_space = probe.observation_space, probe.action_space
        probe.close()
        self._obs_low = torch.as_tensor(obs_space.low, dtype=torch.float32)
        self._obs_high = torch.as_tensor(obs_space.high, dtype=torch.float32)
        self.discrete = isinstance(act_space, gym.spaces.Discrete)
        if not self.discrete:
            self._act_low = torch.as_tensor(act_space.low, dtype=torch.float32)
            self._act_high = torch.as_tensor(act_space.high, dtype=torch.float32)
        self.standardise = bool(standardise)
        if self.standardise:
            obs_space = gym.spaces.Box(-np.inf, np.inf, obs_space.shape, np.float32)
        self.features = None
        if agent_features:
            table = agent_feature_table(sim)
            self.features = torch.as_tensor(table)
            k = table.shape[1]
            obs_space = gym.spaces.Box(np.concatenate([obs_space.low, np.full(k, -np.inf, np.float32)]),
                                       np.concatenate([obs_space.high, np.full(k, np.inf, np.float32)]),
                                       dtype=np.float32)
        super().__init__(num_envs, obs_space, act_space)
        self._dynamics = sim.frozen(self.bf16)
        self._rng = np.random.default_rng(seed)
        self._starts: dict[int, np.ndarray] = {}
        self._state = torch.zeros(num_envs, sim.state_dim)
        self._unit = torch.zeros(num_envs, dtype=torch.long)
        self._next_unit = 0                 # assign="cycle": the place in ``units`` of the next start
        self._members = torch.zeros(num_envs, dtype=torch.long)
        self._t = np.zeros(num_envs, dtype=np.int64)
        self._actions: np.ndarray | None = None

    # ---- SB3's VecEnv interface -------------------------------------------------------------
    def seed(self, seed: int | None = None) -> list[int | None]:
        """Reseed every draw (starts, members, sampled units) from the next :meth:`reset` on."""
        self._rng = np.random.default_rng(seed)
        return [seed] * self.num_envs

    def reset(self) -> np.ndarray:
        if self._seeds[0] is not None:
            self.seed(self._seeds[0])
        self._seeds = [None] * self.num_envs
        self._next_unit = 0
        self._new_episodes(np.arange(self.num_envs))
        return self._observe(self._state)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    @torch.no_grad()
    def step_wait(self):
        if self._actions is None:
            raise RuntimeError("step_async must come before step_wait")
        actions, self._actions = self._actions, None
        with _torch_threads(self.threads):
            given = self._checked_actions(actions)
            state = self._state
            nxt, dis = self._predict(state, given)
            reward = self.family.reward(state, given, nxt).float()
            check_reward(reward.numpy(), actions, self.sim.env_id)   # before the state moves
            terminated = self.family.terminated(state, given, nxt)
            terminated = (torch.as_tensor(terminated).bool() if not isinstance(terminated, bool)
                          else torch.full((self.num_envs,), terminated))
            halted = torch.zeros(self.num_envs, dtype=torch.bool)
            if self.shaping:
                phi = self.family.potential
                reward = reward + self.shaping * (self.shaping_gamma * phi(nxt) * (~terminated) - phi(state))
            if dis is not None:
                reward = reward - self.penalty * dis
                if self.max_disagreement is not None:
                    halted = dis > self.max_disagreement
                    reward = reward - self.halt_penalty * halted.float()
        self._t += 1
        term = terminated.numpy()
        cut = (self._t >= self.max_episode_steps) | halted.numpy()
        done = term | cut
        self._state = nxt
        obs = self._observe(nxt)
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        if done.any():
            idx = np.flatnonzero(done)
            for i in idx:
                infos[i] = {"terminal_observation": obs[i].copy(),
                            "TimeLimit.truncated": bool(cut[i] and not term[i])}
            self._new_episodes(idx)
            obs[idx] = self._observe(self._state[idx], idx)
        if dis is not None:
            for i, d in enumerate(dis.tolist()):
                infos[i]["disagreement"] = d
        return obs, reward.numpy().astype(np.float32), done, infos

    def close(self) -> None:
        pass

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        return [getattr(self, attr_name)] * len(self._indices(indices))

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: Any = None, **method_kwargs: Any):
        return [getattr(self, method_name)(*method_args, **method_kwargs)] * len(self._indices(indices))

    def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
        return [False] * len(self._indices(indices))

    # ---- the batch ----------------------------------------------------------------------------
    def _indices(self, indices: Any) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        return [indices] if isinstance(indices, int) else list(indices)

    def _checked_actions(self, actions: Any) -> torch.Tensor:
        a = np.asarray(actions)
        if self.discrete:
            if a.size != self.num_envs:
                raise ValueError(f"actions must be {self.num_envs} integers (one per env), got shape "
                                 f"{a.shape}")
            a = a.reshape(self.num_envs)
            n = int(self.action_space.n)
            if not np.issubdtype(a.dtype, np.number) or not np.isfinite(a).all() or \
                    (a != np.round(a)).any() or a.min() < 0 or a.max() >= n:
                raise ValueError(f"actions must be {self.num_envs} integers in [0, {n}), got {actions!r}")
            return torch.as_tensor(a.astype(np.int64))
        shape = (self.num_envs, *self.action_space.shape)
        if a.shape != shape:
            raise ValueError(f"actions must be a finite array of shape {shape}, got shape {a.shape}")
        if not np.issubdtype(a.dtype, np.number) or not np.isfinite(a).all():
            bad = "not numbers" if not np.issubdtype(a.dtype, np.number) else \
                f"non-finite at env {int(np.argwhere(~np.isfinite(a))[0][0])}"
            raise ValueError(f"actions must be a finite array of shape {shape}; got one {bad}")
        return torch.as_tensor(a, dtype=torch.float32)   # clipped in _predict, charged as given

    def _predict(self, state: torch.Tensor, given: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Next states (N, D) and the members' disagreement (N,), ``None`` where not needed."""
        act = given if self.discrete else torch.maximum(torch.minimum(given, self._act_high), self._act_low)
        dyn, m = self._dynamics, self.sim.members
        needs_all = self.member == "mean" or self.penalty > 0 or self.max_disagreement is not None
        if not needs_all:
            nxt, dis = dyn.step_members(self._members, self._unit, state, act), None
        else:
            n = self.num_envs
            unit = self._unit.expand(m, n)
            preds = dyn.step(state.expand(m, n, -1), dyn.factors(unit, act.expand(m, *act.shape)))
            preds = torch.nan_to_num(preds, nan=0.0, posinf=0.0, neginf=0.0)
            own = preds[self._members, torch.arange(n)]
            nxt = preds.mean(0) if self.member == "mean" else own
            dis = (torch.clamp(members_disagreement(preds), max=DISAGREEMENT_CAP) if m > 1
                   else torch.zeros(n))
        nxt = torch.nan_to_num(nxt, nan=0.0, posinf=0.0, neginf=0.0)
        return torch.maximum(torch.minimum(nxt, self._obs_high), self._obs_low), dis

    def _observe(self, state: torch.Tensor, idx: np.ndarray | None = None) -> np.ndarray:
        obs = policy_observation(self.sim, state).numpy() if self.standardise else state.numpy()
        obs = obs.astype(np.float32)
        if self.features is None:
            return obs
        unit = self._unit if idx is None else self._unit[torch.as_tensor(idx)]
        return np.concatenate([obs, self.features[unit].numpy()], 1)

    def _new_episodes(self, idx: np.ndarray) -> None:
        rng = self._rng
        if self.assign == "sample":
            pick = rng.integers(len(self.units), size=len(idx))
        else:
            pick = (self._next_unit + np.arange(len(idx))) % len(self.units)
            self._next_unit = int(pick[-1] + 1) % len(self.units)
        self._unit[idx] = torch.as_tensor(self.units[pick])
        units = self._unit[idx].numpy()
        states = np.empty((len(idx), self.sim.state_dim), dtype=np.float32)
        for u in np.unique(units):
            pool = self._start_states(int(u))
            rows = units == u
            states[rows] = pool[rng.integers(len(pool), size=int(rows.sum()))]
        self._state[idx] = torch.as_tensor(states)
        self._members[idx] = torch.as_tensor(rng.integers(self.sim.members, size=len(idx)))
        self._t[idx] = 0

    def _start_states(self, unit: int) -> np.ndarray:
        """Where ``unit``'s episodes may start (made once per unit, see ``start``)."""
        if unit not in self._starts:
            if self.start == "env":
                env = gym.make(self.sim.env_id, **self.family.validate(self.sim.units[unit]))
                seeds = np.random.default_rng([unit, 7]).integers(2**31, size=self.start_pool)
                self._starts[unit] = np.stack([env.reset(seed=int(s))[0] for s in seeds]).astype(np.float32)
                env.close()
            else:
                self._starts.update(self._dataset_starts())
        return self._starts[unit]

    def _dataset_starts(self) -> dict[int, np.ndarray]:
        data = self.sim.training_transitions()
        obs = data.obs.astype(np.float32)
        if self.start == "dataset":
            pool = {u: obs[data.episode_start] for u in self.units.tolist()}
        elif self.start == "all":
            pool = {u: obs for u in self.units.tolist()}
        else:
            pool = {u: obs[data.unit == u] for u in self.units.tolist()}
        empty = [u for u, p in pool.items() if not len(p)]
        if empty:
            raise ValueError(f"start={self.start!r}: units {empty} have no states in {self.sim.dataset_id}")
        return pool
