"""Why MPC in a learned simulator earns less than with the true env: one real episode per model,
planned with iCEM (its authors' HalfCheetah settings) in each simulator, recording per real step
the reward, the state named ``--watch`` and the model's one-step error on the step taken.

    python benchmarks/diagnose_planning.py runs/reproduce/halfcheetah-random-persim-rawangle \
        runs/reproduce/halfcheetah-random-persim --unit 0 --steps 300 \
        --out benchmarks/results/diagnosis/halfcheetah-planning

writes OUT.json and OUT.png (cumulative return and the watched state over time, one line per
model).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

import persim_gym
from persim_agent import PersonalizedSimulator
from persim_agent.planning import ICEM, MPCAgent
from persim_gym.files import write_json_atomic


def episode(sim: PersonalizedSimulator, unit: int, steps: int, watch: int, seed: int,
            propagation: str = "mean") -> dict:
    env = gym.make(sim.env_id, **sim.units[unit])
    agent = MPCAgent(sim, unit, ICEM(), bf16=True, propagation=propagation)
    agent.reset(seed=seed)
    obs, _ = env.reset(seed=seed)
    rewards, watched, errors = [], [], []
    t0 = time.perf_counter()
    for _ in range(steps):
        action = agent.act(obs)
        pred = sim.predict(np.array([unit]), obs[None], np.asarray(action)[None]).mean(0)[0]
        obs, r, term, trunc, _ = env.step(action)
        rewards.append(float(r))
        watched.append(float(obs[watch]))
        errors.append(float(np.sqrt(((pred - obs) ** 2).mean())))
        if term or trunc:
            break
    return {"rewards": rewards, "watched": watched, "one_step_rmse": errors,
            "seconds_per_action": (time.perf_counter() - t0) / len(rewards)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("models", nargs="+")
    parser.add_argument("--unit", type=int, default=0)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--watch", default="root angle", help="a state name of the family")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--propagation", nargs="+", choices=["mean", "members"], default=["mean"],
                        help="how members roll candidates forward (each listed one is run)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", required=True, help="writes OUT.json and OUT.png")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    out = {"unit": args.unit, "steps": args.steps, "watch": args.watch,
           "planner": "iCEM (authors' HalfCheetah settings), bf16", "models": {}}
    for path in args.models:
        sim = PersonalizedSimulator.load(path)
        names = persim_gym.family(sim.env_id).state_names
        if args.watch not in names:
            raise SystemExit(f"--watch must be one of {', '.join(names)}, got {args.watch!r}")
        for prop in args.propagation:
            res = episode(sim, args.unit, args.steps, names.index(args.watch), args.seed, prop)
            res["wrap_angles"], res["propagation"] = sim.preset.wrap_angles, prop
            label = path if len(args.propagation) == 1 else f"{path} [{prop}]"
            out["models"][label] = res
            r = np.cumsum(res["rewards"])
            print(f"{label}: return {r[-1]:.1f} over {len(r)} steps; {args.watch} ends at "
                  f"{res['watched'][-1]:.2f}; mean one-step RMSE {np.mean(res['one_step_rmse']):.3f}; "
                  f"{1000 * res['seconds_per_action']:.0f} ms/action")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(args.out + ".json", out)

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    for label, res in out["models"].items():
        ax1.plot(np.cumsum(res["rewards"]), label=Path(label).name)
        ax2.plot(res["watched"], label=Path(label).name)
    ax1.set(xlabel="real step", ylabel="cumulative return", title=f"unit {args.unit}: MPC (iCEM)")
    ax2.set(xlabel="real step", ylabel=args.watch)
    ax1.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.out + ".png", dpi=100)
    print(f"wrote {args.out}.json and {args.out}.png")


if __name__ == "__main__":
    main()
