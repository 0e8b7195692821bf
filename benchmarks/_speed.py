"""Arithmetic counts and the machine's own dense matmul rate, the yardstick the speed benchmarks
share: a speed figure here is a FLOP rate divided by the same run's matmul rate, which holds on
any CPU (the machines differ from day to day), where a bare millisecond figure does not."""

from __future__ import annotations

import time

import torch


def flops_per_step(p, d: int, action_dim: int) -> int:
    """Multiply-adds x 2 of one member's forward for one (state, action) sample of preset ``p``
    (state factor, action factor and their contraction: the matmuls dominate)."""
    sizes = [d, *p.state_hidden, d * p.rank]
    asizes = [action_dim, *p.action_hidden, p.rank]
    return (sum(2 * a * b for a, b in zip(sizes[:-1], sizes[1:]))
            + sum(2 * a * b for a, b in zip(asizes[:-1], asizes[1:])) + 2 * d * p.rank)


def matmul_flops(n: int = 2048, reps: int = 10, dtype: torch.dtype = torch.float32) -> float:
    """FLOP/s of a dense ``n x n`` matmul on this process's torch threads."""
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    a @ b
    t0 = time.perf_counter()
    for _ in range(reps):
        a @ b
    return 2 * n**3 * reps / (time.perf_counter() - t0)
