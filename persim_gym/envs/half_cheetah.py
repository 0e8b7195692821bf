"""HeteroHalfCheetah: MuJoCo's half-cheetah with every body mass and every joint damping scaled.

Built on Gymnasium's ``HalfCheetah-v5`` (frame skip 5, timestep 0.01, so dt = 0.05). The masses
and dampings are always scaled from the model's original arrays, never compounded across resets.

## Parameters
| name            | default | training range | valid range | meaning                        |
|-----------------|---------|----------------|-------------|--------------------------------|
| `mass_scale`    | 1.0     | [0.2, 1.8]     | (0, 10]     | factor on every body's mass    |
| `damping_scale` | 1.0     | [0.2, 1.8]     | [0, 10]     | factor on every joint damping  |

## Action space
``Box(-1, 1, (6,))``: torques on the back and front thigh, shin and foot.

## Observation space
``Box(18)``, float64: ``[forward velocity, qpos[1:] (8), qvel (9)]`` -- HalfCheetah-v5's 17-d
observation with the forward velocity ``(x_after - x_before) / dt`` prepended, so that the reward
is a function of the next observation. At reset the forward velocity is ``qvel[0]``.

## Reward and termination
``next_obs[0] - 0.1 * ||a||^2``; never terminates; truncated after 1000 steps.

## Starting state
HalfCheetah-v5's: qpos uniform noise of scale 0.1, qvel Gaussian noise of scale 0.1.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium.envs.mujoco.half_cheetah_v5 import HalfCheetahEnv
from gymnasium.spaces import Box

from persim_gym.family import Family, PolicyTraining, array_namespace, register_family
from persim_gym import paper
from persim_gym.params import Param

CTRL_COST_WEIGHT = 0.1
_STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION


def reward(obs: Any, action: Any, next_obs: Any) -> Any:
    """Forward velocity minus 0.1 times the squared action norm (batched; numpy or torch)."""
    return next_obs[..., 0] - CTRL_COST_WEIGHT * (action * action).sum(-1)


def terminated(obs: Any, action: Any, next_obs: Any) -> Any:
    """Never (batched; numpy or torch)."""
    return array_namespace(next_obs).zeros_like(next_obs[..., 0]) != 0


FAMILY = register_family(Family(
    env_id="HeteroHalfCheetah-v0",
    order=3,
    short_name="halfcheetah",
    entry_point="half_cheetah:HeteroHalfCheetahEnv",
    vector_entry_point="half_cheetah:make_vector_env",
    params=(
        Param("mass_scale", 1.0, 0.2, 1.8, 0.0, 10.0, "factor on every body's mass", low_exclusive=True),
        Param("damping_scale", 1.0, 0.2, 1.8, 0.0, 10.0, "factor on every joint's damping"),
    ),
    reward=reward,
    terminated=terminated,
    test_agents=paper.agents("HeteroHalfCheetah-v0", "test_agents"),
    policy_training_agents=paper.agents("HeteroHalfCheetah-v0", "policy_training_agents"),
    max_episode_steps=1000,
    state_names=("forward velocity", "root z", "root angle", "back thigh", "back shin", "back foot",
                 "front thigh", "front shin", "front foot", "root x vel", "root z vel", "root angle vel",
                 "back thigh vel", "back shin vel", "back foot vel", "front thigh vel", "front shin vel",
                 "front foot vel"),
    policy_training=PolicyTraining(
        "td3", 120_000, 3000.0, 4000.0, 10_000,
        dict(learning_rate=1e-3, batch_size=256, buffer_size=200_000, learning_starts=10_000,
             gamma=0.98, train_freq=1, gradient_steps=1, policy_kwargs=dict(net_arch=[256, 256]))),
    model=dict(rank=15, state_hidden=(256, 256, 256, 256), action_hidden=(256, 256), batch_size=512,
               steps=40_000, bf16=True),
    quick_budget=dict(policies=("random",), steps=300, prediction_episodes=20, reward_episodes=1,
                      planner={"num_candidates": 50, "horizon": 10, "iterations": 2},
                      pooled_reward=False, epochs=1),
))


class HeteroHalfCheetahEnv(HalfCheetahEnv):
    """Half-cheetah of one agent: ``gym.make("HeteroHalfCheetah-v0", mass_scale=1.4)``.

    ``env.unwrapped.params`` holds the current parameters; ``reset(options={"params": {...}})``
    switches to another agent.
    """

    family = FAMILY

    def __init__(self, render_mode: str | None = None, **params: float):
        self._made_with = FAMILY.validate(params)
        self._forward_velocity = 0.0
        super().__init__(ctrl_cost_weight=CTRL_COST_WEIGHT, render_mode=render_mode)
        # pickling and deepcopy re-make the env from these (HalfCheetahEnv recorded its own)
        gym.utils.EzPickle.__init__(self, render_mode=render_mode, **params)
        self.observation_space = Box(-np.inf, np.inf, shape=(18,), dtype=np.float64)
        self._body_mass0 = self.model.body_mass.copy()
        self._dof_damping0 = self.model.dof_damping.copy()
        self._apply_params(self._made_with)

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
        obs = self._get_obs()
        x_before = self.data.qpos[0]
        self.do_simulation(a, self.frame_skip)
        self._forward_velocity = (self.data.qpos[0] - x_before) / self.dt
        next_obs = self._get_obs()
        ctrl = CTRL_COST_WEIGHT * float(np.square(a).sum())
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


def make_vector_env(num_envs: int, max_episode_steps: int | None = None, asynchronous: bool = False,
                    **params: Any) -> gym.vector.VectorEnv:
    """``gym.make_vec("HeteroHalfCheetah-v0", num_envs=N, mass_scale=<N values>, ...)``: a Sync
    (or, with ``asynchronous=True``, Async) vector of half-cheetahs, each with its own agent."""
    columns = FAMILY.validate_batch(params, num_envs)
    agents = [{k: float(v[i]) for k, v in columns.items()} for i in range(num_envs)]
    steps = max_episode_steps or FAMILY.max_episode_steps
    fns = [lambda p=p: gym.make("HeteroHalfCheetah-v0", max_episode_steps=steps, **p) for p in agents]
    return gym.vector.AsyncVectorEnv(fns) if asynchronous else gym.vector.SyncVectorEnv(fns)
