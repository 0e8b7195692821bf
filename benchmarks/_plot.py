"""Picture helpers the benchmark scripts share: a headless figure, grouped bars, saving."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from persim_core.files import save_figure_atomic


def figure(cols: int = 1, size: tuple[float, float] = (8, 3.6)):
    """``(fig, axes)`` on the headless Agg backend; ``axes`` is one Axes when ``cols == 1``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.subplots(1, cols, figsize=size)


def save(fig, out: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    save_figure_atomic(fig, out, dpi=110)
    plt.close(fig)
    return out


def grouped_bars(ax, groups: Sequence[str], series: Mapping[str, Sequence[float]],
                 errors: Mapping[str, Sequence[float]] | None = None, log: bool = False) -> None:
    """One bar per series inside each group; NaN values leave a gap."""
    width = 0.8 / max(len(series), 1)
    x = np.arange(len(groups))
    for i, (label, values) in enumerate(series.items()):
        err = None if errors is None else errors.get(label)
        ax.bar(x + (i - (len(series) - 1) / 2) * width, values, width, yerr=err, label=label, capsize=2)
    ax.set_xticks(x, groups, fontsize=7)
    if log:
        ax.set_yscale("log")
    ax.tick_params(labelsize=7)
    ax.legend(fontsize=6)
