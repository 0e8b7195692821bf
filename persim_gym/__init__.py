"""persim_gym: Gymnasium environments whose physics differ per agent, and their offline datasets.

``import persim_gym`` imports every module of ``persim_gym.envs`` (each declares one
:class:`Family`: parameters, reward and termination, agents, policy training, model preset,
budgets) and registers each family with Gymnasium (``HeteroMountainCar-v0``,
``HeteroCartPole-v0``, ``HeteroHalfCheetah-v0``, ...); ``persim_gym.families()`` lists them,
``persim_gym.family(env_id)`` gives one. A new environment is one new module there.
"""

import gymnasium

try:  # the newest Gymnasium API persim uses (1.1): refuse older ones in one line
    from gymnasium.vector import AutoresetMode  # noqa: F401
except ImportError:
    raise ImportError(f"persim needs gymnasium >= 1.1, found {gymnasium.__version__}; "
                      f"pip install -U 'gymnasium[mujoco]>=1.1'") from None

from gymnasium.envs.registration import register, registry  # noqa: E402

import importlib  # noqa: E402
import pkgutil  # noqa: E402

import persim_gym.envs  # noqa: E402
from persim_gym.family import Family, PolicyTraining, checked_env_id, families, family  # noqa: E402
from persim_gym.params import OutOfTrainingRangeWarning, Param  # noqa: E402

__version__ = "0.1.0"
__all__ = ["Family", "OutOfTrainingRangeWarning", "Param", "PolicyTraining", "checked_env_id", "families",
           "family", "__version__"]

for _mod in sorted(pkgutil.iter_modules(persim_gym.envs.__path__), key=lambda m: m.name):
    if not _mod.name.startswith("_"):
        importlib.import_module(f"persim_gym.envs.{_mod.name}")

for _fam in families():
    if _fam.env_id not in registry:
        register(
            id=_fam.env_id,
            entry_point=f"persim_gym.envs.{_fam.entry_point}",
            vector_entry_point=(f"persim_gym.envs.{_fam.vector_entry_point}"
                                if _fam.vector_entry_point else None),
            max_episode_steps=_fam.max_episode_steps,
        )
