"""Reproduce the long-horizon prediction tables (appendix Tables 6-8): PerSim and the pooled
baseline on every dataset, five test agents, 200 episodes x 50 steps each.

    python benchmarks/reproduce_prediction.py                       # all twelve datasets
    python benchmarks/reproduce_prediction.py --envs HeteroCartPole-v0 --steps 10000
    python benchmarks/reproduce_prediction.py --envs HeteroHalfCheetah-v0 --epochs 4

Each (dataset, model) cell is saved to benchmarks/results/prediction/<env>-<policy>.json as it
finishes (so separate processes can share the work); benchmarks/results/prediction.md and
prediction.png are rebuilt from all cells present.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from persim_agent import experiment
from persim_agent.evaluation import PROTOCOLS, evaluate_prediction, plot_predictions, protocol
from persim_agent.kinds import load_model
import persim_gym
from persim_gym import datasets, family
from persim_core import paper
from persim_core.files import save_figure_atomic, write_text_atomic
from persim_gym.policies import POLICY_NAMES, SHORT_NAMES
from persim_core.tables import format_table

RESULTS = Path(__file__).parent / "results"
CELLS = RESULTS / "prediction"
ENVS = tuple(f.env_id for f in persim_gym.families())
#: model kinds and the names of their rows (the paper's names, where it has the method)
KINDS = {"persim": "PerSim", "pooled": "pooled", "cadm": "Vanilla CaDM", "cadm-pets": "PE-TS CaDM"}
#: the paper prints RMSE to 3 decimals: ours meets a cell when at most half a last digit above it
TOLERANCE = 5e-4


def at_or_below(ours: float, published: float) -> bool:
    """Whether our RMSE meets the paper's printed value (``TOLERANCE``)."""
    return ours <= published + TOLERANCE


def run_cell(env_id: str, policy: str, overrides: dict, episodes: int, seed: int,
             runs: Path, eval_only: bool = False, reuse: bool = False,
             kinds: tuple[str, ...] = ("persim", "pooled")) -> dict:
    """Fit (or load) and score each model kind on one dataset; the kinds' results replace theirs
    in the dataset's cell, other kinds' stay."""
    dataset_id = experiment.ensure_dataset(env_id, policy)
    data = datasets.load_transitions(dataset_id)
    file = CELLS / f"{SHORT_NAMES[env_id]}-{policy}.json"
    old = json.loads(file.read_text()) if file.exists() else {}
    cell = {"env_id": env_id, "policy": policy, "dataset_id": dataset_id, "seed": seed,
            "transitions": len(data), "episodes": episodes,   # overrides: per model, below
            "protocols": {p: asdict(protocol(p, env_id)) for p in PROTOCOLS},
            "models": {k: v for k, v in old.get("models", {}).items() if k not in kinds}}
    if old and set(cell["models"]) and (old.get("episodes"), old.get("seed")) != (episodes, seed):
        raise ValueError(f"{file} holds {old.get('episodes')} episodes, seed {old.get('seed')}: "
                         f"score {', '.join(kinds)} the same way (--prediction-episodes, --seed)")
    for kind in kinds:
        path = experiment.model_dir(runs, env_id, policy, kind)
        sim = load_model(path) if eval_only else experiment.fit_or_load(
            path, dataset_id, kind, reuse=reuse, data=data, seed=seed, **overrides)
        t0 = time.perf_counter()
        res = {p: evaluate_prediction(sim, episodes=episodes, seed=seed, protocol_=p)
               for p in PROTOCOLS}
        if kind == "persim":
            plot_predictions(res["paper"][:2], env_id,
                             RESULTS / f"prediction-{SHORT_NAMES[env_id]}-{policy}.png",
                             title=f"{env_id} / {policy} data: PerSim open-loop prediction "
                                   "(paper protocol)")
        cell["models"][kind] = {
            "training": sim.training_summary(), "eval_seconds": round(time.perf_counter() - t0, 1),
            "overrides": overrides, "units": experiment.prediction_units(res)}
        for p in PROTOCOLS:
            print(f"{env_id} {policy} {kind} ({p}): RMSE "
                  + ", ".join(f"{r.rmse:.4f}" for r in res[p]), flush=True)
    experiment.write_cell(CELLS, f"{SHORT_NAMES[env_id]}-{policy}", cell)
    return cell


def render() -> Path:
    """prediction.md (and prediction.png) from every cell file present."""
    lines = ["# Long-horizon prediction: PerSim vs pooled vs the paper (Tables 6-8)", "",
             "Open-loop prediction of the unseen test policy's episodes, ensemble mean vs truth; RMSE "
             "on raw states (mean over episodes) and median variance-weighted R². Units 0-4 are the "
             "five test agents. Two protocols (`persim_agent/evaluation.py`): **paper** is what the "
             "published code measured (its MountainCar and CartPole DQN test policies acted "
             "uniformly at random 90 % of the time; 51 scored states from step 10), compared with "
             "the paper's values; **clean** is the test policy as trained (50 states from step 10), "
             "the stricter measure. Generated by `python benchmarks/reproduce_prediction.py`; "
             "cells in `benchmarks/results/prediction/*.json`, budgets per cell below.", ""]
    wins, fig_rows = [], []
    for env_id in ENVS:
        if not list(CELLS.glob(f"{SHORT_NAMES[env_id]}-*.json")):
            continue   # a family never run here gets no section
        tested = family(env_id).test_agents
        head = ["data", "model"] + [", ".join(f"{k}={v:g}" for k, v in a.items()) for a in tested]
        tables = {p: [] for p in PROTOCOLS}
        budget = []
        for policy in POLICY_NAMES:
            f = CELLS / f"{SHORT_NAMES[env_id]}-{policy}.json"
            ref = paper.lookup("prediction", env_id, policy, "PerSim")
            cell = json.loads(f.read_text()) if f.exists() else None
            if cell is None or "protocols" not in cell:
                for p in PROTOCOLS:
                    tables[p].append([policy, "(not run under this protocol)"] + [""] * 5)
                continue
            for kind in (k for k in KINDS if k in cell["models"]):
                m = cell["models"][kind]
                for p in PROTOCOLS:
                    tables[p].append([policy, f"{KINDS[kind]} (ours)"]
                                     + [f"{u[p]['rmse']:.4f} / {u[p]['r2_median']:.3f}"
                                        for u in m["units"]])
                t = m["training"]
                fit = ("trained on every transition" if not t["val_fraction"] else
                       f"{t['val_fraction']:.0%} held out, val MSE {t['val_mse']:.3g}")
                shape = f"rank {t['rank']}" if t.get("rank") else f"{t['members']} member(s)"
                budget.append(f"{policy}/{kind}: {t['epochs_trained']} epochs = {t['gradient_steps']} "
                              f"steps of batch {t['batch_size']} (lr {t['lr']:g}, {shape}"
                              f"{', bf16' if t.get('bf16') else ''}), {cell['transitions']} transitions, "
                              f"{fit}, train {t['train_seconds']:.0f} s")
            for kind, name in KINDS.items():
                published = paper.lookup("prediction", env_id, policy, name)
                if published and (kind == "persim" or kind in cell["models"]):
                    tables["paper"].append([policy, f"{name} (paper)"]
                                           + [f"{c['rmse']:.3f} / {c['r2']:.3f}" for c in published])
            score = {p: [u[p]["rmse"] for u in cell["models"]["persim"]["units"]] for p in PROTOCOLS}
            pooled = [u["paper"]["rmse"] for u in cell["models"]["pooled"]["units"]]
            beats = [f"{sum(o < u['paper']['rmse'] for o, u in zip(score['paper'], other['units']))}/5"
                     if other else "-" for other in map(cell["models"].get, ("pooled", "cadm", "cadm-pets"))]
            wins.append((env_id, policy,
                         *(sum(at_or_below(o, c["rmse"]) for o, c in zip(score[p], ref)) for p in PROTOCOLS),
                         *beats))
            fig_rows.append((env_id, policy, score["paper"], pooled, [c["rmse"] for c in ref]))
        lines += [f"## {env_id}", "", "Paper protocol, RMSE / median R² per test agent:", "",
                  format_table(head, tables["paper"]), "",
                  "Clean protocol (test policy as trained), RMSE / median R²:", "",
                  format_table(head, tables["clean"]), "", "Budgets: " + "; ".join(budget) + ".", ""]
    if wins:
        def total(i: int) -> str:
            done = [w[i] for w in wins if w[i] != "-"]
            won = sum(int(str(x).split("/")[0]) for x in done)
            return f"{won}/{5 * len(done)}" if done else "-"
        lines += ["## Summary", "",
                  "A cell counts as meeting the paper when our RMSE is at or below the paper's "
                  "value, which is printed to 3 decimals (so within 0.0005 of it). \"PerSim beats X\" "
                  "counts test agents where our PerSim's RMSE is below our X's (paper protocol).", "",
                  format_table(["env", "data", "paper protocol: at or below the paper's RMSE",
                                "clean protocol: at or below the paper's RMSE",
                                "PerSim beats pooled", "PerSim beats Vanilla CaDM",
                                "PerSim beats PE-TS CaDM"],
                               [[e, p, f"{a}/5", f"{b}/5", *rest] for e, p, a, b, *rest in wins]
                               + [["all", ""] + [total(i) for i in range(2, 7)]]), ""]
    out = RESULTS / "prediction.md"
    write_text_atomic(out, "\n".join(lines))
    if fig_rows:
        _plot(fig_rows)
    return out


def _plot(rows) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ncols = len(POLICY_NAMES)
    nrows = -(-len(rows) // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(3.2 * ncols, 2.6 * nrows), squeeze=False)
    for ax in axes.flat[len(rows):]:
        ax.axis("off")
    for ax, (env_id, policy, ours, pooled, ref) in zip(axes.flat, rows):
        x = np.arange(5)
        ax.bar(x - 0.27, ours, 0.27, label="PerSim (ours)", color="tab:red")
        ax.bar(x, pooled, 0.27, label="pooled (ours)", color="tab:gray")
        ax.bar(x + 0.27, ref, 0.27, label="PerSim (paper)", color="tab:blue")
        ax.set_yscale("log")
        ax.set_title(f"{SHORT_NAMES[env_id]} / {policy}", fontsize=8)
        ax.set_xticks(x, [f"u{i}" for i in x], fontsize=7)
        ax.tick_params(labelsize=7)
    for row in axes:
        row[0].set_ylabel("RMSE (log)")
    axes[0][0].legend(fontsize=6)
    fig.tight_layout()
    save_figure_atomic(fig, RESULTS / "prediction.png", dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", nargs="*", default=list(ENVS))
    parser.add_argument("--policies", nargs="*", default=list(POLICY_NAMES))
    parser.add_argument("--steps", type=int, help="override the presets' gradient-step floor")
    parser.add_argument("--epochs", type=int, help="override the presets' 300 epochs (alone: exactly)")
    parser.add_argument("--val-fraction", type=float, default=0.0,
                        help="hold-out for best-epoch selection (default 0: the final models train on "
                        "every transition for the whole schedule, as the appendix's did; the split "
                        "selected hyper-parameters only)")
    parser.add_argument("--prediction-episodes", dest="episodes", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, help="torch threads (1 is fastest for small models)")
    parser.add_argument("--runs", default="runs/reproduce", help="where the simulators are saved")
    parser.add_argument("--kinds", nargs="+", choices=list(KINDS), default=["persim", "pooled"],
                        help="models to fit and score (their rows replace theirs in the cells)")
    parser.add_argument("--render-only", action="store_true")
    parser.add_argument("--eval-only", action="store_true",
                        help="re-evaluate the simulators already saved under --runs (no training)")
    parser.add_argument("--reuse", action="store_true",
                        help="load a simulator already saved under --runs, train the missing ones")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    overrides = {k: v for k, v in (("steps", args.steps), ("epochs", args.epochs),
                                   ("val_fraction", args.val_fraction)) if v is not None}
    if not args.render_only:
        for env_id in args.envs:
            for policy in args.policies:
                run_cell(env_id, policy, overrides, args.episodes, args.seed, Path(args.runs),
                         args.eval_only, args.reuse, tuple(args.kinds))
                render()
    print(f"wrote {render()}")


if __name__ == "__main__":
    main()
