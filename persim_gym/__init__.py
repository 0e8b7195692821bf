"""persim_gym: Gymnasium environments whose physics differ per agent, and their offline datasets.

``import persim_gym`` registers ``HeteroMountainCar-v0``, ``HeteroCartPole-v0`` and
``HeteroHalfCheetah-v0``; ``persim_gym.family(env_id)`` gives each one's parameters, reward and
termination functions and published agents.
"""

import gymnasium

try:  # the newest Gymnasium API persim uses (1.1): refuse older ones in one line
    from gymnasium.vector import AutoresetMode  # noqa: F401
except ImportError:
    raise ImportError(f"persim needs gymnasium >= 1.1, found {gymnasium.__version__}; "
                      f"pip install -U 'gymnasium[mujoco]>=1.1'") from None

from gymnasium.envs.registration import register, registry  # noqa: E402

from persim_gym.envs import mountain_car, cartpole, half_cheetah  # noqa: F401,E402  (registry order)
from persim_gym.family import Family, families, family  # noqa: E402
from persim_gym.params import OutOfTrainingRangeWarning, Param  # noqa: E402

__version__ = "0.1.0"
__all__ = ["Family", "OutOfTrainingRangeWarning", "Param", "families", "family", "__version__"]

_ENTRY_POINTS = {
    "HeteroMountainCar-v0": ("mountain_car:HeteroMountainCarEnv", "mountain_car:HeteroMountainCarVectorEnv"),
    "HeteroCartPole-v0": ("cartpole:HeteroCartPoleEnv", "cartpole:HeteroCartPoleVectorEnv"),
    "HeteroHalfCheetah-v0": ("half_cheetah:HeteroHalfCheetahEnv", "half_cheetah:make_vector_env"),
}

for _env_id, (_single, _vector) in _ENTRY_POINTS.items():
    if _env_id not in registry:
        register(
            id=_env_id,
            entry_point=f"persim_gym.envs.{_single}",
            vector_entry_point=f"persim_gym.envs.{_vector}",
            max_episode_steps=family(_env_id).max_episode_steps,
        )
