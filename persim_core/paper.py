"""The paper's tables as data (``data/paper_tables.json``, transcribed from the appendix): the
test and policy-training agents of Table 4, and the "paper" columns of our reports."""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path
from typing import Any


#: the paper's name for the method behind each model kind (its rows in Tables 6-11)
METHODS = {"persim": "PerSim", "cadm": "Vanilla CaDM", "cadm-pets": "PE-TS CaDM"}


@cache
def tables() -> dict[str, Any]:
    return json.loads((Path(__file__).parent / "data" / "paper_tables.json").read_text())


def agents(env_id: str, kind: str) -> tuple[dict[str, float], ...]:
    """``kind``: ``"test_agents"`` or ``"policy_training_agents"`` (Table 4)."""
    return tuple({k: float(v) for k, v in a.items()} for a in tables()[kind][env_id])


def lookup(table: str, env_id: str, *keys: str) -> Any:
    """``tables()[table][env_id][keys...]``, or ``None`` where the paper has no such cell (an
    environment it never ran has no paper column anywhere)."""
    node: Any = tables().get(table, {}).get(env_id)
    for k in keys:
        if not isinstance(node, dict):
            return None
        node = node.get(k)
    return node


def test_agent_index(env_id: str, params: dict[str, float], defaults: dict[str, float]) -> int | None:
    """Which published test agent ``params`` is (its index in Tables 6-11), or ``None``: equal on
    the parameters the paper gives for it, and every other parameter at the family's default."""
    for i, agent in enumerate(lookup("test_agents", env_id) or ()):
        want = {**defaults, **agent}
        if all(k in params and abs(params[k] - v) < 1e-12 for k, v in agent.items()) and all(
                abs(v - want[k]) < 1e-12 for k, v in params.items() if k in want):
            return i
    return None
