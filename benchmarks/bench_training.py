"""Training throughput: the batched 5-member ensemble against 5 members trained one after
another (the obvious baseline), in the same run, through the real ``train_ensemble``; and the
time of one HalfCheetah-sized epoch (500 agents x 1000 steps, batch 512) and its FLOP rate
as a fraction of the same run's dense fp32 matmul rate (``_speed``), and of its bf16 rate where the
preset trains in bf16 (bf16 native: ``persim_agent.hardware.fast_bf16``).

    python benchmarks/bench_training.py [--json benchmarks/results/training.json]
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
import torch

from persim_agent.hardware import describe, training_bf16
from persim_agent.presets import preset
from persim_agent.training import train_ensemble
from persim_gym.datasets import Transitions
from persim_core.files import write_json_atomic
from persim_core.tables import format_table

from _speed import flops_per_step, matmul_flops


def synthetic(env_id: str, n: int, units: int, seed: int = 0) -> Transitions:
    """Random transitions of ``env_id``'s shapes (throughput does not depend on the values)."""
    env = gym.make(env_id)
    state_dim = env.observation_space.shape[0]
    action_dim = None if isinstance(env.action_space, gym.spaces.Discrete) else env.action_space.shape[0]
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((n, state_dim)).astype(np.float32)
    action = rng.integers(2, size=n) if action_dim is None else \
        rng.uniform(-1, 1, (n, action_dim)).astype(np.float32)
    return Transitions(env_id=env_id, obs=obs, action=action,
                       next_obs=obs + 0.1 * rng.standard_normal((n, state_dim)).astype(np.float32),
                       reward=np.zeros(n), terminated=np.zeros(n, bool), truncated=np.zeros(n, bool),
                       unit=rng.integers(units, size=n), units=[{}] * units,
                       episode_start=np.array([0]))


def transitions_per_s(data: Transitions, p, num_actions, members: int, separately: bool) -> float:
    """Member-transitions processed per second over one epoch (M members x train set)."""
    t0 = time.perf_counter()
    if separately:
        for m in range(members):
            train_ensemble(data, p.override(ensemble=1), seed=m, num_actions=num_actions,
                           progress=False)
    else:
        train_ensemble(data, p.override(ensemble=members), seed=0, num_actions=num_actions,
                       progress=False)
    seconds = time.perf_counter() - t0
    return members * int(len(data) * (1 - p.val_fraction)) * p.epochs / seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", help="write the figures to this JSON file")
    parser.add_argument("--transitions", type=int, default=20_000)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    cp = preset("HeteroCartPole-v0", epochs=1)
    data = synthetic("HeteroCartPole-v0", args.transitions, 500)
    train_ensemble(synthetic("HeteroCartPole-v0", 256, 500), cp, num_actions=2, progress=False)  # warm-up
    batched, separate = [], []
    for _ in range(args.rounds):  # interleaved, best of rounds: the machine is noisy
        batched.append(transitions_per_s(data, cp, 2, 5, separately=False))
        separate.append(transitions_per_s(data, cp, 2, 5, separately=True))

    hc = preset("HeteroHalfCheetah-v0", epochs=1)
    hc_data = synthetic("HeteroHalfCheetah-v0", 40 * hc.batch_size, 500)  # 32 batches, scaled to a full epoch
    peak = matmul_flops()
    t0 = time.perf_counter()
    train_ensemble(hc_data, hc, num_actions=None, progress=False)
    per_batch = (time.perf_counter() - t0) / np.ceil(len(hc_data) * 0.8 / hc.batch_size)
    seconds = time.perf_counter() - t0
    peak = max(peak, matmul_flops())
    # (c) of issue 31: every member's forward and backward (~3 forwards) of the training share and
    # forward of the validation share, as a FLOP rate against the same run's dense fp32 matmul's
    n_train = int(len(hc_data) * (1 - hc.val_fraction))
    epoch_flops = (flops_per_step(hc, 18, 6) * hc.ensemble
                   * (3 * n_train + (len(hc_data) - n_train)))
    full_epoch_batches = int(np.ceil(500 * 1000 * 0.8 / hc.batch_size))
    hc_bf16 = training_bf16(hc.bf16, "cpu")
    # a bf16 epoch (the preset's where bf16 is native) also against the same run's bf16 matmul
    bf16_peak = matmul_flops(dtype=torch.bfloat16) if hc_bf16 else None
    results = {
        "machine": describe(), "halfcheetah_bf16_autocast": hc_bf16,
        "torch_threads": torch.get_num_threads(),
        "cartpole_batched_transitions_per_s": max(batched),
        "cartpole_separate_transitions_per_s": max(separate),
        "batched_vs_separate_ratio": max(batched) / max(separate),
        "halfcheetah_seconds_per_batch": per_batch,
        "halfcheetah_epoch_seconds_500_units": per_batch * full_epoch_batches,
        "fp32_matmul_flops_per_s": peak,
        "halfcheetah_epoch_fraction_of_fp32_matmul": epoch_flops / seconds / peak,
        "bf16_matmul_flops_per_s": bf16_peak,
        "halfcheetah_epoch_fraction_of_bf16_matmul": epoch_flops / seconds / bf16_peak if hc_bf16 else None,
    }
    print(format_table(["what", "value"], [
        ["CartPole-sized, 5 members batched (member-transitions/s)", f"{max(batched):,.0f}"],
        ["CartPole-sized, 5 members one after another", f"{max(separate):,.0f}"],
        ["ratio (goal >= 2.5)", f"{results['batched_vs_separate_ratio']:.2f}"],
        [f"HalfCheetah-sized, s per batch of 512 (5 members, {'bf16' if hc_bf16 else 'fp32'})",
         f"{per_batch:.3f}"],
        ["HalfCheetah-sized, s per epoch (400k training transitions)",
         f"{results['halfcheetah_epoch_seconds_500_units']:.0f}"],
        ["(c) HalfCheetah epoch FLOP/s / fp32 matmul's (goal >= 0.80)",
         f"{results['halfcheetah_epoch_fraction_of_fp32_matmul']:.2f}"],
        *([["(c) the bf16 epoch's FLOP/s / bf16 matmul's",
            f"{results['halfcheetah_epoch_fraction_of_bf16_matmul']:.2f}"]] if hc_bf16 else []),
        ["torch threads", results["torch_threads"]]]))
    if args.json:
        write_json_atomic(args.json, results, indent=2)


if __name__ == "__main__":
    main()
