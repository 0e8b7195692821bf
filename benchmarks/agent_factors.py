"""Agent factors in pictures (appendix F.3): a PCA of each unit's learned agent factor, coloured
by each covariate, and how linearly the covariates can be read off the factors (R^2).

    python benchmarks/agent_factors.py runs/reproduce/cartpole-random-persim [...]

Writes benchmarks/results/agent-factors-<model dir name>.png and prints the R^2 table.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from persim_agent import PersonalizedSimulator
from persim_gym import family
from persim_gym.tables import format_table

RESULTS = Path(__file__).parent / "results"


def factors(sim: PersonalizedSimulator, member: int = 0) -> np.ndarray:
    """The (units, r) agent factors of one member."""
    if sim.kind != "persim":
        raise ValueError(f"{sim.kind} models have no agent factors")
    return (sim.model.unit_table[member] + sim.model.unit_bias[member]).detach().cpu().numpy()


def linear_r2(x: np.ndarray, y: np.ndarray) -> float:
    xx = np.c_[x, np.ones(len(x))]
    coef, *_ = np.linalg.lstsq(xx, y, rcond=None)
    return float(1 - ((xx @ coef - y) ** 2).sum() / ((y - y.mean()) ** 2).sum())


def main() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("models", nargs="+")
    args = parser.parse_args()
    rows = []
    for path in args.models:
        sim = PersonalizedSimulator.load(path)
        fam = family(sim.env_id)
        u = factors(sim)
        centred = u - u.mean(0)
        _, sv, vt = np.linalg.svd(centred, full_matrices=False)
        xy = centred @ vt[:2].T
        covs = fam.covariates
        fig, axes = plt.subplots(1, len(covs), figsize=(4 * len(covs), 3.4), squeeze=False)
        for ax, c in zip(axes[0], covs):
            vals = np.array([unit[c] for unit in sim.units])
            sc = ax.scatter(xy[:, 0], xy[:, 1], c=vals, s=9, cmap="viridis")
            fig.colorbar(sc, ax=ax, label=c)
            ax.set_xlabel("PC 1")
            ax.set_ylabel("PC 2")
            r2 = linear_r2(u, vals)
            ax.set_title(f"coloured by {c} (linear R² from factors {r2:.2f})", fontsize=8)
            rows.append([Path(path).name, c, f"{r2:.3f}", f"{(sv[:2] ** 2).sum() / (sv ** 2).sum():.2f}"])
        fig.suptitle(f"{sim.env_id}: learned agent factors of {len(sim.units)} units "
                     f"({sim.dataset_id}, rank {sim.preset.rank})", fontsize=9)
        fig.tight_layout()
        RESULTS.mkdir(parents=True, exist_ok=True)
        fig.savefig(RESULTS / f"agent-factors-{Path(path).name}.png", dpi=110)
        plt.close(fig)
    print(format_table(["model", "covariate", "R² (linear, from factors)", "variance in 2 PCs"], rows))


if __name__ == "__main__":
    main()
