"""persim reproduce: the whole pipeline end to end on a tiny budget."""

import json

import pytest

import persim_gym
from persim_agent.reproduce import BUDGETS, Budget, reproduce


def test_reproduce_writes_a_report_with_tables_and_pictures(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    tiny = Budget(("random",), None, 4, 1, {"num_sequences": 32, "horizon": 5}, epochs=2)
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
    assert {"paper_rmse", "clean_rmse", "paper_r2_median"} <= set(persim["units"][0])
    html = (tmp_path / "out" / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 2
    # one HTML row per table row: header + 10 (5 units x PerSim and pooled), 13 cells each
    assert html.count("<table>") == 1 and html.count("<tr>") == 11
    assert html.count("<td>") == 10 * 13 and html.count("<th>") == 13
    assert (tmp_path / "out" / "models" / "random-persim" / "simulator.pt").exists()


def test_budgets_cover_every_environment():
    for mode in ("quick", "full"):
        assert set(BUDGETS[mode]) == {f.env_id for f in persim_gym.families()}
    assert BUDGETS["full"]["HeteroCartPole-v0"].epochs == 300  # the paper's schedule


def test_reward_repetitions_are_summarised_as_the_appendix_does():
    from types import SimpleNamespace

    import numpy as np

    from persim_agent.reproduce import _returns

    r = SimpleNamespace(returns=[1.0, 3.0, 5.0, 7.0, 9.0, 11.0], mean=6.0, std=3.4)
    out = _returns(r, 3)
    assert out["repetition_means"] == [2.0, 6.0, 10.0] and out["mean_return"] == 6.0
    assert out["std_return"] == pytest.approx(float(np.std([2.0, 6.0, 10.0])))
    assert _returns(r, 1) == {"mean_return": 6.0, "std_return": 3.4}
    assert BUDGETS["full"]["HeteroHalfCheetah-v0"].reward_repetitions == 5
