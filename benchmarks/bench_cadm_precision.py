"""CaDM training under bfloat16 autocast vs float32: time and prediction error, side by side.

    python benchmarks/bench_cadm_precision.py --threads 1 --dataset persim/cartpole/random-v0

Each precision trains Vanilla CaDM for ``--steps`` gradient steps on the same data and seed and is
scored under the paper protocol; one JSON per dataset in benchmarks/results/cadm_precision/.
Runs on the CPU and needs native bf16 there (``persim_agent.hardware.fast_bf16``: AMX): elsewhere
the preset trains in float32 and there is nothing to compare.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from persim_agent import api, experiment
from persim_agent.hardware import why_not_bf16
from persim_agent.evaluation import evaluate_prediction
from persim_gym import datasets

CELLS = Path(__file__).parent / "results" / "cadm_precision"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", required=True)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--prediction-episodes", type=int, default=50)
    parser.add_argument("--threads", type=int)
    args = parser.parse_args()
    if why := why_not_bf16("cpu"):
        raise SystemExit(f"{why}: the bf16 preset would train in float32, nothing to compare")
    if args.threads:
        torch.set_num_threads(args.threads)
    data = datasets.load_transitions(args.dataset)
    cell = {"dataset": args.dataset, "steps": args.steps, "threads": torch.get_num_threads(),
            "prediction_episodes": args.prediction_episodes, "runs": {}}
    for name, bf16 in (("fp32", False), ("bf16", True)):
        sim = api.fit(data, "cadm", steps=args.steps, progress=False, bf16=bf16)
        res = evaluate_prediction(sim, episodes=args.prediction_episodes, progress=False)
        cell["runs"][name] = {"train_seconds": sim.training_summary()["train_seconds"],
                              "units": [{"unit": r.unit, **experiment.prediction_record(r)} for r in res]}
        print(args.dataset, name, cell["runs"][name]["train_seconds"], "s, RMSE",
              [round(r.rmse, 4) for r in res], flush=True)
    print(f"wrote {experiment.write_cell(CELLS, args.dataset.replace('/', '-'), cell)}")


if __name__ == "__main__":
    main()
