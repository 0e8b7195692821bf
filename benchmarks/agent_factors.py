"""Agent factors in pictures (appendix F.3): a PCA of each unit's learned agent factor, coloured
by each covariate, and how linearly the covariates can be read off the factors (R^2).

    python benchmarks/agent_factors.py runs/reproduce/cartpole-random-persim [...]

Writes benchmarks/results/agent-factors-<model dir name>.png and prints the R^2 table.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from persim_agent import PersonalizedSimulator
from persim_agent.evaluation import plot_agent_factors
from persim_core.tables import format_table

RESULTS = Path(__file__).parent / "results"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("models", nargs="+")
    args = parser.parse_args()
    rows = []
    for path in args.models:
        sim = PersonalizedSimulator.load(path)
        _, r2, share = plot_agent_factors(sim, RESULTS / f"agent-factors-{Path(path).name}.png")
        rows += [[Path(path).name, name, f"{v:.3f}", f"{share:.2f}"] for name, v in r2.items()]
    print(format_table(["model", "covariate", "R² (linear, from factors)", "variance in 2 PCs"], rows))


if __name__ == "__main__":
    main()
