"""MOReL-P / MOReL-A (persim_agent.morel): the pessimistic MDP's threshold and halting, a policy
trained inside it and scored on the real env, from Python and from `persim policy train`."""

import json

import numpy as np
import pytest
from conftest import small_cartpole_run

from persim_agent import api, morel
from persim_agent.sim_env import PersonalizedSimEnv
from persim_gym import datasets


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    mp, _, path, sim = small_cartpole_run(tmp_path_factory, ensemble=3)
    yield path, sim, datasets.load_transitions(sim.dataset_id)
    mp.undo()


def test_own_data_is_one_trajectory_and_disagreement_is_the_envs_measure(run):
    path, sim, data = run
    own = morel.own_data(data, 2)
    assert set(own.unit) == {2} and len(own) == int((data.unit == 2).sum()) and own.units == data.units
    np.testing.assert_array_equal(own.obs, data.obs[data.unit == 2])
    scale = morel.data_disagreement(sim, data)
    # the env reports the same measure: from a dataset state and action it never exceeds the max
    env = PersonalizedSimEnv(path, unit=2, member="mean", start="dataset")
    env.reset(seed=0)
    env.unwrapped._obs = data.obs[0].astype(np.float64)
    _, _, _, _, info = env.step(int(data.action[0]))
    assert 0 < info["disagreement"] <= scale + 1e-9
    with pytest.raises(ValueError, match="unit must be in 0..39, got 40"):
        morel.own_data(data, 40)


def test_halting_truncates_and_charges_the_penalty(run):
    path, sim, data = run
    env = PersonalizedSimEnv(path, unit=0, max_disagreement=1e-9, halt_penalty=5.0)
    env.reset(seed=0)
    _, reward, term, trunc, info = env.step(0)
    assert trunc and not term and reward == pytest.approx(1.0 - 5.0) and info["disagreement"] > 1e-9
    calm = PersonalizedSimEnv(path, unit=0, max_disagreement=1e6, halt_penalty=5.0)
    calm.reset(seed=0)
    assert calm.step(0)[1] == 1.0
    with pytest.raises(ValueError, match="halt_penalty is charged when max_disagreement halts"):
        PersonalizedSimEnv(path, unit=0, halt_penalty=1.0)
    with pytest.raises(ValueError, match="halt_penalty must be a number in"):
        PersonalizedSimEnv(path, unit=0, max_disagreement=1.0, halt_penalty=-1)


def test_morel_a_trains_on_the_agents_own_trajectory_and_scores_on_the_real_env(run, tmp_path):
    _, _, data = run
    own = morel.own_data(data, 1)
    model = tmp_path / "own"
    api.fit(own, "pooled", steps=200, val_fraction=0.0, ensemble=3, progress=False,
            dataset_id="persim/cartpole/random-v0").save(model)
    card = morel.train_morel(model, 1, "ppo", 256, tmp_path / "pi.zip", kappa=3.0, data=own,
                             eval_episodes=2)
    m = card["morel"]
    assert m["data_transitions"] == len(own) and m["threshold"] == pytest.approx(3 * m["data_disagreement"])
    assert card["simulator_options"]["max_disagreement"] == m["threshold"]
    assert card["real_return_mean"] >= 8 and card["params"].items() >= data.units[1].items()
    assert json.loads((tmp_path / "pi.json").read_text())["morel"] == m
    again = morel.train_morel(model, 1, "ppo", 8, tmp_path / "pi2.zip", data=own, eval_episodes=1,
                              scale=m["data_disagreement"])   # measured once, shared by units
    assert again["morel"]["threshold"] == m["threshold"]
    with pytest.raises(ValueError, match="kappa must be a positive number, got 0"):
        morel.train_morel(model, 1, "ppo", 8, tmp_path / "x.zip", kappa=0, data=own)


def test_policy_train_cli_with_morel_kappa(run, tmp_path, capsys):
    from persim_agent.cli import main

    path = run[0]
    out = tmp_path / "morel.zip"
    assert main(["policy", "train", "--model", str(path), "--units", "0", "--algo", "ppo", "--steps",
                 "128", "--out", str(out), "--episodes", "1", "--morel-kappa", "3"]) == 0
    text = capsys.readouterr().out
    assert "MOReL: halting above" in text and "3 x the largest disagreement" in text and out.exists()
    assert main(["policy", "train", "--model", str(path), "--units", "0", "--algo", "ppo", "--steps",
                 "8", "--out", str(tmp_path / "b.zip"), "--morel-kappa", "3",
                 "--max-disagreement", "1"]) == 2
    assert "not both" in capsys.readouterr().err
