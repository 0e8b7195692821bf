"""Hostile inputs to ``persim policy train``, its checkpoints and cards, and to datasets: each is
refused with one line naming the file or argument, before any work or output."""

import os
from pathlib import Path

import pytest

from persim_agent.cli import main


def _policy_train(model: Path, out: str, *extra: str) -> list[str]:
    return ["policy", "train", "--model", str(model), "--units", "0", "--steps", "64",
            "--episodes", "1", "--out", out, *extra]


def test_policy_train_out_inside_the_datasets_root_is_refused(cartpole_model, capsys):
    root = Path(os.environ["MINARI_DATASETS_PATH"])
    out = root / "persim" / "cartpole" / "random-v0" / "pol"
    assert main(_policy_train(cartpole_model, str(out), "--algo", "ppo", "--set", "n_steps=64")) == 2
    err = capsys.readouterr().err
    assert "--out" in err and "inside the Minari datasets root" in err and err.count("\n") == 1
    assert not out.exists()


def test_policy_train_empty_out_and_refused_runs_leave_no_output(cartpole_model, tmp_path, capsys,
                                                                 monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(_policy_train(cartpole_model, "", "--algo", "ppo")) == 2
    assert "--out is empty" in capsys.readouterr().err and not list(tmp_path.iterdir())
    assert main(_policy_train(cartpole_model, str(tmp_path / "a"))) == 2
    assert "--algo" in capsys.readouterr().err
    assert main(_policy_train(cartpole_model, str(tmp_path / "b"), "--algo", "ppo", "--resume")) == 2
    assert "no checkpoint policy.ckpt.pt" in capsys.readouterr().err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


@pytest.mark.parametrize("setting, field", [
    ("learning_rate=NaN", "learning_rate"), ("learning_rate=abc", "learning_rate"),
    ("n_steps=1", "n_steps"), ("batch_size=0", "batch_size"), ("gamma=2", "gamma"),
    ('policy_kwargs={"net_arch": [100000, 100000]}', "net_arch")])
def test_policy_train_hyperparameters_are_checked_before_sb3_builds_its_model(
        cartpole_model, tmp_path, capsys, setting, field):
    assert main(_policy_train(cartpole_model, str(tmp_path / "p"), "--algo", "ppo", "--set", setting)) == 2
    err = capsys.readouterr().err
    assert err.startswith("persim: error: hyperparameters: ") and field in err and err.count("\n") == 1
    assert "Traceback" not in err and not (tmp_path / "p").exists()


def test_policy_train_n_envs_beyond_memory_is_refused_before_allocating(cartpole_model, tmp_path, capsys):
    assert main(_policy_train(cartpole_model, str(tmp_path / "p"), "--algo", "ppo",
                              "--n-envs", str(10**9))) == 2
    err = capsys.readouterr().err
    assert err.startswith("persim: error: n_envs=1000000000 would need about") and err.count("\n") == 1
