"""Data scarcity (appendix F.6, Tables 14-16): PerSim trained on N in {25, 50, 100, 250} units
(units 0-4 are always the five test agents), then the test agents' 50-step prediction error and
their MPC return on the real env, beside the paper's PerSim row and our own N = 500 run.

    python benchmarks/reproduce_scarcity.py --env HeteroMountainCar-v0 --policy random
    python benchmarks/reproduce_scarcity.py --env HeteroCartPole-v0 --policy pure
    python benchmarks/reproduce_scarcity.py --env HeteroMountainCar-v0 --policy random \\
        --units 25 --match-steps
    python benchmarks/reproduce_scarcity.py --env HeteroHalfCheetah-v0 --policy random \\
        --epochs 20 --reward-episodes 1 --num-candidates 50 --iterations 3 --planning-horizon 10 --bf16
    python benchmarks/reproduce_scarcity.py --env HeteroCartPole-v0 --policy random --draws 5 \\
        --backend ray --address HEAD:6379      # the paper's 5 covariate draws, on a cluster

Simulators go to runs/scarcity/ (reused when present), each finished N (and draw d > 0) to
benchmarks/results/scarcity/<env>-<policy>-n<N>[-d<d>].json; benchmarks/results/scarcity-<env>-<policy>.md
is rebuilt from the cells present. The N = 500 row reads the cells of reproduce_prediction.py and
reproduce_reward.py when they exist.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from persim_agent import api, experiment
from persim_agent.decisions import RewardSettings, evaluate_reward
from persim_agent.planning import planner_settings
from persim_agent.evaluation import evaluate_prediction
from persim_agent.simulator import PersonalizedSimulator
from persim_gym import datasets
from persim_core import paper
from persim_core.files import write_text_atomic
from persim_gym.policies import SHORT_NAMES
from persim_core.tables import format_table

RESULTS = Path(__file__).parent / "results"
CELLS = RESULTS / "scarcity"


def dataset_id(env_id: str, policy: str, n: int, draw: int) -> str:
    """Draw 0 keeps the first round's names; draw d > 0 re-draws units 5..N-1 with seed d."""
    return f"persim/{SHORT_NAMES[env_id]}/{policy}-n{n}{f'-d{draw}' if draw else ''}-v0"


def cell_name(env_id: str, policy: str, n: int, draw: int, matched: bool) -> str:
    return (f"{SHORT_NAMES[env_id]}-{policy}-n{n}{f'-d{draw}' if draw else ''}"
            f"{'-matched' if matched else ''}")


def run_sweep(env_id: str, policy: str, runs: Path, args: argparse.Namespace) -> None:
    """Every (N, draw): datasets built, the missing simulators fitted as one batch of tasks on
    ``--backend`` (each fit seeded: the same weights wherever it runs), then each evaluated and
    its cell written."""
    grid = [(n, d) for n in args.units for d in range(args.draws)]
    paths, jobs = {}, []
    for n, d in grid:
        ds = dataset_id(env_id, policy, n, d)
        experiment.ensure_dataset(env_id, policy, n, seed=d, dataset_id=ds, backend=args.backend,
                                  address=args.address)
        paths[n, d] = runs / f"{cell_name(env_id, policy, n, d, args.match_steps)}-persim"
        if not (paths[n, d] / "simulator.pt").exists():
            # --match-steps: the N = 500 schedule in gradient steps (lr halved at the midpoint)
            epochs = round(300 * 500 / n) if args.match_steps else args.epochs
            jobs.append(((n, d), {"data": datasets.load_transitions(ds), "kind": "persim",
                                  "dataset_id": ds, "epochs": epochs}))
    if jobs:
        for (key, _), sim in zip(jobs, api.fit_all([j for _, j in jobs], backend=args.backend,
                                                   address=args.address, desc="scarcity fits")):
            sim.save(paths[key])
    for n, d in grid:
        cell = evaluate_cell(env_id, policy, n, d, PersonalizedSimulator.load(paths[n, d]), args)
        experiment.write_cell(CELLS, cell_name(env_id, policy, n, d, args.match_steps), cell)
        print(n, d, [round(a["mean_return"], 1) for a in cell["test_agents"]],
              [round(a["rmse"], 4) for a in cell["test_agents"]], flush=True)
        render(env_id, policy)


def evaluate_cell(env_id: str, policy: str, n: int, draw: int, sim: PersonalizedSimulator,
                  args: argparse.Namespace) -> dict:
    pred = evaluate_prediction(sim, episodes=args.prediction_episodes, progress=False,
                               protocol_=args.protocol, backend=args.backend, address=args.address)
    discrete = sim.num_actions is not None
    budget = {"candidates": args.num_sequences if discrete else args.num_candidates,
              "horizon": args.planning_horizon, "iterations": None if discrete else args.iterations}
    budget = {k: v for k, v in budget.items() if v is not None}
    settings = RewardSettings(plan=planner_settings(discrete, **budget), episodes=args.episodes,
                              bf16=args.bf16)
    rew = evaluate_reward(sim, settings, progress=False, backend=args.backend, address=args.address)
    return {"env_id": env_id, "dataset": policy, "units": n, "draw": draw,
            "transitions": len(datasets.load_transitions(sim.dataset_id)),
            "epochs": sim.history.epochs, "training": sim.training_summary(),
            "protocol": args.protocol, "matched_steps": bool(args.match_steps), "budget": budget,
            "reward_episodes": args.episodes, "seed": draw,
            "test_agents": [{**experiment.reward_record(r), **experiment.prediction_record(p),
                             "returns": r.returns} for p, r in zip(pred, rew)]}


def full_data_cell(env_id: str, policy: str) -> dict | None:
    """Our N = 500 numbers from the main reproduction, if its cells exist."""
    short = SHORT_NAMES[env_id]
    pred_file = RESULTS / "prediction" / f"{short}-{policy}.json"
    rew_file = RESULTS / "reward" / f"{short}-{policy}.json"
    if not (pred_file.exists() and rew_file.exists()):
        return None
    # cells of reproduce_prediction.py hold both protocols; scarcity cells name theirs (older: clean)
    proto = next((c.get("protocol", "clean") for c in map(json.loads, map(Path.read_text, CELLS.glob(
        f"{short}-{policy}-n*.json")))), "paper")
    pred = [u.get(proto, u) for u in json.loads(pred_file.read_text())["models"]["persim"]["units"]]
    rew = json.loads(rew_file.read_text())["units"]
    return {"units": 500, "test_agents": [{"rmse": p["rmse"], "r2_median": p["r2_median"],
                                          "mean_return": r["mean_return"], "std_return": r["std_return"]}
                                          for p, r in zip(pred, rew)]}


def render(env_id: str, policy: str) -> Path:
    short = SHORT_NAMES[env_id]
    found = [json.loads(f.read_text()) for f in CELLS.glob(f"{short}-{policy}-n*.json")]
    matched = sorted((c for c in found if c.get("matched_steps")), key=lambda c: -c["units"])
    cells = sorted(over_draws([c for c in found if not c.get("matched_steps")]), key=lambda c: -c["units"])
    full = full_data_cell(env_id, policy)
    cells = ([full] if full else []) + cells
    matched_rows = [[c["units"], c["epochs"]]
                    + [f"{a['rmse']:.4f} / {a['mean_return']:.1f}" for a in c["test_agents"]]
                    for c in matched]
    published = paper.tables()["scarcity_reward"].get(env_id, {}).get(policy, {})
    head = ["N", "source"] + [", ".join(f"{k}={v:g}" for k, v in a.items())
                              for a in paper.agents(env_id, "test_agents")]
    reward_rows, pred_rows = [], []
    for c in cells:
        n = c["units"]
        draws = c.get("draws", 1)
        source = "ours" + (f" ({draws} draws)" if draws > 1 else "")
        reward_rows.append([n, source] + [f"{a['mean_return']:.1f} ± {a['std_return']:.1f}"
                                          for a in c["test_agents"]])
        if str(n) in published:
            reward_rows.append([n, "paper"] + [f"{a['mean']:.1f} ± {a['std']:.1f}"
                                               for a in published[str(n)]])
        pred_rows.append([n] + [f"{a['rmse']:.4f} / {a['r2_median']:.3f}" for a in c["test_agents"]])
    table = {"HeteroMountainCar-v0": "Table 14", "HeteroCartPole-v0": "Table 15",
             "HeteroHalfCheetah-v0": "Table 16"}.get(env_id, "appendix F.6")
    lines = [f"# Data scarcity: {env_id}, {policy} data ({table} analogue)",
             "", "PerSim trained on N units (units 0-4 are the test agents); PerSim + MPC return on the "
             "real env (mean ± std over our episodes; the paper: 20 episodes x 5 covariate re-draws). "
             f"Generated by `python benchmarks/reproduce_scarcity.py --env {env_id} --policy {policy}`.", ""]
    if cells and "budget" in cells[-1]:
        c = cells[-1]
        lines += [f"Our budget: {c['epochs'] or 'preset'} epochs, planner {c['budget'] or 'paper'}, "
                  f"{c['reward_episodes']} episode(s) per agent; with several covariate draws "
                  "(`--draws`) a cell is the mean over draws ± their std.", ""]
    lines += ["## Reward", "", format_table(head, reward_rows), "",
              "## 50-step prediction, RMSE / median R² (ours; the paper reports none for F.6)", "",
              format_table(["N"] + head[2:], pred_rows), ""]
    if matched_rows:
        lines += ["## Data or optimisation? The same N with as many gradient steps as N = 500 "
                  "gets in 300 epochs",
                  "", "RMSE / return. `--match-steps` trains for 300 x 500 / N epochs and halves the "
                  "learning rate every 150 x 500 / N: the N = 500 schedule in gradient steps.", "",
                  format_table(["N", "epochs"] + head[2:], matched_rows), ""]
    lines += [f"![reward and prediction against N](scarcity-{short}-{policy}.png)", ""]
    plot(env_id, policy, cells, published)
    out = RESULTS / f"scarcity-{short}-{policy}.md"
    write_text_atomic(out, "\n".join(lines))
    return out


def over_draws(cells: list[dict]) -> list[dict]:
    """One cell per N: several draws' cells become the mean over draws of each test agent's
    mean return and RMSE, with the std of the draws' mean returns."""
    by_n: dict[int, list[dict]] = {}
    for c in cells:
        by_n.setdefault(c["units"], []).append(c)
    out = []
    for n, cs in by_n.items():
        if len(cs) == 1:
            out.append(cs[0])
            continue
        agents = [{"rmse": float(np.mean([c["test_agents"][i]["rmse"] for c in cs])),
                   "r2_median": float(np.mean([c["test_agents"][i]["r2_median"] for c in cs])),
                   "mean_return": float(np.mean([c["test_agents"][i]["mean_return"] for c in cs])),
                   "std_return": float(np.std([c["test_agents"][i]["mean_return"] for c in cs]))}
                  for i in range(len(cs[0]["test_agents"]))]
        out.append({**cs[0], "test_agents": agents, "draws": len(cs)})
    return out


def plot(env_id: str, policy: str, cells: list[dict], published: dict) -> Path:
    from _plot import figure, save

    agents = paper.agents(env_id, "test_agents")
    ns = [c["units"] for c in cells]
    fig, (ax_r, ax_p) = figure(2, (10, 3.6))
    for i, a in enumerate(agents):
        label = ", ".join(f"{k}={v:g}" for k, v in a.items())
        line, = ax_r.plot(ns, [c["test_agents"][i]["mean_return"] for c in cells], "o-", label=label)
        pn = sorted(int(n) for n in published)
        ax_r.plot(pn, [published[str(n)][i]["mean"] for n in pn], "x--", color=line.get_color(), alpha=0.6)
        ax_p.plot(ns, [c["test_agents"][i]["rmse"] for c in cells], "o-", color=line.get_color())
    for ax in (ax_r, ax_p):
        ax.set_xscale("log")
        ax.set_xticks(sorted(ns), [str(n) for n in sorted(ns)])
        ax.minorticks_off()
        ax.set_xlabel("training units N")
    ax_r.set_ylabel("return (ours solid, paper dashed)")
    ax_p.set_ylabel("50-step RMSE")
    ax_p.set_yscale("log")
    ax_r.legend(fontsize=7)
    fig.suptitle(f"{env_id}, {policy} data: PerSim with fewer agents", fontsize=9)
    return save(fig, RESULTS / f"scarcity-{SHORT_NAMES[env_id]}-{policy}.png")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", required=True)
    parser.add_argument("--policy", default="random")
    parser.add_argument("--units", nargs="*", type=int, default=[25, 50, 100, 250])
    parser.add_argument("--epochs", type=int, help="fixed training epochs (default: the preset's "
                        "gradient-step schedule)")
    parser.add_argument("--protocol", choices=["paper", "clean"], default="paper",
                        help="prediction protocol (persim_agent.evaluation)")
    parser.add_argument("--reward-episodes", dest="episodes", type=int, default=2,
                        help="real episodes per test agent for the reward")
    parser.add_argument("--prediction-episodes", type=int, default=200)
    parser.add_argument("--num-sequences", type=int)
    parser.add_argument("--num-candidates", type=int)
    parser.add_argument("--iterations", type=int)
    parser.add_argument("--planning-horizon", type=int)
    parser.add_argument("--bf16", action="store_true")
    parser.add_argument("--runs", type=Path, default=Path("runs/scarcity"))
    parser.add_argument("--threads", type=int)
    parser.add_argument("--match-steps", action="store_true", help="train each N for 300 x 500 / N "
                        "epochs (learning rate halved every 150 x 500 / N): N = 500's schedule in steps")
    parser.add_argument("--draws", type=int, default=1, help="covariate draws per N (units 5..N-1 "
                        "re-drawn with seed 0..draws-1; the paper: 5)")
    parser.add_argument("--backend", choices=["serial", "ray"], help="where builds, fits and "
                        "evaluations run (default $PERSIM_BACKEND or serial)")
    parser.add_argument("--address", help="Ray cluster address (default: a local one)")
    parser.add_argument("--render-only", action="store_true")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    env_id = next(e for e in SHORT_NAMES if e == args.env or SHORT_NAMES[e] == args.env)
    if not args.render_only:
        run_sweep(env_id, args.policy, args.runs, args)
    print(f"wrote {render(env_id, args.policy)}")


if __name__ == "__main__":
    main()
