"""Which of this project's workloads gain from a second torch thread, idle and under load: one
training step (forward, backward, Adam) of the CartPole- and HalfCheetah-sized ensembles at their
presets' batch sizes, and one planning-sized batched prediction of each, timed at 1 and 2 threads
in interleaved rounds; ``--load N`` runs N busy processes (one per core: another user's job)
meanwhile. This is what chose ``hardware.DEFAULT_THREADS``.

    python benchmarks/bench_threads.py            # idle  -> results/threads-idle.{json,md}
    python benchmarks/bench_threads.py --load 2   # loaded -> results/threads-load2.{json,md}
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import time
from pathlib import Path

import numpy as np
import torch

from persim_agent import hardware
from persim_agent.model import TensorDynamicsModel
from persim_agent.presets import preset
from persim_core.files import write_json_atomic, write_text_atomic
from persim_core.tables import format_table

RESULTS = Path(__file__).parent / "results"
SIZES = {"CartPole": ("HeteroCartPole-v0", 4, 2, None), "HalfCheetah": ("HeteroHalfCheetah-v0", 17, None, 6)}


def _busy() -> None:
    x = 0
    while True:
        x += 1


def workloads() -> dict[str, callable]:
    """name -> a function doing one unit of that work."""
    out = {}
    for name, (env_id, d, n_act, a_dim) in SIZES.items():
        p = preset(env_id)
        model = TensorDynamicsModel(500, d, p.rank, p.state_hidden, num_actions=n_act, action_dim=a_dim,
                                    action_hidden=p.action_hidden, members=p.ensemble)
        opt = torch.optim.Adam(model.parameters(), lr=1e-3)
        m, b = p.ensemble, p.batch_size
        unit = torch.randint(500, (m, b))
        state = torch.randn(m, b, d)
        action = torch.randint(n_act, (m, b)) if n_act else torch.randn(m, b, a_dim)
        target = torch.randn(m, b, d)

        def train_step(model=model, opt=opt, unit=unit, state=state, action=action, target=target):
            opt.zero_grad()
            loss = ((model(unit, state, action) - target) ** 2).mean()
            loss.backward()
            opt.step()
        out[f"{name} training step (batch {b})"] = train_step
        # a planner's batch: 1000 sequences (CartPole random shooting) or ~100 (HalfCheetah iCEM)
        k = 1000 if n_act else 100
        f, c = model.frozen()
        pu = torch.randint(500, (m, k))
        ps = torch.randn(m, k, d)
        pa = torch.randint(n_act, (m, k)) if n_act else torch.randn(m, k, a_dim)

        def predict(f=f, c=c, pu=pu, ps=ps, pa=pa):
            with torch.no_grad():
                c(ps, f(pu, pa))
        out[f"{name} planning batch ({k} x {m} members)"] = predict
    return out


def _time(fn, reps: int) -> float:
    fn()
    t0 = time.perf_counter()
    for _ in range(reps):
        fn()
    return 1000 * (time.perf_counter() - t0) / reps


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--load", type=int, default=0, help="busy processes running meanwhile")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--reps", type=int, default=20)
    args = p.parse_args()
    load = [mp.Process(target=_busy, daemon=True) for _ in range(args.load)]
    for proc in load:
        proc.start()
    try:
        work = workloads()
        ms = {name: {1: [], 2: []} for name in work}
        for _ in range(args.rounds):
            for name, fn in work.items():
                for n in (1, 2):
                    torch.set_num_threads(n)
                    ms[name][n].append(_time(fn, args.reps))
    finally:
        for proc in load:
            proc.terminate()
    torch.set_num_threads(1)
    rows, res = [], {}
    for name, t in ms.items():
        one, two = float(np.median(t[1])), float(np.median(t[2]))
        res[name] = {"ms_1_thread": t[1], "ms_2_threads": t[2], "speedup_of_2": one / two}
        rows.append([name, f"{one:.2f}", f"{two:.2f}", f"{one / two:.2f}x"])
    tag = f"load{args.load}" if args.load else "idle"
    cmd = f"python benchmarks/bench_threads.py{f' --load {args.load}' if args.load else ''}"
    write_json_atomic(RESULTS / f"threads-{tag}.json",
                      {"command": cmd, "machine": hardware.describe(), "busy_processes": args.load,
                       "workloads": res})
    text = (f"# Torch threads, {tag} (`{cmd}`)\n\n{hardware.cpu_name()}, {mp.cpu_count()} cores, "
            f"{args.load} busy processes meanwhile; median of {args.rounds} interleaved rounds of "
            f"{args.reps}.\n\n"
            + format_table(["workload", "ms, 1 thread", "ms, 2 threads", "gain of the 2nd thread"], rows)
            + "\n")
    write_text_atomic(RESULTS / f"threads-{tag}.md", text)
    print(text)


if __name__ == "__main__":
    main()
