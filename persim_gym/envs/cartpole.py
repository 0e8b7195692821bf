"""HeteroCartPole: the classic cart-pole with a different push force and pole length per agent.

Physics, spaces, start state and termination are those of Gymnasium's ``CartPole-v1``
(Euler integration, tau = 0.02 s); at the default parameters the two agree bit for bit.

## Parameters
| name       | default | training range | valid range  | meaning                    |
|------------|---------|----------------|--------------|----------------------------|
| `force`    | 10.0    | [2, 18]        | [0, 1000]    | magnitude of the push (N)  |
| `length`   | 0.5     | [0.15, 0.85]   | [0.001, 100] | HALF the pole's length (m) |
| `masspole` | 0.1     | fixed          | [0.001, 100] | pole mass (kg)             |
| `masscart` | 1.0     | fixed          | [0.001, 100] | cart mass (kg)             |

## Action space
``Discrete(2)``: 0 pushes the cart left, 1 pushes it right.

## Observation space
``Box(4)``, float32: cart position, cart velocity, pole angle (rad), pole angular velocity.

## Reward and termination
+1 for every step, the terminating one included. The episode terminates when ``|theta| > 12 deg``
or ``|x| > 2.4``, and is truncated after 200 steps.

## Starting state
All four quantities uniform in [-0.05, 0.05].
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from gymnasium.envs.classic_control.cartpole import CartPoleEnv

from persim_gym.envs._classic import HeteroClassicMixin, HeteroClassicVectorEnv
from persim_gym.family import Family, PolicyTraining, array_namespace, register_family
from persim_core import paper
from persim_gym.params import Param

GRAVITY = 9.8
TAU = 0.02
X_THRESHOLD = 2.4
THETA_THRESHOLD = 12 * 2 * math.pi / 360


def reward(obs: Any, action: Any, next_obs: Any) -> Any:
    """+1 per step (batched; numpy or torch)."""
    return array_namespace(next_obs).ones_like(next_obs[..., 0])


def terminated(obs: Any, action: Any, next_obs: Any) -> Any:
    """The pole fell past 12 degrees, the cart left [-2.4, 2.4], or the state overflowed (extreme
    masses and lengths inside the valid ranges can do that in one step) (batched; numpy or torch)."""
    upright = (abs(next_obs[..., 0]) <= X_THRESHOLD) & (abs(next_obs[..., 2]) <= THETA_THRESHOLD)
    return ~(upright & array_namespace(next_obs).isfinite(next_obs).all(-1))


FAMILY = register_family(Family(
    env_id="HeteroCartPole-v0",
    order=2,
    short_name="cartpole",
    entry_point="cartpole:HeteroCartPoleEnv",
    vector_entry_point="cartpole:HeteroCartPoleVectorEnv",
    params=(
        Param("force", 10.0, 2.0, 18.0, 0.0, 1000.0, "magnitude of the push on the cart (N)"),
        Param("length", 0.5, 0.15, 0.85, 1e-3, 100.0, "half the pole's length (m)"),
        Param("masspole", 0.1, 0.1, 0.1, 1e-3, 100.0, "mass of the pole (kg)"),
        Param("masscart", 1.0, 1.0, 1.0, 1e-3, 100.0, "mass of the cart (kg)"),
    ),
    reward=reward,
    terminated=terminated,
    test_agents=paper.agents("HeteroCartPole-v0", "test_agents"),
    policy_training_agents=paper.agents("HeteroCartPole-v0", "policy_training_agents"),
    max_episode_steps=200,
    state_names=("cart position", "cart velocity", "pole angle", "pole angular velocity"),
    paper_test_epsilon=0.9,
    # DQN settings after rl-baselines3-zoo's tuned CartPole-v1 entry
    policy_training=PolicyTraining(
        "dqn", 100_000, 120.0, 150.0, 2_500,
        dict(learning_rate=2.3e-3, batch_size=64, buffer_size=100_000, learning_starts=1_000,
             gamma=0.99, target_update_interval=10, train_freq=256, gradient_steps=128,
             exploration_fraction=0.16, exploration_final_eps=0.04,
             policy_kwargs=dict(net_arch=[256, 256]))),
    # batch 256 at lr 2e-3 instead of the paper's 64 at 1e-3: fewer, cheaper steps to a better
    # fit (benchmarks/results/schedule.md)
    model=dict(rank=5, state_hidden=(256,), action_hidden=(), batch_size=256, steps=30_000, lr=2e-3),
    quick_budget=dict(policies=("random",), steps=12000, prediction_episodes=50, reward_episodes=1,
                      planner={"candidates": 200, "horizon": 25}, pooled_reward=False, epochs=1),
))


def physics(state: Any, action: Any, p: dict[str, Any]) -> tuple[Any, Any, Any, Any]:
    """One Euler step of the cart-pole; ``state`` unpacks into (x, x_dot, theta, theta_dot),
    each a scalar or an array, and ``p`` holds the parameters (scalars or matching arrays)."""
    x, x_dot, theta, theta_dot = state
    total_mass = p["masspole"] + p["masscart"]
    polemass_length = p["masspole"] * p["length"]
    force = np.sign(action - 0.5) * p["force"]
    costheta = np.cos(theta)
    sintheta = np.sin(theta)
    temp = (force + polemass_length * np.square(theta_dot) * sintheta) / total_mass
    thetaacc = (GRAVITY * sintheta - costheta * temp) / (
        p["length"] * (4.0 / 3.0 - p["masspole"] * np.square(costheta) / total_mass)
    )
    xacc = temp - polemass_length * thetaacc * costheta / total_mass
    return (x + TAU * x_dot, x_dot + TAU * xacc, theta + TAU * theta_dot, theta_dot + TAU * thetaacc)


class HeteroCartPoleEnv(HeteroClassicMixin, CartPoleEnv):
    """Cart-pole of one agent: ``gym.make("HeteroCartPole-v0", force=10.0, length=0.5)``.

    ``env.unwrapped.params`` holds the current parameters; ``reset(options={"params": {...}})``
    switches to another agent (names left out keep the values the env was made with).
    """

    family = FAMILY
    physics = staticmethod(physics)

    def _apply_params(self, params: dict[str, float]) -> None:
        self.params = params
        # Gymnasium's attributes, read by its renderer; the physics reads self.params
        self.force_mag, self.length = params["force"], params["length"]
        self.masspole, self.masscart = params["masspole"], params["masscart"]
        self.total_mass = self.masspole + self.masscart
        self.polemass_length = self.masspole * self.length


class HeteroCartPoleVectorEnv(HeteroClassicVectorEnv):
    """``gym.make_vec("HeteroCartPole-v0", num_envs=N, force=<N values>, length=<N values>)``:
    N cart-poles stepped as numpy arrays, each with its own parameters."""

    family = FAMILY
    physics = staticmethod(physics)
    single_observation_space = CartPoleEnv().observation_space
    single_action_space = CartPoleEnv().action_space

    def _initial_state(self, n: int) -> np.ndarray:
        return self.np_random.uniform(low=-0.05, high=0.05, size=(4, n))
