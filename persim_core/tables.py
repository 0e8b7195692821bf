"""Plain-text tables for the command line."""

from __future__ import annotations

from collections.abc import Sequence


def format_table(headers: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """A Markdown-style table (readable in a terminal, pasteable into a README)."""
    cells = [[str(h) for h in headers]] + [[_fmt(c) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(headers))]
    line = lambda r: "| " + " | ".join(c.ljust(w) for c, w in zip(r, widths)) + " |"  # noqa: E731
    return "\n".join([line(cells[0]), "|" + "|".join("-" * (w + 2) for w in widths) + "|"]
                     + [line(r) for r in cells[1:]])


def format_return(mean: float, std: float, episodes: int, repetitions: int = 1) -> str:
    """A return with its spread and what it is over: ``174.0 (1 episode)``, ``181.2 ± 9.1 (20
    episodes)``, or over repetitions' means ``181.2 ± 2.0 (5 x 20 episodes)``."""
    if episodes <= 1:
        return f"{mean:.1f} (1 episode)"
    over = (f"{repetitions} x {episodes // repetitions} episodes" if repetitions > 1
            else f"{episodes} episodes")
    return f"{mean:.1f} ± {std:.1f} ({over})"


def _fmt(x: object) -> str:
    if isinstance(x, float):
        return f"{x:.4g}"
    return str(x)
