"""Unseen agents: agent factors from covariates or from a few steps of experience."""

import shutil

import gymnasium as gym
import numpy as np
import pytest
import torch

import persim_agent  # noqa: F401  (registers PersonalizedSim-v0)
from persim_agent import api, latent
from persim_agent.planning import MPCAgent, RandomShooting
from persim_gym import datasets

from test_model import _proposition_1_system  # noqa: E402


@pytest.fixture(scope="module")
def synthetic_sim():
    data = _proposition_1_system(n_units=30)
    g = np.random.default_rng(0).uniform(0.2, 2.0, 30)
    sim = api.fit(data, "persim", progress=False, rank=3, epochs=60, ensemble=2, batch_size=128)
    lo, hi = 0.0001, 0.0035  # g mapped onto MountainCar's gravity range as the covariate
    sim.units = [{"gravity": float(lo + (gi - 0.2) / 1.8 * (hi - lo))} for gi in g]
    return sim, data


def test_covariate_map_predicts_factors_of_held_out_units(synthetic_sim):
    sim, _ = synthetic_sim
    cmap = latent.fit_covariate_map(sim, fraction=0.5, seed=0)
    assert len(cmap.train_units) == 15
    factors = latent.unit_factors(sim)
    held = [i for i in range(30) if i not in cmap.train_units]
    err = np.mean([float((cmap(sim.units[i]) - factors[:, i]).pow(2).mean()) for i in held])
    assert err < 0.1 * float(factors.var())


def test_factors_inferred_from_experience_improve_with_k(synthetic_sim):
    sim, data = synthetic_sim
    factors = latent.unit_factors(sim)
    unit = 7
    mask = data.unit == unit
    errs = []
    for k in (5, 100):
        u = latent.infer_factors(sim, data.obs[mask][:k], data.action[mask][:k], data.next_obs[mask][:k])
        errs.append(float((u - factors[:, unit]).pow(2).mean()))
    assert errs[1] < errs[0] and errs[1] < 0.05 * float(factors.var())
    assert all(p.requires_grad for p in sim.model.parameters())  # encoders unfrozen afterwards


def test_unseen_agent_in_personalized_sim_env_and_mpc(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    datasets.build("HeteroCartPole-v0", "random", 30, seed=0, progress=False)
    sim = api.fit(datasets.load_transitions("persim/cartpole/random-v0"), progress=False, epochs=2,
                  ensemble=2)
    sim.save(tmp_path / "m")
    latent.fit_covariate_map(sim, fraction=0.5, epochs=50).save(tmp_path / "m")
    env = gym.make("PersonalizedSim-v0", model=str(tmp_path / "m"), params={"force": 7.5, "length": 0.4})
    assert env.unwrapped.params["force"] == 7.5
    obs, _ = env.reset(seed=0)
    assert env.step(1)[0].shape == (4,)
    new = latent.add_agent(sim, {"force": 7.5, "length": 0.4}, torch.zeros(2, sim.preset.rank))
    assert new == 30 and sim.units[30] == {"force": 7.5, "length": 0.4}
    assert MPCAgent(sim, new, RandomShooting(candidates=32, horizon=5)).act(obs) in (0, 1)
    with pytest.raises(ValueError, match="exactly one of unit"):
        gym.make("PersonalizedSim-v0", model=str(tmp_path / "m"), unit=0, params={"force": 3.0})
    with pytest.raises(ValueError, match=r"factors must have shape \(2, 5\)"):
        latent.add_agent(sim, {"force": 3.0}, torch.zeros(3))
    with pytest.raises(FileNotFoundError, match="no covariate map"):
        latent.CovariateMap.load(tmp_path)


def test_cli_fits_the_covariate_map_and_evaluates_unseen_agents(tmp_path, monkeypatch, capsys):
    from persim_agent.cli import main

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    datasets.build("HeteroCartPole-v0", "random", 30, seed=0, progress=False)
    m = tmp_path / "m"
    api.train("persim/cartpole/random-v0", m, epochs=2, ensemble=2)
    assert main(["eval", "predict", "--model", str(m), "--params", "force=7.5"]) == 2
    assert "no covariate map" in capsys.readouterr().err
    assert main(["latent", "fit", "--model", str(m), "--fraction", "0.5"]) == 0
    assert "fitted on 15 of 30 units" in capsys.readouterr().out and (m / "latent.pt").exists()
    out = tmp_path / "p.json"
    assert main(["eval", "predict", "--model", str(m), "--params", "force=7.5,length=0.4",
                 "--params", "force=19", "--episodes", "4", "--json", str(out)]) == 0
    import json

    units = json.loads(out.read_text())["units"]
    assert [u["unit"] for u in units] == [30, 31]
    assert units[0]["params"] == {"force": 7.5, "length": 0.4} and units[1]["params"]["force"] == 19
    assert all(np.isfinite(u["rmse"]) for u in units)
    capsys.readouterr()
    for bad, msg in ((["--params", "force"], "NAME=VALUE"),
                     (["--params", "force=1", "--units", "0"], "not both"),
                     (["--params", "force=-3"], "force"),
                     # the eighteenth hostile run: Python's float() spellings were force=10
                     (["--params", "force=1_0"], "with decimal numbers"),
                     (["--params", "force=\u0661\u0660"], "with decimal numbers"),
                     (["--params", "force=inf"], "with decimal numbers"),
                     (["--params", "force=1e-400"], "force=1e-400 is too small for a float (it would be 0)"),
                     (["--params", "force=1e400"], "force=1e400 is too large for a float")):
        assert main(["eval", "predict", "--model", str(m), "--episodes", "2", *bad]) == 2
        err = capsys.readouterr().err
        assert msg in err and err.count("\n") == 1
    # a parameter the map was not fitted on is said, once; an out-of-range one once, not twice
    assert main(["eval", "predict", "--model", str(m), "--episodes", "2", "--params",
                 "force=0.5,masspole=0.5"]) == 0
    err = capsys.readouterr().err
    assert ("persim: warning: --params masspole=0.5: latent.pt maps force, length only, so the agent's "
            "factor ignores masspole (the real env uses it)") in err
    assert err.count("parameter 'force' of HeteroCartPole-v0 = 0.5 is outside the training range") == 1
    # the twentieth hostile run: --force wrote into a directory planted at latent.pt
    planted = tmp_path / "planted"
    shutil.copytree(m, planted)
    (planted / "latent.pt").unlink()
    (planted / "latent.pt").mkdir()
    assert main(["latent", "fit", "--model", str(planted), "--force"]) == 2
    assert (f"persim: error: {planted / 'latent.pt'} is not a regular file (a directory, FIFO or device)"
            in capsys.readouterr().err)
    assert not list((planted / "latent.pt").iterdir())
    # the nineteenth hostile run: a misspelt name was first warned about as ignored, then refused
    assert main(["eval", "predict", "--model", str(m), "--episodes", "2", "--params", "force=5,Force=6"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("persim: error: unknown parameter 'Force'") and err.count("\n") == 1
    with pytest.raises(SystemExit):   # refused by the parser, before the model is read
        main(["latent", "fit", "--model", str(m), "--fraction", "0"])
    assert "argument --fraction: must be a number in (0, 1]" in capsys.readouterr().err
    # the sixteenth hostile run: 1e-300 of the units was quietly 2 units, the map recording 1e-300
    assert main(["latent", "fit", "--model", str(m), "--fraction", "1e-300", "--force"]) == 2
    assert "fraction 1e-300 of " in capsys.readouterr().err
    # --model given as its simulator.pt: latent.pt goes beside it (it once replaced simulator.pt)
    weights = (m / "simulator.pt").read_bytes()
    (m / "latent.pt").unlink()
    assert main(["latent", "fit", "--model", str(m / "simulator.pt"), "--fraction", "0.5"]) == 0
    assert (m / "simulator.pt").read_bytes() == weights and (m / "latent.pt").exists()
    assert main(["eval", "predict", "--model", str(m / "simulator.pt"), "--params", "force=7.5",
                 "--episodes", "2"]) == 0
