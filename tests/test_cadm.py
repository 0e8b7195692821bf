"""CaDM baselines (persim_agent.cadm): training on a real dataset, the context's role, checkpoints,
`persim eval predict` / MPC through the shared interfaces, and clear refusals."""

import json

import numpy as np
import pytest
import torch

import persim_agent
from persim_agent import api, cadm
from persim_agent.kinds import load_model
from persim_agent.simulator import CheckpointError, PersonalizedSimulator

SMALL = {"hidden": (64, 64), "encoder_hidden": (32,), "weight_decays": (2.5e-5, 5e-5, 1e-4)}


@pytest.fixture(scope="module")
def cartpole(tmp_path_factory):
    from persim_gym import datasets

    root = tmp_path_factory.mktemp("minari")
    mp = pytest.MonkeyPatch()
    mp.setenv("MINARI_DATASETS_PATH", str(root))
    datasets.build("HeteroCartPole-v0", "random", 40, seed=0, progress=False)
    data = datasets.load_transitions("persim/cartpole/random-v0")
    sim = api.fit(data, "cadm", steps=600, progress=False, dataset_id="persim/cartpole/random-v0",
                  **SMALL)
    model = tmp_path_factory.mktemp("run") / "cadm"
    sim.save(model)
    yield data, sim, model
    mp.undo()


def test_cadm_learns_and_reads_the_agent_from_its_past(cartpole):
    data, sim, _ = cartpole
    h = sim.history
    assert h.steps >= 600 and h.train_loss[-1] < 0.5 * h.train_loss[0]
    # one-step error on each unit's own transitions (t >= 10): the context of the unit's own last
    # 10 transitions against the context of another unit's (a mismatched agent)
    start = np.r_[data.episode_start, len(data)]
    own, swapped = [], []
    for u in range(len(data.units) - 1):
        for v, ctx_unit in ((own, u), (swapped, u + 1)):
            i0, j0 = start[u], start[ctx_unit]
            n = min(start[u + 1] - i0, start[ctx_unit + 1] - j0)
            if n < 12:
                continue
            t = 10
            hist = tuple(x[None, j0 + t - 10:j0 + t] for x in (data.obs, data.action, data.next_obs))
            pred = sim.predict([u], data.obs[None, i0 + t], data.action[None, i0 + t], history=hist)
            v.append(float(np.abs(pred.mean(0)[0] - data.next_obs[i0 + t]).mean()))
    assert len(own) >= 10 and np.mean(own) < np.mean(swapped)


def test_cadm_checkpoint_round_trip_and_refusals(cartpole, tmp_path):
    data, sim, model = cartpole
    loaded = load_model(model)
    assert persim_agent.MODEL_KINDS["cadm"] is cadm.CaDMSimulator
    with pytest.raises(CheckpointError, match="holds a 'cadm' model, not one of persim, pooled; "
                                              "load it with persim_agent.load_model"):
        PersonalizedSimulator.load(model)
    assert isinstance(loaded, cadm.CaDMSimulator) and loaded.kind == "cadm" and loaded.context_steps == 10
    assert loaded.preset == sim.preset and loaded.members == 1
    obs, acts = data.obs[:3], np.zeros((3, 6), dtype=np.int64)
    hist = (data.obs[None, :4].repeat(3, 0), data.action[None, :4].repeat(3, 0),
            data.next_obs[None, :4].repeat(3, 0))
    np.testing.assert_array_equal(loaded.rollout([0, 1, 2], obs, acts, history=hist),
                                  sim.rollout([0, 1, 2], obs, acts, history=hist))
    summary = json.loads((model / "simulator.json").read_text())
    assert summary["kind"] == "cadm" and summary["training"]["history"] == 10
    # a damaged weight is refused like any checkpoint's
    payload = torch.load(model / "simulator.pt", weights_only=True)
    key = next(iter(payload["state_dict"]))
    payload["state_dict"][key] = payload["state_dict"][key][:1, :1]
    torch.save(payload, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match="do not match the recorded architecture"):
        load_model(tmp_path / "bad.pt")
    with pytest.raises(ValueError, match=r"unknown CaDM setting\(s\) \['rank'\]"):
        api.fit(data, "cadm", rank=5, progress=False)
    with pytest.raises(ValueError, match="history must be"):
        sim.rollout([0], obs[:1], acts[:1], history=hist)
    from persim_agent.sim_env import PersonalizedSimEnv
    with pytest.raises(ValueError, match="needs a persim or pooled simulator, got a cadm one"):
        PersonalizedSimEnv(model, unit=0)


def test_eval_predict_cli_scores_cadm_with_the_warmup_as_context(cartpole, tmp_path, capsys):
    from persim_agent.cli import main
    from persim_core import paper

    _, _, model = cartpole
    out = tmp_path / "pred.json"
    assert main(["eval", "predict", "--model", str(model), "--episodes", "6", "--json", str(out)]) == 0
    published = paper.lookup("prediction", "HeteroCartPole-v0", "random", "Vanilla CaDM")[0]["rmse"]
    assert f"{published:.3f}" in capsys.readouterr().out      # the paper's CaDM column, not PerSim's
    res = json.loads(out.read_text())
    assert res["kind"] == "cadm" and len(res["units"]) == 5
    assert all(np.isfinite(u["rmse"]) and u["episodes_scored"] > 0 for u in res["units"])


def test_mpc_feeds_cadm_the_last_real_transitions(cartpole):
    from persim_agent.decisions import RewardSettings, evaluate_reward
    from persim_agent.planning import MPCAgent, RandomShooting, RandomShootingSettings

    data, sim, _ = cartpole
    agent = MPCAgent(sim, 0, RandomShooting(candidates=16, horizon=4, seed=0))
    dyn = agent.evaluator._dynamics
    blank = dyn._ctx.clone()
    agent.reset(0)
    obs = data.obs[0]
    a0 = agent.act(obs)
    assert torch.equal(dyn._ctx, blank)                 # no past at an episode's first step
    agent.act(data.next_obs[0])
    assert len(agent.evaluator._past) == 1 and not torch.equal(dyn._ctx, blank)
    np.testing.assert_array_equal(agent.evaluator._past[0][1], a0)
    agent.reset(0)
    assert torch.equal(dyn._ctx, blank) and not agent.evaluator._past
    settings = RewardSettings(plan=RandomShootingSettings(candidates=32, horizon=5), episodes=1)
    res = evaluate_reward(sim, settings, [0, 1], progress=False)
    again = evaluate_reward(sim, settings, [0, 1], progress=False)
    assert [r.returns for r in res] == [r.returns for r in again] and all(r.mean >= 5 for r in res)


def test_pets_members_are_probabilistic_and_sample_reproducibly(cartpole):
    data = cartpole[0]
    sim = api.fit(data, "cadm-pets", steps=60, ensemble=3, progress=False, **SMALL)
    assert sim.members == 3 and sim.preset.probabilistic and np.isfinite(sim.history.train_loss).all()
    state = torch.as_tensor(data.obs[:8], dtype=torch.float32).expand(3, 8, -1)
    action = torch.as_tensor(data.action[:8]).expand(3, 8)
    first, second = sim.frozen(), sim.frozen()
    s1, s2 = (f.step(state, f.factors(None, action)) for f in (first, second))
    torch.testing.assert_close(s1, s2, rtol=0, atol=0)                  # seeded sampling
    assert not torch.equal(s1, first.step(state, first.factors(None, action)))  # ... that samples
    mean = torch.as_tensor(sim.predict(np.zeros(8, dtype=int), data.obs[:8], data.action[:8]))
    assert (s1 - mean).abs().max() < 10 * (mean - state).abs().max()     # noise of a learned size


def test_persim_train_kind_cadm_and_eval_reward_cli(cartpole, tmp_path, capsys):
    from persim_agent.cli import main

    out = tmp_path / "cli-cadm"
    assert main(["train", "--dataset", "persim/cartpole/random-v0", "--out", str(out), "--kind",
                 "cadm", "--gradient-steps", "30"]) == 0
    text = capsys.readouterr().out
    assert "cadm simulator of HeteroCartPole-v0" in text and "context from the last 10 transitions" in text
    assert main(["eval", "reward", "--model", str(out), "--units", "0", "--episodes", "1",
                 "--candidates", "16", "--horizon", "4"]) == 0
    assert "paper Vanilla CaDM" in capsys.readouterr().out
    assert main(["train", "--dataset", "persim/cartpole/random-v0", "--out", str(tmp_path / "r"),
                 "--kind", "cadm", "--rank", "5"]) == 2
    assert "unknown CaDM setting(s) ['rank']" in capsys.readouterr().err
