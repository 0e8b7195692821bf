"""HeteroMountainCar: Gymnasium's mountain car with a different gravity per agent.

At the default gravity (0.0025) the dynamics equal Gymnasium's ``MountainCar-v0`` bit for bit;
episodes here are cut at 500 steps instead of 200.

## Parameters
| name      | default | training range   | valid range | meaning                          |
|-----------|---------|------------------|-------------|----------------------------------|
| `gravity` | 0.0025  | [0.0001, 0.0035] | [0, 0.1]    | pull of the hills on the car     |

## Action space
``Discrete(3)``: 0 accelerates left, 1 does nothing, 2 accelerates right (force 0.001).

## Observation space
``Box(2)``, float32: position in [-1.2, 0.6], velocity in [-0.07, 0.07].

## Dynamics
``v += (a - 1) * 0.001 - gravity * cos(3 x)``, v clipped to +-0.07; ``x += v``, x clipped to
[-1.2, 0.6]; at the left wall a negative velocity is set to 0.

## Reward and termination
-1 for every step, the last included. The episode terminates when ``x >= 0.5`` and ``v >= 0``,
and is truncated after 500 steps.

## Starting state
Position uniform in [-0.6, -0.4], velocity 0.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium.envs.classic_control.mountain_car import MountainCarEnv

from persim_gym.envs._classic import HeteroClassicMixin, HeteroClassicVectorEnv
from persim_gym.family import Family, PolicyTraining, array_namespace, register_family
from persim_core import paper
from persim_gym.params import Param

FORCE = 0.001
MIN_POSITION, MAX_POSITION, MAX_SPEED = -1.2, 0.6, 0.07
GOAL_POSITION, GOAL_VELOCITY = 0.5, 0.0


def reward(obs: Any, action: Any, next_obs: Any) -> Any:
    """-1 per step (batched; numpy or torch)."""
    return -array_namespace(next_obs).ones_like(next_obs[..., 0])


def terminated(obs: Any, action: Any, next_obs: Any) -> Any:
    """The car reached the flag, ``x >= 0.5`` moving right (batched; numpy or torch)."""
    return (next_obs[..., 0] >= GOAL_POSITION) & (next_obs[..., 1] >= GOAL_VELOCITY)


def wall(next_obs: Any) -> Any:
    """The left wall, a rule every agent obeys: a car at x = -1.2 moving left stops (batched;
    numpy or torch; positions are already inside the observation space)."""
    xp = array_namespace(next_obs)
    stop = (next_obs[..., 0] <= MIN_POSITION) & (next_obs[..., 1] < 0)
    return xp.stack([next_obs[..., 0], xp.where(stop, xp.zeros_like(next_obs[..., 1]), next_obs[..., 1])], -1)


def hit_wall(obs: Any, next_obs: Any) -> Any:
    """Transitions that :func:`wall` shaped: moving left, the car ended at the wall, stopped."""
    return (next_obs[..., 0] <= MIN_POSITION + 1e-6) & (next_obs[..., 1] == 0) & (obs[..., 1] < 0)


def highest_position(states: Any) -> Any:
    """The published planner's shaping: the highest position a planned path reaches (the true
    reward, -1 per step, ranks nothing until a path reaches the flag)."""
    x = states[..., 0]
    return x.amax(-1) if hasattr(x, "amax") else x.max(-1)


def energy(states: Any) -> Any:
    """A potential for shaping policies' training reward: the car's height on the hill (0 at the
    valley's bottom, 1 at the crests) plus its speed squared on the same scale (0 to 1). Reaching
    the flag needs the height that only rocking back and forth builds; the -1 per step gives a
    policy nothing to climb until then."""
    xp = array_namespace(states)
    height = (xp.sin(3 * states[..., 0]) + 1) / 2
    return height + (states[..., 1] / MAX_SPEED) ** 2


FAMILY = register_family(Family(
    env_id="HeteroMountainCar-v0",
    order=1,
    short_name="mountaincar",
    entry_point="mountain_car:HeteroMountainCarEnv",
    vector_entry_point="mountain_car:HeteroMountainCarVectorEnv",
    params=(Param("gravity", 0.0025, 0.0001, 0.0035, 0.0, 0.1, "pull of the hills on the car"),),
    reward=reward,
    terminated=terminated,
    test_agents=paper.agents("HeteroMountainCar-v0", "test_agents"),
    policy_training_agents=paper.agents("HeteroMountainCar-v0", "policy_training_agents"),
    max_episode_steps=500,
    state_names=("position", "velocity"),
    paper_test_epsilon=0.9,
    known_constraint=wall,
    constraint_hit=hit_wall,
    # DQN settings after rl-baselines3-zoo's tuned MountainCar-v0 entry
    policy_training=PolicyTraining(
        "dqn", 200_000, -200.0, -150.0, 10_000,
        dict(learning_rate=4e-3, batch_size=128, buffer_size=10_000, learning_starts=1_000,
             gamma=0.98, target_update_interval=600, train_freq=16, gradient_steps=8,
             exploration_fraction=0.2, exploration_final_eps=0.07,
             policy_kwargs=dict(net_arch=[256, 256]))),
    model=dict(rank=3, state_hidden=(256,), action_hidden=(), batch_size=512, steps=40_000),
    quick_budget=dict(policies=("random",), steps=4000, prediction_episodes=50, reward_episodes=1,
                      planner={"candidates": 300, "horizon": 50}, pooled_reward=False, epochs=1),
    planning_bonus=highest_position,
    potential=energy,
))


def physics(state: Any, action: Any, p: dict[str, Any]) -> tuple[Any, Any]:
    """One step of the car; ``state`` unpacks into (position, velocity), scalars or arrays."""
    position, velocity = state
    velocity = velocity + ((action - 1) * FORCE + np.cos(3 * position) * (-p["gravity"]))
    velocity = np.clip(velocity, -MAX_SPEED, MAX_SPEED)
    position = np.clip(position + velocity, MIN_POSITION, MAX_POSITION)
    velocity = np.where((position == MIN_POSITION) & (velocity < 0), 0.0, velocity)
    return position, velocity


class HeteroMountainCarEnv(HeteroClassicMixin, MountainCarEnv):
    """Mountain car of one agent: ``gym.make("HeteroMountainCar-v0", gravity=0.001)``.

    ``env.unwrapped.params`` holds the current parameters; ``reset(options={"params": {...}})``
    switches to another agent.
    """

    family = FAMILY
    physics = staticmethod(physics)

    def _apply_params(self, params: dict[str, float]) -> None:
        self.params = params
        self.gravity = params["gravity"]  # Gymnasium's attribute; the physics reads self.params


class HeteroMountainCarVectorEnv(HeteroClassicVectorEnv):
    """``gym.make_vec("HeteroMountainCar-v0", num_envs=N, gravity=<N values>)``: N cars stepped as
    numpy arrays, each with its own gravity."""

    family = FAMILY
    physics = staticmethod(physics)
    single_observation_space = MountainCarEnv().observation_space
    single_action_space = MountainCarEnv().action_space

    def _initial_state(self, n: int) -> np.ndarray:
        return np.stack([self.np_random.uniform(low=-0.6, high=-0.4, size=n), np.zeros(n)])
