"""Our CEM against mbrl-lib 0.2.0's ``CEMOptimizer`` at the paper's HalfCheetah budget, side by
side in one run: 200 candidates x horizon 30, 50 elites, 5 rounds, on an ensemble of our
HalfCheetah preset's size (5 members, 4 x 256 state MLP, 2 x 256 action MLP, rank 15).

    VENV=$HOME/.cache/peer-cem-venv bash ../shared/peer_cem/setup.sh     # once: mbrl-lib's venv
    python benchmarks/bench_peer_cem.py --threads 1

mbrl-lib pins gymnasium 0.26, so its side runs in its own venv (``--peer-python``) through
``../shared/peer_cem/bench_cem.py``; ours is timed before and after it (the machine is noisy) and
the medians of both are reported. Same FLOPs on both sides: every candidate rolled through every
member at every step. The bf16 rows run only where bf16 is native (``hardware.fast_bf16``: AMX);
the result records the machine. Writes benchmarks/results/peer_cem.json and peer_cem.md (``--out``
another name).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from bench_mpc import random_simulator  # noqa: E402

from persim_agent.hardware import describe, fast_bf16  # noqa: E402
from persim_agent.planning import CEM, MPCAgent  # noqa: E402
from persim_core.files import write_json_atomic, write_text_atomic  # noqa: E402
from persim_core.tables import format_table  # noqa: E402

RESULTS = Path(__file__).parent / "results"
ROUNDS = 5      # mbrl-lib's num_iterations=5; our CEM's 1 + iterations


def time_ours(agent: MPCAgent, reps: int) -> list[float]:
    obs = np.zeros(18)
    agent.act(obs)                                      # warm-up
    out = []
    for _ in range(reps):
        agent.planner.reset()                           # every decision from the same cold start
        t0 = time.perf_counter()
        agent.act(obs)
        out.append(1000 * (time.perf_counter() - t0))
    return out


def run_peer(python: str, script: Path, runs: int, threads: int, bf16: bool) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "peer.json"
        subprocess.run([python, str(script), "--runs", str(runs), "--threads", str(threads),
                        "--json", str(out), *([] if bf16 else ["--no-bf16"])],
                       check=True, stdout=subprocess.DEVNULL)
        return json.loads(out.read_text())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1, help="torch threads, both sides")
    parser.add_argument("--reps", type=int, default=5, help="our timed decisions per dtype and pass")
    parser.add_argument("--runs", type=int, default=3, help="mbrl-lib's timed rounds")
    parser.add_argument("--peer", type=Path,
                        default=Path(__file__).resolve().parents[2] / "shared" / "peer_cem")
    parser.add_argument("--out", default="peer_cem",
                        help="result files' name under benchmarks/results (default peer_cem)")
    parser.add_argument("--peer-python", default=os.environ.get(
        "PEER_VENV", str(Path.home() / ".cache" / "peer-cem-venv")) + "/bin/python")
    args = parser.parse_args()
    if not Path(args.peer_python).exists():
        raise SystemExit(f"--peer-python {args.peer_python} does not exist: run "
                         f"VENV=$HOME/.cache/peer-cem-venv bash {args.peer}/setup.sh first")
    torch.set_num_threads(args.threads)
    sim = random_simulator("HeteroHalfCheetah-v0")
    dtypes = ("fp32", "bf16") if fast_bf16("cpu") else ("fp32",)
    agents = {dt: MPCAgent(sim, 0, CEM(candidates=200, horizon=30, elites=50,
                                       iterations=ROUNDS - 1), bf16=dt == "bf16")
              for dt in dtypes}
    ours = {dt: time_ours(a, args.reps) for dt, a in agents.items()}
    peer = run_peer(args.peer_python, args.peer / "bench_cem.py", args.runs, args.threads,
                    "bf16" in dtypes)
    for dt, a in agents.items():
        ours[dt] += time_ours(a, args.reps)
    res = {"machine": describe(), "threads": args.threads,
           "budget": {"candidates": 200, "horizon": 30, "elites": 50, "rounds": ROUNDS,
                      "members": sim.members},
           "peer_env": peer["env"], "dtypes": {}}
    rows = []
    for dt in dtypes:
        theirs = peer["results"][f"{dt}/a_mbrl_cem"]["median_ms"]
        mine = statistics.median(ours[dt])
        mm = peer["results"][f"{dt}/c_matmul_2048"]["gflops"]
        flop = peer["results"][f"{dt}/c_obj_fun"]["gflop_per_call"] * ROUNDS
        res["dtypes"][dt] = {"ours_ms": mine, "ours_all_ms": ours[dt], "mbrl_ms": theirs,
                             "speedup": theirs / mine, "matmul_2048_gflops": mm,
                             "ours_fraction_of_matmul": flop / (mine / 1000) / mm,
                             "mbrl_fraction_of_matmul": flop / (theirs / 1000) / mm}
        d = res["dtypes"][dt]
        rows.append([dt, f"{mine:.0f}", f"{theirs:.0f}", f"{d['speedup']:.2f}x", f"{mm:.0f}",
                     f"{d['ours_fraction_of_matmul']:.2f}", f"{d['mbrl_fraction_of_matmul']:.2f}"])
    table = format_table(["dtype", "ours ms/decision", "mbrl-lib ms/decision", "ours faster by",
                          "2048² matmul GFLOP/s", "ours / matmul rate", "mbrl-lib / matmul rate"], rows)
    print(table)
    write_json_atomic(RESULTS / f"{args.out}.json", res)
    m = res["machine"]
    write_text_atomic(RESULTS / f"{args.out}.md", "\n".join([
        "# Our CEM against mbrl-lib's CEMOptimizer", "",
        f"Generated by `python benchmarks/bench_peer_cem.py --threads {args.threads} --reps {args.reps} "
        f"--runs {args.runs}{'' if args.out == 'peer_cem' else ' --out ' + args.out}`: the paper's "
        f"HalfCheetah budget (200 x 30, 50 elites, {ROUNDS} rounds, {sim.members} members, our "
        "preset's network sizes), one decision from a cold start; ours timed before and after "
        "mbrl-lib in the same run (medians). 'matmul rate' compares each rollout's FLOPs per "
        "second with the same dtype's 2048² matmul measured by the peer script.", "",
        f"Machine: {m['cpu']} ({m['isa']}, {m['cores']} cores, AMX: {m['amx']}, native bf16: "
        f"{m.get('native_bf16', m['amx'])}), torch {m['torch']}.",
        "", table, ""]))


if __name__ == "__main__":
    main()
