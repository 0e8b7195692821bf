"""``persim reproduce ENV_ID``: the whole pipeline for one environment in one command.

Builds the missing datasets, trains PerSim and the pooled baseline, evaluates long-horizon
prediction and reward (MPC in the learned simulator, and with the true env as the reference), and
writes ``report.md`` + ``report.html`` (pictures embedded) + ``results.json`` beside the paper's
values. ``quick`` is a CPU budget that finishes in minutes; ``full`` follows the paper.
"""

from __future__ import annotations

import base64
import json
import re
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any


from persim_agent import experiment
from persim_agent.decisions import evaluate_reward, paper_reward, planner_settings
from persim_agent.evaluation import (PROTOCOLS, evaluate_prediction, paper_prediction,
                                     plot_agent_factors, plot_predictions, protocol)
from persim_agent.presets import PAPER_EPOCHS
from persim_agent.simulator import PersonalizedSimulator
import persim_gym
from persim_gym import datasets, family
from persim_gym.files import write_json_atomic, write_text_atomic
from persim_gym.policies import POLICY_NAMES, SHORT_NAMES
from persim_gym.tables import format_table


@dataclass(frozen=True)
class Budget:
    """How much of the paper's protocol a run does. ``steps`` / ``epochs`` override the model
    preset's schedule (``None``: the preset's gradient-step schedule)."""

    policies: tuple[str, ...]
    steps: int | None
    prediction_episodes: int
    reward_episodes: int
    planner: dict[str, int] = field(default_factory=dict)   # overrides of the paper's planner
    pooled_reward: bool = True    # also plan with the pooled model (prediction is always scored)
    epochs: int | None = None
    val_fraction: float = 0.0     # final models see every transition, as the appendix's did
    reward_repetitions: int = 1   # the appendix: mean and std over 5 repetitions of 20 episodes


BUDGETS: dict[str, dict[str, Budget]] = {
    # quick: each family's Family.quick_budget (steps alone set the schedule: epochs=1, no floor)
    "quick": {f.env_id: Budget(**f.quick_budget) for f in persim_gym.families() if f.quick_budget},
    "full": {f.env_id: Budget(POLICY_NAMES, None, 200, 20, epochs=PAPER_EPOCHS, reward_repetitions=5)
             for f in persim_gym.families()},
}


def _fmt_params(p: dict[str, float]) -> str:
    return ", ".join(f"{k}={v:g}" for k, v in p.items())


def _check_protocol_dataset(dataset_id: str, meta: dict[str, Any]) -> bool:
    """Whether the local dataset is the paper's protocol dataset (500 units, test agents first,
    seed 0, as `persim data build` makes it by default); warns when it is not."""
    fam = family(meta["env_id"])
    units, first = meta["units"], [dict(a) for a in fam.test_agents]
    ok = (len(units) == 500 and meta.get("seed") == 0
          and [{k: u[k] for k in a} for u, a in zip(units, first)] == first)
    if not ok:
        warnings.warn(f"{dataset_id} holds {len(units)} units (seed {meta.get('seed')}), not the "
                      f"500-agent protocol dataset (seed 0, test agents first): results are not "
                      f"comparable with the paper's; rebuild it with `persim data build --env "
                      f"{fam.env_id} --policy {meta['policy']} --force`", stacklevel=3)
    return ok


def reproduce(env_id: str, mode: str = "quick", out: str | Path | None = None, seed: int = 0,
              progress: bool = True, budget: Budget | None = None, backend: str | None = None,
              address: str | None = None) -> Path:
    """Run the pipeline (``budget`` replaces the mode's); returns the report's path. With
    ``backend="ray"`` dataset builds and evaluations run on a Ray cluster (same results)."""
    env_id = family(env_id).env_id
    if mode not in BUDGETS:
        raise ValueError(f"mode must be one of {', '.join(BUDGETS)}, got {mode!r}")
    budget = budget or BUDGETS[mode][env_id]
    out = Path(out or f"runs/reproduce-{SHORT_NAMES[env_id]}-{mode}")
    out.mkdir(parents=True, exist_ok=True)
    where = {"backend": backend, "address": address}
    episodes = budget.reward_episodes * budget.reward_repetitions
    t0 = time.perf_counter()
    results: dict[str, Any] = {"env_id": env_id, "mode": mode, "budget": asdict(budget), "datasets": {}}
    pictures: list[tuple[str, Path]] = []
    for policy in budget.policies:
        ds_id = experiment.ensure_dataset(env_id, policy, progress=progress, **where)
        data = datasets.load_transitions(ds_id)
        standard = _check_protocol_dataset(ds_id, datasets.persim_metadata(datasets.load_dataset(ds_id)))
        cell: dict[str, Any] = {"dataset_id": ds_id, "transitions": len(data), "units": len(data.units),
                                "protocol_dataset": standard, "models": {}}
        sims: dict[str, PersonalizedSimulator] = {}
        for kind in ("persim", "pooled"):
            sim = experiment.fit_or_load(out / "models" / f"{policy}-{kind}", ds_id, kind,
                                         reuse=False, data=data, seed=seed, progress=progress,
                                         steps=budget.steps, epochs=budget.epochs,
                                         val_fraction=budget.val_fraction)
            sims[kind] = sim
            pred = {proto: evaluate_prediction(sim, episodes=budget.prediction_episodes, seed=seed,
                                               progress=progress, protocol_=proto, **where)
                    for proto in PROTOCOLS}
            rew = evaluate_reward(sim, "mpc", episodes=episodes, seed=seed,
                                  progress=progress, **where, **budget.planner) \
                if kind == "persim" or budget.pooled_reward else [None] * len(pred["paper"])
            cell["models"][kind] = {
                "training": sim.training_summary(),
                "protocols": {p: asdict(protocol(p, env_id)) for p in PROTOCOLS},
                "units": [{**u, **(experiment.reward_record(r, budget.reward_repetitions) if r
                                   else {"mean_return": None, "std_return": None, "episodes": 0})}
                          for u, r in zip(experiment.prediction_units(pred), rew)]}
            if kind == "persim":
                pictures.append((f"{policy} data: PerSim prediction vs truth (paper protocol)",
                                 plot_predictions(pred["paper"][:2], env_id,
                                                  out / f"prediction-{policy}.png")))
        true = evaluate_reward(sims["persim"], "true-mpc", episodes=episodes, seed=seed,
                               progress=progress, **where, **budget.planner)
        cell["planner"] = planner_settings(sims["persim"], "mpc", seed, **budget.planner)
        cell["true_env_mpc"] = [experiment.reward_record(r, budget.reward_repetitions) for r in true]
        pictures.append((f"{policy} data: learned agent factors",
                         plot_agent_factors(sims["persim"], out / f"agent-factors-{policy}.png")[0]))
        results["datasets"][policy] = cell
    results["seconds"] = round(time.perf_counter() - t0, 1)
    write_json_atomic(out / "results.json", results)
    report = _write_report(results, pictures, out)
    return report


def _write_report(results: dict[str, Any], pictures: list[tuple[str, Path]], out: Path) -> Path:
    env_id = results["env_id"]
    lines = [f"# persim reproduce {env_id} ({results['mode']})", "",
             f"Finished in {results['seconds']:.0f} s. Budget: `{json.dumps(results['budget'])}` "
             "(`full` follows the paper: 4 datasets, 300 epochs, 200 prediction episodes, and "
             "returns as mean ± std over 5 repetitions of 20 episodes).", "",
             "Prediction under two protocols (`persim_agent.evaluation`): **paper**, as the "
             "published code measured it (its DQN test policies acted at random 90 % of the "
             "time), beside the paper's values; **clean**, the test policy as trained, the "
             "stricter measure.", ""]
    for policy, cell in results["datasets"].items():
        rows = []
        for kind in ("persim", "pooled"):
            m = cell["models"][kind]
            for u, t in zip(m["units"], cell["true_env_mpc"]):
                pp = paper_prediction(env_id, policy, u["params"])
                pr, pt = paper_reward(env_id, policy, u["params"])
                rows.append([u["unit"], _fmt_params(u["params"]), kind,
                             f"{u['paper']['rmse']:.4f}", f"{pp['rmse']:.3f}" if pp else "-",
                             f"{u['paper']['r2_median']:.3f}", f"{pp['r2']:.3f}" if pp else "-",
                             f"{u['clean']['rmse']:.4f}", f"{u['clean']['r2_median']:.3f}",
                             f"{u['mean_return']:.1f} ± {u['std_return']:.1f}" if u["episodes"] else "-",
                             f"{pr['mean']:g}" if pr and kind == "persim" else "-",
                             f"{t['mean_return']:.1f}" if kind == "persim" else "",
                             f"{pt['mean']:g}" if pt and kind == "persim" else ""])
        tp, tq = cell["models"]["persim"]["training"], cell["models"]["pooled"]["training"]
        units = cell.get("units")
        note = "" if cell.get("protocol_dataset", True) else "; **not the 500-agent protocol dataset**"
        lines += [f"## `{cell['dataset_id']}` ({units} units, {cell['transitions']} transitions{note})", "",
                  f"PerSim trained {tp['epochs_trained']} epochs ({tp['gradient_steps']} gradient "
                  f"steps of batch {tp['batch_size']}), pooled {tq['epochs_trained']} epochs "
                  f"({tq['gradient_steps']} steps), on {_share(tp['val_fraction'])}.", "",
                  format_table(["unit", "params", "model", "RMSE (paper protocol)", "paper", "R²",
                                "paper", "RMSE (clean)", "R² (clean)", "MPC return",
                                "paper PerSim", "true env + MPC", "paper"], rows), ""]
    lines += [f"![{title}]({path.name})" for title, path in pictures]
    md = out / "report.md"
    md.write_text("\n".join(lines) + "\n")
    write_text_atomic(out / "report.html", markdown_to_html(md.read_text(), pictures))
    return md


def _share(val_fraction: float) -> str:
    return "every transition" if not val_fraction else f"{1 - val_fraction:.0%} of the transitions"


def markdown_to_html(text: str, pictures: list[tuple[str, Path]]) -> str:
    """The report's Markdown (headings, paragraphs, pipe tables) as one self-contained HTML page
    with the pictures embedded."""
    from html import escape

    def inline(t: str) -> str:
        t = escape(t)
        t = re.sub(r"\*\*(.+?)\*\*", r"<b>\1</b>", t)
        return re.sub(r"`(.+?)`", r"<code>\1</code>", t)

    html = ["<!doctype html><meta charset='utf-8'><title>persim report</title>",
            "<style>body{font-family:sans-serif;max-width:1200px;margin:auto}table{border-collapse:"
            "collapse;font-size:13px}td,th{border:1px solid #ccc;padding:2px 6px}</style>"]
    table: list[list[str]] = []
    for line in text.splitlines() + [""]:
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if not set("".join(cells)) <= set("-: "):
                table.append(cells)
            continue
        if table:
            head, *body = table
            html.append("<table><tr>" + "".join(f"<th>{inline(c)}</th>" for c in head) + "</tr>"
                        + "".join("<tr>" + "".join(f"<td>{inline(c)}</td>" for c in r) + "</tr>"
                                  for r in body) + "</table>")
            table = []
        if line.startswith("#"):
            level = len(line) - len(line.lstrip("#"))
            html.append(f"<h{level}>{inline(line.lstrip('# '))}</h{level}>")
        elif line and not line.startswith("!["):
            html.append(f"<p>{inline(line)}</p>")
    for title, path in pictures:
        data = base64.b64encode(path.read_bytes()).decode()
        html.append(f"<h3>{escape(title)}</h3><img src='data:image/png;base64,{data}' "
                    f"alt='{escape(title)}' style='max-width:100%'>")
    return "\n".join(html) + "\n"
