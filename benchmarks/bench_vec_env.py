"""SB3 PPO's rollout collection inside :class:`~persim_agent.vec_env.SimVecEnv` against the raw
vector env's step rate, in interleaved rounds of one run (the overhead SB3 adds: its policy's
forward pass, the rollout buffer, the per-env info dicts).

    python benchmarks/bench_vec_env.py --model runs/pendulum-random     # results/vec_env-<env>.{json,md}
    python benchmarks/bench_vec_env.py --model runs/pendulum-random --profile   # where PPO's time goes
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from stable_baselines3 import PPO

from persim_agent import hardware
from persim_agent.vec_env import SimVecEnv
from persim_core.files import write_json_atomic, write_text_atomic
from persim_gym.policies import SHORT_NAMES
from persim_core.tables import format_table

RESULTS = Path(__file__).parent / "results"


def raw_rate(venv: SimVecEnv, steps: int) -> float:
    """Env-steps per second stepping random actions (sampled before the clock starts)."""
    actions = [np.stack([venv.action_space.sample() for _ in range(venv.num_envs)]) for _ in range(steps)]
    venv.reset()
    t0 = time.perf_counter()
    for a in actions:
        venv.step(a)
    return steps * venv.num_envs / (time.perf_counter() - t0)


def ppo_collection_rate(agent: PPO, steps: int) -> float:
    """Env-steps per second of PPO's ``collect_rollouts`` (policy forward, buffer, env) alone."""
    _, callback = agent._setup_learn(10**12, None, reset_num_timesteps=False)
    callback.on_training_start(locals(), globals())
    t0 = time.perf_counter()
    agent.collect_rollouts(agent.env, callback, agent.rollout_buffer, n_rollout_steps=steps)
    return steps * agent.env.num_envs / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True)
    p.add_argument("--num-envs", type=int, default=1024)
    p.add_argument("--steps", type=int, default=64, help="vector steps per round")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--profile", action="store_true", help="print cProfile's top entries of one "
                   "collection instead (nothing written)")
    args = p.parse_args()
    hardware.set_threads()
    venv = SimVecEnv(args.model, units=range(10, 20), num_envs=args.num_envs, seed=0)
    agent = PPO("MlpPolicy", venv, n_steps=args.steps, batch_size=args.num_envs, device="cpu", seed=0)
    raw_rate(venv, 4), ppo_collection_rate(agent, 4)            # warm-up
    if args.profile:
        import cProfile
        import pstats

        prof = cProfile.Profile()
        prof.runcall(ppo_collection_rate, agent, args.steps)
        pstats.Stats(prof).sort_stats("tottime").print_stats(12)
        return
    raw, ppo = [], []
    for _ in range(args.rounds):                                 # interleaved: same machine load
        raw.append(raw_rate(venv, args.steps))
        ppo.append(ppo_collection_rate(agent, args.steps))
    env_id = venv.sim.env_id
    res = {"command": f"python benchmarks/bench_vec_env.py --model {args.model} --num-envs {args.num_envs}",
           "machine": hardware.describe(), "env_id": env_id, "num_envs": args.num_envs,
           "raw_env_steps_per_s": raw, "ppo_collect_env_steps_per_s": ppo,
           "ppo_over_raw_median": float(np.median(ppo) / np.median(raw))}
    name = f"vec_env-{SHORT_NAMES[env_id]}"
    write_json_atomic(RESULTS / f"{name}.json", res)
    rows = [["SimVecEnv, random actions", f"{np.median(raw):,.0f}", f"{min(raw):,.0f}-{max(raw):,.0f}"],
            ["SB3 PPO collect_rollouts in it", f"{np.median(ppo):,.0f}", f"{min(ppo):,.0f}-{max(ppo):,.0f}"]]
    text = (f"# SimVecEnv with SB3 PPO, {env_id}, {args.num_envs} envs (`{res['command']}`)\n\n"
            f"{res['machine']['cpu']}, {res['machine']['torch_threads']} torch thread; "
            f"{args.rounds} interleaved rounds of {args.steps} vector steps.\n\n"
            + format_table(["what", "env-steps/s (median)", "range"], rows)
            + f"\n\nPPO's collection runs at {res['ppo_over_raw_median']:.2f} of the raw env rate "
              f"(overhead {100 * (1 - res['ppo_over_raw_median']):.0f} %).\n")
    write_text_atomic(RESULTS / f"{name}.md", text)
    print(text)


if __name__ == "__main__":
    main()
