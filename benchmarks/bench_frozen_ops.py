"""The frozen networks' small kernels on this CPU, each against the obvious alternative in the
same run (best of ``--reps`` calls, one torch thread): bfloat16 relu on the int16 view against
``torch.relu_``, a 288-wide against a 270-wide last layer (HalfCheetah's 18 x 16 padded rank
against 18 x 15), and the five members' batched matmul against one matmul of as many rows.

    python benchmarks/bench_frozen_ops.py --json benchmarks/results/frozen_ops.json
"""

from __future__ import annotations

import argparse
import time

import torch

from persim_agent.model import relu_
from persim_core.files import write_json_atomic
from persim_core.tables import format_table


def best_us(fn, reps: int) -> float:
    fn()
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return 1e6 * best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=300)
    parser.add_argument("--json")
    args = parser.parse_args()
    torch.set_num_threads(1)
    m, rows, hidden, bf = 5, 211, 256, torch.bfloat16   # 1000 envs' rows grouped by member
    x = torch.randn(m, rows, hidden, dtype=bf)
    res = {"relu_torch_us": best_us(lambda: torch.relu_(x), args.reps),
           "relu_int16_view_us": best_us(lambda: relu_(x), args.reps)}
    for width in (270, 288):
        w, b = torch.randn(m, hidden, width, dtype=bf), torch.randn(m, 1, width, dtype=bf)
        res[f"last_layer_{width}_us"] = best_us(lambda: torch.baddbmm(b, x, w), args.reps)
    w = torch.randn(m, hidden, hidden, dtype=bf)
    flat = x.reshape(m * rows, hidden)
    flops = 2 * m * rows * hidden * hidden
    res["members_bmm_gflops"] = flops / best_us(lambda: torch.bmm(x, w), args.reps) / 1e3
    res["one_matmul_gflops"] = flops / best_us(lambda: flat @ w[0], args.reps) / 1e3
    print(format_table(["what (bf16, 5 x 211 x 256, best of %d)" % args.reps, "value"], [
        ["torch.relu_: µs", f"{res['relu_torch_us']:.1f}"],
        ["relu on the int16 view: µs", f"{res['relu_int16_view_us']:.1f}"],
        ["last layer 256 -> 270 (rank 15): µs", f"{res['last_layer_270_us']:.0f}"],
        ["last layer 256 -> 288 (rank padded to 16): µs", f"{res['last_layer_288_us']:.0f}"],
        ["5 members' batched 256 x 256 matmul: GFLOP/s", f"{res['members_bmm_gflops']:.0f}"],
        ["one matmul of the same 1055 rows: GFLOP/s", f"{res['one_matmul_gflops']:.0f}"]]))
    if args.json:
        write_json_atomic(args.json, res)


if __name__ == "__main__":
    main()
