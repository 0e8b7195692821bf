"""Serial vs Ray on this machine, side by side in one run: a 500-agent MountainCar ``pure``
dataset build, 10 CartPole MPC episodes in a learned simulator (serially on torch's threads and on
one, as each Ray worker plans), and Ray's overhead per task.

    python benchmarks/bench_backends.py      # benchmarks/results/backends.{json,md}

Both backends must give the same dataset (SHA-256) and the same returns; the script checks it.
The Ray cluster is local (``ray.init`` on this machine's cores) and started before the timings,
so its start-up is reported apart.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import torch

from persim_agent import api, decisions
from persim_gym import datasets
from persim_core.backend import run_tasks
from persim_core.files import write_json_atomic, write_text_atomic
from persim_core.tables import format_table


def _noop(shared, i):
    return i


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, default=500)
    parser.add_argument("--reward-episodes", dest="episodes", type=int, default=10)
    parser.add_argument("--cpus", type=int, default=os.cpu_count())
    parser.add_argument("--out", default="benchmarks/results/backends", help="writes OUT.json and OUT.md")
    args = parser.parse_args()
    import ray

    os.environ["MINARI_DATASETS_PATH"] = tempfile.mkdtemp(prefix="bench-backends-")
    t0 = time.perf_counter()
    ray.init(num_cpus=args.cpus, include_dashboard=False, log_to_driver=False, configure_logging=False)
    run_tasks(_noop, [(i,) for i in range(args.cpus)], backend="ray", progress=False)  # workers up
    startup = time.perf_counter() - t0
    t0 = time.perf_counter()
    run_tasks(_noop, [(i,) for i in range(200)], backend="ray", progress=False)
    overhead_ms = 1000 * (time.perf_counter() - t0) / 200

    rows, out = [], {"cpus": args.cpus, "ray_startup_s": round(startup, 2),
                     "ray_overhead_ms_per_task": round(overhead_ms, 2)}
    wall, sha = {}, {}
    for backend in ("serial", "ray"):
        t0 = time.perf_counter()
        datasets.build("HeteroMountainCar-v0", "pure", args.agents, seed=0, progress=False,
                       dataset_id=f"bench/mc-pure-{backend}-v0", backend=backend)
        wall[backend] = time.perf_counter() - t0
        sha[backend] = datasets.statistics(f"bench/mc-pure-{backend}-v0")["sha256"]
    assert sha["serial"] == sha["ray"], "the backends built different datasets"
    rows.append([f"MountainCar pure build, {args.agents} agents", f"{wall['serial']:.1f}",
                 f"{wall['ray']:.1f}", f"{wall['serial'] / wall['ray']:.2f}x", "yes"])
    out["build"] = {"agents": args.agents, "serial_s": wall["serial"], "ray_s": wall["ray"],
                    "sha256": sha["serial"]}

    datasets.build("HeteroCartPole-v0", "random", 100, seed=0, progress=False)
    sim = api.fit(datasets.load_transitions("persim/cartpole/random-v0"), progress=False, epochs=20,
                  dataset_id="persim/cartpole/random-v0")
    units = list(range(5))
    per_unit = -(-args.episodes // len(units))
    returns, wall = {}, {}
    threads = torch.get_num_threads()
    # serial with torch's threads (the default) and with one, as each Ray worker runs
    runs = (("serial", "serial", threads), ("serial1", "serial", 1), ("ray", "ray", threads))
    for name, backend, n in runs:
        torch.set_num_threads(n)
        t0 = time.perf_counter()
        res = decisions.evaluate_reward(sim, decisions.RewardSettings(episodes=per_unit), units,
                                        progress=False, backend=backend)
        wall[name] = time.perf_counter() - t0
        returns[name] = [r.returns for r in res]
    torch.set_num_threads(threads)
    assert returns["serial"] == returns["ray"], "the backends gave different returns"
    episodes = per_unit * len(units)
    rows.append([f"CartPole MPC, {episodes} episodes (paper budget)", f"{wall['serial']:.1f}",
                 f"{wall['ray']:.1f}", f"{wall['serial'] / wall['ray']:.2f}x", "yes"])
    rows.append([f"the same, serial on 1 torch thread ({threads} above)", f"{wall['serial1']:.1f}",
                 f"{wall['ray']:.1f}", f"{wall['serial1'] / wall['ray']:.2f}x",
                 "yes" if returns["serial1"] == returns["ray"] else "no"])
    out["mpc"] = {"episodes": episodes, "serial_s": wall["serial"], "serial_1_thread_s": wall["serial1"],
                  "ray_s": wall["ray"], "torch_threads": threads, "returns": returns["serial"]}
    ray.shutdown()
    text = (f"local Ray cluster, {args.cpus} CPUs: start-up {startup:.1f} s, {overhead_ms:.2f} ms per "
            f"empty task\n\n" + format_table(["job", "serial s", "ray s", "speed-up", "same result"], rows))
    print(text)
    write_json_atomic(args.out + ".json", out)
    write_text_atomic(args.out + ".md",
                      "# Serial vs Ray (`python benchmarks/bench_backends.py`)\n\n" + text + "\n")
    print(f"wrote {args.out}.json and {args.out}.md")


if __name__ == "__main__":
    main()
