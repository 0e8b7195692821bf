"""Unseen agents (appendix F.5, Tables 12-13): agents that contributed no data (the paper's five
MountainCar gravities, three of them outside the training range) get an agent factor from

- a covariate map (MLP 2 x 64) fitted on the factors of a fraction p of the 500 training units;
- k transitions of their own experience (uniformly random actions on the real env), fitting only
  the factor with every encoder frozen (no covariates needed);
- two naive references: the mean training factor, and the factor of the nearest training agent;
- and the same MPC planning with the agent's real env (the planner's own limit);

and are scored on 50-step prediction (the F.1 protocol) and on PerSim + MPC return on the real env.

    python benchmarks/reproduce_unseen.py --models runs/reproduce/mountaincar-random-persim \\
        runs/reproduce/mountaincar-pure-persim

Each finished row goes to benchmarks/results/unseen/<model>.json; benchmarks/results/unseen.md is
rebuilt from all rows present, beside the paper's PerSim rows.
"""

from __future__ import annotations

import argparse
from dataclasses import asdict
import json
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

import persim_gym
from persim_agent import PersonalizedSimulator, experiment, latent
from persim_agent.decisions import RewardSettings, evaluate_reward
from persim_agent.evaluation import dataset_policy_of, evaluate_prediction, protocol
from persim_core import paper
from persim_core.files import write_json_atomic, write_text_atomic
from persim_core.tables import format_table

RESULTS = Path(__file__).parent / "results"
CELLS = RESULTS / "unseen"
TRUE_ENV = "true env + MPC (reference)"


def own_steps(env_id: str, params: dict[str, float], k: int, seed: int):
    """The first k transitions of one real episode with uniformly random actions (restarting
    after an episode ends)."""
    env = gym.make(env_id, **params)
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    rows = []
    while len(rows) < k:
        a = env.action_space.sample()
        nxt, _, term, trunc, _ = env.step(a)
        rows.append((obs, a, nxt))
        obs = env.reset()[0] if term or trunc else nxt
    o, a, n = map(np.asarray, zip(*rows))
    return o, a, n


def factor_sources(base: PersonalizedSimulator, agents, args) -> dict[str, tuple[list, bool]]:
    """label -> (one factor (M, r) per unseen agent, whether the row gets the reward test)."""
    fam = persim_gym.family(base.env_id)
    factors = latent.unit_factors(base)                                  # (M, N, r)
    train = tuple(base.units)
    out = {}
    for p in args.fractions:
        cmap = latent.fit_covariate_map(base, fraction=p, seed=args.seed)
        out[f"covariate map, p = {p:g}"] = ([cmap(a) for a in agents], True)
    out["mean training factor"] = ([factors.mean(1)] * len(agents), True)
    out["nearest training agent"] = ([factors[:, fam.nearest(a, train)] for a in agents], True)
    for k in args.ks:
        fs = [latent.infer_factors(base, *own_steps(base.env_id, a, k, args.seed + i))
              for i, a in enumerate(agents)]
        out[f"from k = {k} own steps"] = (fs, k in args.reward_ks)
    return out


def run_model(model: str, args) -> None:
    base = PersonalizedSimulator.load(model)
    agents = paper.agents(base.env_id, "unseen_agents")
    file = CELLS / f"{Path(model).name}.json"
    done = json.loads(file.read_text()) if file.exists() else {
        "model": model, "env_id": base.env_id, "dataset": dataset_policy_of(base), "rows": {},
        "protocol": asdict(protocol(args.protocol, base.env_id)), "seed": args.seed,
        "training": base.training_summary(), "reward_episodes": args.reward_episodes,
        "planner": RewardSettings(seed=args.seed).for_model(base).record()}
    sources = factor_sources(base, agents, args)
    sources[TRUE_ENV] = (sources["mean training factor"][0], True)  # the factor is not used
    for label, (fs, with_reward) in sources.items():
        if label in done["rows"]:
            continue
        sim = PersonalizedSimulator.load(model)
        units = [latent.add_agent(sim, a, f) for a, f in zip(agents, fs)]
        if label == TRUE_ENV:
            row = {"agents": [{"params": a} for a in agents]}
        else:
            pred = evaluate_prediction(sim, units, episodes=args.episodes, progress=False,
                                       protocol_=args.protocol)
            row = {"agents": [{"params": a, **experiment.prediction_record(r)}
                              for a, r in zip(agents, pred)]}
        if with_reward:
            planner = "true-mpc" if label == TRUE_ENV else "mpc"
            settings = RewardSettings(planner, episodes=args.reward_episodes, seed=args.seed)
            rew = evaluate_reward(sim, settings, units, progress=False)
            for cell, r in zip(row["agents"], rew):
                cell.update(experiment.reward_record(r), returns=r.returns)
        done["rows"][label] = row
        write_json_atomic(file, done)
        print(Path(model).name, label, [round(c.get("rmse", np.nan), 4) for c in row["agents"]],
              [round(c.get("mean_return", np.nan), 1) for c in row["agents"]], flush=True)
        render()


def render() -> Path:
    lines = ["# Unseen agents (appendix F.5, Tables 12-13)", "",
             "Agents that contributed no data get their agent factor from a covariate map fitted on "
             "a fraction p of the 500 training units, from k transitions of their own experience "
             "(random actions, encoders frozen), or from two naive references. Prediction: RMSE / "
             "median R² of the 50-step open-loop prediction (F.1 protocol, 200 episodes). Reward: "
             "PerSim + MPC (the paper's random shooting 1000 x 50) on the real env, mean ± std over "
             "our episodes (the paper: 20 episodes x 5 repetitions). Generated by "
             "`python benchmarks/reproduce_unseen.py`.", ""]
    for file in sorted(CELLS.glob("*.json")):
        d = json.loads(file.read_text())
        published = paper.tables()
        pp = published["unseen_prediction"].get(d["env_id"], {}).get(d["dataset"], {})
        pr = published["unseen_reward"].get(d["env_id"], {}).get(d["dataset"], {})
        agents = paper.agents(d["env_id"], "unseen_agents")
        head = ["agent factor", "source"] + [", ".join(f"{k}={v:g}" for k, v in a.items()) for a in agents]
        pred_rows, rew_rows = [], []
        for label, row in d["rows"].items():
            if "rmse" in row["agents"][0]:
                pred_rows.append([label, "ours"] + [f"{c['rmse']:.4f} / {c['r2_median']:.3f}"
                                                    for c in row["agents"]])
            if "mean_return" in row["agents"][0]:
                rew_rows.append([label, "ours"] + [f"{c['mean_return']:.1f} ± {c['std_return']:.1f}"
                                                   for c in row["agents"]])
            p = label.removeprefix("covariate map, p = ")
            if p in pp:
                pred_rows.append(["", "paper"] + [f"{c['rmse']:.3f} / {c['r2']:.2f}" for c in pp[p]])
            if p in pr and "mean_return" in row["agents"][0]:
                rew_rows.append(["", "paper"] + [f"{c['mean']:.1f} ± {c['std']:.1f}" for c in pr[p]])
        n_ep = next((len(c["returns"]) for r in d["rows"].values() for c in r["agents"] if "returns" in c), 0)
        picture = plot(d, head[2:])
        lines += [f"## {d['env_id']}, {d['dataset']} data (`{d['model']}`)", "",
                  "### Prediction (Table 12)", "", format_table(head, pred_rows), "",
                  f"### Reward (Table 13; ours: {n_ep} episode(s) per agent)", "",
                  format_table(head, rew_rows), "", f"![unseen agents]({picture.name})", ""]
    out = RESULTS / "unseen.md"
    write_text_atomic(out, "\n".join(lines))
    return out


def plot(d: dict, agents: list[str]) -> Path:
    from _plot import figure, grouped_bars, save

    rows = d["rows"]
    fig, (ax_p, ax_r) = figure(2, (12, 3.8))
    grouped_bars(ax_p, agents, {k: [c["rmse"] for c in r["agents"]] for k, r in rows.items()
                                if "rmse" in r["agents"][0]}, log=True)
    ax_p.set_ylabel("50-step RMSE (log)")
    rew = {k: r["agents"] for k, r in rows.items() if "mean_return" in r["agents"][0]}
    grouped_bars(ax_r, agents, {k: [c["mean_return"] for c in v] for k, v in rew.items()},
                 {k: [c["std_return"] for c in v] for k, v in rew.items()})
    ax_r.set_ylabel("return on the real env")
    fig.suptitle(f"{d['env_id']}, {d['dataset']} data: agents that contributed no data", fontsize=9)
    return save(fig, RESULTS / f"unseen-{Path(d['model']).name}.png")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", required=True)
    parser.add_argument("--fractions", nargs="*", type=float, default=[1.0, 0.5, 0.25, 0.1])
    parser.add_argument("--ks", nargs="*", type=int, default=[5, 20, 50, 200])
    parser.add_argument("--reward-ks", nargs="*", type=int, default=[50],
                        help="k rows that also get the (slow) reward test")
    parser.add_argument("--prediction-episodes", dest="episodes", type=int, default=200,
                        help="prediction episodes per agent")
    parser.add_argument("--protocol", choices=["paper", "clean"], default="paper",
                        help="prediction protocol (persim_agent.evaluation)")
    parser.add_argument("--reward-episodes", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int)
    parser.add_argument("--render-only", action="store_true")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    warnings.simplefilter("once", persim_gym.params.OutOfTrainingRangeWarning)
    if not args.render_only:
        for model in args.models:
            run_model(model, args)
    print(f"wrote {render()}")


if __name__ == "__main__":
    main()
