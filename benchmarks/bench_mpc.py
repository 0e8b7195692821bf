"""Planning speed at the paper's budgets, against the machine's own matmul rate in the same run.

- ms per action: CartPole random shooting (1000 x 50, 5 members), HalfCheetah CEM (200 x 30,
  1 + 5 rounds, 5 members);
- the FLOP rate of the HalfCheetah CEM rollout, of (a) one iCEM decision and (b) the 1000-env
  learned HalfCheetah env (own member), each as a fraction of the same run's dense fp32 2048^2
  matmul rate (``_speed``), and where (a)'s time goes: iCEM's simulator rollouts alone (their
  share of a decision, their FLOP rate at iCEM's small batches) against the planner's own work;
- HalfCheetah iCEM ms per action (fp32, bf16) and an SB3 SAC policy's;
- PersonalizedSim-v0 vectorised (1000 envs) steps/s against the real vector env's (CartPole),
  and for HalfCheetah with every member against each env's own member (fp32, bf16), beside one
  real MuJoCo env;
- the iCEM decision and the vector env again with torch on all of the machine's cores (the other
  rows run on ``--threads`` threads), in the machine's fast dtype: bf16 where it is native
  (``persim_agent.hardware.fast_bf16``: AMX, or AVX512-BF16 timed faster), float32 elsewhere;
  there, the bf16 rows' FLOP rates also against the same run's dense bf16 matmul rate;
- the iCEM decision of 25 agents planned together (``plan_together``, as ``persim eval reward
  --lockstep 25`` plans episodes), fast dtype: ms per agent's decision, on ``--threads`` and all
  cores.

The bf16 rows run only where bf16 is native (emulated, they take tens of minutes; their JSON values
are then null). The result file records the machine (``hardware.describe()``).

    python benchmarks/bench_mpc.py [--json benchmarks/results/mpc.json] [--threads N]

Simulators are built with random weights of the presets' sizes (speed does not depend on the
weights), so the benchmark needs no dataset.
"""

from __future__ import annotations

import argparse
import os
import time

import gymnasium as gym
import numpy as np
import torch

import persim_gym
from persim_agent.hardware import describe, fast_bf16
from persim_agent.model import TensorDynamicsModel
from persim_agent.planning import CEM, ICEM, MPCAgent, RandomShooting, SimulatorEvaluator, plan_together
from persim_agent.presets import preset
from persim_agent.sim_env import PersonalizedSimVectorEnv
from persim_agent.simulator import PersonalizedSimulator
from persim_agent.training import Normaliser
from persim_core.files import write_json_atomic
from persim_core.tables import format_table

from _speed import flops_per_step, matmul_flops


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


def ms_per_action(agent: MPCAgent, obs: np.ndarray, n: int) -> float:
    agent.act(obs)  # warm-up
    t0 = time.perf_counter()
    for _ in range(n):
        agent.act(obs)
    return 1000 * (time.perf_counter() - t0) / n


def lockstep_ms_per_decision(sim: PersonalizedSimulator, agents: int, n: int, bf16: bool) -> float:
    """ms per agent's decision when ``agents`` agents (units 0, 1, ...) plan together."""
    ev = MPCAgent(sim, 0, ICEM(), bf16=bf16).evaluator
    planners = [ICEM(seed=i) for i in range(agents)]
    starts, units = np.zeros((agents, sim.state_dim)), np.arange(agents) % len(sim.units)
    ev.set_starts(starts, units)
    plan_together(planners, ev)  # warm-up
    t0 = time.perf_counter()
    for _ in range(n):
        ev.set_starts(starts, units)
        plan_together(planners, ev)
    return 1000 * (time.perf_counter() - t0) / (n * agents)


def icem_rollouts_ms(sim: PersonalizedSimulator, obs: np.ndarray, n: int) -> float:
    """ms per decision that iCEM's simulator rollouts alone take: its rounds' populations (kept
    elites and the mean included) scored by the evaluator, without the planner's sampling,
    sorting and refitting; the rest of an iCEM decision is the planner's own work."""
    s, ev = ICEM().settings, SimulatorEvaluator(sim, 0)
    ev.set_start(obs)
    rng = np.random.default_rng(0)
    sizes = [s.population(i) + s.kept + (i == s.iterations - 1) for i in range(s.iterations)]
    seqs = [rng.uniform(-1, 1, (k, s.horizon, 6)) for k in sizes]
    for x in seqs:
        ev.returns(x)  # warm-up
    t0 = time.perf_counter()
    for _ in range(n):
        for x in seqs:
            ev.returns(x)
    return 1000 * (time.perf_counter() - t0) / n


def _ms(ms: float | None) -> str:
    return "n/a (bf16 not native here)" if ms is None else f"{ms:.0f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json")
    parser.add_argument("--threads", type=int)
    parser.add_argument("--actions", type=int, default=5)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    native = fast_bf16("cpu")
    fast = "bf16" if native else "fp32"
    machine = describe()

    cp = random_simulator("HeteroCartPole-v0")
    cp_ms = ms_per_action(MPCAgent(cp, 0, RandomShooting()), np.zeros(4, np.float32), args.actions)

    hc = random_simulator("HeteroHalfCheetah-v0")
    cem = CEM()
    hc_agent = MPCAgent(hc, 0, cem)
    obs = np.zeros(18)
    peak_before = matmul_flops()
    hc_ms = ms_per_action(hc_agent, obs, max(1, args.actions // 2))
    peak_after = matmul_flops()
    hc_bf16_ms = (ms_per_action(MPCAgent(hc, 0, CEM(), bf16=True), obs, max(1, args.actions // 2))
                  if native else None)
    peak = max(peak_before, peak_after)
    rounds = 1 + cem.settings.iterations
    flops = (flops_per_step(hc.preset, 18, 6) * hc.members * cem.settings.candidates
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

    # iCEM (its authors' HalfCheetah settings, ~107 sequences per step) in the same simulator
    # (the decision and its rollouts alone interleaved, best of three each: the machine is noisy)
    icem_agent = MPCAgent(hc, 0, ICEM())
    pairs = [(ms_per_action(icem_agent, obs, args.actions), icem_rollouts_ms(hc, obs, args.actions))
             for _ in range(3)]
    icem_ms, rollouts_ms = (min(x) for x in zip(*pairs))
    icem_bf16_ms = ms_per_action(MPCAgent(hc, 0, ICEM(), bf16=True), obs, args.actions) if native else None
    threads = torch.get_num_threads()
    torch.set_num_threads(cores := os.cpu_count() or 1)
    icem_all_cores_ms = ms_per_action(MPCAgent(hc, 0, ICEM(), bf16=native), obs, args.actions)
    lockstep_all_cores_ms = lockstep_ms_per_decision(hc, 25, max(1, args.actions // 2), native)
    torch.set_num_threads(threads)
    lockstep_ms = lockstep_ms_per_decision(hc, 25, max(1, args.actions // 2), native)
    # a policy trained in the simulator decides with one forward of its actor
    from stable_baselines3 import SAC

    sac = SAC("MlpPolicy", gym.make("HeteroHalfCheetah-v0"), buffer_size=1, device="cpu")
    sac.predict(obs.astype(np.float32), deterministic=True)
    t0 = time.perf_counter()
    for _ in range(200):
        sac.predict(obs.astype(np.float32), deterministic=True)
    sac_ms = 1000 * (time.perf_counter() - t0) / 200

    # the learned HalfCheetah simulator as a vector env: every member (a penalty asks for the
    # disagreement) against each env's own member, fp32 and bf16; the real MuJoCo env beside it
    hc_rates = {}
    hc_actions = np.random.default_rng(0).uniform(-1, 1, (20, n, 6))
    variants = [("all members", {"uncertainty_penalty": 1e-6}), ("own member", {})]
    if native:
        variants.append(("own member, bf16", {"bf16": True}))
    variants.append((f"own member, {fast}, {cores} threads", {"bf16": native, "threads": cores}))
    for name, kw in variants:
        v = PersonalizedSimVectorEnv(n, hc, unit=0, **kw)
        v.reset(seed=0)
        v.step(hc_actions[0])
        t0 = time.perf_counter()
        for a in hc_actions:
            v.step(a)
        hc_rates[name] = len(hc_actions) * n / (time.perf_counter() - t0)
    mj = gym.make("HeteroHalfCheetah-v0")
    mj.reset(seed=0)
    t0 = time.perf_counter()
    for a in hc_actions[:, 0].repeat(50, 0)[:1000]:
        mj.step(a)
    mujoco_sps = 1000 / (time.perf_counter() - t0)
    peak = max(peak, matmul_flops())
    # issue 31's ratios: each FLOP rate / the same run's dense fp32 matmul rate (best of three
    # measurements spread over the run, so that a quiet moment is the yardstick)
    fwd = flops_per_step(hc.preset, 18, 6)
    icem_settings = ICEM().settings
    icem_flops = fwd * hc.members * icem_settings.sequences_per_step * icem_settings.horizon
    ratios = {"icem_decision": icem_flops / (icem_ms / 1000) / peak,
              "learned_env_1000": hc_rates["own member"] * fwd / peak,
              "cem_decision": achieved / peak,
              "icem_rollouts_alone": icem_flops / (rollouts_ms / 1000) / peak}
    # where an iCEM decision's time goes: the simulator rollouts (whose FLOP rate at iCEM's small
    # batches is the ceiling of (a)) and the planner's own sampling, sorting and refitting
    profile = {"rollouts_ms": rollouts_ms, "planner_ms": icem_ms - rollouts_ms,
               "rollouts_share": rollouts_ms / icem_ms}
    # where bf16 is native, the bf16 rows against the same run's dense bf16 matmul rate
    bf16_peak = matmul_flops(dtype=torch.bfloat16) if native else None
    bf16_ratios = ({"icem_decision": icem_flops / (icem_bf16_ms / 1000) / bf16_peak,
                    "learned_env_1000": hc_rates["own member, bf16"] * fwd / bf16_peak,
                    "cem_decision": flops / (hc_bf16_ms / 1000) / bf16_peak} if native else None)

    res = {"machine": machine, "fast_dtype": fast,
           "torch_threads": torch.get_num_threads(), "cartpole_ms_per_action": cp_ms,
           "halfcheetah_icem_ms_per_action": icem_ms, "halfcheetah_icem_bf16_ms_per_action": icem_bf16_ms,
           "halfcheetah_icem_fast_all_cores_ms_per_action": icem_all_cores_ms, "cores": cores,
           "halfcheetah_icem_fast_25_together_ms_per_decision": lockstep_ms,
           "halfcheetah_icem_fast_25_together_all_cores_ms_per_decision": lockstep_all_cores_ms,
           "halfcheetah_sac_policy_ms_per_action": sac_ms,
           "halfcheetah_sim_vector_steps_per_s": hc_rates,
           "halfcheetah_mujoco_single_env_steps_per_s": mujoco_sps,
           "halfcheetah_ms_per_action": hc_ms, "halfcheetah_bf16_ms_per_action": hc_bf16_ms,
           "halfcheetah_rollout_flops_per_s": achieved,
           "fp32_matmul_flops_per_s": peak, "halfcheetah_fraction_of_matmul_peak": achieved / peak,
           "personalized_sim_vector_steps_per_s": sim_sps, "real_vector_steps_per_s": real_sps,
           "halfcheetah_flops_per_member_step": fwd, "halfcheetah_icem_flops_per_decision": icem_flops,
           "fraction_of_fp32_matmul": ratios, "icem_profile": profile,
           "bf16_matmul_flops_per_s": bf16_peak, "bf16_fraction_of_bf16_matmul": bf16_ratios}
    print(format_table(["what", "value"], [
        ["CartPole random shooting 1000 x 50, 5 members: ms/action", f"{cp_ms:.1f}"],
        ["HalfCheetah CEM 200 x 30 x 6 rounds, 5 members: ms/action", f"{hc_ms:.0f}"],
        ["  the same with bf16 networks (bf16=True): ms/action", _ms(hc_bf16_ms)],
        ["HalfCheetah rollout GFLOP/s (fp32)", f"{achieved / 1e9:.1f}"],
        ["fp32 2048^2 matmul GFLOP/s (same run)", f"{peak / 1e9:.1f}"],
        ["fraction of matmul peak (goal >= 0.3)", f"{achieved / peak:.2f}"],
        ["HalfCheetah iCEM (40 -> 32 -> 25, 3 rounds, 30 steps): ms/action", f"{icem_ms:.0f}"],
        ["  the same with bf16 networks: ms/action", _ms(icem_bf16_ms)],
        [f"  {fast} on all {cores} cores (goal <= 60): ms/action", f"{icem_all_cores_ms:.0f}"],
        [f"  {fast}, 25 agents planned together: ms per agent's decision", f"{lockstep_ms:.0f}"],
        [f"  the same on all {cores} cores: ms per agent's decision", f"{lockstep_all_cores_ms:.0f}"],
        ["HalfCheetah SAC policy (256 x 256 actor): ms/action", f"{sac_ms:.2f}"],
        ["(a) iCEM decision FLOP/s / fp32 matmul's (goal >= 0.80)", f"{ratios['icem_decision']:.2f}"],
        ["  its simulator rollouts alone: share of the decision", f"{profile['rollouts_share']:.2f}"],
        ["  their FLOP/s / fp32 matmul's (the ceiling of (a) at iCEM's batch sizes)",
         f"{ratios['icem_rollouts_alone']:.2f}"],
        ["(b) learned HalfCheetah env, 1000 envs, own member / fp32 matmul's (goal >= 0.85)",
         f"{ratios['learned_env_1000']:.2f}"],
        *([["bf16 2048^2 matmul GFLOP/s (same run)", f"{bf16_peak / 1e9:.1f}"],
           ["(a) bf16 iCEM decision FLOP/s / bf16 matmul's", f"{bf16_ratios['icem_decision']:.2f}"],
           ["(b) bf16 learned env, 1000 envs / bf16 matmul's", f"{bf16_ratios['learned_env_1000']:.2f}"]]
          if native else []),
        ["PersonalizedSim-v0 vector (CartPole), 1000 envs: steps/s", f"{sim_sps:,.0f}"],
        ["HeteroCartPole-v0 vector, 1000 envs: steps/s", f"{real_sps:,.0f}"],
        *[[f"PersonalizedSim-v0 vector (HalfCheetah, {k}), 1000 envs: steps/s", f"{v:,.0f}"]
          for k, v in hc_rates.items()],
        ["HeteroHalfCheetah-v0 (MuJoCo) single env: steps/s", f"{mujoco_sps:,.0f}"],
        ["torch threads", res["torch_threads"]],
        ["machine", f"{machine['cpu']} ({machine['isa']}, {cores} cores, AMX: {machine['amx']}, "
                    f"native bf16: {native})"]]))
    if args.json:
        write_json_atomic(args.json, res)


if __name__ == "__main__":
    main()
