"""What the classic-control families share: a single env that takes its physics parameters from
the family record, and a numpy-vectorised twin in which every sub-env has its own agent."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from persim_gym.family import Family


def check_discrete_action(action: Any, n: int, shape: tuple[int, ...] = ()) -> np.ndarray:
    """``action`` as an int array of ``shape`` with values in ``{0, ..., n-1}``, or ValueError."""
    a = np.asarray(action)
    ok = a.shape == shape and (a.dtype.kind in "iu" or (a.dtype.kind == "f" and (a == a.round()).all()))
    if not ok or (a < 0).any() or (a >= n).any():
        raise ValueError(
            f"action must be {'an integer' if not shape else f'an integer array of shape {shape}'} "
            f"in {{0, ..., {n - 1}}}, got {action!r}"
        )
    return a.astype(np.int64)


def check_bound_options(options: dict[str, Any] | None, names: tuple[str, ...]) -> None:
    """The reset options ``names`` that bound the initial state, where given: finite numbers, or a
    ValueError naming the option (numpy's uniform draw would say only "range exceeds bounds")."""
    for name in names:
        value = (options or {}).get(name)
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float, np.number))
                                  or not np.isfinite(value)):
            raise ValueError(f"reset option {name} must be a finite number bounding the initial state, "
                             f"got {value!r:.40}")


def check_state(state: Any, space: spaces.Box, names: tuple[str, ...], lead: tuple[int, ...] = ()
                ) -> np.ndarray:
    """``state`` as a float64 array of shape ``lead + space.shape``, finite and inside the
    observation space's bounds, or a ValueError naming the first bad entry."""
    s = np.asarray(state, dtype=np.float64)
    if s.shape != lead + space.shape:
        raise ValueError(f"state must have shape {lead + space.shape}, got {s.shape}")
    bad = ~np.isfinite(s) | (s < space.low) | (s > space.high)
    if bad.any():
        *row, i = np.argwhere(bad)[0]
        at = f"state[{', '.join(map(str, [*row, i]))}]"
        raise ValueError(f"{at} ({names[i]}) = {float(s[tuple([*row, i])])!r} is impossible: it must be "
                         f"finite and in [{space.low[i]:g}, {space.high[i]:g}]")
    return s


class HeteroClassicMixin:
    """A Gymnasium classic-control env driven by its family: parameters, reset options, and a
    ``step`` that applies the module's ``physics`` and the family's reward and termination.
    Subclasses set ``family`` and ``physics`` and mirror the parameters Gymnasium's renderer reads
    in ``_apply_params``."""

    family: Family
    physics: Any  # staticmethod(state, action, params) -> next state components
    params: dict[str, float]
    state: Any

    def __init__(self, render_mode: str | None = None, **params: float):
        super().__init__(render_mode=render_mode)
        self._made_with = self.family.validate(params)
        self._apply_params(self._made_with)

    def _apply_params(self, params: dict[str, float]) -> None:
        self.params = params

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """``options["params"]`` switches to another agent (missing names: the made-with values);
        Gymnasium's ``low``/``high`` bound the initial state, which must be a possible one."""
        if (agent := self.family.switched(self._made_with, options, allowed=("low", "high"))) is not None:
            self._apply_params(agent)
        check_bound_options(options, ("low", "high"))
        obs, info = super().reset(seed=seed, options=options)
        self.state = np.asarray(self.state, dtype=np.float64)
        if options and ("low" in options or "high" in options):
            try:
                check_state(self.state, self.observation_space, self.family.state_names)
            except ValueError as e:
                self.state = None
                raise ValueError(f"reset options low/high give an impossible initial state: {e}") from None
        return obs, info

    def step(self, action: Any):
        if getattr(self, "state", None) is None:
            raise RuntimeError("call reset() before step()")
        a = int(check_discrete_action(action, int(self.action_space.n)))
        prev = self.state
        self.state = np.array(self.physics(prev, a, self.params), dtype=np.float64)
        done = bool(self.family.terminated(prev, a, self.state))
        r = float(self.family.reward(prev, a, self.state))
        if self.render_mode == "human":
            self.render()
        return np.array(self.state, dtype=np.float32), r, done, False, {}

    def show_observation(self, obs: Any, first: bool = False) -> None:
        """Put the system in the state observation ``obs`` describes, for :meth:`render` (the
        observation is the whole state here, so ``first`` changes nothing)."""
        self.set_state(obs)

    def get_state(self) -> np.ndarray:
        """The full simulator state (for these systems: the observation, in float64)."""
        if getattr(self, "state", None) is None:
            raise RuntimeError("call reset() before get_state()")
        return np.array(self.state, dtype=np.float64)

    def set_state(self, state: Any) -> None:
        """Restore a state returned by :meth:`get_state` (finite, inside the observation space)."""
        self.state = check_state(state, self.observation_space, self.family.state_names).copy()


class HeteroClassicVectorEnv(VectorEnv):
    """A numpy-vectorised family env with per-env parameters (autoreset: next step).

    The state is stored as ``(S, num_envs)`` so that each physical quantity is one contiguous row.
    Subclasses set ``family``, ``physics`` (``(state, action, params) -> rows of the next state``),
    the single spaces, and implement :meth:`_initial_state`. By default the state is the
    observation and actions are discrete; a family whose state differs (the pendulum keeps its
    angle) overrides :meth:`_observe` and :meth:`_from_observation`, one with box actions
    :meth:`_actions`.
    """

    metadata: dict[str, Any] = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}
    family: Family
    physics: Any
    single_observation_space: spaces.Box
    single_action_space: spaces.Space

    def __init__(self, num_envs: int = 1, max_episode_steps: int | None = None, **params: Any):
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        from persim_core.files import check_memory

        # per env, a low estimate: the state, the parameters, the batched spaces' bounds and the
        # step's buffers, float64 (10**9 envs asked numpy for 15 GiB before failing)
        per_env = 8 * (4 * len(self.family.state_names) + 2 * len(self.family.params) + 8)
        check_memory("num_envs", int(num_envs), int(num_envs) * per_env)
        self.num_envs = int(num_envs)
        self.max_episode_steps = self.family.episode_limit(max_episode_steps)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._made_with = self.family.validate_batch(params, self.num_envs)
        self._apply_params(self._made_with)
        self.state: np.ndarray | None = None
        self.steps = np.zeros(self.num_envs, dtype=np.int32)
        self.prev_done = np.zeros(self.num_envs, dtype=np.bool_)

    def _apply_params(self, params: dict[str, np.ndarray]) -> None:
        self.params = params

    def _initial_state(self, n: int) -> np.ndarray:
        raise NotImplementedError

    def _observe(self, state: np.ndarray) -> np.ndarray:
        """Observations ``(num_envs, D)`` of states ``(S, num_envs)``."""
        return state.T

    def _from_observation(self, obs: np.ndarray) -> np.ndarray:
        """States ``(S, num_envs)`` of checked observations ``(num_envs, D)``."""
        return np.array(obs.T, order="C")

    def _actions(self, action: Any) -> tuple[np.ndarray, np.ndarray]:
        """The batched action, checked: ``(for the physics, for the reward)``."""
        a = check_discrete_action(action, int(self.single_action_space.n), (self.num_envs,))
        return a, a

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Reset every sub-env; ``options["params"]`` (scalars or arrays) switches agents."""
        super().reset(seed=seed)
        if (agent := self.family.switched(self._made_with, options, self.num_envs)) is not None:
            self._apply_params(agent)
        self.state = self._initial_state(self.num_envs)
        self.steps[:] = 0
        self.prev_done[:] = False
        return self._observe(self.state).astype(np.float32), {}

    def step(self, action: Any):
        if getattr(self, "state", None) is None:
            raise RuntimeError("call reset() before step()")
        a, a_reward = self._actions(action)
        prev = self._observe(self.state)
        self.state = np.stack(self.physics(self.state, a, self.params))
        nxt = self._observe(self.state)
        terminated = np.asarray(self.family.terminated(prev, a_reward, nxt))
        reward = np.asarray(self.family.reward(prev, a_reward, nxt), dtype=np.float32)
        self.steps += 1
        truncated = self.steps >= self.max_episode_steps
        done = self.prev_done
        if done.any():
            self.state[:, done] = self._initial_state(int(done.sum()))
            self.steps[done] = 0
            reward[done] = 0.0
            terminated[done] = False
            truncated[done] = False
        self.prev_done = terminated | truncated
        return self._observe(self.state).astype(np.float32), reward, terminated, truncated, {}

    def get_state(self) -> np.ndarray:
        """States of all sub-envs as observations, shape ``(num_envs, D)``, float64."""
        if self.state is None:
            raise RuntimeError("call reset() before get_state()")
        return np.array(self._observe(self.state), dtype=np.float64)

    def set_state(self, state: Any) -> None:
        """Set every sub-env's state (shape ``(num_envs, D)``, or ``(D,)`` broadcast to all);
        step counters restart from zero."""
        d = self.single_observation_space.shape[0]
        s = np.asarray(state, dtype=np.float64)
        if s.shape == (d,):
            s = np.broadcast_to(s, (self.num_envs, d))
        s = check_state(s, self.single_observation_space, self.family.state_names, (self.num_envs,))
        self.state = self._from_observation(s)
        self.steps[:] = 0
        self.prev_done[:] = False
