"""Kinds of model by name, as SB3's ``policy_aliases``: the one table that knows every class.

``persim`` and ``pooled`` are :class:`~persim_agent.simulator.PersonalizedSimulator` (the tensor
model with one factor per agent, or one shared by all); ``cadm`` and ``cadm-pets`` the paper's CaDM
baselines (:class:`~persim_agent.cadm.CaDMSimulator`). The simulator module knows no subclass: it
builds the classes it is handed, which is why this table sits above both.
"""

from __future__ import annotations

from pathlib import Path

from persim_agent.cadm import CaDMSimulator
from persim_agent.simulator import PersonalizedSimulator

#: model kind -> the class that trains, saves and loads it
MODEL_KINDS: dict[str, type[PersonalizedSimulator]] = {
    "persim": PersonalizedSimulator,
    "pooled": PersonalizedSimulator,
    "cadm": CaDMSimulator,
    "cadm-pets": CaDMSimulator,
}


def check_kind(kind: str, argument: str = "kind") -> str:
    """``kind`` if it names a model kind, else a ValueError naming ``argument`` and the kinds."""
    if kind not in MODEL_KINDS:
        raise ValueError(f"{argument} must be one of {', '.join(MODEL_KINDS)}, got {kind!r}")
    return kind


def load_model(path: str | Path, device: str = "cpu", env_id: str | None = None,
               repair: bool = False) -> PersonalizedSimulator:
    """A simulator of any kind from its checkpoint (see :meth:`PersonalizedSimulator.load`)."""
    return PersonalizedSimulator.load(path, device, env_id, repair, kinds=MODEL_KINDS)
