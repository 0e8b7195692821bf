"""Planning speed at the paper's budgets, against the machine's own matmul rate in the same run.

- ms per action: CartPole random shooting (1000 x 50, 5 members), HalfCheetah CEM (200 x 30,
  1 + 5 rounds, 5 members);
- the HalfCheetah rollout's achieved FLOP/s as a fraction of a dense fp32 2048^2 matmul's;
- PersonalizedSim-v0 vectorised (1000 envs) steps/s against the real vector env's.

    python benchmarks/bench_mpc.py [--json benchmarks/results/mpc.json] [--threads N]

Simulators are built with random weights of the presets' sizes (speed does not depend on the
weights), so the benchmark needs no dataset.
"""

from __future__ import annotations

import argparse
import json
import time

import gymnasium as gym
import numpy as np
import torch

import persim_gym
from persim_agent.model import TensorDynamicsModel
from persim_agent.planning import CEM, MPCAgent, RandomShooting
from persim_agent.presets import preset
from persim_agent.sim_env import PersonalizedSimVectorEnv
from persim_agent.simulator import PersonalizedSimulator
from persim_agent.training import Normaliser
from persim_gym.tables import format_table


def random_simulator(env_id: str, units: int = 500) -> PersonalizedSimulator:
    p = preset(env_id)
    env = gym.make(env_id)
    d = env.observation_space.shape[0]
    discrete = isinstance(env.action_space, gym.spaces.Discrete)
    model = TensorDynamicsModel(units, d, p.rank, p.state_hidden,
                                num_actions=int(env.action_space.n) if discrete else None,
                                action_dim=None if discrete else env.action_space.shape[0],
                                action_hidden=p.action_hidden, members=p.ensemble).eval()
    norm = Normaliser(np.zeros(d), np.ones(d), np.full(d, 0.01))
    agents = persim_gym.family(env_id).sample_agents(units, seed=0)
    return PersonalizedSimulator(env_id, model, norm, agents, p)


def matmul_flops(n: int = 2048, reps: int = 10) -> float:
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    t0 = time.perf_counter()
    for _ in range(reps):
        a @ b
    return 2 * n**3 * reps / (time.perf_counter() - t0)


def rollout_flops_per_sample_step(p, d: int, action_dim: int) -> int:
    """Multiply-adds x 2 of one member's forward for one sample (the matmuls dominate)."""
    sizes = [d, *p.state_hidden, d * p.rank]
    flops = sum(2 * a * b for a, b in zip(sizes[:-1], sizes[1:]))
    asizes = [action_dim, *p.action_hidden, p.rank]
    flops += sum(2 * a * b for a, b in zip(asizes[:-1], asizes[1:]))
    return flops + 2 * d * p.rank


def ms_per_action(agent: MPCAgent, obs: np.ndarray, n: int) -> float:
    agent.act(obs)  # warm-up
    t0 = time.perf_counter()
    for _ in range(n):
        agent.act(obs)
    return 1000 * (time.perf_counter() - t0) / n


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json")
    parser.add_argument("--threads", type=int)
    parser.add_argument("--actions", type=int, default=5)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    cp = random_simulator("HeteroCartPole-v0")
    cp_ms = ms_per_action(MPCAgent(cp, 0, RandomShooting()), np.zeros(4, np.float32), args.actions)

    hc = random_simulator("HeteroHalfCheetah-v0")
    cem = CEM()
    hc_agent = MPCAgent(hc, 0, cem)
    obs = np.zeros(18)
    peak_before = matmul_flops()
    hc_ms = ms_per_action(hc_agent, obs, max(1, args.actions // 2))
    peak_after = matmul_flops()
    hc_bf16_ms = ms_per_action(MPCAgent(hc, 0, CEM(), bf16=True), obs, max(1, args.actions // 2))
    peak = max(peak_before, peak_after)
    rounds = 1 + cem.iterations
    flops = (rollout_flops_per_sample_step(hc.preset, 18, 6) * hc.members * cem.num_candidates
             * cem.horizon * rounds)
    achieved = flops / (hc_ms / 1000)

    n = 1000
    sim_vec = PersonalizedSimVectorEnv(n, cp, unit=0)
    sim_vec.reset(seed=0)
    actions = np.random.default_rng(0).integers(2, size=(50, n))
    t0 = time.perf_counter()
    for a in actions:
        sim_vec.step(a)
    sim_sps = 50 * n / (time.perf_counter() - t0)
    real = gym.make_vec("HeteroCartPole-v0", num_envs=n)
    real.reset(seed=0)
    t0 = time.perf_counter()
    for a in actions:
        real.step(a)
    real_sps = 50 * n / (time.perf_counter() - t0)

    res = {"torch_threads": torch.get_num_threads(), "cartpole_ms_per_action": cp_ms,
           "halfcheetah_ms_per_action": hc_ms, "halfcheetah_bf16_ms_per_action": hc_bf16_ms, "halfcheetah_rollout_flops_per_s": achieved,
           "fp32_matmul_flops_per_s": peak, "halfcheetah_fraction_of_matmul_peak": achieved / peak,
           "personalized_sim_vector_steps_per_s": sim_sps, "real_vector_steps_per_s": real_sps}
    print(format_table(["what", "value"], [
        ["CartPole random shooting 1000 x 50, 5 members: ms/action", f"{cp_ms:.1f}"],
        ["HalfCheetah CEM 200 x 30 x 6 rounds, 5 members: ms/action", f"{hc_ms:.0f}"],
        ["  the same with bf16 networks (bf16=True): ms/action", f"{hc_bf16_ms:.0f}"],
        ["HalfCheetah rollout GFLOP/s (fp32)", f"{achieved / 1e9:.1f}"],
        ["fp32 2048^2 matmul GFLOP/s (same run)", f"{peak / 1e9:.1f}"],
        ["fraction of matmul peak (goal >= 0.3)", f"{achieved / peak:.2f}"],
        ["PersonalizedSim-v0 vector, 1000 envs: steps/s", f"{sim_sps:,.0f}"],
        ["HeteroCartPole-v0 vector, 1000 envs: steps/s", f"{real_sps:,.0f}"],
        ["torch threads", res["torch_threads"]]]))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)


if __name__ == "__main__":
    main()
