"""The experiment layer shared by ``persim reproduce``, the CLI's ``--json`` files and the
benchmarks: make sure a dataset exists, fit a simulator or load the one already trained, and turn
evaluation results into the records every result file holds.

A *cell* is one JSON file of results (one dataset, one planner, ...); a *unit record* is one test
agent's row in it. Keeping these in one place is what lets ``persim reproduce`` and the
``benchmarks/`` scripts read each other's files.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from persim_agent import api
from persim_agent.kinds import load_model
from persim_agent.simulator import CHECKPOINT_NAME, PersonalizedSimulator
from persim_gym import datasets, family
from persim_core.files import write_json_atomic

PROTOCOL_UNITS = 500   # the paper's datasets: 500 agents, seed 0, the five test agents first


def ensure_dataset(env_id: str, policy: str, units: int = PROTOCOL_UNITS, seed: int = 0,
                   dataset_id: str | None = None, progress: bool = True,
                   backend: str | None = None, address: str | None = None) -> str:
    """The dataset's id, after building it (``persim data build``'s defaults: the paper's
    500-agent protocol dataset) when it is not on disk yet."""
    dataset_id = dataset_id or datasets.default_dataset_id(env_id, policy)
    if not datasets.get_dataset_path(dataset_id).exists():
        datasets.build(env_id, policy, units, seed=seed, dataset_id=dataset_id, progress=progress,
                       backend=backend, address=address)
    return dataset_id


def model_dir(runs: str | Path, env_id: str, policy: str, kind: str = "persim") -> Path:
    """Where the experiments keep the ``kind`` simulator of ``env_id``'s ``policy`` dataset."""
    return Path(runs) / f"{family(env_id).short_name}-{policy}-{kind}"


def fit_or_load(path: str | Path, dataset_id: str, kind: str = "persim", reuse: bool = True,
                data: datasets.Transitions | None = None, **fit_options: Any) -> PersonalizedSimulator:
    """The simulator saved in ``path`` when ``reuse`` and one of this ``kind`` and dataset is
    there (one of another is refused, not used); otherwise fitted on the dataset (``data`` when
    already loaded; ``fit_options`` as :func:`persim_agent.api.fit`) and saved to ``path``."""
    path = Path(path)
    if reuse and (path / CHECKPOINT_NAME).exists():
        sim = load_model(path)
        if (sim.kind, sim.dataset_id) != (kind, dataset_id):
            raise ValueError(f"{path} holds a {sim.kind} model of {sim.dataset_id}, not the {kind} model "
                             f"of {dataset_id} asked for; give another path or reuse=False")
        return sim
    data = data if data is not None else datasets.load_transitions(dataset_id)
    sim = api.fit(data, kind, dataset_id=dataset_id, **fit_options)
    sim.save(path)
    return sim


def prediction_record(r: Any) -> dict[str, Any]:
    """One unit's prediction scores (a :class:`~persim_agent.evaluation.UnitPrediction`)."""
    return {"rmse": r.rmse, "r2_median": r.r2_median, "episodes_scored": r.episodes,
            "episodes_dropped": r.dropped}


def prediction_units(by_protocol: Mapping[str, Sequence[Any]]) -> list[dict[str, Any]]:
    """Unit records from ``{protocol: [UnitPrediction per unit]}``: unit, params and one
    :func:`prediction_record` per protocol."""
    rows = list(zip(*by_protocol.values()))
    return [{"unit": r[0].unit, "params": r[0].params,
             **{p: prediction_record(x) for p, x in zip(by_protocol, r)}} for r in rows]


def reward_record(r: Any, repetitions: int = 1) -> dict[str, Any]:
    """One unit's returns (a :class:`~persim_agent.decisions.UnitReward`): mean and std over
    its episodes, or with ``repetitions`` over the repetitions' means (each a block of
    consecutive, independently seeded episodes), as the appendix reports them."""
    out = {"unit": r.unit, "params": r.params, "mean_return": r.mean, "std_return": r.std,
           "episodes": len(r.returns), "seconds_per_action": r.seconds_per_action}
    if repetitions > 1:
        means = [float(np.mean(b)) for b in np.array_split(np.asarray(r.returns), repetitions)]
        out.update(mean_return=float(np.mean(means)), std_return=float(np.std(means)),
                   repetition_means=means)
    return out


def write_cell(directory: str | Path, name: str, cell: Mapping[str, Any]) -> Path:
    """Write one result cell as ``directory/name.json`` (atomically); returns its path."""
    path = Path(directory) / f"{name}.json"
    write_json_atomic(path, dict(cell))
    return path
