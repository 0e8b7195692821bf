"""HeteroHalfCheetah: MuJoCo's half-cheetah with every body mass and every joint damping scaled.

Built on Gymnasium's ``HalfCheetah-v5`` (frame skip 5, timestep 0.01, so dt = 0.05). The masses
and dampings are always scaled from the model's original arrays, never compounded across resets.

## Parameters
| name            | default | training range | valid range | meaning                       |
|-----------------|---------|----------------|-------------|-------------------------------|
| `mass_scale`    | 1.0     | [0.2, 1.8]     | [0.001, 10] | factor on every body's mass   |
| `damping_scale` | 1.0     | [0.2, 1.8]     | [0, 10]     | factor on every joint damping |

## Action space
``Box(-1, 1, (6,))``: torques on the back and front thigh, shin and foot. As in HalfCheetah-v5,
MuJoCo clips actions outside into the bounds while the control cost charges them as given; an
action so large that its control cost overflows float64 (entries around 1e153 and beyond) is
refused with a ValueError, as are NaN and infinite ones, instead of giving a reward of -inf.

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

from persim_gym.family import Family, PolicyTraining, never, register_family
from persim_core import paper
from persim_gym.params import Param

CTRL_COST_WEIGHT = 0.1


def reward(obs: Any, action: Any, next_obs: Any) -> Any:
    """Forward velocity minus 0.1 times the squared action norm (batched; numpy or torch)."""
    return next_obs[..., 0] - CTRL_COST_WEIGHT * (action * action).sum(-1)


def control_cost_overflow(action: Any) -> str:
    """The refusal of an action whose control cost is not a float64 number (the real env's and
    ``PersonalizedSim-v0``'s message)."""
    return (f"action {action!r} is too large: its control cost {CTRL_COST_WEIGHT:g} * sum(a^2) "
            f"overflows float64 (the dynamics clip actions into [-1, 1]; give a finite action whose "
            f"entries are at most about 1e153 in size)")


FAMILY = register_family(Family(
    env_id="HeteroHalfCheetah-v0",
    order=3,
    short_name="halfcheetah",
    entry_point="_half_cheetah_mujoco:HeteroHalfCheetahEnv",  # MuJoCo imported only there
    vector_entry_point="half_cheetah:make_vector_env",
    params=(
        Param("mass_scale", 1.0, 0.2, 1.8, 1e-3, 10.0, "factor on every body's mass"),
        Param("damping_scale", 1.0, 0.2, 1.8, 0.0, 10.0, "factor on every joint's damping"),
    ),
    reward=reward,
    terminated=never,
    test_agents=paper.agents("HeteroHalfCheetah-v0", "test_agents"),
    policy_training_agents=paper.agents("HeteroHalfCheetah-v0", "policy_training_agents"),
    max_episode_steps=1000,
    state_names=("forward velocity", "root z", "root angle", "back thigh", "back shin", "back foot",
                 "front thigh", "front shin", "front foot", "root x vel", "root z vel", "root angle vel",
                 "back thigh vel", "back shin vel", "back foot vel", "front thigh vel", "front shin vel",
                 "front foot vel"),
    angles=(2,),
    policy_training=PolicyTraining(
        "td3", 120_000, 3000.0, 4000.0, 10_000,
        dict(learning_rate=1e-3, batch_size=256, buffer_size=200_000, learning_starts=10_000,
             gamma=0.98, train_freq=1, gradient_steps=1, policy_kwargs=dict(net_arch=[256, 256]))),
    model=dict(rank=15, state_hidden=(256, 256, 256, 256), action_hidden=(256, 256), batch_size=512,
               steps=40_000, bf16=True),
    quick_budget=dict(policies=("random",), steps=300, prediction_episodes=20, reward_episodes=1,
                      planner={"candidates": 50, "horizon": 10, "iterations": 2},
                      pooled_reward=False, epochs=1),
))


def make_vector_env(num_envs: int, max_episode_steps: int | None = None, asynchronous: bool = False,
                    **params: Any) -> gym.vector.VectorEnv:
    """``gym.make_vec("HeteroHalfCheetah-v0", num_envs=N, mass_scale=<N values>, ...)``: a Sync
    (or, with ``asynchronous=True``, Async) vector of half-cheetahs, each with its own agent."""
    columns = FAMILY.validate_batch(params, num_envs)
    agents = [{k: float(v[i]) for k, v in columns.items()} for i in range(num_envs)]
    steps = FAMILY.episode_limit(max_episode_steps)
    fns = [lambda p=p: gym.make("HeteroHalfCheetah-v0", max_episode_steps=steps, **p) for p in agents]
    return gym.vector.AsyncVectorEnv(fns) if asynchronous else gym.vector.SyncVectorEnv(fns)
