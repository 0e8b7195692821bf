"""The tables' "policy trained in the simulator" rows: an SB3 policy trained only inside a learned
simulator (``persim_agent.policy_training``), scored on the real env of the test agents 0-4 and of
units 5-9 side by side (or, with ``--select``, of units 10-19 only: where settings are chosen),
beside the paper's PerSim mean and, in the same run, the decision cost of the planner it replaces.

    python benchmarks/policy_rows.py --model runs/pendulum-random --recipe ppo-batched \\
        --set gamma=0.9 --steps 10000000 --name pendulum-random-ppo
    python benchmarks/policy_rows.py --model runs/pendulum-random --recipe sac-batched \\
        --per-agent --steps 64000 --name pendulum-random-sac

Default: one agent-conditioned policy trained across every unit of the dataset (``--agent-features``
on); ``--per-agent``: one policy per scored unit, trained in that unit's simulator alone. Writes
``benchmarks/results/policy/<name>.{json,md}``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from persim_agent import decisions, evaluation, hardware
from persim_agent.cli import _hyperparameter
from persim_agent.planning import planner_settings
from persim_agent.policy_training import train_in_simulator
from persim_agent.simulator import PersonalizedSimulator
from persim_core.files import write_json_atomic, write_text_atomic
from persim_core.tables import format_table

RESULTS = Path(__file__).parent / "results" / "policy"
TEST, HELD_OUT, SELECTION = list(range(5)), list(range(5, 10)), list(range(10, 20))


def planner_ms(sim: PersonalizedSimulator, unit: int, decisions_timed: int = 10) -> tuple[str, float]:
    """The paper's planner for the action space (random shooting 1000 x 50 for discrete actions,
    iCEM at its authors' settings for box actions) and its ms per decision on this unit."""
    import gymnasium as gym

    plan = planner_settings(sim.num_actions is not None, None if sim.num_actions is not None else "icem")
    act, reset = decisions.make_actor(sim, unit, decisions.RewardSettings(plan=plan))
    env = gym.make(sim.env_id, **sim.units[unit])
    obs, _ = env.reset(seed=0)
    reset()
    act(obs, None)                                       # warm-up
    t0 = time.perf_counter()
    for _ in range(decisions_timed):
        act(obs, None)
    name = "random shooting 1000 x 50" if sim.num_actions is not None else "iCEM (authors' settings)"
    return name, 1000 * (time.perf_counter() - t0) / decisions_timed


def _params(p: dict[str, float]) -> str:
    return ", ".join(f"{k}={v:g}" for k, v in p.items())


def unseen_row(sim: PersonalizedSimulator, model: str, policy: Path, card: dict, spec: str,
               episodes: int) -> dict:
    """Real-env returns of the agent-conditioned ``policy`` for an agent that contributed no
    data: its factor from ``latent.pt`` (``persim latent fit``), its real env made with ``spec``."""
    import gymnasium as gym

    from persim_agent.latent import CovariateMap, add_agent
    from persim_agent.policy_training import policy_actor

    params = {k: float(v) for k, v in (kv.split("=") for kv in spec.split(","))}
    base = len(sim.units)
    unit = add_agent(sim, params, CovariateMap.load(model, sim)(params))
    act = policy_actor(policy, card, sim, unit, base_units=base)
    env = gym.make(sim.env_id, **sim.units[unit])
    returns = []
    for e in range(episodes):
        obs, _ = env.reset(seed=20_000 + e)
        total, done = 0.0, False
        while not done:
            obs, r, term, trunc, _ = env.step(act(obs))
            total, done = total + float(r), term or trunc
        returns.append(total)
    return {"params": dict(sim.units[unit]), "returns": returns, "mean_return": float(np.mean(returns)),
            "std_return": float(np.std(returns)), "episodes": episodes}


def true_env_baseline(sim: PersonalizedSimulator, args: argparse.Namespace) -> None:
    """The recipe trained on the real env of one unit (SB3's ``make_vec_env``, the recipe's env
    count), scored as the simulator's policies are; writes ``<name>.json`` / ``.md``."""
    from stable_baselines3.common.env_util import make_vec_env

    from persim_agent.policy_training import evaluate_on_real_env, recipe_for
    from persim_gym.policies import _algo_class, quiet_logger

    import gymnasium as gym

    name, rec = recipe_for(args.recipe, None)
    hp = {**rec.hyperparameters, **dict(args.set)}
    unit = args.true_env
    venv = make_vec_env(lambda: gym.make(sim.env_id, **sim.units[unit]), n_envs=args.n_envs or rec.n_envs,
                        seed=args.seed)
    agent = _algo_class(rec.algo)("MlpPolicy", venv, seed=args.seed, device="cpu", verbose=0, **hp)
    t0 = time.perf_counter()
    quiet_logger(agent).learn(args.steps, progress_bar=True)
    seconds = time.perf_counter() - t0
    row = evaluate_on_real_env(agent, sim, [unit], args.episodes)[0]
    result = {"command": "python benchmarks/policy_rows.py " + " ".join(_argv()),
              "machine": hardware.describe(), "date": time.strftime("%Y-%m-%d"), "env_id": sim.env_id,
              "recipe": name, "algo": rec.algo, "hyperparameters": hp, "true_env": True,
              "num_timesteps": int(agent.num_timesteps), "gradient_updates": int(agent._n_updates),
              "train_seconds": round(seconds, 1), "results": [row]}
    RESULTS.mkdir(parents=True, exist_ok=True)
    write_json_atomic(RESULTS / f"{args.name}.json", result)
    text = (f"# {args.name}: {rec.algo} ({name}) trained on the real env of unit {unit}\n\n"
            f"`{result['command']}`\n\n{result['num_timesteps']:,} real steps, "
            f"{result['gradient_updates']:,} updates, {seconds:.0f} s; {_params(row['params'])}: "
            f"{row['mean_return']:.1f} ± {row['std_return']:.1f} over {args.episodes} real episodes.\n")
    write_text_atomic(RESULTS / f"{args.name}.md", text)
    print(text)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True)
    p.add_argument("--recipe", required=True)
    p.add_argument("--set", type=_hyperparameter, action="append", default=[])
    p.add_argument("--steps", type=int, required=True)
    p.add_argument("--n-envs", type=int)
    p.add_argument("--per-agent", action="store_true")
    p.add_argument("--standardise", action=argparse.BooleanOptionalAction, help="default: the recipe's")
    p.add_argument("--select", action="store_true", help="score units 10-19 only (choosing settings)")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--name", required=True)
    p.add_argument("--resume", action="store_true", help="continue an interrupted run of the same "
                   "--name from its checkpoint (off-policy: with an empty replay buffer)")
    p.add_argument("--true-env", type=int, metavar="UNIT", help="instead: the same recipe and step count "
                   "trained on the real env of UNIT (the baseline a simulator should approach)")
    p.add_argument("--unseen", action="append", default=[], metavar="NAME=VALUE,...",
                   help="also score an agent outside the data (its factor from the model's latent.pt), "
                   "e.g. force=7,length=0.3 (repeatable; one policy for all units only)")
    args = p.parse_args()
    hardware.set_threads()

    sim = PersonalizedSimulator.load(args.model)
    if args.true_env is not None:
        return true_env_baseline(sim, args)
    scored = SELECTION if args.select else TEST + HELD_OUT
    work = RESULTS / "work" / args.name
    common = dict(recipe=args.recipe, n_envs=args.n_envs, hyperparameters=dict(args.set), seed=args.seed,
                  eval_episodes=args.episodes, progress=True, standardise=args.standardise,
                  resume=args.resume)
    if args.per_agent:
        cards = [train_in_simulator(args.model, u, steps=args.steps, out=work / f"unit{u}.zip", **common)
                 for u in scored]
        rows = [c["results"][0] for c in cards]
        card = {**cards[0], "results": rows, "train_seconds": sum(c["train_seconds"] for c in cards),
                "units": scored}
    else:
        card = train_in_simulator(args.model, range(len(sim.units)), steps=args.steps, out=work / "all.zip",
                                  agent_features=True, eval_units=scored, **common)
        rows = card["results"]
    unseen = [unseen_row(sim, args.model, work / "all.zip", card, spec, args.episodes)
              for spec in args.unseen] if not args.per_agent else []
    planner, mpc_ms = planner_ms(sim, scored[0])
    dataset = evaluation.dataset_policy_of(sim)
    table = []
    for r in rows:
        persim, _ = decisions.paper_reward(sim.env_id, dataset, r["params"], "persim")
        r["paper_persim"] = persim["mean"] if persim else None
        r["at_or_above_paper"] = None if persim is None else bool(r["mean_return"] >= persim["mean"])
        table.append([r["unit"], _params(r["params"]),
                      f"{r['mean_return']:.1f} ± {r['std_return']:.1f}",
                      "-" if persim is None else f"{persim['mean']:g}"])
    means = {u["unit"]: u["mean_return"] for u in rows}
    summary = {"decision_ms_policy": card["ms_per_action"], "decision_ms_planner": round(mpc_ms, 2),
               "planner": planner, "cost_ratio": card["ms_per_action"] / mpc_ms}
    if not args.select:
        test, held = np.mean([means[u] for u in TEST]), np.mean([means[u] for u in HELD_OUT])
        summary.update(mean_test_agents=float(test), mean_units_5_9=float(held),
                       relative_gap=float(abs(held - test) / max(abs(test), 1e-9)),
                       at_or_above_paper=sum(bool(r["at_or_above_paper"]) for r in rows))
    if unseen:
        summary["unseen"] = unseen
    result = {"command": "python benchmarks/policy_rows.py " + " ".join(_argv()),
              "machine": hardware.describe(), "date": time.strftime("%Y-%m-%d"), "summary": summary, **card}
    RESULTS.mkdir(parents=True, exist_ok=True)
    write_json_atomic(RESULTS / f"{args.name}.json", result)
    lines = [f"# {args.name}: {card['algo']} ({card['recipe']}) trained only in `{args.model}`",
             "", f"`{result['command']}`", "",
             f"{card['num_timesteps']:,} simulated steps, {card['gradient_updates']:,} updates, "
             f"{card['train_seconds']:.0f} s on {result['machine']['cpu']} ({torch.get_num_threads()} torch "
             f"thread); {args.episodes} real episodes per unit (mean ± std).", "",
             format_table(["unit", "params", "return", "paper PerSim (MPC)"], table), "",
             f"One decision: policy {card['ms_per_action']:.3f} ms, {planner} {mpc_ms:.1f} ms "
             f"(ratio {summary['cost_ratio']:.4f}, same run)."]
    if not args.select:
        lines.append(f"Mean return: test agents 0-4 {summary['mean_test_agents']:.1f}, units 5-9 "
                     f"{summary['mean_units_5_9']:.1f} (gap {100 * summary['relative_gap']:.0f} %).")
    for u in unseen:
        lines.append(f"Agent outside the data ({_params(u['params'])}, factor from latent.pt): "
                     f"{u['mean_return']:.1f} ± {u['std_return']:.1f} over {u['episodes']} episodes.")
    write_text_atomic(RESULTS / f"{args.name}.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


def _argv() -> list[str]:
    import shlex
    import sys

    return [shlex.quote(a) for a in sys.argv[1:]]


if __name__ == "__main__":
    main()
