"""docs/results.md is what benchmarks/render_results.py makes of the committed cells, and every
figure in the README's results section is one that page prints (no training: JSON only)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "benchmarks"
#: the README sections whose figures must come from the rendered page
CHECKED = ("## Results in one screen",)
_NUM = r"[-−]?(?:\d{1,3}(?:,\d{3})+|\d+)(?:\.\d+)?x?"
#: a figure: a number, or numbers joined by spaces, "-", "/" or " of " (a run, a range, a count)
FIGURE = re.compile(rf"(?<![\w.\-/]){_NUM}(?:(?:\s+of\s+|\s*[-–/]\s*|[ \t]+){_NUM})*(?!\w|\.\d)")


@pytest.fixture(scope="module")
def renderer() -> ModuleType:
    sys.path.insert(0, str(BENCH))
    try:
        import render_results
    finally:
        sys.path.remove(str(BENCH))
    return render_results


@pytest.fixture(scope="module")
def page(renderer: ModuleType) -> str:
    return renderer.render()


def normalise(text: str) -> str:
    """One spelling per figure: no thousands commas, "a of b" as "a/b", table cells as runs."""
    text = re.sub(r"(?<=\d),(?=\d{3}\b)", "", text.replace("−", "-").replace("–", "-"))
    text = re.sub(r"(?<=\d) of (?=-?\d)", "/", text.replace("|", " "))
    return re.sub(r"\s+", " ", text)


def figures(markdown: str) -> list[str]:
    """The figures of some Markdown, outside code spans and link targets."""
    prose = re.sub(r"`[^`]*`|\]\([^)]*\)", " ", markdown)
    return [normalise(m.group()) for m in FIGURE.finditer(normalise(prose))]


def printed(figure: str, page: str) -> bool:
    return re.search(rf"(?<![\w.\-/]){re.escape(figure)}(?!\w|\.\d|/\d)", normalise(page)) is not None


def section(markdown: str, heading: str) -> str:
    start = markdown.index(heading + "\n")
    end = markdown.find("\n## ", start + len(heading))
    return markdown[start:end if end >= 0 else None]


def test_the_committed_results_page_is_what_the_cells_give():
    """`--check` against the committed docs/results.md: regenerate it when a cell changes."""
    run = subprocess.run([sys.executable, str(BENCH / "render_results.py"), "--check"], cwd=ROOT,
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr


def test_check_mode_names_a_stale_page_in_one_line(renderer, page, tmp_path, monkeypatch, capsys):
    doc = tmp_path / "results.md"
    doc.write_text(page.replace("45/60", "46/60", 1))
    monkeypatch.setattr(renderer, "DOC", doc)
    monkeypatch.setattr(sys, "argv", ["render_results.py", "--check"])
    with pytest.raises(SystemExit) as stopped:
        renderer.main()
    message = str(stopped.value.code)
    assert "is stale: 1 line differs" in message and "\n" not in message
    assert doc.read_text() != page   # check mode writes nothing
    doc.write_text(page)
    renderer.main()
    assert "is up to date" in capsys.readouterr().out


def test_every_readme_results_figure_is_one_the_page_prints(page):
    readme = (ROOT / "README.md").read_text()
    found = [f for heading in CHECKED for f in figures(section(readme, heading))]
    assert len(found) > 30   # the extraction still sees the section's figures
    assert [f for f in found if not printed(f, page)] == []


def test_a_hand_edited_figure_is_caught(page):
    assert printed("27/30", "cells give 27/30") and not printed("29/30", "cells give 27/30")
    assert figures("on **29 of 30** agents, `--steps 2000`, 2,000 gradient steps, pure-eps20") == \
        ["29/30", "2000"]
    assert figures("| CartPole | 5/5 | 0/5 |") == ["5/5 0/5"]
    assert not printed("1288 2470 6744 489 2433", page) and printed("1288 2470 6744 489 2432", page)


def test_links_into_the_page_name_its_headings(page):
    """README's and docs' `results.md#anchor` links land on a heading the renderer writes."""
    anchors = {re.sub(r"[^\w\- ]", "", h.lower()).replace(" ", "-")
               for h in re.findall(r"^#+ (.+)$", page, re.M)}
    linked = {a for f in [ROOT / "README.md", *(ROOT / "docs").glob("*.md")]
              for a in re.findall(r"results\.md#([\w-]+)", f.read_text())}
    assert linked and linked <= anchors, linked - anchors


def test_the_prose_quotes_no_figure_of_its_own(renderer):
    """Hand-written prose holds figures only as {placeholders} filled from the cells (or in code)."""
    for name, text in renderer.PROSE.items():
        assert not re.search(r"[0-9]", re.sub(r"\{[^}]*\}|`[^`]*`", "", text)), name
