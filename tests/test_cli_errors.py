"""Bad command lines get one line naming the flag and what is allowed (exit 2), before any work."""

import pytest

from persim_agent.cli import main

CASES = [
    (["eval", "predict", "--model", "m", "--episodes", "0"],
     "argument --episodes: must be an integer >= 1, got '0'"),
    (["eval", "predict", "--model", "m", "--horizon", "-3"],
     "argument --horizon: must be an integer >= 1, got '-3'"),
    (["eval", "reward", "--model", "m", "--seed", "-1"],
     "argument --seed: must be an integer >= 0, got '-1'"),
    (["--threads", "0", "envs"], "argument --threads: must be an integer >= 1, got '0'"),
    (["eval", "reward", "--model", "m", "--units", "a,b"],
     "argument --units: must be comma-separated unit ids"),
    (["train", "--dataset", "d", "--out", "o", "--patience", "-2"],
     "argument --patience: must be an integer >= 0"),
    (["train", "--dataset", "d", "--out", "o", "--steps", "0"], "argument --steps: must be an integer >= 1"),
    (["data", "build", "--env", "HeteroCartPole-v0", "--policy", "random", "--agents", "0"],
     "argument --agents: must be an integer >= 1"),
    (["eval", "predict", "--model", "m", "--protocol", "strict"],
     "argument --protocol: invalid choice: 'strict'"),
    (["policy", "train", "--model", "m", "--unit", "0", "--algo", "ppo", "--steps", "8", "--out", "o.zip",
      "--episodes", "0"], "argument --episodes: must be an integer >= 1, got '0'"),
    (["behaviour", "train", "--env", "HeteroCartPole-v0", "--steps", "-5"],
     "argument --steps: must be an integer >= 1"),
    (["eval", "reward", "--model", "m", "--iterations", "-1"],
     "argument --iterations: must be an integer >= 0"),
]


@pytest.mark.parametrize("argv, message", CASES, ids=[" ".join(a[:3]) + " " + a[-2] for a, _ in CASES])
def test_bad_flags_get_one_line(argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert e.value.code == 2 and message in err


def test_train_refuses_to_overwrite_a_model_without_force(tmp_path, capsys):
    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "simulator.pt").write_bytes(b"x")
    assert main(["train", "--dataset", "persim/cartpole/random-v0", "--out", str(tmp_path / "m")]) == 2
    assert "already holds a simulator; pass --force to replace it" in capsys.readouterr().err
    (tmp_path / "f").write_text("")
    assert main(["train", "--dataset", "persim/cartpole/random-v0", "--out", str(tmp_path / "f")]) == 2
    assert "is a file; give a directory" in capsys.readouterr().err
