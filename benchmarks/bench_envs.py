"""Environment speed: the vectorised HeteroCartPole (500 envs, per-env parameters) against
Gymnasium's CartPoleVectorEnv in the same run, and single-env steps/s of all three families.

    python benchmarks/bench_envs.py [--json benchmarks/results/envs.json]
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

import persim_gym
from persim_core.files import write_json_atomic
from persim_core.tables import format_table

ENV_IDS = tuple(f.env_id for f in persim_gym.families())


def vector_steps_per_s(env: gym.vector.VectorEnv, steps: int, rounds: int) -> float:
    """Best of ``rounds`` timings of ``steps`` batched steps, in env-steps per second."""
    rng = np.random.default_rng(0)
    actions = rng.integers(2, size=(steps, env.num_envs))
    env.reset(seed=0)
    best = np.inf
    for _ in range(rounds):
        t0 = time.perf_counter()
        for a in actions:
            env.step(a)
        best = min(best, time.perf_counter() - t0)
    return steps * env.num_envs / best


def single_steps_per_s(env_id: str, steps: int) -> float:
    env = gym.make(env_id)
    env.reset(seed=0)
    env.action_space.seed(0)
    actions = [env.action_space.sample() for _ in range(steps)]
    t0 = time.perf_counter()
    for a in actions:
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", help="write the figures to this JSON file")
    parser.add_argument("--num-envs", type=int, default=500)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()

    n = args.num_envs
    agents = persim_gym.family("HeteroCartPole-v0").sample_agents(n, seed=0)
    ours = gym.make_vec("HeteroCartPole-v0", num_envs=n, force=[a["force"] for a in agents],
                        length=[a["length"] for a in agents])
    theirs = gym.make_vec("CartPole-v1", num_envs=n, vectorization_mode="vector_entry_point")
    # interleave the two so that machine noise hits both alike
    hetero, base = [], []
    for _ in range(args.rounds):
        hetero.append(vector_steps_per_s(ours, args.steps // args.rounds, 1))
        base.append(vector_steps_per_s(theirs, args.steps // args.rounds, 1))
    results = {
        "num_envs": n,
        "hetero_cartpole_vector_steps_per_s": max(hetero),
        "gymnasium_cartpole_vector_steps_per_s": max(base),
        "hetero_vs_gymnasium_vector_ratio": max(hetero) / max(base),
        "single_env_steps_per_s": {
            env_id: single_steps_per_s(env_id, 20_000 if "Cheetah" not in env_id else 5_000)
            for env_id in ENV_IDS
        },
    }
    rows = [[f"HeteroCartPole vector ({n} envs, per-env params)", f"{max(hetero):,.0f}"],
            [f"Gymnasium CartPoleVectorEnv ({n} envs)", f"{max(base):,.0f}"],
            ["ratio (goal >= 0.8)", f"{results['hetero_vs_gymnasium_vector_ratio']:.2f}"]]
    rows += [[f"{k} single env", f"{v:,.0f}"] for k, v in results["single_env_steps_per_s"].items()]
    print(format_table(["what", "env-steps/s"], rows))
    if args.json:
        write_json_atomic(args.json, results, indent=2)


if __name__ == "__main__":
    main()
