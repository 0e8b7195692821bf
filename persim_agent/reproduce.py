"""``persim reproduce ENV_ID``: the whole pipeline for one environment in one command.

Builds the missing datasets, trains PerSim and the pooled baseline, evaluates long-horizon
prediction and reward (MPC in the learned simulator, and with the true env as the reference), and
writes ``report.md`` + ``report.html`` (pictures embedded) + ``results.json`` beside the paper's
values. ``quick`` is a CPU budget that finishes in minutes; ``full`` follows the paper.
"""

from __future__ import annotations

import base64
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from persim_agent import api
from persim_agent.decisions import evaluate_reward, paper_reward
from persim_agent.evaluation import (evaluate_prediction, paper_prediction, plot_agent_factors,
                                     plot_predictions)
from persim_agent.simulator import PersonalizedSimulator
from persim_gym import datasets, family
from persim_gym.policies import POLICY_NAMES, SHORT_NAMES
from persim_gym.tables import format_table


@dataclass(frozen=True)
class Budget:
    """How much of the paper's protocol a run does."""

    policies: tuple[str, ...]
    epochs: int | None            # None: the preset's 300
    prediction_episodes: int
    reward_episodes: int
    planner: dict[str, int] = field(default_factory=dict)   # overrides of the paper's planner
    pooled_reward: bool = True    # also plan with the pooled model (prediction is always scored)


BUDGETS: dict[str, dict[str, Budget]] = {
    "quick": {
        "HeteroMountainCar-v0": Budget(("random",), 20, 50, 1, {"num_sequences": 300, "horizon": 50},
                                       pooled_reward=False),
        "HeteroCartPole-v0": Budget(("random",), 60, 50, 1, {"num_sequences": 200, "horizon": 25},
                                    pooled_reward=False),
        "HeteroHalfCheetah-v0": Budget(("random",), 1, 20, 1,
                                       {"num_candidates": 50, "horizon": 10, "iterations": 2},
                                       pooled_reward=False),
    },
    "full": {e: Budget(POLICY_NAMES, None, 200, 20) for e in SHORT_NAMES},
}


def _fmt_params(p: dict[str, float]) -> str:
    return ", ".join(f"{k}={v:g}" for k, v in p.items())


def reproduce(env_id: str, mode: str = "quick", out: str | Path | None = None, seed: int = 0,
              progress: bool = True, budget: Budget | None = None) -> Path:
    """Run the pipeline (``budget`` replaces the mode's); returns the report's path."""
    env_id = family(env_id).env_id
    if mode not in BUDGETS:
        raise ValueError(f"mode must be one of {', '.join(BUDGETS)}, got {mode!r}")
    budget = budget or BUDGETS[mode][env_id]
    out = Path(out or f"runs/reproduce-{SHORT_NAMES[env_id]}-{mode}")
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    results: dict[str, Any] = {"env_id": env_id, "mode": mode, "budget": asdict(budget), "datasets": {}}
    pictures: list[tuple[str, Path]] = []
    for policy in budget.policies:
        ds_id = datasets.default_dataset_id(env_id, policy)
        if not datasets.get_dataset_path(ds_id).exists():
            datasets.build(env_id, policy, 500, seed=0, progress=progress)
        data = datasets.load_transitions(ds_id)
        cell: dict[str, Any] = {"dataset_id": ds_id, "transitions": len(data), "models": {}}
        sims: dict[str, PersonalizedSimulator] = {}
        for kind in ("persim", "pooled"):
            sim = api.fit(data, kind, seed=seed, dataset_id=ds_id, progress=progress, epochs=budget.epochs)
            sim.save(out / "models" / f"{policy}-{kind}")
            sims[kind] = sim
            pred = evaluate_prediction(sim, episodes=budget.prediction_episodes, seed=seed, progress=progress)
            rew = evaluate_reward(sim, "mpc", episodes=budget.reward_episodes, seed=seed,
                                  progress=progress, **budget.planner) \
                if kind == "persim" or budget.pooled_reward else [None] * len(pred)
            cell["models"][kind] = {
                "epochs": len(sim.history.val_loss), "val_mse": float(min(sim.history.val_loss)),
                "train_seconds": round(sim.history.seconds, 1),
                "units": [{"unit": p.unit, "params": p.params, "rmse": p.rmse, "r2_median": p.r2_median,
                           "mean_return": r.mean if r else None, "std_return": r.std if r else None,
                           "episodes": len(r.returns) if r else 0}
                          for p, r in zip(pred, rew)]}
            if kind == "persim":
                pictures.append((f"{policy} data: PerSim prediction vs truth",
                                 plot_predictions(pred[:2], env_id, out / f"prediction-{policy}.png")))
        true = evaluate_reward(sims["persim"], "true-mpc", episodes=budget.reward_episodes, seed=seed,
                               progress=progress, **budget.planner)
        cell["true_env_mpc"] = [{"unit": r.unit, "mean_return": r.mean, "std_return": r.std} for r in true]
        pictures.append((f"{policy} data: learned agent factors",
                         plot_agent_factors(sims["persim"], out / f"agent-factors-{policy}.png")[0]))
        results["datasets"][policy] = cell
    results["seconds"] = round(time.perf_counter() - t0, 1)
    (out / "results.json").write_text(json.dumps(results, indent=1))
    report = _write_report(results, pictures, out)
    return report


def _write_report(results: dict[str, Any], pictures: list[tuple[str, Path]], out: Path) -> Path:
    env_id = results["env_id"]
    lines = [f"# persim reproduce {env_id} ({results['mode']})", "",
             f"Finished in {results['seconds']:.0f} s. Budget: `{json.dumps(results['budget'])}` "
             "(`full` follows the paper: 4 datasets, 300 epochs, 200 prediction and 20 reward episodes).", ""]
    for policy, cell in results["datasets"].items():
        rows = []
        for kind in ("persim", "pooled"):
            m = cell["models"][kind]
            for u, t in zip(m["units"], cell["true_env_mpc"]):
                pp = paper_prediction(env_id, policy, u["params"])
                pr, pt = paper_reward(env_id, policy, u["params"])
                rows.append([u["unit"], _fmt_params(u["params"]), kind,
                             f"{u['rmse']:.4f}", f"{pp['rmse']:.3f}" if pp else "-",
                             f"{u['r2_median']:.3f}", f"{pp['r2']:.3f}" if pp else "-",
                             f"{u['mean_return']:.1f} ± {u['std_return']:.1f}" if u["episodes"] else "-",
                             f"{pr['mean']:g}" if pr and kind == "persim" else "-",
                             f"{t['mean_return']:.1f}" if kind == "persim" else "",
                             f"{pt['mean']:g}" if pt and kind == "persim" else ""])
        lines += [f"## `{cell['dataset_id']}` ({cell['transitions']} transitions)", "",
                  "PerSim trained {0} epochs (validation MSE {1:.3g}); pooled {2} epochs ({3:.3g}).".format(
                      cell["models"]["persim"]["epochs"], cell["models"]["persim"]["val_mse"],
                      cell["models"]["pooled"]["epochs"], cell["models"]["pooled"]["val_mse"]), "",
                  format_table(["unit", "params", "model", "RMSE", "paper", "R²", "paper",
                                "MPC return", "paper PerSim", "true env + MPC", "paper"], rows), ""]
    lines += [f"![{title}]({path.name})" for title, path in pictures]
    md = out / "report.md"
    md.write_text("\n".join(lines) + "\n")
    html = ["<!doctype html><meta charset='utf-8'><title>persim report</title>",
            "<style>body{font-family:sans-serif;max-width:1100px;margin:auto}table{border-collapse:"
            "collapse;font-size:13px}td,th{border:1px solid #ccc;padding:2px 6px}</style>"]
    for line in lines:
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            if set("".join(cells)) <= set("-"):
                continue
            html.append("<tr>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
        elif line.startswith("#"):
            html.append(f"<h{line.count('#', 0, 3)}>{line.lstrip('# ')}</h{line.count('#', 0, 3)}>")
        elif line.startswith("!["):
            continue
        elif line:
            html.append(f"<p>{line}</p>")
    body = "\n".join(html).replace("</p>\n<tr>", "</p>\n<table><tr>").replace("</tr>\n<h", "</tr></table>\n<h")
    body = body.replace("</tr>\n<p>", "</tr></table>\n<p>")
    for title, path in pictures:
        data = base64.b64encode(path.read_bytes()).decode()
        body += f"\n<h3>{title}</h3><img src='data:image/png;base64,{data}' style='max-width:100%'>"
    (out / "report.html").write_text(body + "\n")
    return md
