"""Issue 31, the choice among short HalfCheetah schedules, from committed cells: every candidate
has at most 1/6 of the 150-epoch simulators' training arithmetic (members x epochs x FLOPs per
sample x loss steps, against their 5 x 150 of the paper's network) and is scored by iCEM return on training
units 10-14 only (one episode each, the five planned in lockstep); the test agents never choose.

    python benchmarks/hc_schedule_select.py --data pure   # results/hc-schedule/select-pure.{md,json}

Reads ``hc-schedule/select-<data>-<candidate>.json`` (``persim eval reward`` cells, the commands
in hc-schedule/README.md). Arithmetic: gradient steps x batch x members x FLOPs per sample x 3
(forward and backward), against the 150-epoch schedule's on the same data and network.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from persim_core.files import write_json_atomic, write_text_atomic
from persim_core.tables import format_table

from hc_schedule_report import training_flops

RESULTS = Path(__file__).parent / "results" / "hc-schedule"
#: the 150-epoch schedule: 5 members x 150 epochs of the paper's network, the same batches
FULL_MEMBERS, FULL_EPOCHS = 5, 150


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="pure", help="the HalfCheetah dataset: random, pure, pure-eps20, "
                    "pure-eps40")
    args = ap.parse_args()
    cells = sorted(RESULTS.glob(f"select-{args.data}-*.json"))
    if not cells:
        raise SystemExit(f"no {RESULTS}/select-{args.data}-*.json cell to report")
    rows, out, reference = [], {}, {}
    for path in cells:
        name = path.stem.removeprefix(f"select-{args.data}-")
        out[name] = _cell(json.loads(path.read_text()))
        rows.append(_row(name, out[name]))
    for path in sorted(RESULTS.glob(f"reference-{args.data}-*.json")):  # scored, never chosen
        name = path.stem.removeprefix(f"reference-{args.data}-")
        reference[name] = _cell(json.loads(path.read_text()))
        rows.append(_row(f"{name} (reference)", reference[name]))
    # trainings of one schedule (another seed or precision) are one candidate: their cells' mean
    schedules: dict[tuple, list[str]] = {}
    for name, c in out.items():
        key = (c["state_hidden"], c["members"], c["snapshots"], c["epochs"], c["kept"], c["loss_steps"],
               c["lr"], c["lr_schedule"], c["batch_size"])
        schedules.setdefault(key, []).append(name)
    score = {min(names, key=len): float(np.mean([out[n]["mean_return"] for n in names]))
             for names in schedules.values()}
    best = max(score, key=score.get)
    runs = next(names for names in schedules.values() if best in names)
    text = (f"# Short HalfCheetah schedules on `{args.data}`: the choice on units 10-14\n\n"
            f"`python benchmarks/hc_schedule_select.py --data {args.data}`, from the "
            f"`select-{args.data}-*.json` cells here. iCEM at its authors' settings, one 1000-step "
            f"episode per unit (seed 0). The share column is a candidate's training arithmetic against the "
            f"150-epoch schedule's (1/6 is 0.167; a hold-out's forward steps counted). A reference row "
            f"(`reference-{args.data}-*.json`) is scored the same way and never chosen.\n\n"
            + format_table(["candidate", "state factor", "members (x snapshots)", "epochs", "epoch kept",
                            "loss steps", "batch", "lr, schedule", "share of 150 ep", "training PFLOP",
                            "iCEM return, units 10-14", "mean"], rows)
            + f"\n\nChosen (highest mean on units 10-14, a schedule's trainings averaged): **{best}**"
            + (f" ({len(runs)} trainings: {', '.join(sorted(runs))}; mean {score[best]:.0f})" if len(runs) > 1
               else "") + ".\n")
    write_json_atomic(RESULTS / f"select-{args.data}.json",
                      {"chosen": best, "chosen_trainings": sorted(runs), "candidates": out,
                       "references": reference})
    write_text_atomic(RESULTS / f"select-{args.data}.md", text)
    print(text)


def _cell(d: dict) -> dict:
    """One ``persim eval reward --json`` cell: its schedule, its share of the 150-epoch schedule's
    arithmetic, and its returns."""
    t = d["training"]
    returns = [u["returns"][0] for u in d["units"]]
    net = d.get("preset") or {}
    # the 150-epoch schedule trained on every transition (a candidate's hold-out included)
    whole = round(t["batches_per_epoch"] / (1 - (t.get("val_fraction") or 0.0)))
    full = {**t, "members": FULL_MEMBERS, "gradient_steps": FULL_EPOCHS * whole, "val_fraction": 0.0}
    width = "x".join(str(w) for w in net.get("state_hidden", (256,) * 4))
    return {"state_hidden": width, "members": t["members"], "snapshots": net.get("snapshots", 1),
            "epochs": t["epochs_trained"],
            "loss_steps": net.get("loss_steps", 1), "lr_schedule": t["lr_schedule"],
            "batch_size": t["batch_size"], "lr": t["lr"],
            "kept": ("last" if not t.get("val_fraction") else
                     f"{t['best_epoch'] + 1}, by {net.get('val_steps', 1)}-step val"),
            "arithmetic_share": training_flops(t, net) / training_flops(full),
            "training_pflop": training_flops(t, net) / 1e15,
            "units": [u["unit"] for u in d["units"]], "returns": returns,
            "mean_return": float(np.mean(returns)),
            "ms_per_decision": 1e3 * float(np.mean([u["seconds_per_action"] for u in d["units"]])),
            "model": d["model"]}


def _row(name: str, c: dict) -> list:
    members = f"{c['members'] // c['snapshots']} x {c['snapshots']}" if c["snapshots"] > 1 else c["members"]
    return [name, c["state_hidden"], members, c["epochs"], c["kept"], c["loss_steps"], c["batch_size"],
            f"{c['lr']:g} {c['lr_schedule']}",
            f"{c['arithmetic_share']:.3f}", f"{c['training_pflop']:.2f}",
            " ".join(f"{r:.0f}" for r in c["returns"]), f"{c['mean_return']:.0f}"]


if __name__ == "__main__":
    main()
