"""The MuJoCo side of ``HeteroHalfCheetah-v0`` (its family and documentation are in
``half_cheetah.py``): imported only when such an env is made, so ``import persim_gym`` does not
load MuJoCo."""

from __future__ import annotations

import contextlib
import sys
import threading
from collections.abc import Iterator
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium.envs.mujoco.half_cheetah_v5 import HalfCheetahEnv
from gymnasium.spaces import Box

from persim_gym.envs.half_cheetah import CTRL_COST_WEIGHT, FAMILY, control_cost_overflow, reward

_STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION
_SETTOTALMASS = "compiler attribute 'settotalmass' is deprecated"
_COMPILE_LOCK = threading.Lock()   # MuJoCo's warning callback is one per process


@contextlib.contextmanager
def _without_settotalmass_notice() -> Iterator[None]:
    """Gymnasium's ``half_cheetah.xml`` sets ``settotalmass``, which MuJoCo 4 reports as
    deprecated at every compile, on stderr and into ``MUJOCO_LOG.TXT`` in the working directory
    (one line per env: hundreds in a vector env or a dataset build). While the model compiles that
    notice is dropped; any other MuJoCo warning goes to the handler in place before (restored
    afterwards) or, with none, to stderr as MuJoCo would print it. The callback adds no exception
    of its own (one raised there aborts the process), and compiles in several threads take turns."""
    with _COMPILE_LOCK:
        previous = mujoco.get_mju_user_warning()

        def handler(message: str) -> None:
            if _SETTOTALMASS in message:
                return
            if previous is not None:
                previous(message)
            else:
                sys.stderr.write(f"WARNING: {message}\n")

        mujoco.set_mju_user_warning(handler)
        try:
            yield
        finally:
            mujoco.set_mju_user_warning(previous)


class HeteroHalfCheetahEnv(HalfCheetahEnv):
    """Half-cheetah of one agent: ``gym.make("HeteroHalfCheetah-v0", mass_scale=1.4)``.

    ``env.unwrapped.params`` holds the current parameters; ``reset(options={"params": {...}})``
    switches to another agent.
    """

    family = FAMILY

    def __init__(self, render_mode: str | None = None, **params: float):
        self._made_with = FAMILY.validate(params)
        self._forward_velocity = 0.0
        with _without_settotalmass_notice():
            super().__init__(ctrl_cost_weight=CTRL_COST_WEIGHT, render_mode=render_mode)
        # pickling and deepcopy re-make the env from these (HalfCheetahEnv recorded its own), then
        # restore the current agent and state (__setstate__)
        gym.utils.EzPickle.__init__(self, render_mode=render_mode, **params)
        self.observation_space = Box(-np.inf, np.inf, shape=(18,), dtype=np.float64)
        self._body_mass0 = self.model.body_mass.copy()
        self._dof_damping0 = self.model.dof_damping.copy()
        self._apply_params(self._made_with)

    def __getstate__(self) -> dict[str, Any]:
        """The made-with arguments (to re-make the env) and what happened since: the current
        agent (``reset(options={"params": ...})`` may have switched it), the simulation state and
        the random generator, so a pickled or ``copy.deepcopy``'d env steps on as the original."""
        return {**super().__getstate__(), "params": dict(self.params), "state": self.get_state(),
                "np_random": self._np_random, "np_random_seed": self._np_random_seed}

    def __setstate__(self, d: dict[str, Any]) -> None:
        super().__setstate__(d)
        if "params" in d:   # a pickle of an older persim holds the made-with arguments only
            self._apply_params(FAMILY.validate(d["params"]))
            self.set_state(d["state"])
            self._np_random, self._np_random_seed = d["np_random"], d["np_random_seed"]

    def _apply_params(self, params: dict[str, float]) -> None:
        self.params = params
        self.model.body_mass[:] = self._body_mass0 * params["mass_scale"]
        self.model.dof_damping[:] = self._dof_damping0 * params["damping_scale"]

    def _get_obs(self) -> np.ndarray:
        return np.concatenate(([self._forward_velocity], self.data.qpos[1:], self.data.qvel))

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if (agent := FAMILY.switched(self._made_with, options)) is not None:
            self._apply_params(agent)
        return super().reset(seed=seed, options=options)

    def reset_model(self) -> np.ndarray:
        super().reset_model()
        self._forward_velocity = float(self.data.qvel[0])
        return self._get_obs()

    def step(self, action: Any):
        a = np.asarray(action, dtype=np.float64)
        if a.shape != self.action_space.shape or not np.isfinite(a).all():
            raise ValueError(f"action must be a finite array of shape {self.action_space.shape}, "
                             f"got {action!r}")
        with np.errstate(over="ignore"):
            ctrl = CTRL_COST_WEIGHT * float(np.square(a).sum())
        if not np.isfinite(ctrl):   # refused before the simulation moves
            raise ValueError(control_cost_overflow(action))
        obs = self._get_obs()
        x_before = self.data.qpos[0]
        self.do_simulation(a, self.frame_skip)
        self._forward_velocity = (self.data.qpos[0] - x_before) / self.dt
        next_obs = self._get_obs()
        info = {"x_position": self.data.qpos[0], "x_velocity": self._forward_velocity,
                "reward_forward": self._forward_velocity, "reward_ctrl": -ctrl}
        if self.render_mode == "human":
            self.render()
        return next_obs, float(reward(obs, a, next_obs)), False, False, info

    def show_observation(self, obs: Any, first: bool = False) -> None:
        """Pose the model as observation ``obs`` describes, for :meth:`render` (a learned
        simulator's prediction, say). The observation holds no x position: it is integrated from
        the forward velocity over the calls since the last one with ``first=True``."""
        o = np.asarray(obs, dtype=np.float64)
        x = 0.0 if first else float(self.data.qpos[0]) + self.dt * float(o[0])
        self.set_state(np.concatenate(([x], o[1:9])), o[9:18])
        self._forward_velocity = float(o[0])

    def get_state(self) -> np.ndarray:
        """Everything that restores the simulation exactly: MuJoCo's integration state (time,
        qpos, qvel, actuation, warm start, ...) followed by the last forward velocity."""
        size = mujoco.mj_stateSize(self.model, _STATE_SPEC)
        s = np.empty(size + 1)
        mujoco.mj_getState(self.model, self.data, s[:size], _STATE_SPEC)
        s[size] = self._forward_velocity
        return s

    def set_state(self, state: Any, qvel: Any = None) -> None:
        """Restore a state from :meth:`get_state`. (Called with ``(qpos, qvel)`` it is MuJoCo-env's
        ``set_state``, which Gymnasium's reset uses.)"""
        if qvel is not None:
            if not (np.isfinite(state).all() and np.isfinite(qvel).all()):
                raise ValueError("qpos and qvel must be finite")
            super().set_state(state, qvel)
            return
        size = mujoco.mj_stateSize(self.model, _STATE_SPEC)
        s = np.asarray(state, dtype=np.float64)
        if s.shape != (size + 1,):
            raise ValueError(f"state must have shape ({size + 1},) as from get_state(), got {s.shape}")
        if not np.isfinite(s).all():
            i = int(np.argwhere(~np.isfinite(s))[0][0])
            raise ValueError(f"state[{i}] = {float(s[i])!r} is impossible: every entry must be finite")
        mujoco.mj_setState(self.model, self.data, s[:size], _STATE_SPEC)
        mujoco.mj_forward(self.model, self.data)
        self._forward_velocity = float(s[size])
