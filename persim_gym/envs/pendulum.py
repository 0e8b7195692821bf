"""HeteroPendulum: Gymnasium's inverted pendulum swing-up with each agent's own pole mass, pole
length and gravity.

Built on Gymnasium's ``Pendulum-v1`` (dt 0.05, torque limit 2, speed limit 8); at the defaults it
steps exactly as ``Pendulum-v1``. The contexts follow CARL's pendulum (mass, length, gravity),
with the torque limit fixed so that every agent shares one action space.

## Parameters
| name      | default | training range | valid range | meaning                          |
|-----------|---------|----------------|-------------|----------------------------------|
| `mass`    | 1.0     | [0.5, 1.5]     | (0, 100]    | mass of the pole (kg)            |
| `length`  | 1.0     | [0.5, 1.5]     | (0, 100]    | length of the pole (m)           |
| `gravity` | 10.0    | [8.0, 12.0]    | [0, 100]    | gravitational acceleration (m/s²) |

## Action space
``Box(-2, 2, (1,))``: the torque on the pole's free end; actions outside are clipped.

## Observation space
``Box([-1, -1, -8], [1, 1, 8])``, float32: ``[cos(theta), sin(theta), angular velocity]``, theta 0
upright. ``set_state`` takes such an observation as given and refuses a ``(cos, sin)`` off the
unit circle (see ``HeteroPendulumEnv``).

## Reward and termination
``-(theta² + 0.1 thetadot² + 0.001 u²)`` of the state the action was taken in (theta normalised
to [-pi, pi]); never terminates; truncated after 200 steps.

## Starting state
``Pendulum-v1``'s: theta uniform in [-pi, pi], angular velocity uniform in [-1, 1].
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium.envs.classic_control.pendulum import PendulumEnv

from persim_gym.envs._classic import HeteroClassicVectorEnv, check_bound_options, check_state
from persim_gym.family import Family, PolicyTraining, array_namespace, never, register_family
from persim_gym.params import Param

DT = 0.05
MAX_SPEED = 8.0
MAX_TORQUE = 2.0


def reward(obs: Any, action: Any, next_obs: Any) -> Any:
    """Pendulum-v1's negative cost of the state acted in and the (clipped) torque (batched)."""
    xp = array_namespace(obs)
    theta = xp.arctan2(obs[..., 1], obs[..., 0])
    u = xp.clip(action[..., 0], -MAX_TORQUE, MAX_TORQUE)
    return -(theta ** 2 + 0.1 * obs[..., 2] ** 2 + 0.001 * u ** 2)


FAMILY = register_family(Family(
    env_id="HeteroPendulum-v0",
    order=4,
    short_name="pendulum",
    entry_point="pendulum:HeteroPendulumEnv",
    vector_entry_point="pendulum:HeteroPendulumVectorEnv",
    params=(
        # at least 1e-3: below, 3 / (m l^2) of the dynamics overflows float64 into inf and NaN
        Param("mass", 1.0, 0.5, 1.5, 1e-3, 100.0, "mass of the pole (kg)"),
        Param("length", 1.0, 0.5, 1.5, 1e-3, 100.0, "length of the pole (m)"),
        Param("gravity", 10.0, 8.0, 12.0, 0.0, 100.0, "gravitational acceleration (m/s^2)"),
    ),
    reward=reward,
    terminated=never,
    # the default, the four corners of the mass x length square at the extreme gravities
    test_agents=({"mass": 1.0, "length": 1.0, "gravity": 10.0},
                 {"mass": 0.5, "length": 0.5, "gravity": 12.0},
                 {"mass": 1.5, "length": 1.5, "gravity": 8.0},
                 {"mass": 0.5, "length": 1.5, "gravity": 10.0},
                 {"mass": 1.5, "length": 0.5, "gravity": 10.0}),
    policy_training_agents=({"mass": 0.75, "length": 0.75, "gravity": 10.0},
                            {"mass": 1.25, "length": 1.25, "gravity": 10.0},
                            {"mass": 0.75, "length": 1.25, "gravity": 9.0},
                            {"mass": 1.25, "length": 0.75, "gravity": 11.0}),
    max_episode_steps=200,
    state_names=("cos angle", "sin angle", "angular velocity"),
    # SAC after rl-baselines3-zoo's Pendulum-v1 entry (learning rate 1e-3)
    policy_training=PolicyTraining("sac", 30_000, -300.0, -250.0, 2_000, dict(learning_rate=1e-3)),
    model=dict(rank=5, state_hidden=(256, 256), action_hidden=(64,), batch_size=256, steps=30_000),
    quick_budget=dict(policies=("random",), steps=8000, prediction_episodes=50, reward_episodes=1,
                      planner={"candidates": 100, "horizon": 20, "iterations": 2},
                      pooled_reward=False, epochs=1),
))


def physics(state: Any, u: Any, p: dict[str, Any]) -> tuple[Any, Any]:
    """One step from ``state`` = (angle, angular velocity) under clipped torque ``u`` (scalars or
    arrays), Pendulum-v1's integration."""
    theta, thetadot = state
    g, m, length = p["gravity"], p["mass"], p["length"]
    thetadot = thetadot + (3 * g / (2 * length) * np.sin(theta) + 3.0 / (m * length ** 2) * u) * DT
    thetadot = np.clip(thetadot, -MAX_SPEED, MAX_SPEED)
    return theta + thetadot * DT, thetadot


def _observe(theta: Any, thetadot: Any) -> np.ndarray:
    return np.stack([np.cos(theta), np.sin(theta), thetadot], -1)


#: how far ``cos^2 + sin^2`` of a state given to ``set_state`` may be from 1 (float32
#: observations are within about 2e-7)
CIRCLE_TOLERANCE = 1e-6


def _angle(obs: np.ndarray) -> np.ndarray:
    """The angle in (-pi, pi] of checked observations ``(..., 3)``, or a ValueError naming the first
    whose ``(cos, sin)`` is not a point of the unit circle (no angle has it; it is never rescaled)."""
    c, s = obs[..., 0], obs[..., 1]
    bad = np.abs(c * c + s * s - 1.0) > CIRCLE_TOLERANCE
    if bad.any():
        row = tuple(np.argwhere(bad)[0]) if bad.ndim else ()
        at = f"state[{''.join(f'{i}, ' for i in row)}0:2]"
        raise ValueError(f"{at} (cos angle, sin angle) = ({float(c[row])!r}, {float(s[row])!r}) is "
                         f"impossible: cos^2 + sin^2 must be 1 (to {CIRCLE_TOLERANCE:g}), got "
                         f"{float((c * c + s * s)[row]):.6g}")
    return np.arctan2(s, c)


def _torque(action: Any, lead: tuple[int, ...]) -> np.ndarray:
    """The clipped torque, in the action's own float dtype (as Pendulum-v1 computes with it)."""
    a = np.asarray(action)
    if a.dtype.kind != "f":
        a = a.astype(np.float64)
    if a.shape != lead + (1,) or not np.isfinite(a).all():
        raise ValueError(f"action must be a finite array of shape {lead + (1,)}, got {action!r}")
    return np.clip(a[..., 0], -MAX_TORQUE, MAX_TORQUE)


class HeteroPendulumEnv(PendulumEnv):
    """Pendulum of one agent: ``gym.make("HeteroPendulum-v0", mass=1.2, length=0.8)``.

    ``env.unwrapped.params`` holds the current parameters; ``reset(options={"params": {...}})``
    switches to another agent. The angle is kept as ``Pendulum-v1`` keeps it (unwrapped), so the
    observations equal ``Pendulum-v1``'s at the defaults bit for bit.

    ``get_state`` / ``set_state`` speak observations, ``[cos, sin, angular velocity]``: a state is
    kept as given (``get_state()`` returns it, to float rounding), never normalised, so a
    ``(cos, sin)`` off the unit circle (further than :data:`CIRCLE_TOLERANCE`) is refused with a
    ValueError, like any state outside the observation space. The angle set is the one in
    (-pi, pi]: the number of turns is no part of the state (the observation, reward and dynamics
    do not depend on it). ``show_observation`` draws a learned simulator's prediction and does
    project it onto the circle.
    """

    family = FAMILY

    def __init__(self, render_mode: str | None = None, **params: float):
        super().__init__(render_mode=render_mode)
        self._made_with = FAMILY.validate(params)
        self._apply_params(self._made_with)

    def _apply_params(self, params: dict[str, float]) -> None:
        self.params = params
        self.g, self.m = params["gravity"], params["mass"]  # the attributes Pendulum-v1 has
        self.l = params["length"]  # noqa: E741  (Pendulum-v1's name)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if (agent := FAMILY.switched(self._made_with, options, allowed=("x_init", "y_init"))) is not None:
            self._apply_params(agent)
        check_bound_options(options, ("x_init", "y_init"))
        obs, info = super().reset(seed=seed, options=options)
        if options and ("x_init" in options or "y_init" in options):
            try:
                check_state(obs, self.observation_space, FAMILY.state_names)
            except ValueError as e:
                self.state = None
                raise ValueError(f"reset options x_init/y_init give an impossible initial state: "
                                 f"{e}") from None
        return obs, info

    def step(self, action: Any):
        if getattr(self, "state", None) is None:
            raise RuntimeError("call reset() before step()")
        u = _torque(action, ())
        prev = _observe(*self.state)
        theta, thetadot = physics(self.state, u, self.params)
        self.state = np.array([theta, thetadot])
        self.last_u = u
        # the physics uses the torque in the action's dtype, as Pendulum-v1 does (bit-exact
        # observations); the reward is the family's, in float64 (Pendulum-v1's to ~1e-8)
        r = float(FAMILY.reward(prev, np.atleast_1d(u).astype(np.float64), _observe(theta, thetadot)))
        if self.render_mode == "human":
            self.render()
        return self._get_obs(), r, False, False, {}

    def get_state(self) -> np.ndarray:
        """The state as an observation, float64 (``[cos, sin, angular velocity]``)."""
        if getattr(self, "state", None) is None:
            raise RuntimeError("call reset() before get_state()")
        return _observe(*self.state).astype(np.float64)

    def set_state(self, state: Any) -> None:
        """Restore a state from :meth:`get_state`: finite, inside the observation space, its
        ``(cos, sin)`` on the unit circle (see the class docstring)."""
        s = check_state(state, self.observation_space, FAMILY.state_names)
        self.state = np.array([_angle(s), s[2]])

    def show_observation(self, obs: Any, first: bool = False) -> None:
        """Put the pendulum where observation ``obs`` says, for :meth:`render`; a predicted
        ``(cos, sin)`` off the unit circle is drawn at its angle."""
        s = check_state(obs, self.observation_space, FAMILY.state_names)
        self.state = np.array([np.arctan2(s[1], s[0]), s[2]])


class HeteroPendulumVectorEnv(HeteroClassicVectorEnv):
    """``gym.make_vec("HeteroPendulum-v0", num_envs=N, mass=<N values>, ...)``: N pendulums
    stepped as numpy arrays, each with its own agent (autoreset: next step). The state rows are
    the angle and the angular velocity; ``get_state`` / ``set_state`` speak observations, as the
    single env's do (a ``(cos, sin)`` off the unit circle is refused)."""

    family = FAMILY
    physics = staticmethod(physics)
    single_observation_space = PendulumEnv().observation_space
    single_action_space = PendulumEnv().action_space

    def _initial_state(self, n: int) -> np.ndarray:
        return self.np_random.uniform(low=[-np.pi, -1.0], high=[np.pi, 1.0], size=(n, 2)).T

    def _observe(self, state: np.ndarray) -> np.ndarray:
        return _observe(*state)

    def _from_observation(self, obs: np.ndarray) -> np.ndarray:
        return np.stack([_angle(obs), obs[:, 2]])

    def _actions(self, action: Any) -> tuple[np.ndarray, np.ndarray]:
        # the physics takes the torque in the action's dtype, the reward float64 (as the single env)
        u = _torque(action, (self.num_envs,))
        return u, u[:, None].astype(np.float64)
