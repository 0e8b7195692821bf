"""``persim reproduce ENV_ID``: the whole pipeline for one environment in one command.

Builds the missing datasets, trains PerSim and the pooled baseline, evaluates long-horizon
prediction and reward (MPC in the learned simulator, and with the true env as the reference), and
writes ``report.md`` + ``report.html`` (pictures embedded) + ``results.json`` beside the paper's
values. ``quick`` is a CPU budget that finishes in minutes; ``full`` follows the paper.
"""

from __future__ import annotations

import base64
import contextlib
import dataclasses
import re
import tempfile
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any


from persim_agent import experiment
from persim_agent.api import check_model_place
from persim_agent.decisions import RewardSettings, evaluate_reward, paper_reward
from persim_agent.planning import PlannerSettings, planner_settings
from persim_agent.evaluation import (PROTOCOLS, evaluate_prediction, paper_prediction,
                                     plot_agent_factors, plot_predictions, protocol)
from persim_agent.presets import PAPER_EPOCHS
from persim_agent.simulator import PersonalizedSimulator
import persim_gym
from persim_gym import datasets, family
from persim_core.files import (TRAINING_LOCK, check_output_name, exclusive_lock, json_text,
                               refuse_links_below, save_figure_atomic, write_together)
from persim_gym.policies import POLICY_NAMES, SHORT_NAMES
from persim_core.tables import format_return, format_table


@dataclass(frozen=True)
class Budget:
    """How much of the paper's protocol a run does. ``steps`` / ``epochs`` override the model
    preset's schedule (``None``: the preset's gradient-step schedule)."""

    policies: tuple[str, ...]
    steps: int | None
    prediction_episodes: int
    reward_episodes: int
    planner: dict[str, int] = field(default_factory=dict)   # planner_settings' fields (else the paper's)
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


def default_out(env_id: str, mode: str) -> Path:
    """Where ``persim reproduce`` writes without ``--out``."""
    return Path(f"runs/reproduce-{SHORT_NAMES[family(env_id).env_id]}-{mode}")


def reproduce(env_id: str, mode: str = "quick", out: str | Path | None = None, seed: int = 0,
              progress: bool = True, budget: Budget | None = None, backend: str | None = None,
              address: str | None = None) -> Path:
    """Run the pipeline (``budget`` replaces the mode's); returns the report's path. With
    ``backend="ray"`` dataset builds and evaluations run on a Ray cluster (same results)."""
    env_id = family(env_id).env_id
    if mode not in BUDGETS:
        raise ValueError(f"mode must be one of {', '.join(BUDGETS)}, got {mode!r}")
    budget = budget or BUDGETS[mode][env_id]
    out = Path(out or default_out(env_id, mode))
    # every folder and file written below --out: a link planted there would take them elsewhere
    files = (*(f"{n}-{p}.png" for p in budget.policies for n in ("prediction", "agent-factors")),
             "persim-vs-pooled.png", "results.json", "report.md", "report.html")
    models = [out / "models" / f"{p}-{k}" for p in budget.policies for k in ("persim", "pooled")]
    refuse_links_below(out, *(m.relative_to(out) for m in models), *files)
    check_output_name(*(out / f for f in files))   # a directory or FIFO there: refused before the work
    for folder in models:   # as persim train refuses a policy's folder (checked again once locked)
        check_model_place(f"--out {out}:", folder, advice="give reproduce another --out")
    out.mkdir(parents=True, exist_ok=True)
    with contextlib.ExitStack() as locks:   # no training writes into a model folder while this runs
        for folder in models:
            locks.enter_context(exclusive_lock(folder / TRAINING_LOCK,
                                               f"{folder} (a training writing there)"))
            check_model_place(f"--out {out}:", folder, advice="give reproduce another --out")
        # the pictures are drawn into a private folder and renamed into --out with the report
        # that shows them, so an interrupted run leaves the old report and its pictures
        staged = locks.enter_context(tempfile.TemporaryDirectory(dir=out, prefix=".persim-pictures-"))
        return _reproduce(env_id, mode, budget, out, Path(staged), seed, progress, backend, address)


def _reproduce(env_id: str, mode: str, budget: Budget, out: Path, staged: Path, seed: int, progress: bool,
               backend: str | None, address: str | None) -> Path:
    where = {"backend": backend, "address": address}
    episodes = budget.reward_episodes * budget.reward_repetitions

    def plan_of(sim: PersonalizedSimulator) -> PlannerSettings:
        return planner_settings(sim.num_actions is not None, **budget.planner)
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
            rew = evaluate_reward(sim, RewardSettings("mpc", plan_of(sim), episodes, seed),
                                  progress=progress, **where) \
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
                                                  staged / f"prediction-{policy}.png")))
        mpc = RewardSettings("mpc", plan_of(sims["persim"]), episodes, seed)
        true = evaluate_reward(sims["persim"], dataclasses.replace(mpc, planner="true-mpc"),
                               progress=progress, **where)
        cell["planner"] = mpc.record()
        cell["true_env_mpc"] = [experiment.reward_record(r, budget.reward_repetitions) for r in true]
        pictures.append((f"{policy} data: learned agent factors",
                         plot_agent_factors(sims["persim"], staged / f"agent-factors-{policy}.png")[0]))
        results["datasets"][policy] = cell
    results["seconds"] = round(time.perf_counter() - t0, 1)
    results["provenance"] = provenance()
    pictures.insert(0, ("PerSim against the pooled model: prediction error per test agent",
                        plot_persim_vs_pooled(results, staged / "persim-vs-pooled.png")))
    return _write_report(results, pictures, out)


def provenance() -> dict[str, Any]:
    """What produced a report: date, persim's commit (when run from a git checkout), versions of
    the packages that shape its numbers, and the machine (``hardware.describe``)."""
    import importlib.metadata as md
    import subprocess

    from persim_agent.hardware import describe

    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=Path(__file__).parent,
                                capture_output=True, text=True, timeout=10).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        commit = None
    versions = {}
    for pkg in ("persim", "torch", "gymnasium", "stable-baselines3", "minari", "mujoco", "numpy"):
        try:
            versions[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            versions[pkg] = None
    return {"date": time.strftime("%Y-%m-%d %H:%M:%S %Z"), "commit": commit, "versions": versions,
            "machine": describe()}


def plot_persim_vs_pooled(results: dict[str, Any], file: Path) -> Path:
    """Bars of the paper-protocol RMSE of PerSim and of the pooled model, per dataset and test
    agent (log scale), with the paper's PerSim RMSE marked where published."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    env_id, cells = results["env_id"], results["datasets"]
    fig, axes = plt.subplots(1, len(cells), figsize=(max(6.4, 4.2 * len(cells)), 3.6),
                             squeeze=False)
    for ax, (policy, cell) in zip(axes[0], cells.items()):
        units = cell["models"]["persim"]["units"]
        x = np.arange(len(units))
        for k, (kind, colour) in enumerate((("persim", "tab:blue"), ("pooled", "tab:grey"))):
            rmse = [u["paper"]["rmse"] for u in cell["models"][kind]["units"]]
            ax.bar(x + (k - 0.5) * 0.38, rmse, 0.38, color=colour, label="PerSim" if k == 0 else "pooled")
        paper = [(paper_prediction(env_id, policy, u["params"]) or {}).get("rmse") for u in units]
        if any(v is not None for v in paper):
            ax.scatter(x - 0.19, [np.nan if v is None else v for v in paper], marker="_", s=300,
                       color="black", label="paper PerSim", zorder=3)
        ax.set_yscale("log")
        ax.set_xticks(x, [str(u["unit"]) for u in units])
        ax.set_xlabel("test agent (unit)")
        ax.set_title(f"{policy} data")
    axes[0][0].set_ylabel("RMSE, paper protocol (log)")
    axes[0][-1].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.suptitle(f"{env_id}: PerSim against the agent-blind pooled model", fontsize=10)
    fig.tight_layout()
    save_figure_atomic(fig, file)
    plt.close(fig)
    return file


def _verdict(env_id: str, policy: str, cell: dict[str, Any]) -> str:
    """One line: what the table says (PerSim vs pooled, vs the paper's RMSE and return)."""
    ours, pooled = cell["models"]["persim"]["units"], cell["models"]["pooled"]["units"]
    n = len(ours)
    better = sum(a["paper"]["rmse"] < b["paper"]["rmse"] for a, b in zip(ours, pooled))
    parts = [f"PerSim predicts better than pooled on {better} of {n} agents"]
    paper = [paper_prediction(env_id, policy, u["params"]) for u in ours]
    if any(paper):
        at = sum(bool(p) and u["paper"]["rmse"] <= p["rmse"] for u, p in zip(ours, paper))
        parts.append(f"at or below the paper's RMSE on {at} of {sum(map(bool, paper))}")
    rewards = [(u, paper_reward(env_id, policy, u["params"])[0]) for u in ours if u["episodes"]]
    if any(r for _, r in rewards):
        at = sum(bool(r) and u["mean_return"] >= r["mean"] for u, r in rewards)
        published = sum(bool(r) for _, r in rewards)
        parts.append(f"MPC return at or above the paper's PerSim on {at} of {published}")
    return "**Verdict:** " + "; ".join(parts) + "."


def _write_report(results: dict[str, Any], pictures: list[tuple[str, Path]], out: Path) -> Path:
    """``results.json``, ``report.md``, ``report.html`` (the pictures embedded) and the pictures
    (drawn elsewhere, taken by name), renamed into ``out`` together."""
    env_id, budget, prov = results["env_id"], results["budget"], results["provenance"]
    reps = budget.get("reward_repetitions", 1)
    m = prov["machine"]
    lines = [f"# persim reproduce {env_id} ({results['mode']})", "",
             f"Finished in {results['seconds']:.0f} s on {prov['date']}.", "",
             "| budget | this run |", "|---|---|",
             f"| datasets | {', '.join(budget['policies'])} |",
             f"| training | {_schedule(budget)} |",
             f"| prediction episodes per agent | {budget['prediction_episodes']} |",
             f"| MPC episodes per agent | {budget['reward_episodes']}"
             + (f" x {reps} repetitions" if reps > 1 else "") + " |",
             f"| planner overrides | {_fmt_params(budget['planner']) or 'none (the paper’s settings)'} |",
             f"| pooled model plans too | {'yes' if budget['pooled_reward'] else 'no'} |", "",
             "`full` follows the paper: 4 datasets, 300 epochs, 200 prediction episodes, and "
             "returns as mean ± std over 5 repetitions of 20 episodes.", "",
             f"Provenance: persim {prov['versions']['persim']} (commit {prov['commit'] or 'unknown'}), "
             + ", ".join(f"{k} {v}" for k, v in prov["versions"].items() if k != "persim" and v)
             + f"; {m['cpu']} ({m['cores']} cores, {m['isa']}), {m['torch_threads']} torch thread(s).", "",
             "Prediction under two protocols (`persim_agent.evaluation`): **paper**, as the "
             "published code measured it (its DQN test policies acted at random 90 % of the "
             "time), beside the paper's values; **clean**, the test policy as trained, the "
             "stricter measure. R² is 1 - (squared error) / (variance of the true states) over "
             "the scored steps, so a model whose open-loop predictions leave the range of the "
             "states (the pooled model's, typically) scores large negative values.", ""]
    for policy, cell in results["datasets"].items():
        rows = []
        for kind in ("persim", "pooled"):
            mo = cell["models"][kind]
            for u, t in zip(mo["units"], cell["true_env_mpc"]):
                pp = paper_prediction(env_id, policy, u["params"])
                pr, pt = paper_reward(env_id, policy, u["params"])
                rows.append([u["unit"], _fmt_params(u["params"]), kind,
                             f"{u['paper']['rmse']:.4f}", f"{pp['rmse']:.3f}" if pp else "-",
                             f"{u['paper']['r2_median']:.3f}", f"{pp['r2']:.3f}" if pp else "-",
                             f"{u['clean']['rmse']:.4f}", f"{u['clean']['r2_median']:.3f}",
                             format_return(u["mean_return"], u["std_return"], u["episodes"], reps)
                             if u["episodes"] else "-",
                             f"{pr['mean']:g}" if pr and kind == "persim" else "-",
                             format_return(t["mean_return"], t["std_return"], t["episodes"], reps)
                             if kind == "persim" else "",
                             f"{pt['mean']:g}" if pt and kind == "persim" else ""])
        tp, tq = cell["models"]["persim"]["training"], cell["models"]["pooled"]["training"]
        units = cell.get("units")
        note = "" if cell.get("protocol_dataset", True) else "; **not the 500-agent protocol dataset**"
        lines += [f"## `{cell['dataset_id']}` ({units} units, {cell['transitions']} transitions{note})", "",
                  f"PerSim trained {tp['epochs_trained']} epochs ({tp['gradient_steps']} gradient "
                  f"steps of batch {tp['batch_size']}), pooled {tq['epochs_trained']} epochs "
                  f"({tq['gradient_steps']} steps), on {_share(tp['val_fraction'])}.", "",
                  format_table(["unit", "params", "model", "RMSE (paper protocol)", "paper RMSE",
                                "R² (paper protocol)", "paper R²", "RMSE (clean)", "R² (clean)",
                                "MPC return", "paper PerSim return", "true env + MPC",
                                "paper true env + MPC"], rows), "",
                  _verdict(env_id, policy, cell), ""]
    lines += [f"![{title}]({path.name})" for title, path in pictures]
    text = "\n".join(lines) + "\n"
    staged = {path.name: path for _, path in pictures}
    write_together({**{out / name: path.read_bytes() for name, path in staged.items()},
                    out / "results.json": json_text(results), out / "report.md": text,
                    out / "report.html": markdown_to_html(text, pictures[0][1].parent if pictures else out)})
    return out / "report.md"


def _schedule(budget: dict[str, Any]) -> str:
    """The budget's training schedule in words (``steps`` is a floor, ``epochs`` too when both)."""
    steps, epochs = budget.get("steps"), budget.get("epochs")
    if steps:
        more = f" and {epochs} epochs" if epochs and epochs > 1 else ""
        return f"at least {steps:,} gradient steps{more}"
    if epochs:
        return f"{epochs} epochs"
    return "the preset's schedule"


def _share(val_fraction: float) -> str:
    return "every transition" if not val_fraction else f"{1 - val_fraction:.0%} of the transitions"


def markdown_to_html(text: str, directory: Path) -> str:
    """The report's Markdown as one self-contained HTML page (CommonMark with tables, rendered by
    markdown-it-py), each picture of ``directory`` embedded as a data URI."""
    from html import escape

    from markdown_it import MarkdownIt

    def embed(match: re.Match) -> str:
        file = directory / match.group(2)
        if not file.is_file():
            return match.group(0)
        data = base64.b64encode(file.read_bytes()).decode()
        return f"![{match.group(1)}](data:image/png;base64,{data})"

    body = MarkdownIt("commonmark").enable("table").render(
        re.sub(r"!\[([^\]]*)\]\(([^)/]+\.png)\)", embed, text))
    title = escape(text.splitlines()[0].lstrip("# ")) if text else "persim report"
    return ("<!doctype html><html><head><meta charset='utf-8'><title>" + title + "</title>"
            "<style>body{font-family:sans-serif;max-width:1250px;margin:auto}table{border-collapse:"
            "collapse;font-size:13px}td,th{border:1px solid #ccc;padding:2px 6px}img{max-width:100%}"
            "</style></head><body>\n" + body + "</body></html>\n")
