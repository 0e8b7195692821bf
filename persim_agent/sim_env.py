"""``PersonalizedSim-v0``: a Gymnasium env whose dynamics are one agent's learned simulator, so
that any Gymnasium algorithm can train inside it.

    env = gym.make("PersonalizedSim-v0", model="runs/cartpole-random", unit=3)

Spaces, reward, termination and time limit are those of the real env; the start state is drawn
from the real env's initial-state distribution (``start="env"``), from the dataset's episode starts
(``start="dataset"``), or, for short MBPO-style rollouts branched from real data, from any state
of this unit's own trajectory (``"unit"``) or of the whole dataset (``"all"``); ``horizon`` cuts
episodes after that many steps (default: the real env's limit). Each episode steps with one ensemble
member drawn at reset (``member="random"``) or with the ensemble mean (``member="mean"``).
``uncertainty_penalty=lambda`` subtracts lambda x ensemble disagreement (MOPO-style) from the
reward; ``max_disagreement`` truncates the episode when the disagreement exceeds it (MOReL's
halting; ``halt_penalty`` is then subtracted from that step's reward); only then (or
with ``member="mean"``) does a step run every member and report ``info["disagreement"]``, otherwise
it runs just the episode's own member (``bf16=True``: bfloat16 weights). Observations are
always finite and clipped into the observation space. All randomness comes from ``reset(seed=...)``.
``env_id`` (optional) must name the model's environment. ``params={...}`` instead of ``unit`` runs
an agent that contributed no data, its factor given by the covariate map saved as ``latent.pt`` in
the model directory (``persim_agent.latent``); ``reset(options={"params": {...}})`` switches to such
an agent the same way (and is refused without ``latent.pt``).

As a Gymnasium citizen: ``env.spec.max_episode_steps`` is the episode limit (``horizon``, default
the real env's), so ``TimeAwareObservation`` works; a ``max_episode_steps`` given to
``gym.make`` adds Gymnasium's ``TimeLimit`` as usual, which can shorten episodes but not lengthen
them past ``horizon``. Actions are what the real env takes: integral floats for a discrete space;
for a box, any finite action, clipped into the bounds for the dynamics (as MuJoCo clips its
controls) while the reward's control cost sees the action as given (one whose cost overflows
float64 is a ValueError, as in the real env). ``render_mode="rgb_array"`` draws each predicted
state with the real env's renderer (HalfCheetah's x position, absent from its observation,
integrated from the predicted forward velocity). Torch runs with ``threads``
threads (default 1) while the env steps, restored afterwards: one thread is many times faster for
these small batches on a busy machine.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import contextlib
import dataclasses
import math
from collections.abc import Iterator, Mapping

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

import persim_gym
from persim_agent.kinds import load_model
from persim_agent.simulator import PersonalizedSimulator, members_disagreement
from persim_gym.envs._classic import check_discrete_action
from persim_core.files import check_memory

#: ensemble disagreement is capped here (state units) so that a diverging member cannot overflow
#: a penalised reward; penalties are at most MAX_PENALTY
DISAGREEMENT_CAP = 1e6
MAX_PENALTY = 1e6


def _load(model: str | Path | PersonalizedSimulator, device: str) -> PersonalizedSimulator:
    if not isinstance(model, (str, Path, PersonalizedSimulator)):
        raise ValueError(f"model must be a simulator directory (from persim train) or a "
                         f"PersonalizedSimulator, got {model!r}")
    sim = model if isinstance(model, PersonalizedSimulator) else load_model(model, device)
    if sim.context_steps:
        raise ValueError(f"model: PersonalizedSim-v0 needs a persim or pooled simulator, got a "
                         f"{sim.kind} one (its context comes from real transitions)")
    return sim


#: where episodes start: the real env's initial states, the dataset's episode starts, any state
#: of this unit's own trajectory, or any state of the dataset (the last two: MBPO-style branching)
START_MODES = ("env", "dataset", "unit", "all")


@contextlib.contextmanager
def _torch_threads(n: int | None) -> Iterator[None]:
    old = torch.get_num_threads()
    if n is None or n == old:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def _number_in(value: Any, low: float, high: float) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and low <= value <= high


def check_disagreement_used(members: int, uncertainty_penalty: float = 0.0,
                            max_disagreement: float | None = None) -> None:
    """Refuse a penalty or a halting threshold on the members' disagreement for a model of one
    member, whose disagreement is always 0: the option would silently do nothing."""
    for name, value in (("uncertainty_penalty", uncertainty_penalty), ("max_disagreement", max_disagreement)):
        if value and members < 2:
            raise ValueError(f"{name} {value:g} acts on the ensemble members' disagreement, and this "
                             f"model has {members} member (its disagreement is always 0); train one "
                             f"with --ensemble 2 or more, or leave {name} out")


def check_sim_options(member: str, start: str, horizon: int | None, uncertainty_penalty: float,
                      max_disagreement: float | None, halt_penalty: float, threads: int | None) -> None:
    """The options every learned env shares (this module's and ``persim_agent.vec_env``'s),
    checked once; a bad one is a ``ValueError`` naming it, its value and what is allowed."""
    if member not in ("random", "mean"):
        raise ValueError(f"member must be 'random' or 'mean', got {member!r}")
    if start not in START_MODES:
        raise ValueError(f"start must be one of {', '.join(START_MODES)}, got {start!r}")
    if horizon is not None and (isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1):
        raise ValueError(f"horizon must be a positive integer or None, got {horizon!r}")
    if not _number_in(uncertainty_penalty, 0, MAX_PENALTY):
        raise ValueError(f"uncertainty_penalty must be a number in [0, {MAX_PENALTY:g}], got "
                         f"{uncertainty_penalty!r}")
    if max_disagreement is not None and not (_number_in(max_disagreement, 0, math.inf)
                                             and 0 < max_disagreement < math.inf):
        raise ValueError(f"max_disagreement must be a finite number > 0 or None, got {max_disagreement!r}")
    if not _number_in(halt_penalty, 0, MAX_PENALTY):
        raise ValueError(f"halt_penalty must be a number in [0, {MAX_PENALTY:g}], got {halt_penalty!r}")
    if halt_penalty and max_disagreement is None:
        raise ValueError("halt_penalty is charged when max_disagreement halts an episode; give "
                         "max_disagreement too")
    from persim_agent.hardware import MAX_THREADS

    if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int)
                                or not 1 <= threads <= MAX_THREADS):   # 10**6 made torch segfault
        raise ValueError(f"threads must be an integer in 1..{MAX_THREADS} or None (torch's setting), got "
                         f"{threads!r}")


def check_num_envs_memory(sim: PersonalizedSimulator, num_envs: int, extra_per_env: int = 0) -> None:
    """Refuse ``num_envs`` learned sub-envs this machine could not hold: each keeps ~2 KiB of
    lists and counters and its members' batched states, plus ``extra_per_env`` bytes."""
    per_env = 2048 + 16 * (sim.members + 2) * (sim.state_dim + 8) + extra_per_env
    check_memory("num_envs", num_envs, num_envs * per_env)


class _SimCore:
    """What the single and the vector env share: checked options, starts, one batched step."""

    def __init__(self, model, unit, member, start, uncertainty_penalty, max_disagreement, device,
                 env_id=None, params=None, bf16=False, horizon=None, render_mode=None, threads=1,
                 halt_penalty=0.0):
        check_sim_options(member, start, horizon, uncertainty_penalty, max_disagreement, halt_penalty,
                          threads)
        with _torch_threads(threads):   # a child forked from a multi-threaded parent must stay on one
            self._init(model, unit, member, start, uncertainty_penalty, max_disagreement, device, env_id,
                       params, bf16, horizon, render_mode, threads, halt_penalty)

    def _init(self, model, unit, member, start, uncertainty_penalty, max_disagreement, device, env_id,
              params, bf16, horizon, render_mode, threads, halt_penalty) -> None:
        self.model = model
        self.sim = _load(model, device)
        if not isinstance(bf16, bool):
            raise ValueError(f"bf16 must be True or False, got {bf16!r}")
        self.bf16 = bf16
        if env_id is not None and persim_gym.family(env_id).env_id != self.sim.env_id:
            raise ValueError(f"model is a simulator of {self.sim.env_id}, not of {env_id}")
        if (unit is None) == (params is None):
            raise ValueError("give exactly one of unit (a training unit's id) or params (an unseen "
                             "agent's parameters, mapped to a factor by the model's latent.pt)")
        if params is not None:
            unit = self._unseen_unit(params)
        self.sim.check_units([unit])
        check_disagreement_used(self.sim.members, uncertainty_penalty, max_disagreement)
        if params is not None and start != "env":
            raise ValueError(f"start={start!r} needs dataset states; an unseen agent has none, "
                             f"use start='env'")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.member, self.start = member, start
        self.penalty, self.max_disagreement = float(uncertainty_penalty), max_disagreement
        self.halt_penalty = float(halt_penalty)
        self.render_mode, self.threads = render_mode, threads
        self.family = persim_gym.family(self.sim.env_id)
        self.max_episode_steps = horizon or self.family.max_episode_steps
        self._starts: np.ndarray | None = None
        self.use_unit(unit)

    def __getstate__(self) -> dict[str, Any]:
        """Pickled without the real env and the frozen networks, which are rebuilt on load."""
        state = self.__dict__.copy()
        del state["_dynamics"], state["real"]
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        with _torch_threads(self.threads):
            self.real = gym.make(self.sim.env_id, render_mode=self.render_mode, **self.params)
            self._dynamics = self.sim.frozen(self.bf16)

    def use_unit(self, unit: int) -> None:
        """Simulate ``unit`` from now on (its real env gives spaces, starts and the renderer)."""
        self.unit = int(unit)
        self.params = self.family.validate(self.sim.units[self.unit])
        self.real = gym.make(self.sim.env_id, render_mode=self.render_mode, **self.params)
        self.observation_space = self.real.observation_space
        self.action_space = self.real.action_space
        self._starts = None
        self._dynamics = self.sim.frozen(self.bf16)   # after the unit exists (latent.pt adds one)

    def _unseen_unit(self, params: dict[str, float]) -> int:
        """A new unit for an agent that contributed no data, its factor from ``latent.pt``."""
        from persim_agent.latent import CovariateMap, add_agent

        if not isinstance(params, Mapping):
            raise ValueError(f"params must be a dict of parameter names to values (e.g. {{'force': 3.0}}), "
                             f"got {type(params).__name__} {params!r:.60}")
        params = dict(params)

        if isinstance(self.model, PersonalizedSimulator):
            raise ValueError("params needs a model directory holding latent.pt, not a simulator object")
        return add_agent(self.sim, params, CovariateMap.load(self.model, self.sim)(params))

    def switch(self, options: dict[str, Any] | None) -> None:
        """``reset(options={"params": {...}})``: switch to that agent (see the module docstring)."""
        if not options:
            return
        unknown = set(options) - {"params"}
        if unknown:
            raise ValueError(f"reset options may hold 'params' only, got {sorted(unknown)}")
        if self.start != "env":
            raise ValueError(f"options['params'] runs an agent without data: it needs start='env', "
                             f"not {self.start!r}")
        self.use_unit(self._unseen_unit(options["params"]))

    def initial_states(self, rng: np.random.Generator, n: int) -> np.ndarray:
        if self.start != "env":
            if self._starts is None:
                data = self.sim.training_transitions()
                pick = {"dataset": data.episode_start, "unit": data.unit == self.unit,
                        "all": np.ones(len(data), bool)}[self.start]
                if not pick.any():
                    raise ValueError(f"start={self.start!r}: unit {self.unit} has no states in "
                                     f"{self.sim.dataset_id}")
                self._starts = data.obs[pick]
            return self._starts[rng.integers(len(self._starts), size=n)].astype(np.float64)
        return np.stack([self.real.reset(seed=int(rng.integers(2**31)))[0] for _ in range(n)])

    def check_actions(self, actions: Any, lead: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
        """Actions as the real env takes them, of shape ``lead`` + the space's (``lead`` is ``()``
        for the single env, ``(N,)`` for the vector env) -> batched (for the dynamics, for the
        reward)."""
        space = self.action_space
        if isinstance(space, gym.spaces.Discrete):
            a = check_discrete_action(actions, int(space.n), lead).reshape(-1)
            return a, a
        a = np.asarray(actions, dtype=np.float64)
        if a.shape != lead + space.shape or not np.isfinite(a).all():
            raise ValueError(f"action must be a finite array of shape {lead + space.shape}, got {actions!r}")
        a = a.reshape(-1, *space.shape)
        return np.clip(a, space.low, space.high).astype(np.float32), a

    @property
    def needs_all_members(self) -> bool:
        """Whether a step must run every member: the ensemble mean, a penalty or halting."""
        return self.member == "mean" or self.penalty > 0 or self.max_disagreement is not None

    @torch.no_grad()
    def step(self, obs: np.ndarray, actions: Any, members: np.ndarray, lead: tuple[int, ...]):
        """One batched step: obs (N, D), actions as given to the env (see :meth:`check_actions`),
        members (N,) with -1 meaning the mean. Without a need for all members
        (:attr:`needs_all_members`) only each env's own member runs and the disagreement is not
        computed (``None``)."""
        act, given = self.check_actions(actions, lead)
        with _torch_threads(self.threads):
            if not self.needs_all_members:
                nxt, dis = self._step_own_members(obs, act, members), None
            else:
                preds = self.sim.predict(np.full(len(obs), self.unit), obs, act)  # (M, N, D)
                preds = np.nan_to_num(preds.astype(np.float64), nan=0.0, posinf=0.0, neginf=0.0)
                mean = preds.mean(0)
                own = preds[np.maximum(members, 0), np.arange(len(obs))]
                nxt = np.where((members < 0)[:, None], mean, own)
                nxt = np.clip(nxt, self.observation_space.low, self.observation_space.high)
                dis = (np.minimum(members_disagreement(preds), DISAGREEMENT_CAP)
                       if self.sim.members > 1 else np.zeros(len(obs)))
        with np.errstate(over="ignore", invalid="ignore"):
            reward = np.asarray(self.family.reward(obs, given, nxt), dtype=np.float64)
        check_reward(reward, given, self.family.env_id)
        terminated = np.asarray(self.family.terminated(obs, given, nxt), dtype=bool)
        if dis is None:
            return nxt, reward, terminated, np.zeros(len(obs), bool), None
        too_uncertain = (dis > self.max_disagreement) if self.max_disagreement else np.zeros(len(obs), bool)
        return (nxt, reward - self.penalty * dis - self.halt_penalty * too_uncertain, terminated,
                too_uncertain, dis)

    def _step_own_members(self, obs: np.ndarray, actions: np.ndarray, members: np.ndarray) -> np.ndarray:
        """Next states (N, D), float32, finite and in the observation space."""
        sim = self.sim
        s = torch.as_tensor(obs, dtype=torch.float32, device=sim.device)
        a = sim.actions_tensor(actions, (len(obs),))
        unit = torch.full((len(obs),), self.unit, dtype=torch.long, device=sim.device)
        nxt = self._dynamics.step_members(torch.as_tensor(members, device=sim.device), unit, s, a)
        nxt = torch.nan_to_num_(nxt, nan=0.0, posinf=0.0, neginf=0.0)
        return torch.clamp_(nxt, sim._low, sim._high).cpu().numpy()


def check_reward(reward: np.ndarray, given: np.ndarray, env_id: str) -> None:
    """The rule of both learned envs, ``PersonalizedSim-v0`` and ``SimVecEnv``, as of the real
    ones: the dynamics clip a box action into the action space, the reward's control cost charges
    it as given, and an action whose reward (batched, of the env's reward type: float64 here,
    float32 in SB3's ``SimVecEnv``) is then no finite number is refused before the state moves."""
    reward = np.asarray(reward)
    if np.isfinite(reward).all():
        return
    i = int(np.flatnonzero(~np.isfinite(reward))[0])
    size = int(math.log10(math.sqrt(float(np.finfo(reward.dtype).max)))) - 1
    which = f" (sub-env {i})" if len(reward) > 1 else ""
    raise ValueError(f"action {np.asarray(given)[i].tolist()!r}{which} is too large: its reward is "
                     f"{reward[i]} (the control cost of {env_id} overflows {reward.dtype}; the dynamics "
                     f"clip actions into the action space, so give a finite action whose entries are "
                     f"at most about 1e{size} in size)")


def _with_limit(spec: gym.envs.registration.EnvSpec | None, limit: int):
    """``spec`` reporting the env's own episode limit where ``gym.make`` left it unset."""
    if spec is None or spec.max_episode_steps is not None:
        return spec
    return dataclasses.replace(spec, max_episode_steps=limit)


class PersonalizedSimEnv(gym.Env):
    """The learned simulator of one unit as a Gymnasium env (see the module docstring)."""

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, model: str | Path | PersonalizedSimulator, unit: int | None = None,
                 member: str = "random", start: str = "env", uncertainty_penalty: float = 0.0,
                 max_disagreement: float | None = None, device: str = "cpu", env_id: str | None = None,
                 params: dict[str, float] | None = None, bf16: bool = False, horizon: int | None = None,
                 render_mode: str | None = None, threads: int | None = 1, halt_penalty: float = 0.0):
        self.core = _SimCore(model, unit, member, start, uncertainty_penalty, max_disagreement, device,
                             env_id, params, bf16, horizon, render_mode, threads, halt_penalty)
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": self.core.real.metadata.get("render_fps", 30)}
        self.observation_space = self.core.observation_space
        self.action_space = self.core.action_space
        self._obs: np.ndarray | None = None
        self._member = -1
        self._t = 0

    @property
    def params(self) -> dict[str, float]:
        """The simulated agent's parameters."""
        return self.core.params

    @property
    def spec(self):
        return _with_limit(self._spec, self.core.max_episode_steps)

    @spec.setter
    def spec(self, value) -> None:
        self._spec = value

    _spec = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self.core.switch(options)
        self._obs = self.core.initial_states(self.np_random, 1)[0]
        members = self.core.sim.members
        self._member = -1 if self.core.member == "mean" else int(self.np_random.integers(members))
        self._t = 0
        self._show(first=True)
        return self._obs.astype(self.observation_space.dtype), {"member": self._member}

    def step(self, action: Any):
        if self._obs is None:
            raise RuntimeError("call reset() before step()")
        nxt, r, term, unsure, dis = self.core.step(self._obs[None], action, np.array([self._member]), ())
        self._obs = nxt[0]
        self._t += 1
        self._show()
        truncated = bool(unsure[0]) or self._t >= self.core.max_episode_steps
        info = {} if dis is None else {"disagreement": float(dis[0])}
        return (self._obs.astype(self.observation_space.dtype), float(r[0]), bool(term[0]), truncated, info)

    def _show(self, first: bool = False) -> None:
        if self.render_mode is not None:
            self.core.real.unwrapped.show_observation(self._obs, first)

    def render(self) -> np.ndarray | None:
        """The current predicted state drawn by the real env (``render_mode="rgb_array"``)."""
        return None if self.render_mode is None else self.core.real.render()

    def close(self) -> None:
        self.core.real.close()


class PersonalizedSimVectorEnv(VectorEnv):
    """``gym.make_vec("PersonalizedSim-v0", num_envs=N, model=..., unit=...)``: N episodes of the
    same unit's simulator stepped as one batch (autoreset: next step). ``render()`` gives one
    frame per sub-env."""

    metadata = {"render_modes": ["rgb_array"], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int, model: str | Path | PersonalizedSimulator, unit: int | None = None,
                 member: str = "random", start: str = "env", uncertainty_penalty: float = 0.0,
                 max_disagreement: float | None = None, device: str = "cpu", env_id: str | None = None,
                 params: dict[str, float] | None = None, max_episode_steps: int | None = None,
                 bf16: bool = False, horizon: int | None = None, render_mode: str | None = None,
                 threads: int | None = 1, halt_penalty: float = 0.0):
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer (sub-envs stepped as one batch), "
                             f"got {num_envs!r}")
        limit = horizon   # as gym.make's TimeLimit does for the single env: the shorter limit ends it
        if max_episode_steps is not None:
            if isinstance(max_episode_steps, bool) or not isinstance(max_episode_steps, (int, np.integer)) \
                    or max_episode_steps < 1:
                raise ValueError(f"max_episode_steps must be a positive integer or None, got "
                                 f"{max_episode_steps!r}")
            if horizon is None:
                limit = int(max_episode_steps)
            elif isinstance(horizon, (int, np.integer)) and not isinstance(horizon, bool):
                limit = min(int(horizon), int(max_episode_steps))
        self.core = _SimCore(model, unit, member, start, uncertainty_penalty, max_disagreement, device,
                             env_id, params, bf16, limit, render_mode, threads, halt_penalty)
        check_num_envs_memory(self.core.sim, num_envs, 2**20 if render_mode else 0)   # a real env each
        self.num_envs = int(num_envs)
        self.render_mode = render_mode
        self.single_observation_space = self.core.observation_space
        self.single_action_space = self.core.action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.max_episode_steps = self.core.max_episode_steps
        self._obs = np.zeros((self.num_envs, self.single_observation_space.shape[0]),
                             dtype=self.single_observation_space.dtype)
        self._members = np.full(self.num_envs, -1)
        self._t = np.zeros(self.num_envs, dtype=np.int64)
        self._done = np.zeros(self.num_envs, dtype=bool)
        self._renderers = [gym.make(self.core.sim.env_id, render_mode=render_mode,
                                    **self.core.params).unwrapped
                           for _ in range(self.num_envs if render_mode else 0)]

    def _new_episodes(self, idx: np.ndarray) -> None:
        self._obs[idx] = self.core.initial_states(self.np_random, len(idx))
        if self.core.member == "random":
            self._members[idx] = self.np_random.integers(self.core.sim.members, size=len(idx))
        self._t[idx] = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if options:
            raise ValueError("the vector env simulates one agent; make one per agent instead of "
                             "switching with reset options")
        self._new_episodes(np.arange(self.num_envs))
        self._done[:] = False
        self._show(np.ones(self.num_envs, bool))
        return self._obs.astype(self.single_observation_space.dtype), {}

    def step(self, actions: Any):
        nxt, r, term, unsure, dis = self.core.step(self._obs, actions, self._members, (self.num_envs,))
        self._obs = nxt
        self._t += 1
        trunc = unsure | (self._t >= self.max_episode_steps)
        first = self._done.copy()
        if self._done.any():
            idx = np.flatnonzero(self._done)
            self._new_episodes(idx)
            r[idx], term[idx], trunc[idx] = 0.0, False, False
        self._done = term | trunc
        self._show(first)
        return (self._obs.astype(self.single_observation_space.dtype), r, term, trunc,
                {} if dis is None else {"disagreement": dis})

    def _show(self, first: np.ndarray) -> None:
        for env, obs, f in zip(self._renderers, self._obs, first):
            env.show_observation(obs, bool(f))

    def render(self) -> tuple[np.ndarray, ...] | None:
        return tuple(env.render() for env in self._renderers) if self._renderers else None

    def close_extras(self, **kwargs: Any) -> None:
        for env in self._renderers:
            env.close()
