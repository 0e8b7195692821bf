"""The model-size frontier of the HalfCheetah simulator (issue 31 item 2): prediction RMSE and
iCEM return against FLOPs per simulated step, for the paper's network (4x256 state factor, 2x256
action factor, rank 15) and narrower ones, all trained on the same schedule (25 epochs, cosine
learning rate, no hold-out) in one run.

Settings are judged on the training units 5-9 (return: iCEM at its authors' settings, one episode
each, planned in lockstep); the test agents 0-4 are reported beside for prediction only, never
used to choose. Each configuration is saved as it finishes (``--resume`` is the default: a
configuration whose cell exists is skipped), so a long run can be split.

    python benchmarks/model_frontier.py                        # every configuration
    python benchmarks/model_frontier.py --only "1/2 width" "1/4 width"
    python benchmarks/model_frontier.py --render-only

Writes benchmarks/results/model-frontier/{cells/<name>.json, README.md, frontier.png}; models go
to runs/frontier/<name>/ (``--reuse-paper DIR`` takes the paper-size model from an earlier run).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from persim_agent import api, hardware
from persim_agent.decisions import RewardSettings, evaluate_reward
from persim_agent.evaluation import evaluate_prediction
from persim_agent.kinds import load_model
from persim_agent.planning import ICEMSettings
from persim_core.files import write_json_atomic, write_text_atomic
from persim_core.tables import format_table

from _speed import flops_per_step

RESULTS = Path(__file__).parent / "results" / "model-frontier"
DATASET, ENV_ID = "persim/halfcheetah/random-v0", "HeteroHalfCheetah-v0"
SCHEDULE = {"epochs": 25, "lr_schedule": "cosine", "val_fraction": 0.0}
SELECTION, TEST = [5, 6, 7, 8, 9], [0, 1, 2, 3, 4]
#: name -> preset overrides (the schedule above for all)
CONFIGS = {
    "paper (4x256, rank 15)": {},
    "1/2 width": {"state_hidden": (128,) * 4, "action_hidden": (128,) * 2},
    "1/4 width": {"state_hidden": (64,) * 4, "action_hidden": (64,) * 2},
    "1/8 width": {"state_hidden": (32,) * 4, "action_hidden": (32,) * 2},
    "1/2 width, rank 5": {"state_hidden": (128,) * 4, "action_hidden": (128,) * 2, "rank": 5},
    "1/2 width, rank 30": {"state_hidden": (128,) * 4, "action_hidden": (128,) * 2, "rank": 30},
    # the paper network's training arithmetic at 25 epochs, spent on half the width (x0.308 FLOPs)
    "1/2 width, 81 epochs": {"state_hidden": (128,) * 4, "action_hidden": (128,) * 2, "epochs": 81},
}


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() else "-" for c in name).strip("-").replace("--", "-")


def run_config(name: str, runs: Path, episodes: int, reuse_paper: str | None) -> dict:
    out = Path(reuse_paper) if reuse_paper and not CONFIGS[name] else runs / _slug(name)
    t0 = time.perf_counter()
    if (out / "simulator.pt").exists():
        sim = load_model(out)
    else:
        sim = api.train(DATASET, out, **{**SCHEDULE, **CONFIGS[name]})
    trained_here = time.perf_counter() - t0 > 60
    p, h = sim.preset, sim.history
    fwd = flops_per_step(p, 18, 6)
    pred = {"selection": evaluate_prediction(sim, SELECTION, episodes=episodes, progress=False),
            "test": evaluate_prediction(sim, TEST, episodes=episodes, progress=False)}
    t1 = time.perf_counter()
    rew = evaluate_reward(sim, RewardSettings(plan=ICEMSettings(), episodes=1, lockstep=len(SELECTION)),
                          SELECTION, progress=True)
    return {"config": name, "overrides": {k: list(v) if isinstance(v, tuple) else v
                                          for k, v in CONFIGS[name].items()},
            "model": str(out), "schedule": {k: CONFIGS[name].get(k, v) for k, v in SCHEDULE.items()},
            "flops_per_step": fwd,
            "parameters": int(sum(x.numel() for x in sim.model.parameters())),
            "gradient_steps": h.steps,
            # forward + backward ~ 3 forwards, per sample of every batch, for every member
            "training_flops": 3 * fwd * p.batch_size * sim.members * h.steps,
            "train_seconds": h.seconds, "trained_in_this_run": trained_here,
            "prediction_episodes": episodes,
            "rmse": {k: [r.rmse for r in v] for k, v in pred.items()},
            "icem_returns_selection": [r.mean for r in rew],
            "icem_ms_per_decision": 1000 * float(np.mean([r.seconds_per_action for r in rew])),
            "reward_seconds": time.perf_counter() - t1, "machine": hardware.describe()}


def render(cells: list[dict]) -> Path:
    from _plot import figure, save
    from matplotlib.ticker import NullFormatter

    cells = sorted(cells, key=lambda c: c["flops_per_step"])
    paper = next((c for c in cells if not c["overrides"]), None)
    rows = []
    for c in cells:
        ret, rmse = np.mean(c["icem_returns_selection"]), np.median(c["rmse"]["selection"])
        rows.append([c["config"], f"{c['flops_per_step']:,}", f"{c['parameters']:,}",
                     f"{c['flops_per_step'] / paper['flops_per_step']:.3f}" if paper else "-",
                     f"{c['training_flops'] / paper['training_flops']:.2f}" if paper else "-",
                     f"{rmse:.3f}", f"{np.median(c['rmse']['test']):.3f}",
                     " ".join(f"{x:.0f}" for x in c["icem_returns_selection"]), f"{ret:.0f}",
                     c["machine"]["isa"]])
    # the cells' wall times ran on two CPU kinds under other load: the FLOP ratio (x paper) is the
    # speed figure; each cell's milliseconds stay in its JSON
    table = format_table(["network", "FLOPs/step/member", "parameters", "x paper", "training x paper",
                          "median RMSE 5-9",
                          "median RMSE 0-4", "iCEM return 5-9 (1 ep each)", "mean", "CPU"], rows)
    fig, (a, b) = figure(2, (10, 3.6))
    x = [c["flops_per_step"] for c in cells]
    # the widths at rank 15 and 25 epochs as lines; other ranks and schedules as points beside them
    for ranked, style in ((False, "-"), (True, "")):
        part = [c for c in cells if bool({"rank", "epochs"} & set(c["overrides"])) == ranked]
        px = [c["flops_per_step"] for c in part]
        a.plot(px, [np.median(c["rmse"]["selection"]) for c in part], "o" + style, color="C0",
               label="units 5-9" if style else None)
        a.plot(px, [np.median(c["rmse"]["test"]) for c in part], "s" + style.replace("-", "--"), color="C1",
               label="test agents 0-4" if style else None)
        b.plot(px, [np.mean(c["icem_returns_selection"]) for c in part], "o" + style, color="C2")
    for c, xx in zip(cells, x):
        a.annotate(c["config"], (xx, np.median(c["rmse"]["test"])), fontsize=7)
    for ax, ylabel in ((a, "median prediction RMSE"), (b, "iCEM return, units 5-9")):
        ax.set_xscale("log")
        ax.xaxis.set_minor_formatter(NullFormatter())   # the minor labels overlap
        ax.set_xlabel("FLOPs per simulated step per member")
        ax.set_ylabel(ylabel)
    for c, xx in zip(cells, x):
        b.annotate(c["config"], (xx, np.mean(c["icem_returns_selection"])), fontsize=7)
    a.legend()
    save(fig, RESULTS / "frontier.png")
    machines = sorted({f"{c['machine']['cpu']}, {c['machine']['cores']} cores, {c['machine']['isa']}"
                       for c in cells})
    text = "\n".join([
        "# HalfCheetah simulator: model-size frontier (issue 31 item 2)", "",
        "    python benchmarks/model_frontier.py", "",
        f"Every network trained on `{DATASET}` with the same schedule ({SCHEDULE['epochs']} epochs "
        f"unless its name gives others, cosine learning rate, no hold-out, batch 512, 5 members); "
        f"prediction RMSE under the paper "
        f"protocol ({cells[0]['prediction_episodes'] if cells else '-'} episodes per unit; the median "
        f"over units, as one diverging unit swamps a mean); return: "
        f"iCEM at its authors' settings, one 1000-step episode per training unit 5-9, the five "
        f"planned in lockstep. Units 5-9 choose; the test agents' RMSE is shown beside, never "
        f"used. Machines (the CPU column): {'; '.join(machines)}, one torch thread, each shared with "
        f"other jobs, so no wall time is compared: the cost is the FLOP ratio to the paper's "
        f"network (x paper).", "", table, "",
        "![frontier](frontier.png)", ""])
    return write_text_atomic(RESULTS / "README.md", text)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--only", nargs="*", choices=list(CONFIGS), default=list(CONFIGS))
    parser.add_argument("--runs", default="runs/frontier")
    parser.add_argument("--reuse-paper", help="directory of a paper-size model trained on this schedule")
    parser.add_argument("--prediction-episodes", type=int, default=100)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--render-only", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cells_dir = RESULTS / "cells"
    if not args.render_only:
        for name in args.only:
            file = cells_dir / f"{_slug(name)}.json"
            if file.exists():
                continue
            cell = run_config(name, Path(args.runs), args.prediction_episodes, args.reuse_paper)
            write_json_atomic(file, cell)
            print(f"{name}: RMSE 5-9 {np.median(cell['rmse']['selection']):.3f}, iCEM 5-9 "
                  f"{np.mean(cell['icem_returns_selection']):.0f}", flush=True)
    cells = [json.loads(f.read_text()) for f in sorted(cells_dir.glob("*.json"))]
    print(render(cells).read_text())


if __name__ == "__main__":
    main()
