"""Policy files are data: loading one never runs code from it."""

import base64
import json
import pickle
import zipfile

import numpy as np
import pytest

from persim_agent.cli import main
from persim_gym.policies import load_policy, load_weights, policy_path


class _Payload:
    """Unpickling this creates the file ``marker``: proof that code from the file ran."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def crafted_zip(path, marker):
    """An SB3-shaped zip whose pickled ``data`` entry would write ``marker`` when loaded."""
    payload = base64.b64encode(pickle.dumps(_Payload(marker))).decode()
    data = {"policy_class": {":type:": "<class 'abc.ABCMeta'>", ":serialized:": payload}}
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("data", json.dumps(data))
        z.writestr("_stable_baselines3_version", "2.9.2")
    return path


def test_the_crafted_zip_does_run_code_when_sb3_loads_it(tmp_path):
    from stable_baselines3.common.save_util import load_from_zip_file

    marker = tmp_path / "pwned"
    try:
        load_from_zip_file(crafted_zip(tmp_path / "evil.zip", marker), device="cpu")
    except Exception:
        pass
    assert marker.exists()   # the payload is live: the checks below can fail


@pytest.fixture
def cartpole_model(tmp_path, monkeypatch):
    from persim_agent import api
    from persim_gym import datasets

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    datasets.build("HeteroCartPole-v0", "random", 10, seed=0, progress=False)
    sim = api.fit(datasets.load_transitions("persim/cartpole/random-v0"), progress=False, epochs=1,
                  ensemble=1, dataset_id="persim/cartpole/random-v0")
    sim.save(tmp_path / "sim")
    return tmp_path / "sim"


def test_persim_never_runs_code_from_a_policy_file(tmp_path, cartpole_model, capsys):
    marker = tmp_path / "pwned"
    evil = crafted_zip(tmp_path / "evil.zip", marker)
    # a bare SB3 zip is refused without --trust-policy-file
    assert main(["eval", "reward", "--model", str(cartpole_model), "--planner", "sb3", "--policy",
                 str(evil), "--units", "0", "--episodes", "1"]) == 2
    assert "--trust-policy-file" in capsys.readouterr().err and not marker.exists()
    # with a card naming an algorithm only its weights are read: refused, nothing run
    evil.with_suffix(".json").write_text(json.dumps({"algo": "ppo"}))
    assert main(["eval", "reward", "--model", str(cartpole_model), "--planner", "sb3", "--policy",
                 str(evil), "--units", "0", "--episodes", "1"]) == 2
    assert "holds no ppo MlpPolicy weights" in capsys.readouterr().err and not marker.exists()
    # fine-tuning from it reads weights only too
    with pytest.raises(ValueError, match="holds no dqn MlpPolicy weights"):
        load_weights(evil, "HeteroCartPole-v0", "dqn")
    assert main(["behaviour", "train", "--env", "HeteroCartPole-v0", "--which", "0", "--init",
                 str(tmp_path / "missing.zip"), "--out", str(tmp_path)]) == 2
    assert "--init " + str(tmp_path / "missing.zip") + ": no such policy file" in capsys.readouterr().err
    assert not marker.exists()


def test_shipped_policies_load_from_weights_and_act_as_saved():
    import stable_baselines3 as sb3

    path = policy_path("HeteroCartPole-v0", "test")
    ours = load_policy("HeteroCartPole-v0", "test")
    theirs = sb3.DQN.load(path, device="cpu")  # our own file: SB3's loader as the reference
    obs = np.random.default_rng(0).uniform(-0.2, 0.2, (500, 4)).astype(np.float32)
    assert np.array_equal(ours.predict(obs, deterministic=True)[0],
                          theirs.predict(obs, deterministic=True)[0])


def test_atomic_writes_leave_no_temporary_and_the_usual_permissions(tmp_path):
    import os

    from persim_gym.files import atomic_target, write_json_atomic

    out = write_json_atomic(tmp_path / "a.json", {"x": 1})
    umask = os.umask(0)
    os.umask(umask)
    assert json.loads(out.read_text()) == {"x": 1} and (out.stat().st_mode & 0o777) == 0o666 & ~umask
    with pytest.raises(RuntimeError):
        with atomic_target(tmp_path / "b.bin") as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("killed mid-write")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]
