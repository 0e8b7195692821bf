"""Why a simulator predicts a test agent badly: does the unseen test policy visit states that
agent's own trajectory never showed? Prints, per unit, the one-step error on test-policy states
against the one-step error on its own training trajectory, and both state ranges.

    python benchmarks/diagnose_prediction.py runs/reproduce/cartpole-pure-persim --units 1 4
    python benchmarks/diagnose_prediction.py runs/reproduce/mountaincar-pure-eps20-persim \
        --json benchmarks/results/diagnosis/mountaincar-pure-eps20.json

States come from the test policy under ``--protocol`` (default paper: the published code's
random test actions); ``--json`` writes the table's numbers.
"""

from __future__ import annotations

import argparse
from dataclasses import asdict

import numpy as np

from persim_agent import PersonalizedSimulator
from persim_agent.evaluation import collect_test_trajectories, protocol
from persim_core.files import write_json_atomic
from persim_gym.datasets import load_transitions
from persim_core.tables import format_table


def one_step_rmse(sim: PersonalizedSimulator, unit: int, obs, act, nxt) -> float:
    pred = sim.predict(np.full(len(obs), unit), obs, act).mean(0)
    return float(np.sqrt(((pred - nxt) ** 2).mean()))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model")
    parser.add_argument("--units", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    parser.add_argument("--prediction-episodes", dest="episodes", type=int, default=200)
    parser.add_argument("--protocol", choices=["paper", "clean"], default="paper")
    parser.add_argument("--json", help="write the numbers to this file")
    args = parser.parse_args()
    sim = PersonalizedSimulator.load(args.model)
    data = load_transitions(sim.dataset_id)
    discrete = sim.num_actions is not None
    rows, cells = [], []
    for u in args.units:
        proto = protocol(args.protocol, sim.env_id)
        start, act, true = collect_test_trajectories(sim.env_id, sim.units[u], args.episodes, proto.warmup,
                                                     proto.horizon, 100_000 * u, None, proto.test_epsilon)
        obs = np.concatenate([start[:, None], true[:, :-1]], 1).reshape(-1, true.shape[-1])
        a = act.reshape(len(obs), *act.shape[2:])
        nxt = true.reshape(-1, true.shape[-1])
        ok = ~np.isnan(obs).any(1) & ~np.isnan(nxt).any(1)
        a = a[ok].astype(np.int64) if discrete else a[ok]
        own = data.unit == u
        own_a = data.action[own].astype(np.int64) if discrete else data.action[own]
        fmt = lambda x: "[" + ", ".join(f"{lo:.3g}..{hi:.3g}"  # noqa: E731
                                        for lo, hi in zip(x.min(0), x.max(0))) + "]"
        test_err = one_step_rmse(sim, u, obs[ok], a, nxt[ok])
        own_err = one_step_rmse(sim, u, data.obs[own], own_a, data.next_obs[own])
        rows.append([u, ", ".join(f"{k}={v:g}" for k, v in sim.units[u].items()), f"{test_err:.2e}",
                     f"{own_err:.2e}", f"{test_err / own_err:.1f}", int(own.sum()), fmt(nxt[ok]),
                     fmt(data.obs[own])])
        cells.append({"unit": u, "params": sim.units[u], "one_step_rmse_test_states": test_err,
                      "one_step_rmse_own_data": own_err, "own_steps": int(own.sum()),
                      "test_state_min": nxt[ok].min(0).tolist(), "test_state_max": nxt[ok].max(0).tolist(),
                      "own_state_min": data.obs[own].min(0).tolist(),
                      "own_state_max": data.obs[own].max(0).tolist()})
    print(f"{sim.env_id}, {sim.kind} model {args.model} ({sim.dataset_id})")
    print(format_table(["unit", "params", "1-step RMSE, test-policy states", "1-step RMSE, own data",
                        "ratio", "own steps", "test-policy state ranges", "own-data state ranges"], rows))
    if args.json:
        write_json_atomic(args.json, {"model": args.model, "dataset_id": sim.dataset_id,
                                      "protocol": asdict(proto), "episodes": args.episodes,
                                      "units": cells})


if __name__ == "__main__":
    main()
