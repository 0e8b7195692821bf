"""persim_agent: personalized simulators learned from persim_gym's offline datasets.

``fit`` / ``train`` learn a :class:`PersonalizedSimulator` (``fit_all``: many, as tasks) (an
ensemble of :class:`TensorDynamicsModel` members) from a dataset; ``load_model`` reads a model of
any kind back (``MODEL_KINDS``: kind name -> class); :class:`PersonalizedSimEnv` is one agent's
learned simulator as a Gymnasium env (registered as ``PersonalizedSim-v0``).
"""

from persim_agent.api import choose_rank, fit, fit_all, train
from persim_agent.kinds import MODEL_KINDS, load_model
from persim_agent.model import TensorDynamicsModel
from persim_agent.presets import PRESETS, ModelPreset, preset
from persim_agent.simulator import CheckpointError, PersonalizedSimulator
from persim_agent.sim_env import PersonalizedSimEnv

from gymnasium.envs.registration import register as _register, registry as _registry

if "PersonalizedSim-v0" not in _registry:
    _register(id="PersonalizedSim-v0", entry_point="persim_agent.sim_env:PersonalizedSimEnv",
              vector_entry_point="persim_agent.sim_env:PersonalizedSimVectorEnv")

__all__ = ["CheckpointError", "MODEL_KINDS", "ModelPreset", "PRESETS", "PersonalizedSimEnv",
           "PersonalizedSimulator", "TensorDynamicsModel", "choose_rank", "fit", "fit_all", "load_model",
           "preset", "train"]
