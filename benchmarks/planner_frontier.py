"""Return against planning compute per action for HalfCheetah: the paper's CEM (200 x 30, 1 + 5
rounds) and iCEM at about 1/4, 1/10 and 1/20 of its sequences, on the true env
(``TrueEnvEvaluator``) and inside a learned simulator, for the five test agents.

    python benchmarks/planner_frontier.py --model runs/reproduce/halfcheetah-random-persim --steps 100

Episodes are cut at ``--steps`` real steps (the paper's are 1000: a paper-budget CEM with the
true env costs over a second per action here), so returns are over that prefix. Compute per
action = sequences scored x horizon x members (1 for the true env). Writes
benchmarks/results/frontier.json, frontier.md and frontier.png (each configuration replaces its
own entry, so runs can be split with ``--only``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from tqdm.auto import tqdm

from persim_agent.planning import planner_settings
from persim_agent.decisions import _card_of
from persim_agent.planning import MPCAgent, TrueEnvEvaluator, policy_guide
from persim_agent.policy_training import policy_actor
from persim_agent.simulator import PersonalizedSimulator
from persim_gym import family
from persim_core.files import save_figure_atomic, write_json_atomic, write_text_atomic
from persim_core.tables import format_table

RESULTS = Path(__file__).parent / "results"
ENV_ID = "HeteroHalfCheetah-v0"
CONFIGS = {   # name -> planner budget
    "CEM paper (200 x 30, 6 rounds)": {"optimizer": "cem"},
    "iCEM ~1/4 (120 first round)": {"optimizer": "icem", "candidates": 120, "elites": 15},
    "iCEM ~1/10 (authors' 40)": {"optimizer": "icem"},
    "iCEM ~1/20 (20 first round)": {"optimizer": "icem", "candidates": 20, "elites": 5},
    # the authors' iCEM with a shorter horizon, and with each member rolling its own predictions
    # (returns averaged over members, PETS' TS-inf) instead of stepping from the ensemble mean
    "iCEM ~1/22 (horizon 15)": {"optimizer": "icem", "horizon": 15},
    "iCEM ~1/10, members propagation": {"optimizer": "icem", "propagation": "members"},
    # with --policy-file: the policy alone, and iCEM whose first mean and one candidate each step
    # are the policy's actions rolled out in the learned simulator (policy-guided iCEM)
    "policy alone": {"policy": True},
    "iCEM ~1/10 + policy guide": {"optimizer": "icem", "guide": True},
    "iCEM ~1/20 + policy guide": {"optimizer": "icem", "candidates": 20, "elites": 5, "guide": True},
    "iCEM ~1/40 + policy guide": {"optimizer": "icem", "candidates": 10, "elites": 3, "iterations": 2,
                                  "guide": True},
    "iCEM ~1/40 (10 first round, 2 rounds)": {"optimizer": "icem", "candidates": 10, "elites": 3,
                                              "iterations": 2},
}
POLICY_CONFIGS = {n for n, c in CONFIGS.items() if c.get("policy") or c.get("guide")}


def run_config(name: str, where: str, sim: PersonalizedSimulator | None, steps: int, seed: int,
               bf16: bool, units: list[int], policy_file: str | None = None) -> dict:
    budget = dict(CONFIGS[name])
    propagation = budget.pop("propagation", "mean")
    alone, guided = budget.pop("policy", False), budget.pop("guide", False)
    settings = planner_settings(False, **budget)
    plan = settings.build(seed)
    members = 1 if where == "true env" else sim.members
    agents = [sim.units[u] for u in units] if sim is not None else family(ENV_ID).test_agents
    returns, seconds = [], []
    for unit, agent in zip(units, tqdm(agents, desc=f"{where}: {name}", unit="agent")):
        plan = settings.build(seed)
        policy = policy_actor(policy_file, _card_of(policy_file), sim, unit) if alone or guided else None
        if alone:
            agent_ = _PolicyAgent(policy)
        elif where == "true env":
            agent_ = MPCAgent(TrueEnvEvaluator(ENV_ID, dict(agent), settings.max_sequences), planner=plan)
        else:
            guide = policy_guide(sim, unit, policy, settings.horizon) if guided else None
            agent_ = MPCAgent(sim, unit, plan, guide=guide, bf16=bf16, propagation=propagation)
        env = gym.make(ENV_ID, **agent)
        obs, _ = env.reset(seed=seed + unit)
        total, t0 = 0.0, time.perf_counter()
        for _ in range(steps):
            obs, r, term, trunc, _ = env.step(agent_.act(obs, env.unwrapped.get_state()))
            total += r
            if term or trunc:
                break
        seconds.append((time.perf_counter() - t0) / steps)
        returns.append(total)
    seqs = 0 if alone else plan.sequences_per_step + (1 if guided else 0)
    # a guide rolls the policy through the model once per decision: one sequence more
    return {"config": name, "where": where, "budget": CONFIGS[name], "units": units,
            "planner": "policy" if alone else type(plan).__name__, "policy_file": policy_file,
            "horizon": plan.horizon, "sequences_per_action": seqs, "members": members,
            "compute_per_action": max(seqs, 1) * plan.horizon * members, "bf16": bf16 and where != "true env",
            "steps": steps, "seed": seed, "returns": returns, "mean_return": float(np.mean(returns)),
            "ms_per_action": 1000 * float(np.mean(seconds))}


class _PolicyAgent:
    """A policy with :class:`MPCAgent`'s ``act(obs, state)``."""

    def __init__(self, act) -> None:
        self._act = act

    def act(self, obs, state=None):
        return self._act(obs)


def render(cells: dict, file: Path = RESULTS / "frontier.json") -> None:
    rows = [[c["where"], c["config"], c["sequences_per_action"], c["compute_per_action"],
             f"{c['ms_per_action']:.0f}", " ".join(f"{r:.0f}" for r in c["returns"]),
             f"{c['mean_return']:.1f}"] for c in cells.values()]
    model = next((c.get("model") for c in cells.values() if c.get("model")), "-")
    units = sorted({u for c in cells.values() for u in c.get("units", range(5))})
    lines = ["# Planning frontier: HalfCheetah return against compute per action", "",
             f"Generated by `python benchmarks/planner_frontier.py` (learned simulator: `{model}`); "
             f"returns over the first {next(iter(cells.values()))['steps']} real steps per agent "
             f"(units {', '.join(map(str, units))}). Compute = sequences x horizon x members.", "",
             format_table(["evaluator", "planner", "sequences/action", "compute/action", "ms/action",
                           "return per agent", "mean"], rows), "",
             f"![frontier]({file.with_suffix('.png').name})", ""]
    write_text_atomic(file.with_suffix(".md"), "\n".join(lines))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for where, marker in (("true env", "o"), ("learned simulator", "s")):
        cs = sorted((c for c in cells.values() if c["where"] == where), key=lambda c: c["compute_per_action"])
        if not cs:
            continue
        axes[0].plot([c["compute_per_action"] for c in cs], [c["mean_return"] for c in cs], marker + "-",
                     label=where)
        axes[1].plot([c["ms_per_action"] for c in cs], [c["mean_return"] for c in cs], marker + "-",
                     label=where)
        for c in cs:
            axes[0].annotate(c["config"].split(" (")[0], (c["compute_per_action"], c["mean_return"]),
                             fontsize=6)
    axes[0].set_xlabel("compute per action (sequences x horizon x members)")
    axes[1].set_xlabel("ms per action (this machine)")
    for ax in axes:
        ax.set_xscale("log")
        ax.set_ylabel("mean return (first steps)")
        ax.legend(fontsize=7)
    fig.suptitle("HeteroHalfCheetah-v0: MPC return against planning compute", fontsize=9)
    fig.tight_layout()
    save_figure_atomic(fig, file.with_suffix(".png"), dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", help="a HalfCheetah simulator directory (learned-simulator rows)")
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--where", nargs="*", default=["true env", "learned simulator"])
    parser.add_argument("--only", nargs="*", default=list(CONFIGS), help="configuration names")
    parser.add_argument("--bf16", action="store_true", help="bf16 networks in the simulator")
    parser.add_argument("--threads", type=int)
    parser.add_argument("--units", type=lambda s: [int(u) for u in s.split(",")], default=[0, 1, 2, 3, 4],
                        help="comma-separated units of --model (default the test agents 0-4)")
    parser.add_argument("--policy-file", help="a policy from persim policy train trained in --model: "
                        "enables the 'policy alone' and '+ policy guide' configurations")
    parser.add_argument("--results", default=str(RESULTS / "frontier.json"),
                        help="the cells' JSON file (default benchmarks/results/frontier.json)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    file = Path(args.results)
    cells = json.loads(file.read_text()) if file.exists() else {}
    sim = PersonalizedSimulator.load(args.model) if args.model else None
    for where in args.where:
        if where == "learned simulator" and sim is None:
            continue
        for name in args.only:
            if name in POLICY_CONFIGS and (where == "true env" or not args.policy_file):
                continue
            cell = run_config(name, where, sim, args.steps, args.seed, args.bf16, args.units,
                              args.policy_file)
            if sim is not None and where != "true env":
                cell["model"] = args.model
            cells = json.loads(file.read_text()) if file.exists() else {}  # other runs' cells too
            cells[f"{where}: {name}"] = cell
            write_json_atomic(file, cells)
            render(cells, file)
            print(f"{where} {name}: {cell['mean_return']:.1f} at {cell['ms_per_action']:.0f} ms/action",
                  flush=True)


if __name__ == "__main__":
    main()
