"""Why MPC in a learned simulator earns less than with the true env: one real episode per model,
planned with iCEM (its authors' HalfCheetah settings) in each simulator, recording per real step
the reward, the state named ``--watch`` and the model's one-step error on the step taken.

    python benchmarks/diagnose_planning.py runs/reproduce/halfcheetah-random-persim-rawangle \
        runs/reproduce/halfcheetah-random-persim --unit 0 --steps 300 \
        --out benchmarks/results/diagnosis/halfcheetah-planning

writes OUT.json and OUT.png (cumulative return and the watched state over time, one line per
model). ``--true-env`` adds the same planner with the agent's real physics as the first row;
``--start-angle A`` (HalfCheetah) starts every episode posed at root angle A (pi: on its back),
let fall and settle for 30 zero-action steps, to see whether a planner gets out of that pose.
``--propagation``, ``--penalty`` (the planner's uncertainty penalty) and ``--units`` take several
values: each combination is one episode (the figure shows the first unit).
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
from persim_agent.planning import ICEM, MPCAgent, TrueEnvEvaluator
from persim_core.files import save_figure_atomic, write_json_atomic


SETTLE_STEPS = 30


def posed_start(env: gym.Env, angle: float) -> np.ndarray:
    """HalfCheetah at rest with its root angle set to ``angle`` (lifted 0.3 so that it does not
    start inside the floor), after :data:`SETTLE_STEPS` zero-action steps: the observation."""
    u = env.unwrapped
    qpos = u.data.qpos.copy()
    qpos[1], qpos[2] = qpos[1] + 0.3, angle
    u.set_state(qpos, np.zeros_like(u.data.qvel))
    for _ in range(SETTLE_STEPS):
        obs, *_ = env.step(np.zeros(env.action_space.shape))
    return obs


def episode(sim: PersonalizedSimulator, unit: int, steps: int, watch: int, seed: int,
            propagation: str = "mean", true_env: bool = False, start_angle: float | None = None,
            penalty: float = 0.0) -> dict:
    """One real episode of ``steps`` planned in ``sim`` (or, ``true_env``, with the real physics)."""
    env = gym.make(sim.env_id, **sim.units[unit])
    plan = ICEM()
    if true_env:
        agent = MPCAgent(TrueEnvEvaluator(sim.env_id, sim.units[unit], plan.max_sequences), planner=plan)
    else:
        agent = MPCAgent(sim, unit, plan, bf16=True, propagation=propagation,
                         uncertainty_penalty=penalty)
    agent.reset(seed=seed)
    obs, _ = env.reset(seed=seed)
    if start_angle is not None:
        obs = posed_start(env, start_angle)
    rewards, watched, errors = [], [], []
    t0 = time.perf_counter()
    for _ in range(steps):
        action = agent.act(obs, env.unwrapped.get_state() if true_env else None)
        pred = sim.predict(np.array([unit]), obs[None], np.asarray(action)[None]).mean(0)[0]
        obs, r, term, trunc, _ = env.step(action)
        rewards.append(float(r))
        watched.append(float(obs[watch]))
        errors.append(float(np.sqrt(((pred - obs) ** 2).mean())))
        if term or trunc:
            break
    return {"rewards": rewards, "watched": watched, "one_step_rmse": errors,
            "start_angle": start_angle, "uncertainty_penalty": penalty,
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
    parser.add_argument("--penalty", type=float, nargs="+", default=[0.0], help="uncertainty "
                        "penalties λ of the planner's score (each listed one is run)")
    parser.add_argument("--units", type=int, nargs="+", help="several units (overrides --unit); "
                        "the figure shows the first")
    parser.add_argument("--true-env", action="store_true", help="also plan with the real physics "
                        "(first row; the one-step error is still the first model's)")
    parser.add_argument("--start-angle", type=float, help="HalfCheetah: start posed at this root "
                        "angle (rad), settled")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", required=True, help="writes OUT.json and OUT.png")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    units = args.units or [args.unit]
    out = {"units": units, "steps": args.steps, "watch": args.watch,
           "planner": "iCEM (authors' HalfCheetah settings), bf16", "models": {}}
    runs = [(path, prop, lam) for path in args.models for prop in args.propagation
            for lam in args.penalty]
    if args.true_env:
        runs.insert(0, (args.models[0], "true env", 0.0))
    several = len(runs) - args.true_env > 1
    sims = {path: PersonalizedSimulator.load(path) for path in args.models}
    for sim in sims.values():
        names = persim_gym.family(sim.env_id).state_names
        if args.watch not in names:
            raise SystemExit(f"--watch must be one of {', '.join(names)}, got {args.watch!r}")
        if args.start_angle is not None and sim.env_id != "HeteroHalfCheetah-v0":
            raise SystemExit(f"--start-angle poses HalfCheetah only, not {sim.env_id}")
    for path, prop, lam in runs:
        sim = sims[path]
        names = persim_gym.family(sim.env_id).state_names
        true_env = prop == "true env"
        label = "true env" if true_env else (f"{path} [{prop}, λ={lam:g}]" if several else path)
        for unit in units:
            res = episode(sim, unit, args.steps, names.index(args.watch), args.seed,
                          "mean" if true_env else prop, true_env, args.start_angle, lam)
            res["wrap_angles"], res["propagation"] = sim.preset.wrap_angles, prop
            out["models"][label if len(units) == 1 else f"{label} unit {unit}"] = res
            r = np.cumsum(res["rewards"])
            print(f"{label} unit {unit}: return {r[-1]:.1f} over {len(r)} steps; {args.watch} ends "
                  f"at {res['watched'][-1]:.2f}; mean one-step RMSE {np.mean(res['one_step_rmse']):.3f}; "
                  f"{1000 * res['seconds_per_action']:.0f} ms/action", flush=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(args.out + ".json", out)

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    for label, res in out["models"].items():
        if len(units) > 1 and not label.endswith(f" unit {units[0]}"):
            continue
        ax1.plot(np.cumsum(res["rewards"]), label=Path(label).name)
        ax2.plot(res["watched"], label=Path(label).name)
    ax1.set(xlabel="real step", ylabel="cumulative return", title=f"unit {units[0]}: MPC (iCEM)")
    ax2.set(xlabel="real step", ylabel=args.watch)
    ax1.legend(fontsize=8)
    fig.tight_layout()
    save_figure_atomic(fig, args.out + ".png", dpi=100)
    print(f"wrote {args.out}.json and {args.out}.png")


if __name__ == "__main__":
    main()
