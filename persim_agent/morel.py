"""MOReL (Kidambi et al. 2020, "MOReL: Model-Based Offline Reinforcement Learning"), one of the
paper's offline-RL baselines: a policy optimised inside a pessimistic MDP built from a learned
ensemble, which halts an episode once the members disagree more than ``kappa`` times the largest
disagreement they show on the data (mjrl's MOReL, ``pessimism_coef`` 3 in its D4RL settings).

The paper runs it two ways: **MOReL-P** on an ensemble fitted to the pooled data of all agents
(our ``pooled`` simulator: the tensor model without agent factors) and **MOReL-A** on an ensemble
fitted to the test agent's own trajectory only (:func:`own_data`). The pessimistic MDP is
``PersonalizedSim-v0`` with ``max_disagreement`` (and ``halt_penalty``, subtracted on the halting
step; mjrl's default ``truncate_reward`` is 0), and the policy is trained by SB3 as
``persim policy train`` does. Disagreement is the env's own measure, the largest distance of a
member's prediction from the ensemble mean (mjrl's is the largest pairwise distance; as a
threshold relative to its maximum on the data the two differ by at most a factor of 2).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from persim_agent.policy_training import sealed, train_in_simulator
from persim_agent.simulator import PersonalizedSimulator, members_disagreement
from persim_gym.datasets import Transitions
from persim_core.files import write_json_atomic

KAPPA = 3.0   # mjrl's pessimism_coef in its D4RL configurations


def own_data(data: Transitions, unit: int) -> Transitions:
    """The transitions of ``unit`` alone (its one trajectory), unit ids and table kept."""
    if not 0 <= unit < len(data.units):
        raise ValueError(f"unit must be in 0..{len(data.units) - 1}, got {unit!r}")
    rows = np.flatnonzero(np.asarray(data.unit) == unit)
    if not len(rows):
        raise ValueError(f"unit {unit} has no transitions in this dataset")
    pick = lambda a: np.asarray(a)[rows]  # noqa: E731
    return Transitions(data.env_id, pick(data.obs), pick(data.action), pick(data.next_obs),
                       pick(data.reward), pick(data.terminated), pick(data.truncated),
                       pick(data.unit), data.units, np.zeros(1, dtype=np.int64))


def data_disagreement(sim: PersonalizedSimulator, data: Transitions, chunk: int = 50_000) -> float:
    """The largest ensemble disagreement (max over members of the distance from the ensemble
    mean, raw state units) over ``data``'s transitions, each member stepping from the real
    state: the scale MOReL's halting threshold is relative to."""
    if sim.members < 2:
        raise ValueError("MOReL needs an ensemble of at least 2 members to measure disagreement")
    top = 0.0
    actions = np.asarray(data.action)
    if sim.num_actions is not None:
        actions = actions.astype(np.int64)
    for i in range(0, len(data), chunk):
        sl = slice(i, i + chunk)
        preds = sim.predict(np.asarray(data.unit)[sl], data.obs[sl], actions[sl]).astype(np.float64)
        top = max(top, float(members_disagreement(preds).max()))
    return top


def train_morel(model: str | Path, unit: int, algo: str, steps: int, out: str | Path,
                kappa: float = KAPPA, halt_penalty: float = 0.0, data: Transitions | None = None,
                seed: int = 0, eval_episodes: int = 20, progress: bool = False,
                scale: float | None = None, **env_kwargs: Any) -> dict[str, Any]:
    """Train an SB3 policy (``algo``) for ``unit`` inside the pessimistic MDP of ``model``: the
    episode halts once disagreement exceeds ``kappa`` x :func:`data_disagreement` on ``data``
    (default: the model's whole dataset, as for MOReL-P; MOReL-A passes the unit's own
    trajectory, the model's training data); ``scale``, when given, is that disagreement already
    measured (several units of one model share it). Returns the policy's card (as
    :func:`~persim_agent.policy_training.train_in_simulator`) with the threshold added."""
    if isinstance(kappa, bool) or not isinstance(kappa, (int, float)) or not kappa > 0:
        raise ValueError(f"kappa must be a positive number, got {kappa!r}")
    if scale is None:
        sim = PersonalizedSimulator.load(model)
        if data is None:
            data = sim.training_transitions()
        scale = data_disagreement(sim, data)
    threshold = kappa * scale if scale > 0 else 1e-9
    card = train_in_simulator(model, unit, algo, steps, out, seed=seed,
                              eval_episodes=eval_episodes, progress=progress,
                              max_disagreement=threshold, halt_penalty=halt_penalty, **env_kwargs)
    card["morel"] = {"kappa": kappa, "data_disagreement": scale, "threshold": threshold,
                     "halt_penalty": halt_penalty,
                     "data_transitions": None if data is None else len(data)}
    card = sealed(card)   # the threshold is a field of the card like the others
    write_json_atomic(Path(out).with_suffix(".json"), card)
    return card
