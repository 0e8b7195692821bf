"""Issue 31's first measure, from committed cells: the 25-epoch cosine HalfCheetah simulators
(1/6 of the training arithmetic) against the 150-epoch ones, per dataset, on prediction RMSE (test
agents and units 5-9) and Table 11 return with iCEM at 1/11 of the paper's compute, beside the
paper's PerSim; a picture of both against training FLOPs.

    python benchmarks/hc_schedule_report.py      # results/hc-schedule/summary.{md,json,png}
    python benchmarks/hc_schedule_report.py --schedule m2-e62-cos   # summary-m2-e62-cos.*: 2 x 62

Reads ``hc-schedule/{prediction,reward}-<data>-<schedule>*.json`` and the 150-epoch
``hc150/prediction-<data>-150ep.json`` and ``hc150/reward-<data>-icem-10ep.json``. The 25-epoch
rewards are one episode per test agent (seed 0), so the 150-epoch column shows its first episode
(the same start state) beside its 10-episode mean. Wall time is not compared: the two schedules
ran on different CPUs and precisions; the arithmetic (gradient steps x batch x members x FLOPs
per sample x 3 for forward and backward) is exact.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from persim_agent.presets import preset
from persim_core import paper
from persim_core.files import write_json_atomic, write_text_atomic
from persim_core.tables import format_table

from _plot import figure, save
from _speed import flops_per_step

RESULTS = Path(__file__).parent / "results"
ENV = "HeteroHalfCheetah-v0"
DATASETS = ("random", "pure", "pure-eps20", "pure-eps40")


def _read(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.exists() else None


def _units(d: dict | None, key: str) -> dict[int, object]:
    return {} if d is None else {u["unit"]: u[key] for u in d["units"]}


def _mean(xs: list) -> float:
    """The mean, NaN where a cell is missing (the 150-epoch pure model has no prediction cell)."""
    return float("nan") if None in xs else float(np.mean(xs))


def training_flops(training: dict, network: dict | None = None) -> float:
    """FLOPs of a training run from its summary; ``network``: the cell's ``preset`` (widths, rank
    and ``loss_steps``, K model steps per sample; a cell without one trained the HalfCheetah
    preset's network on the one-step loss). A hold-out adds one forward step per held-out
    transition and epoch (its size from ``val_fraction``, the training set about a whole number
    of batches). Members: the preset's ``ensemble``, those trained."""
    keys = ("state_hidden", "action_hidden", "rank")
    p = preset(ENV, **{k: tuple(v) if isinstance(v, list) else v for k, v in (network or {}).items()
                       if k in keys})
    # members trained (a snapshot ensemble's extra members cost nothing)
    trained = (network or {}).get("ensemble", training["members"])
    per_sample = trained * flops_per_step(p, 18, 6)
    vf = training.get("val_fraction") or 0.0
    held_out = training["batches_per_epoch"] * training["batch_size"] * vf / (1 - vf)
    return (3.0 * training["gradient_steps"] * training["batch_size"] * per_sample
            * (network or {}).get("loss_steps", 1) + training["epochs_trained"] * held_out * per_sample)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--schedule", default="e25-cos", help="the short schedule's cell name: e25-cos (5 "
                    "members x 25 epochs), m2-e62-cos (2 x 62) or m2-e62-s2-cos (2 x 62, 2 snapshots)")
    sched = ap.parse_args().schedule
    short, long_ = RESULTS / "hc-schedule", RESULTS / "hc150"
    suffix = "" if sched == "e25-cos" else f"-{sched}"
    rows, cells = [], {}
    for data in DATASETS:
        r25 = _read(short / f"reward-{data}-{sched}-icem-1ep.json")
        if r25 is None:
            continue
        p25 = _read(short / f"prediction-{data}-{sched}.json")
        p150 = _read(long_ / f"prediction-{data}-150ep.json")
        r150 = _read(long_ / f"reward-{data}-icem-10ep.json")
        paper_ret = [x["mean"] for x in paper.lookup("reward", ENV, data)["PerSim"]]
        paper_rmse = [x["rmse"] for x in paper.lookup("prediction", ENV, data)["PerSim"]]
        rm25, rm150 = _units(p25, "rmse"), _units(p150, "rmse")
        ret25, ret150 = _units(r25, "returns"), _units(r150, "returns")
        at25 = sum(ret25[u][0] >= paper_ret[u] for u in range(5))
        at150_first = sum(ret150[u][0] >= paper_ret[u] for u in range(5)) if ret150 else None
        at150 = sum(np.mean(ret150[u]) >= paper_ret[u] for u in range(5)) if ret150 else None
        cells[data] = {
            "members": (r25.get("preset") or {}).get("ensemble", r25["training"]["members"]),
            "snapshots": (r25.get("preset") or {}).get("snapshots", 1),
            "epochs": r25["training"]["epochs_trained"],
            "flops_25": training_flops(r25["training"], r25.get("preset")),
            "flops_150": training_flops(r150["training"]) if r150 else None,
            "rmse_25": [rm25.get(u) for u in range(10)], "rmse_150": [rm150.get(u) for u in range(5)],
            "return_25": [ret25[u][0] for u in range(5)],
            "return_150_first": [ret150[u][0] for u in range(5)] if ret150 else None,
            "return_150_mean": [float(np.mean(ret150[u])) for u in range(5)] if ret150 else None,
            "paper_return": paper_ret, "paper_rmse": paper_rmse,
            "at_paper_25": at25, "at_paper_150_first": at150_first, "at_paper_150_mean": at150}
        for u in range(10):
            test = u < 5
            rows.append([data, u, "test" if test else "held out (5-9)",
                         f"{paper_rmse[u]:.3f}" if test else "-",
                         f"{rm150[u]:.3f}" if u in rm150 else "-",
                         f"{rm25[u]:.3f}" if u in rm25 else "-",
                         f"{paper_ret[u]:.0f}" if test else "-",
                         f"{ret150[u][0]:.0f} / {np.mean(ret150[u]):.0f}" if test and ret150 else "-",
                         f"{ret25[u][0]:.0f}" if u in ret25 else "-"])
    if not cells:
        raise SystemExit(f"no hc-schedule/reward-*-{sched}-icem-1ep.json cell to report")
    summary = [[d, f"{c['flops_25'] / 1e15:.2f}", f"{c['flops_150'] / 1e15:.2f}" if c["flops_150"] else "-",
                f"{c['at_paper_25']}/5",
                f"{c['at_paper_150_first']}/5 ({c['at_paper_150_mean']}/5 over 10)"
                if c["at_paper_150_first"] is not None else "-"]
               for d, c in cells.items()]
    total25 = sum(c["at_paper_25"] for c in cells.values())
    total150 = sum(c["at_paper_150_mean"] or 0 for c in cells.values())
    t = next(iter(cells.values()))
    short_name = f"{t['members']} x {t['epochs']} ep"
    if t["snapshots"] > 1:   # members trained x epochs, each kept at the end of every cycle
        short_name += f", {t['snapshots']} snapshots"
    text = (f"# {short_name} (cosine) against 5 x 150 epochs (HalfCheetah, issue 31)\n\n"
            f"`python benchmarks/hc_schedule_report.py --schedule {sched}`, from the cells in this folder "
            f"and `../hc150/` (the commands are in [README.md](README.md)). Return: iCEM at its authors' "
            f"settings (1/11 of the paper's planning compute), one episode per test agent for the short "
            f"schedule; for 150 epochs its first episode (same start) / its 10-episode mean.\n\n"
            + format_table(["data", f"training PFLOP, {short_name}", "150 ep", "short at paper (1 ep)",
                            "150 ep at paper (ep 1; mean of 10)"], summary)
            + f"\n\nOver the datasets with both: {short_name} at the paper's PerSim mean on {total25} of "
              f"{5 * len(cells)} cells, 150 epochs (10-episode mean) on {total150}.\n\n"
            + format_table(["data", "unit", "agent", "paper RMSE", "150 ep RMSE", "short RMSE",
                            "paper return", "150 ep return (ep 1 / mean)", "short return (1 ep)"], rows)
            + f"\n\n![summary](summary{suffix}.png)\n")
    write_json_atomic(short / f"summary{suffix}.json", cells)
    write_text_atomic(short / f"summary{suffix}.md", text)

    fig, (ax1, ax2) = figure(2, (10, 3.8))
    for data, c in cells.items():
        if c["flops_150"] is None:
            continue
        x = [c["flops_25"] / 1e15, c["flops_150"] / 1e15]
        ax1.plot(x, [_mean(c["rmse_25"][:5]), _mean(c["rmse_150"])], "o-", label=data)
        ax2.plot(x, [c["at_paper_25"], c["at_paper_150_first"]], "o-", label=data)
    ax1.set(xlabel="training PFLOP", ylabel="mean RMSE, test agents", title="prediction (paper protocol)")
    ax2.set(xlabel="training PFLOP", ylabel="test agents at the paper's mean (episode 1)",
            title="Table 11, iCEM 1/11 compute", ylim=(-0.2, 5.2))
    ax1.legend(fontsize=7)
    save(fig, short / f"summary{suffix}.png")
    print(text)


if __name__ == "__main__":
    main()
