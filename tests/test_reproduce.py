"""persim reproduce: the whole pipeline end to end on a tiny budget."""

import json

import pytest

import persim_gym
from persim_agent.reproduce import BUDGETS, Budget, reproduce


def test_reproduce_writes_a_report_with_tables_and_pictures(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    tiny = Budget(("random",), None, 4, 1, {"candidates": 32, "horizon": 5}, epochs=2)
    report = reproduce("HeteroCartPole-v0", out=tmp_path / "out", progress=False, budget=tiny)
    text = report.read_text()
    assert "persim/cartpole/random-v0" in text and "paper PerSim" in text and "0.014" in text
    assert "RMSE (paper protocol)" in text and "RMSE (clean)" in text
    res = json.loads((tmp_path / "out" / "results.json").read_text())
    cell = res["datasets"]["random"]
    assert set(cell["models"]) == {"persim", "pooled"} and len(cell["true_env_mpc"]) == 5
    assert all(len(m["units"]) == 5 for m in cell["models"].values())
    persim = cell["models"]["persim"]
    assert persim["training"]["epochs_trained"] == 2 and persim["protocols"]["paper"]["test_epsilon"] == 0.9
    u = persim["units"][0]
    assert {"rmse", "r2_median", "episodes_scored"} <= set(u["paper"]) and set(u["paper"]) == set(u["clean"])
    assert u["episodes"] == 1 and u["mean_return"] is not None
    assert "(1 episode)" in text and "± 0.0" not in text        # one episode has no spread
    assert "paper RMSE" in text and "paper R²" in text and "paper true env + MPC" in text
    assert "**Verdict:** PerSim predicts better than pooled on" in text
    assert "Provenance: persim" in text and "torch" in text and res["provenance"]["machine"]["cpu"]
    assert "| datasets | random |" in text and "| training | 2 epochs |" in text
    tables = _html_tables((tmp_path / "out" / "report.html").read_text())
    html = (tmp_path / "out" / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 3 and (tmp_path / "out" / "persim-vs-pooled.png").exists()
    budget, main = tables
    assert budget[0] == ["budget", "this run"] and ["datasets", "random"] in budget
    # header + 10 rows (5 units x PerSim and pooled), 13 cells each
    assert len(main) == 11 and all(len(r) == 13 for r in main) and main[0][4] == "paper RMSE"
    assert (tmp_path / "out" / "models" / "random-persim" / "simulator.pt").exists()
    _check_in_a_browser(tmp_path / "out" / "report.html", tables, tmp_path)
    # the twenty-fourth hostile run (F5): an interrupted rerun left the old report beside its new
    # pictures; the report, its pictures and results are replaced together or not at all
    from persim_agent import reproduce as module

    files = ["report.md", "report.html", "results.json", "prediction-random.png", "agent-factors-random.png",
             "persim-vs-pooled.png"]
    before = {f: (tmp_path / "out" / f).read_bytes() for f in files}

    def interrupted(*args):
        raise KeyboardInterrupt
    monkeypatch.setattr(module, "plot_persim_vs_pooled", interrupted)   # the last picture drawn
    with pytest.raises(KeyboardInterrupt):
        reproduce("HeteroCartPole-v0", out=tmp_path / "out", progress=False, budget=tiny, seed=1)
    assert {f: (tmp_path / "out" / f).read_bytes() for f in files} == before
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == sorted([*files, "models"])
    # F4: a directory where a report goes is refused before the work
    (tmp_path / "out2" / "report.md").mkdir(parents=True)
    with pytest.raises(FileExistsError, match="report.md is a directory, where persim writes a file"):
        reproduce("HeteroCartPole-v0", out=tmp_path / "out2", progress=False, budget=tiny)
    assert [p.name for p in (tmp_path / "out2").iterdir()] == ["report.md"]


def _check_in_a_browser(page, tables, tmp_path):
    """The report as a reader sees it: headless Chromium's DOM holds the same tables, and its
    screenshot is neither blank nor without the plots' colours. Skipped without a Chromium unless
    ``PERSIM_REQUIRE_BROWSER=1`` (CI, whose script installs one)."""
    import os
    import shutil
    import subprocess

    import matplotlib.image

    browser = next(filter(None, map(shutil.which, ("chromium", "chromium-browser", "google-chrome"))), None)
    if browser is None:
        if os.environ.get("PERSIM_REQUIRE_BROWSER") == "1":
            pytest.fail("PERSIM_REQUIRE_BROWSER=1 but no chromium on PATH")
        pytest.skip("no headless Chromium on PATH")
    flags = [browser, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
             f"--user-data-dir={tmp_path / 'chromium'}"]
    dom = subprocess.run([*flags, "--dump-dom", page.as_uri()], capture_output=True, text=True,
                         timeout=120).stdout
    assert _html_tables(dom) == tables
    shot = tmp_path / "report.png"
    subprocess.run([*flags, f"--screenshot={shot}", "--window-size=1280,4000", page.as_uri()],
                   capture_output=True, timeout=120, check=True)
    rgb = matplotlib.image.imread(shot)[..., :3]
    ink = (rgb.max(-1) < 0.5).mean()                      # text, rules, axes
    colour = ((rgb.max(-1) - rgb.min(-1)) > 0.3).mean()   # the plots' coloured lines and bars
    assert ink > 0.002 and colour > 0.0005, (ink, colour)


def _html_tables(html: str) -> list[list[list[str]]]:
    """Every table of an HTML page as rows of cell texts (the standard library's parser)."""
    from html.parser import HTMLParser

    class Tables(HTMLParser):
        def __init__(self):
            super().__init__()
            self.tables, self.cell = [], None

        def handle_starttag(self, tag, attrs):
            if tag == "table":
                self.tables.append([])
            elif tag == "tr":
                self.tables[-1].append([])
            elif tag in ("td", "th"):
                self.cell = ""

        def handle_endtag(self, tag):
            if tag in ("td", "th"):
                self.tables[-1][-1].append(self.cell.strip())
                self.cell = None

        def handle_data(self, data):
            if self.cell is not None:
                self.cell += data
    parser = Tables()
    parser.feed(html)
    return parser.tables


def test_budgets_cover_every_environment():
    for mode in ("quick", "full"):
        assert set(BUDGETS[mode]) == {f.env_id for f in persim_gym.families()}
    assert BUDGETS["full"]["HeteroCartPole-v0"].epochs == 300  # the paper's schedule


def test_reward_repetitions_are_summarised_as_the_appendix_does():
    import numpy as np

    from persim_agent.decisions import UnitReward
    from persim_agent.experiment import reward_record

    r = UnitReward(3, {"force": 10.0}, [1.0, 3.0, 5.0, 7.0, 9.0, 11.0], 0.01)
    out = reward_record(r, 3)
    assert out["repetition_means"] == [2.0, 6.0, 10.0] and out["mean_return"] == 6.0
    assert out["std_return"] == pytest.approx(float(np.std([2.0, 6.0, 10.0])))
    one = reward_record(r, 1)
    assert one["mean_return"] == 6.0 and one["std_return"] == pytest.approx(float(np.std(r.returns)))
    assert one["episodes"] == 6 and one["unit"] == 3 and "repetition_means" not in one
    assert BUDGETS["full"]["HeteroHalfCheetah-v0"].reward_repetitions == 5


def test_experiment_layer_builds_once_fits_once_and_writes_cells(tmp_path, monkeypatch):
    import torch

    from persim_agent import experiment
    from persim_gym import datasets

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    env = "HeteroCartPole-v0"
    ds = experiment.ensure_dataset(env, "random", units=6, dataset_id="persim/cartpole/tiny-v0",
                                   progress=False)
    stamp = datasets.get_dataset_path(ds).stat().st_mtime_ns
    assert experiment.ensure_dataset(env, "random", units=6, dataset_id=ds) == ds
    assert datasets.get_dataset_path(ds).stat().st_mtime_ns == stamp   # not rebuilt
    path = experiment.model_dir(tmp_path / "runs", env, "random")
    assert path.name == "cartpole-random-persim"
    fitted = experiment.fit_or_load(path, ds, epochs=1, progress=False)
    loaded = experiment.fit_or_load(path, ds, epochs=5, progress=False)   # the saved one, as is
    assert loaded.training_summary()["epochs_trained"] == 1
    weights = zip(fitted.model.state_dict().values(), loaded.model.state_dict().values())
    assert all(torch.equal(a, b) for a, b in weights)
    refit = experiment.fit_or_load(path, ds, "pooled", reuse=False, epochs=2, progress=False)
    assert refit.kind == "pooled" and refit.training_summary()["epochs_trained"] == 2
    # the twelfth hostile run: a saved model of another kind (or dataset) was handed back as asked for
    with pytest.raises(ValueError, match=f"holds a pooled model of {ds}, not the persim model of {ds}"):
        experiment.fit_or_load(path, ds, "persim", epochs=1, progress=False)
    cell = experiment.write_cell(tmp_path / "cells", "one", {"units": [1, 2]})
    assert json.loads(cell.read_text()) == {"units": [1, 2]} and len(list(cell.parent.iterdir())) == 1


def test_the_committed_policy_summary_is_what_its_cells_give():
    """docs/results.md quotes benchmarks/results/policy/summary.md: regenerated from the cells,
    it must not have drifted from them."""
    import sys
    from pathlib import Path

    bench = Path(__file__).parents[1] / "benchmarks"
    sys.path.insert(0, str(bench))
    try:
        from render_policy_rows import render
    finally:
        sys.path.remove(str(bench))
    assert render() == (bench / "results" / "policy" / "summary.md").read_text()
