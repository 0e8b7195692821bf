"""Where on the circle a simulator's one-step error lies: the normalised squared error of the
ensemble-mean prediction on a sample of the dataset's own transitions, binned by how far the
state's first free angle (HalfCheetah's root angle) is from upright. A seam in the networks'
input at +-pi (angles wrapped into [-pi, pi)) would show as an error peak in the last bin.

    python benchmarks/diagnose_angle_error.py runs/reproduce/halfcheetah-random-persim \
        runs/reproduce/halfcheetah-pure-persim --json benchmarks/results/diagnosis/angle-error.json
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

import persim_gym
from persim_agent import PersonalizedSimulator
from persim_gym import datasets
from persim_core.files import write_json_atomic
from persim_core.tables import format_table

EDGES = (0.0, 0.5, 1.5, 2.5, 2.9, np.pi)


def binned_error(sim: PersonalizedSimulator, sample: int, seed: int, chunk: int = 5000) -> list[dict]:
    """One row per bin of |angle from upright|: transitions, mean error (all dims, angle dim)."""
    angle = persim_gym.family(sim.env_id).angles[0]
    tr = datasets.load_transitions(sim.dataset_id)
    idx = np.random.default_rng(seed).choice(len(tr.obs), min(sample, len(tr.obs)), replace=False)
    o, a, n, u = tr.obs[idx], tr.action[idx], tr.next_obs[idx], tr.unit[idx]
    pred = np.concatenate([sim.predict(u[i:i + chunk], o[i:i + chunk], a[i:i + chunk]).mean(0)
                           for i in range(0, len(o), chunk)])
    err = ((pred - n) / sim.normaliser.delta_std) ** 2
    dist = np.abs((o[:, angle] + np.pi) % (2 * np.pi) - np.pi)
    rows = []
    for lo, hi in zip(EDGES, EDGES[1:]):
        m = (dist >= lo) & (dist <= hi if hi == EDGES[-1] else dist < hi)
        rows.append({"from": lo, "to": hi, "transitions": int(m.sum()),
                     "mse": float(err[m].mean()), "mse_angle_dim": float(err[m][:, angle].mean())})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("models", nargs="+")
    parser.add_argument("--sample", type=int, default=60_000, help="transitions drawn per dataset")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    torch.set_num_threads(1)
    out = {}
    for path in args.models:
        sim = PersonalizedSimulator.load(path)
        if not persim_gym.family(sim.env_id).angles:
            raise SystemExit(f"{path}: {sim.env_id} has no free angle to bin by")
        rows = binned_error(sim, args.sample, args.seed)
        out[path] = {"wrap_angles": sim.preset.wrap_angles, "bins": rows}
        print(f"{path} (wrap_angles={sim.preset.wrap_angles})")
        print(format_table(["|angle| from upright", "transitions", "mse", "mse, angle dim"],
                           [[f"[{r['from']:.1f}, {r['to']:.2f}]", r["transitions"], f"{r['mse']:.4f}",
                             f"{r['mse_angle_dim']:.4f}"] for r in rows]))
    if args.json:
        write_json_atomic(args.json, {"sample": args.sample, "seed": args.seed, "models": out})


if __name__ == "__main__":
    main()
