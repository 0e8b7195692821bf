"""Reproduce the reward tables (appendix Tables 9-11): PerSim + MPC on each dataset's simulator,
the true env + MPC reference, and an SB3 agent trained only inside PersonalizedSim-v0.

    python benchmarks/reproduce_reward.py --envs HeteroCartPole-v0 --reward-episodes 5
    python benchmarks/reproduce_reward.py --sb3 --envs HeteroCartPole-v0 --policies random

Needs the simulators of ``reproduce_prediction.py`` (runs/reproduce/<env>-<policy>-persim; one
is trained when missing). Each cell is saved to benchmarks/results/reward/<env>-<what>.json as it
finishes; benchmarks/results/reward.md is rebuilt from all cells present.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from persim_agent import experiment
from persim_agent.decisions import RewardSettings, evaluate_reward
from persim_agent.planning import planner_settings
from persim_agent.policy_training import train_in_simulator
from persim_agent.simulator import PersonalizedSimulator
import persim_gym
from persim_gym import datasets, family
from persim_core import paper
from persim_core.files import write_text_atomic
from persim_gym.policies import POLICY_NAMES, SHORT_NAMES
from persim_core.tables import format_table

RESULTS = Path(__file__).parent / "results"
CELLS = RESULTS / "reward"
ENVS = tuple(f.env_id for f in persim_gym.families())


def simulator(env_id: str, policy: str, runs: Path, kind: str = "persim",
              **fit_options) -> tuple[PersonalizedSimulator, Path]:
    path = experiment.model_dir(runs, env_id, policy, kind)
    return experiment.fit_or_load(path, experiment.ensure_dataset(env_id, policy), kind,
                                  **fit_options), path


def _rows(res) -> list[dict]:
    return [experiment.reward_record(r) for r in res]


def run(env_id: str, policies: list[str], episodes: int, runs: Path, seed: int, true_env: bool,
        bf16: bool, budget: dict, only_true_env: bool = False, backend: str | None = None,
        kind: str = "persim", fit_options: dict | None = None, penalty: float = 0.0) -> None:
    for policy in [] if only_true_env else policies:
        sim, _ = simulator(env_id, policy, runs, kind, **(fit_options or {}))
        settings = RewardSettings("mpc", planner_settings(sim.num_actions is not None, **budget),
                                  episodes, seed, bf16=bf16, uncertainty_penalty=penalty)
        res = evaluate_reward(sim, settings, backend=backend)
        name = f"{SHORT_NAMES[env_id]}-{policy}" + ("" if kind == "persim" else f"-{kind}")
        experiment.write_cell(CELLS, name, {
            "kind": kind, "env_id": env_id, "planner": "mpc", "dataset": policy, "budget": budget,
            "settings": settings.record(),
            "training": sim.training_summary(), "episodes": episodes, "units": _rows(res)})
        print(f"{env_id} {policy} mpc: " + ", ".join(f"{r.mean:.1f}" for r in res), flush=True)
        render()
    if true_env:
        sim, _ = simulator(env_id, policies[0], runs)
        settings = RewardSettings("true-mpc", planner_settings(sim.num_actions is not None, **budget),
                                  episodes, seed)
        res = evaluate_reward(sim, settings, backend=backend)
        experiment.write_cell(CELLS, f"{SHORT_NAMES[env_id]}-true-mpc", {
            "env_id": env_id, "planner": "true-mpc", "budget": budget, "episodes": episodes,
            "settings": settings.record(), "units": _rows(res)})
        render()


def run_sb3(env_id: str, policy: str, steps: int, episodes: int, runs: Path, seed: int,
            units: list[int], **sim_options) -> None:
    sim, path = simulator(env_id, policy, runs)
    algo = "ppo" if sim.num_actions is not None else "sac"
    name = f"{SHORT_NAMES[env_id]}-{policy}-sb3"
    done = {u["unit"]: u for u in json.loads((CELLS / f"{name}.json").read_text())["units"]} \
        if (CELLS / f"{name}.json").exists() else {}
    for u in units:   # each unit saved as it finishes (a long run can be split with --units)
        out = runs / "sb3" / f"{SHORT_NAMES[env_id]}-{policy}-unit{u}.zip"
        info = train_in_simulator(path, u, algo, steps, out, seed=seed, eval_episodes=1,
                                  progress=True, **sim_options)
        res = evaluate_reward(sim, RewardSettings("sb3", episodes=episodes, seed=seed, policy_file=str(out)),
                              [u], progress=False)[0]
        done[u] = {**_rows([res])[0], "train_seconds": info["train_seconds"], "steps": steps,
                   "simulator_options": sim_options}
        experiment.write_cell(CELLS, name, {"env_id": env_id, "planner": f"sb3-{algo}", "dataset": policy,
                                            "units": [done[k] for k in sorted(done)]})
        print(f"{env_id} {policy} {algo} unit {u}: {res.mean:.1f} ± {res.std:.1f}", flush=True)
    render()


def run_morel(env_id: str, policy: str, variant: str, steps: int, episodes: int, runs: Path,
              seed: int, units: list[int], model_steps: int, kappa: float) -> None:
    """MOReL-P (the pooled ensemble of all agents' data) or MOReL-A (an ensemble of the test
    agent's own trajectory, ``model_steps`` gradient steps): an SB3 policy trained in the
    pessimistic MDP, scored on the real env; each unit saved as it finishes."""
    from persim_agent import morel

    ds = experiment.ensure_dataset(env_id, policy)
    data = datasets.load_transitions(ds)
    name = f"{SHORT_NAMES[env_id]}-{policy}-morel-{variant.lower()}"
    done = {u["unit"]: u for u in json.loads((CELLS / f"{name}.json").read_text())["units"]} \
        if (CELLS / f"{name}.json").exists() else {}
    if variant == "P":   # one pooled ensemble, its data disagreement measured once
        path, own = experiment.model_dir(runs, env_id, policy, "pooled"), data
        sim = experiment.fit_or_load(path, ds, "pooled", data=data)
        scale = morel.data_disagreement(sim, data)
    for u in units:
        if variant == "A":
            own = morel.own_data(data, u)
            path = runs / "morel" / f"{SHORT_NAMES[env_id]}-{policy}-unit{u}-pooled"
            sim = experiment.fit_or_load(path, ds, "pooled", data=own, steps=model_steps,
                                         val_fraction=0.0, progress=False)
            scale = morel.data_disagreement(sim, own)
        algo = "ppo" if sim.num_actions is not None else "sac"
        out = runs / "morel" / f"{name}-unit{u}.zip"
        card = morel.train_morel(path, u, algo, steps, out, kappa, data=own, seed=seed,
                                 eval_episodes=episodes, progress=True, scale=scale)
        done[u] = {"unit": u, "params": card["params"], "mean_return": card["real_return_mean"],
                   "std_return": card["real_return_std"], "episodes": episodes,
                   "seconds_per_action": card["ms_per_action"] / 1000, "algo": algo, "steps": steps,
                   "train_seconds": card["train_seconds"], "morel": card["morel"],
                   "model": {"transitions": len(own), **sim.training_summary()}}
        experiment.write_cell(CELLS, name, {"env_id": env_id, "planner": f"morel-{variant.lower()}",
                                            "dataset": policy, "algo": algo,
                                            "units": [done[k] for k in sorted(done)]})
        print(f"{env_id} {policy} MOReL-{variant} unit {u}: {card['real_return_mean']:.1f}", flush=True)
    render()


#: model kinds other than PerSim with MPC rows, by the paper's names for them
BASELINES = {"pooled": "pooled", "cadm": "Vanilla CaDM", "cadm-pets": "PE-TS CaDM"}
#: offline-RL baselines scored on the real env, by the paper's names
OFFLINE_RL = {"morel-p": "MOReL-P", "morel-a": "MOReL-A"}
#: ... and those of augment_offline.py's cells (its ``real`` and ``own`` variants)
D3RLPY = {f"{a}-{v}": f"{a.upper()}-{v.upper()}" for a in ("bcq", "cql") for v in ("p", "a")}
PAPER_CEM_COMPUTE = 200 * 6 * 30 * 5   # the paper's CEM: 200 candidates x 6 rounds x horizon 30 x 5 members


def _label(base: str, c: dict) -> str:
    """A row label naming the planner's budget; box-action planners also by compute per action
    (sequences x horizon x members) as a fraction of the paper's CEM."""
    st = c.get("settings") or {}
    optimizer = {"cem": "CEM", "icem": "iCEM", "ICEM": "iCEM"}.get(st.get("optimizer"), st.get("optimizer"))
    if optimizer in ("CEM", "iCEM"):   # cells before RewardSettings: flat settings, lockstep beside
        horizon = st.get("horizon") or st["plan"]["horizon"]
        lockstep = st.get("lockstep") or c.get("lockstep", 1)
        members = 1 if c["planner"] == "true-mpc" else c.get("training", {}).get("members", 5)
        compute = st["sequences_per_step"] * horizon * members
        together = f", {lockstep} episodes planned together" if lockstep > 1 else ""
        return (f"{base} [{optimizer}, {st['sequences_per_step']} seq x {horizon} steps x {members} "
                f"members = 1/{PAPER_CEM_COMPUTE / compute:.0f} of the paper's compute{together}]")
    if c.get("budget"):
        return base + " [" + ", ".join(f"{k}={v}" for k, v in c["budget"].items()) + "]"
    return base


def _d3rlpy_rows(env_id: str, policy: str) -> dict[str, tuple[str, list[str], list]]:
    """BCQ-P/-A and CQL-P/-A from ``augment_offline.py``'s cells (its ``real`` and ``own``
    variants): ``{name: (row label, one column per test agent, means)}``."""
    rows = {}
    for algo in ("bcq", "cql"):
        f = RESULTS / "augment" / f"{SHORT_NAMES[env_id]}-{policy}-persim-{algo}.json"
        if not f.exists():
            continue
        c = json.loads(f.read_text())
        for variant, suffix in (("real", "P"), ("own", "A")):
            res = [c["results"].get(f"{variant}/{u}") for u in range(5)]
            if any(res):
                steps = next(r.get("steps", c["steps"]) for r in res if r)
                rows[f"{algo.upper()}-{suffix}"] = (
                    f"{algo.upper()}-{suffix} (ours) [d3rlpy, {steps} steps]",
                    [f"{r['mean']:.1f} ± {r['std']:.1f} ({len(r['returns'])})" if r else "" for r in res],
                    [r["mean"] if r else None for r in res])
    return rows


def _summary(scores: dict[tuple[str, str], dict[str, list]]) -> list[str]:
    """For each dataset and baseline: on how many test agents (run by both) our PerSim + MPC
    earned at least the baseline's mean return."""
    names = [n for n in ("pooled", "Vanilla CaDM", "PE-TS CaDM", "MOReL-P", "MOReL-A", "BCQ-P",
                         "BCQ-A", "CQL-P", "CQL-A")
             if any(n in m for m in scores.values())]
    rows = []
    for (env_id, policy), m in scores.items():
        if "PerSim" not in m or len(m) < 2:
            continue
        cells = []
        for n in names:
            pairs = [(a, b) for a, b in zip(m["PerSim"], m.get(n, [])) if a is not None and b is not None]
            cells.append(f"{sum(a >= b for a, b in pairs)}/{len(pairs)}" if pairs else "-")
        if set(cells) != {"-"}:
            rows.append([env_id, policy] + cells)
    if not rows:
        return []
    return ["## PerSim against each baseline", "",
            "Test agents on which our PerSim + MPC earned at least the baseline's mean return "
            "(of the agents both were run on; budgets in the tables above).", "",
            format_table(["env", "data"] + [f"PerSim ≥ {n}" for n in names], rows), ""]


def render() -> Path:
    lines = ["# Reward on the real environments (Tables 9-11)", "",
             "Mean ± std of the return over the episodes given per cell (the paper: 20 episodes "
             "per test agent, 5 repetitions). `ms/action` is the decision cost on this machine "
             "(2 CPU cores, shared with other jobs while these ran). Generated by "
             "`python benchmarks/reproduce_reward.py`.", ""]
    scores: dict[tuple[str, str], dict[str, list]] = {}
    for env_id in ENVS:
        tested = family(env_id).test_agents
        head = ["data", "decision maker"] + [", ".join(f"{k}={v:g}" for k, v in a.items())
                                             for a in tested] + ["ms/action"]
        rows = []
        fmt = lambda u: f"{u['mean_return']:.1f} ± {u['std_return']:.1f} ({u['episodes']})"  # noqa: E731

        def cols(c: dict) -> list[str]:   # one column per test agent, blank where not run
            by_unit = {u["unit"]: u for u in c["units"]}
            return [fmt(by_unit[i]) if i in by_unit else "" for i in range(len(tested))]
        for policy in POLICY_NAMES:
            got = scores.setdefault((env_id, policy), {})
            for suffix, label in (("", "PerSim + MPC (ours)"), ("-sb3", "SB3 in PersonalizedSim (ours)"),
                                  *((f"-{k}", f"{name} + MPC (ours)") for k, name in BASELINES.items()),
                                  *((f"-{k}", f"{name} (ours)") for k, name in OFFLINE_RL.items())):
                f = CELLS / f"{SHORT_NAMES[env_id]}-{policy}{suffix}.json"
                if f.exists():
                    c = json.loads(f.read_text())
                    method = label.split(" + ")[0].replace(" (ours)", "")
                    u0 = c["units"][0]
                    if suffix == "-sb3":
                        opts = "".join(f", {k} {v}" for k, v in u0.get("simulator_options", {}).items())
                        label = (label.replace("SB3", c["planner"].replace("sb3-", "").upper())
                                 + f" [{u0['steps']} steps{opts}]")
                    elif suffix.startswith("-morel"):
                        label = (f"{label} [{c['algo'].upper()} {u0['steps']} steps, halting at "
                                 f"{u0['morel']['kappa']:g} x data disagreement]")
                    rows.append([policy, _label(label, c)] + cols(c)
                                + [f"{1000 * np.mean([u['seconds_per_action'] for u in c['units']]):.1f}"])
                    by_unit = {u["unit"]: u["mean_return"] for u in c["units"]}
                    got[method] = [by_unit.get(i) for i in range(5)]
            d3 = _d3rlpy_rows(env_id, policy)
            rows += [[policy, label] + c + [""] for label, c, _ in d3.values()]
            got.update({name: means for name, (_, _, means) in d3.items()})
            for kind, name in {"persim": "PerSim", **BASELINES, **OFFLINE_RL, **D3RLPY}.items():
                ref = paper.lookup("reward", env_id, policy, name)
                ours = any(r[0] == policy for r in rows) if kind == "persim" else (
                    CELLS / f"{SHORT_NAMES[env_id]}-{policy}-{kind}.json").exists() or name in d3
                if ref and ours:
                    rows.append([policy, f"{name} (paper)"]
                                + [f"{c['mean']:g} ± {c['std']:g}" for c in ref] + [""])
        f = CELLS / f"{SHORT_NAMES[env_id]}-true-mpc.json"
        if f.exists():
            c = json.loads(f.read_text())
            rows.append(["-", _label("true env + MPC (ours)", c)] + cols(c)
                        + [f"{1000 * np.mean([u['seconds_per_action'] for u in c['units']]):.1f}"])
            published = paper.lookup("true_env_mpc", env_id)
            if published:
                rows.append(["-", "true env + MPC (paper)"]
                            + [f"{c['mean']:g} ± {c['std']:g}" for c in published] + [""])
        if rows:
            lines += [f"## {env_id}", "", format_table(head, rows), ""]
    lines += _summary(scores)
    out = RESULTS / "reward.md"
    write_text_atomic(out, "\n".join(lines))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", nargs="*", default=list(ENVS))
    parser.add_argument("--policies", nargs="*", default=list(POLICY_NAMES))
    parser.add_argument("--reward-episodes", dest="episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--runs", default="runs/reproduce")
    parser.add_argument("--threads", type=int)
    parser.add_argument("--sb3", action="store_true", help="train and score SB3 agents in the simulator")
    parser.add_argument("--sb3-steps", type=int, default=30_000)
    parser.add_argument("--sb3-start", choices=["env", "dataset", "unit", "all"], default="env",
                        help="PersonalizedSim-v0 episode starts for --sb3 (see persim policy train)")
    parser.add_argument("--sb3-horizon", type=int, help="cut simulated episodes after this many steps")
    parser.add_argument("--units", type=int, nargs="*", default=[0, 1, 2, 3, 4])
    parser.add_argument("--no-true-env", action="store_true", help="skip the true env + MPC row")
    parser.add_argument("--candidates", type=int, help="planner candidates (default: the paper's)")
    parser.add_argument("--horizon", type=int, help="planning horizon (default: the paper's)")
    parser.add_argument("--iterations", type=int, help="CEM rounds after the first (default 5), "
                        "iCEM rounds (default 3)")
    parser.add_argument("--optimizer", choices=["cem", "icem"], help="box actions: the paper's CEM "
                        "(default) or iCEM (its authors' HalfCheetah settings)")
    parser.add_argument("--elites", type=int, help="CEM/iCEM elites (default: the optimizer's)")
    parser.add_argument("--only-true-env", action="store_true", help="only the true env + MPC row")
    parser.add_argument("--backend", choices=["serial", "ray"], help="where episodes run")
    parser.add_argument("--bf16", action="store_true", help="bfloat16 networks while planning")
    parser.add_argument("--uncertainty-penalty", type=float, default=0.0, help="MPC in the "
                        "simulator: reward minus this times the members' disagreement per step")
    parser.add_argument("--kind", choices=["persim", *BASELINES], default="persim",
                        help="the simulator MPC plans in (trained under --runs when missing)")
    parser.add_argument("--steps", type=int, help="gradient steps when a --kind simulator is trained")
    parser.add_argument("--morel", nargs="+", choices=["P", "A"], help="MOReL-P / MOReL-A rows "
                        "(SB3 steps: --sb3-steps)")
    parser.add_argument("--morel-model-steps", type=int, default=3000,
                        help="gradient steps of MOReL-A's ensemble on the one trajectory")
    parser.add_argument("--kappa", type=float, default=3.0, help="MOReL's pessimism coefficient")
    parser.add_argument("--render-only", action="store_true")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    if not args.render_only:
        for env_id in args.envs:
            if args.morel:
                for policy in args.policies:
                    for variant in args.morel:
                        run_morel(env_id, policy, variant, args.sb3_steps, args.episodes,
                                  Path(args.runs), args.seed, args.units, args.morel_model_steps,
                                  args.kappa)
            elif args.sb3:
                for policy in args.policies:
                    opts = {"start": args.sb3_start,
                            **({"horizon": args.sb3_horizon} if args.sb3_horizon else {})}
                    run_sb3(env_id, policy, args.sb3_steps, args.episodes, Path(args.runs), args.seed,
                            args.units, **opts)
            else:
                budget = {k: getattr(args, k) for k in ("optimizer", "candidates", "horizon", "iterations",
                                                        "elites") if getattr(args, k) is not None}
                run(env_id, args.policies, args.episodes, Path(args.runs), args.seed,
                    not args.no_true_env, args.bf16, budget, args.only_true_env, args.backend,
                    args.kind, {"steps": args.steps} if args.steps else {}, args.uncertainty_penalty)
    print(f"wrote {render()} ({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
