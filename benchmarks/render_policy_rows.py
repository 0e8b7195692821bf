"""One table of every committed policy row (``benchmarks/results/policy/<name>.json`` from
``policy_rows.py``; the ``select-*`` runs excluded): returns on the test agents beside the paper's
PerSim mean, the units 5-9 alongside, and the decision cost against the planner's, as the cells
record them.

    python benchmarks/render_policy_rows.py      # benchmarks/results/policy/summary.md
"""

from __future__ import annotations

import json
from pathlib import Path

from persim_core.files import write_text_atomic
from persim_core.tables import format_table

RESULTS = Path(__file__).parent / "results" / "policy"


def render() -> str:
    """The summary's Markdown, from the cells."""
    rows = []
    for file in sorted(RESULTS.glob("*.json")):
        if file.name.startswith("select-") or file.name.startswith("true-env-"):
            continue
        r = json.loads(file.read_text())
        s, units = r["summary"], {u["unit"]: u for u in r["results"]}
        test = [units[u] for u in range(5)]
        cells = " ".join(f"{u['mean_return']:.0f}" for u in test)
        paper = " ".join("-" if u.get("paper_persim") is None else f"{u['paper_persim']:g}" for u in test)
        published = sum(u.get("paper_persim") is not None for u in test)
        rows.append([r["env_id"].removeprefix("Hetero").removesuffix("-v0"), Path(r["model"]).name,
                     f"{r['algo']} ({r['recipe']})",
                     "one for all 500 (agent features)" if r["agent_features"] else "one per agent",
                     f"{r['num_timesteps'] / 1e6:.2f} M / {r['gradient_updates']:,}",
                     f"{r['train_seconds']:.0f}", cells, paper,
                     f"{s['at_or_above_paper']}/{published}" if published else "-",
                     f"{s['mean_test_agents']:.1f}", f"{s['mean_units_5_9']:.1f}",
                     f"{100 * s['relative_gap']:.0f} %",
                     f"{s['decision_ms_policy']:.2f} / {s['decision_ms_planner']:.0f}",
                     f"{s['cost_ratio']:.4f}", f"[{file.stem}]({file.stem}.md)"])
    head = ["env", "simulator", "policy", "policies", "sim. steps / updates (each)", "train s",
            "return, test agents 0-4", "paper PerSim (MPC)", "at or above", "mean 0-4", "mean 5-9", "gap",
            "ms: policy / planner", "cost ratio", "cell"]
    text = ("# Policies trained only in the learned simulator\n\n"
            "`python benchmarks/render_policy_rows.py` (from the cells beside it; settings chosen on "
            "units 10-19: [selection.md](selection.md)). Returns are means over the real-env episodes "
            "each cell records; the planner is the paper's (random shooting 1000 x 50 for discrete "
            "actions, iCEM for box actions), timed in the same run as the policy.\n\n"
            + format_table(head, rows) + "\n")
    return text


def main() -> None:
    text = render()
    write_text_atomic(RESULTS / "summary.md", text)
    print(text)


if __name__ == "__main__":
    main()
