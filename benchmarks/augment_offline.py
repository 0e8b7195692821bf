"""Offline RL baselines and simulator-augmented offline RL (Tables 9-11, appendix F.4): an offline
learner (d3rlpy's CQL or BCQ, discrete or continuous) trained on the pooled offline data of all
500 units (``real``: the paper's BCQ-P / CQL-P rows), on the test agent's own trajectory only
(``own``: BCQ-A / CQL-A), on the pooled data plus synthetic episodes of the test agent from its
personalized simulator (``real+sim``, persim_agent.synthetic), and on the synthetic episodes
alone (``sim``); each policy's return on the agent's real env.

d3rlpy 2.8.1 declares gymnasium==1.0.0 (persim needs >= 1.1) but runs on the newer one; one command
installs it beside persim in the active python (benchmarks/d3rlpy-constraints.txt keeps gymnasium
>= 1.1):

    bash benchmarks/setup_d3rlpy.sh
    python benchmarks/augment_offline.py --model runs/reproduce/cartpole-random-persim
    python benchmarks/augment_offline.py --model runs/reproduce/halfcheetah-random-persim \
        --algo bcq --variants real own --steps 3000

Writes benchmarks/results/augment/<model>-<algo>.json per finished run and rebuilds
benchmarks/results/augment.md from all of them.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from persim_agent import PersonalizedSimulator
from persim_agent.synthetic import synthetic_episodes
from persim_core import paper
from persim_gym.datasets import Transitions, load_transitions
from persim_gym.policies import evaluate
from persim_core.files import write_json_atomic, write_text_atomic
from persim_core.tables import format_table

RESULTS = Path(__file__).parent / "results"
CELLS = RESULTS / "augment"
TEST_UNITS = (0, 1, 2, 3, 4)
VARIANTS = ("real", "own", "real+sim", "sim")


def to_mdp(parts: list[Transitions], discrete: bool):
    import d3rlpy

    obs = np.concatenate([p.obs for p in parts]).astype(np.float32)
    act = np.concatenate([p.action for p in parts]).astype(np.int64 if discrete else np.float32)
    rew = np.concatenate([p.reward for p in parts]).astype(np.float32)
    term = np.concatenate([p.terminated for p in parts]).astype(np.float32)
    # d3rlpy refuses a step that is both: a goal reached on the last allowed step is terminal
    trunc = np.concatenate([p.truncated & ~p.terminated for p in parts]).astype(np.float32)
    space = d3rlpy.constants.ActionSpace.DISCRETE if discrete else d3rlpy.constants.ActionSpace.CONTINUOUS
    # an episode must end in a terminal or a timeout: the last step of each part's trajectories
    for i, p in enumerate(parts):
        end = sum(len(q) for q in parts[:i + 1]) - 1
        if not (term[end] or trunc[end]):
            trunc[end] = 1.0
    return d3rlpy.dataset.MDPDataset(obs, act, rew, term, timeouts=trunc, action_space=space)


def learner(algo: str, seed: int, steps: int, discrete: bool = True):
    """Discrete: the paper's CQL (3 critics, alpha 1, lr 1e-4; batch 512 there, 256 here) or
    d3rlpy's discrete BCQ, the target network synchronised as often relative to training length
    as d3rlpy's default (every 8000 of the paper's 5.5e5 steps, i.e. 69 times). Continuous
    (HalfCheetah): d3rlpy's CQL and BCQ with their defaults, batch 256."""
    import d3rlpy

    d3rlpy.seed(seed)
    sync = max(1, steps // 69)
    if not discrete:
        if algo not in ("cql", "bcq"):
            raise ValueError(f"algo must be 'cql' or 'bcq', got {algo!r}")
        cfg = (d3rlpy.algos.CQLConfig(batch_size=256) if algo == "cql"
               else d3rlpy.algos.BCQConfig(batch_size=256))
        return cfg.create(device="cpu:0")
    if algo == "cql":
        cfg = d3rlpy.algos.DiscreteCQLConfig(n_critics=3, alpha=1.0, learning_rate=1e-4, batch_size=256,
                                             target_update_interval=sync)
    elif algo == "bcq":
        cfg = d3rlpy.algos.DiscreteBCQConfig(batch_size=256, target_update_interval=sync)
    else:
        raise ValueError(f"algo must be 'cql' or 'bcq', got {algo!r}")
    return cfg.create(device="cpu:0")


def fit(algo: str, parts: list[Transitions], steps: int, seed: int, discrete: bool = True):
    import d3rlpy

    model = learner(algo, seed, steps, discrete)
    model.fit(to_mdp(parts, discrete), n_steps=steps, n_steps_per_epoch=steps, show_progress=False,
              save_interval=10**9, logger_adapter=d3rlpy.logging.NoopAdapterFactory())
    return model


class Greedy:
    """A d3rlpy policy behind SB3's ``predict`` so that ``persim_gym.policies.evaluate`` runs it."""

    def __init__(self, algo):
        self.algo = algo

    def predict(self, obs, deterministic: bool = True):
        a = self.algo.predict(np.asarray(obs, dtype=np.float32)[None])[0]
        return (int(a) if np.ndim(a) == 0 else a), None


def run(args: argparse.Namespace) -> None:
    sim = PersonalizedSimulator.load(args.model)
    real = load_transitions(sim.dataset_id)
    name = f"{Path(args.model).name}-{args.algo}" + (f"-execute{args.execute}" if args.execute else "")
    file = CELLS / f"{name}.json"
    cell = json.loads(file.read_text()) if file.exists() else {
        "model": args.model, "env_id": sim.env_id, "dataset": sim.dataset_id, "algo": args.algo,
        "steps": args.steps, "synthetic_episodes": args.synthetic, "execute": args.execute,
        "eval_episodes": args.eval_episodes, "real_transitions": len(real), "results": {}}
    res = cell["results"]

    def record(key: str, model, unit: int, extra: dict) -> None:
        rets = evaluate(Greedy(model), sim.env_id, sim.units[unit], args.eval_episodes,
                        10_000 + 100 * unit).tolist()
        res[key] = {"unit": unit, "params": sim.units[unit], "mean": float(np.mean(rets)),
                    "std": float(np.std(rets)), "returns": rets, **extra}
        write_json_atomic(file, cell)
        print(name, key, f"{res[key]['mean']:.1f}", flush=True)

    discrete = sim.num_actions is not None
    if "real" in args.variants and not all(f"real/{u}" in res for u in TEST_UNITS):
        t0 = time.perf_counter()
        model = fit(args.algo, [real], args.steps, args.seed, discrete)
        for u in TEST_UNITS:
            record(f"real/{u}", model, u, {"train_seconds": time.perf_counter() - t0,
                                           "steps": args.steps})
    for u in TEST_UNITS:   # -A: the agent's one trajectory alone
        if "own" in args.variants and f"own/{u}" not in res:
            from persim_agent.morel import own_data

            t0 = time.perf_counter()
            own = own_data(real, u)
            model = fit(args.algo, [own], args.own_steps, args.seed, discrete)
            record(f"own/{u}", model, u, {"train_seconds": time.perf_counter() - t0,
                                          "steps": args.own_steps, "transitions": len(own)})
    for u in TEST_UNITS:
        todo = [v for v in ("real+sim", "sim") if v in args.variants and f"{v}/{u}" not in res]
        if not todo:
            continue
        syn = synthetic_episodes(sim, u, episodes=args.synthetic, seed=args.seed, execute=args.execute,
                                 progress=False)
        ends = np.r_[syn.episode_start[1:], len(syn)]
        info = {"synthetic_transitions": len(syn),
                "synthetic_sim_returns": [float(syn.reward[s:e].sum())
                                          for s, e in zip(syn.episode_start, ends)]}
        for v in todo:
            t0 = time.perf_counter()
            model = fit(args.algo, [real, syn] if v == "real+sim" else [syn], args.steps, args.seed,
                        discrete)
            record(f"{v}/{u}", model, u, {**info, "train_seconds": time.perf_counter() - t0})


def render() -> Path:
    lines = ["# Simulator-augmented offline RL (appendix F.4)", "",
             "Return on the real env (mean ± std over the evaluation episodes) of an offline learner "
             "trained on the pooled offline data of all 500 units (`real`), on that data plus "
             "synthetic episodes of the test agent from its PerSim simulator (`real+sim`, one "
             "policy per agent), and on the synthetic episodes alone (`sim`). Synthetic episodes: "
             "MPC plans inside the simulator, executing each whole plan (`execute` = horizon, as "
             "published) or its first `execute` steps. Generated by `benchmarks/augment_offline.py`.", ""]
    for file in sorted(CELLS.glob("*.json")):
        c = json.loads(file.read_text())
        res = c["results"]
        units = sorted({r["unit"] for r in res.values()})
        head = ["training data"] + [
            ", ".join(f"{k}={v:g}"
                      for k, v in res[next(k for k in res if res[k]["unit"] == u)]["params"].items())
            for u in units]
        rows = []
        for v in VARIANTS:
            if any(f"{v}/{u}" in res for u in units):
                rows.append([v] + [f"{res[f'{v}/{u}']['mean']:.1f} ± {res[f'{v}/{u}']['std']:.1f}"
                                   if f"{v}/{u}" in res else "" for u in units])
        published = paper.tables()["reward"][c["env_id"]].get(
            c["dataset"].split("/")[-1].rsplit("-v", 1)[0], {})
        for v, suffix in (("real", "P"), ("own", "A")):
            ref = published.get(f"{c['algo'].upper()}-{suffix}")
            at = next((i for i, r in enumerate(rows) if r[0] == v), None)
            if ref and at is not None:
                rows.insert(at + 1, [f"{v}: paper's {c['algo'].upper()}-{suffix}"]
                            + [f"{r['mean']:.1f} ± {r['std']:.1f}" for r in ref])
        sim_rows = [res[f"sim/{u}"] if f"sim/{u}" in res else res.get(f"real+sim/{u}") for u in units]
        if any(sim_rows):
            rows.append(["(synthetic episodes' return in the simulator)"] +
                        [" ".join(f"{x:.0f}" for x in r["synthetic_sim_returns"]) if r else ""
                         for r in sim_rows])
        picture = plot(file.stem, c, head[1:], units)
        execute = c["execute"] or "horizon"
        lines += [f"## {c['env_id']}, {c['dataset']}, {c['algo'].upper()}", "",
                  f"{c['steps']} gradient steps per policy, {c['synthetic_episodes']} synthetic episodes "
                  f"per agent (execute = {execute}), {c['eval_episodes']} real evaluation episodes; "
                  f"{c['real_transitions']} real transitions. "
                  f"`python benchmarks/augment_offline.py --model {c['model']} --algo {c['algo']} "
                  f"--steps {c['steps']}" + (f" --execute {c['execute']}" if c["execute"] else "") + "`", "",
                  format_table(head, rows), "", f"![offline RL with synthetic data]({picture.name})", ""]
    out = RESULTS / "augment.md"
    write_text_atomic(out, "\n".join(lines))
    return out


def plot(stem: str, c: dict, agents: list[str], units: list[int]) -> Path:
    from _plot import figure, grouped_bars, save

    res = c["results"]
    get = lambda v, key: [res[f"{v}/{u}"][key] if f"{v}/{u}" in res else np.nan for u in units]  # noqa: E731
    present = [v for v in VARIANTS if any(f"{v}/{u}" in res for u in units)]
    fig, ax = figure()
    grouped_bars(ax, agents, {v: get(v, "mean") for v in present}, {v: get(v, "std") for v in present})
    ax.set_ylabel("return on the real env")
    ax.set_title(f"{c['env_id']}: {c['algo'].upper()} on real data, real + PerSim synthetic, synthetic only",
                 fontsize=9)
    return save(fig, RESULTS / f"augment-{stem}.png")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", required=True, help="a PerSim simulator directory (its dataset is "
                        "the offline data; its simulator makes the synthetic episodes)")
    parser.add_argument("--algo", default="cql", choices=("cql", "bcq"))
    parser.add_argument("--steps", type=int, default=6000, help="gradient steps per policy")
    parser.add_argument("--own-steps", type=int, default=2000,
                        help="gradient steps of an -A policy (one trajectory of data)")
    parser.add_argument("--synthetic", type=int, default=5, help="synthetic episodes per test agent")
    parser.add_argument("--execute", type=int, help="plan steps executed before replanning (default: all)")
    parser.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=VARIANTS)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int)
    parser.add_argument("--render-only", action="store_true")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if not args.render_only:
        run(args)
    print(f"wrote {render()}")


if __name__ == "__main__":
    main()
