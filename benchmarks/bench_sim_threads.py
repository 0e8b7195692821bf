"""PersonalizedSim-v0 step time with one torch thread (its default) against torch's own setting,
side by side in interleaved rounds on one small CartPole simulator.

    python benchmarks/bench_sim_threads.py      # benchmarks/results/sim_threads.{json,md}
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import gymnasium as gym
import numpy as np
import torch

import persim_agent  # noqa: F401  (registers PersonalizedSim-v0)
from persim_agent import api
from persim_gym import datasets
from persim_core.files import write_json_atomic, write_text_atomic
from persim_core.tables import format_table


def _ms_per_step(env: gym.Env, steps: int) -> float:
    env.reset(seed=0)
    t0 = time.perf_counter()
    for i in range(steps):
        if any(env.step(i % 2)[2:4]):
            env.reset()
    return 1000 * (time.perf_counter() - t0) / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--out", default="benchmarks/results/sim_threads")
    args = parser.parse_args()
    os.environ["MINARI_DATASETS_PATH"] = tempfile.mkdtemp(prefix="bench-threads-")
    datasets.build("HeteroCartPole-v0", "random", 40, seed=0, progress=False)
    sim = api.fit(datasets.load_transitions("persim/cartpole/random-v0"), progress=False, epochs=3,
                  dataset_id="persim/cartpole/random-v0")
    default = f"torch's ({torch.get_num_threads()})"
    envs = {"1 (default)": gym.make("PersonalizedSim-v0", model=sim, unit=3),
            default: gym.make("PersonalizedSim-v0", model=sim, unit=3, threads=None)}
    times: dict[str, list[float]] = {k: [] for k in envs}
    for _ in range(args.rounds):
        for name, env in envs.items():
            times[name].append(_ms_per_step(env, args.steps))
    rows = [[name, f"{np.median(t):.3f}", f"{min(t):.3f}", f"{max(t):.3f}"] for name, t in times.items()]
    text = (f"# PersonalizedSim-v0 ms per step (`python benchmarks/bench_sim_threads.py`)\n\n"
            f"CartPole, 5-member simulator, {args.rounds} interleaved rounds of {args.steps} steps, "
            f"{os.cpu_count()} CPUs.\n\n"
            + format_table(["torch threads", "median ms", "min ms", "max ms"], rows) + "\n")
    print(text)
    write_json_atomic(args.out + ".json", {"steps": args.steps, "rounds": args.rounds,
                                           "ms_per_step": times})
    write_text_atomic(args.out + ".md", text)


if __name__ == "__main__":
    main()
