"""persim_gym: Gymnasium environments whose physics differ per agent, and their offline datasets.

``import persim_gym`` registers ``HeteroMountainCar-v0``, ``HeteroCartPole-v0`` and
``HeteroHalfCheetah-v0``; ``persim_gym.family(env_id)`` gives each one's parameters, reward and
termination functions and published agents.
"""

from gymnasium.envs.registration import register, registry

from persim_gym.envs import mountain_car, cartpole, half_cheetah  # noqa: F401  (registry order)
from persim_gym.family import Family, families, family
from persim_gym.params import OutOfTrainingRangeWarning, Param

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
