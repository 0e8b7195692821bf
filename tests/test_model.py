"""The tensor dynamics model, its batched ensemble training and the saved simulator."""

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

import persim_gym
from persim_agent import api
from persim_agent.cli import main
from persim_agent.model import TensorDynamicsModel, relu_
from persim_agent.presets import PRESETS, preset
from persim_agent.simulator import CheckpointError, PersonalizedSimulator
from persim_agent.training import TrainingDiverged
from persim_gym import datasets
from persim_gym.datasets import Transitions


@pytest.fixture
def minari_root(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    return tmp_path / "minari"


@pytest.fixture
def cartpole_data(minari_root):
    datasets.build("HeteroCartPole-v0", "random", 60, seed=0, progress=False)
    return datasets.load_transitions("persim/cartpole/random-v0")


def test_presets_follow_the_appendix_and_override_cleanly():
    ranks = {"HeteroMountainCar-v0": 3, "HeteroCartPole-v0": 5, "HeteroHalfCheetah-v0": 15}  # appendix D.1
    assert {e: PRESETS[e].rank for e in ranks} == ranks
    assert PRESETS["HeteroMountainCar-v0"].batch_size == 512
    assert PRESETS["HeteroHalfCheetah-v0"].state_hidden == (256,) * 4
    assert PRESETS["HeteroHalfCheetah-v0"].action_hidden == (256, 256)
    assert all(p.epochs == 300 and p.ensemble == 5 for p in PRESETS.values())
    p = preset("HeteroCartPole-v0", rank=7, epochs=None)
    assert p.rank == 7 and p.epochs == 300 and p.steps == PRESETS["HeteroCartPole-v0"].steps
    with pytest.raises(ValueError, match="rank must be a positive integer, got 0"):
        preset("HeteroCartPole-v0", rank=0)
    with pytest.raises(ValueError, match=r"unknown preset field\(s\) \['depth'\]"):
        preset("HeteroCartPole-v0", depth=3)
    with pytest.raises(ValueError, match="patience must be a non-negative integer"):
        preset("HeteroCartPole-v0", patience=-1)


def test_schedule_is_300_epochs_or_the_gradient_step_floor_whichever_is_longer():
    p = preset("HeteroCartPole-v0", steps=10_000, batch_size=100)
    assert p.planned_epochs(batches_per_epoch=10) == 1000     # small data: the step floor
    assert p.planned_epochs(batches_per_epoch=100) == 300     # large data: the paper's epochs
    fixed = preset("HeteroCartPole-v0", epochs=7)             # epochs alone: exactly that
    assert fixed.planned_epochs(10) == 7 and fixed.planned_epochs(10_000) == 7


def test_shapes_and_batched_members_equal_separate_members():
    torch.manual_seed(0)
    m = TensorDynamicsModel(num_units=7, state_dim=5, rank=4, state_hidden=(16, 16),
                            action_dim=3, action_hidden=(8,), members=3)
    u = torch.randint(0, 7, (3, 11))
    s, a = torch.randn(3, 11, 5), torch.randn(3, 11, 3)
    out = m(u, s, a)
    assert out.shape == (3, 11, 5)
    # member 1 computed by hand from its own slice of every stacked weight
    k = 1
    h = s[k]
    for i, layer in enumerate(m.g_v.layers):
        h = h @ layer.weight[k] + layer.bias[k]
        h = torch.relu(h) if i < len(m.g_v.layers) - 1 else h
    w = a[k]
    for i, layer in enumerate(m.g_w.layers):
        w = w @ layer.weight[k] + layer.bias[k]
        w = torch.relu(w) if i < len(m.g_w.layers) - 1 else w
    uu = m.unit_table[k][u[k]] + m.unit_bias[k]
    manual = (h.view(11, 5, 4) * (uu * w)[:, None, :]).sum(-1)
    torch.testing.assert_close(out[k], manual)
    # members start different
    assert not torch.allclose(m.g_v.layers[0].weight[0], m.g_v.layers[0].weight[1])
    pooled = TensorDynamicsModel(7, 5, 4, (16,), num_actions=2, members=2, pooled=True)
    assert not hasattr(pooled, "unit_table")
    assert pooled(u[:2], s[:2], torch.randint(0, 2, (2, 11))).shape == (2, 11, 5)


def test_bf16_relu_on_the_bits_is_torchs_relu():
    special = torch.tensor([-0.0, 0.0, float("inf"), -float("inf"), 1e-40, -1e-40])
    x = torch.cat([torch.randn(10_000), special])
    for dtype in (torch.bfloat16, torch.float32):
        got = relu_(x.to(dtype))
        assert torch.equal(got, torch.relu(x.to(dtype)))


@pytest.mark.parametrize("kind", ["continuous", "discrete", "pooled", "no hidden layer"])
def test_frozen_copy_equals_the_model_and_bf16_stays_close(kind):
    """The planners' frozen copy (weights cast once, normalisation and delta scale folded into the
    first and last layers) computes what the trainable model does."""
    torch.manual_seed(0)
    hidden = () if kind == "no hidden layer" else (32, 32)
    kw = {"num_actions": 3} if kind == "discrete" else {"action_dim": 2, "action_hidden": (8,)}
    m = TensorDynamicsModel(num_units=6, state_dim=4, rank=3, state_hidden=hidden, members=2,
                            pooled=kind == "pooled", **kw)
    u = torch.randint(0, 6, (2, 9))
    a = torch.randint(0, 3, (2, 9)) if kind == "discrete" else torch.rand(2, 9, 2) * 2 - 1
    raw = torch.randn(2, 9, 4) * 3 + 1
    mean, std = torch.tensor([1.0, -2, 0.5, 3]), torch.tensor([2.0, 0.5, 1, 4])
    scale = torch.tensor([0.1, 2, 1, 3])
    with torch.no_grad():
        want = m(u, (raw - mean) / std, a) * scale
        factors, combine = m.frozen(torch.float32, mean, std, scale)
        torch.testing.assert_close(combine(raw, factors(u, a)), want, rtol=1e-4, atol=1e-4)
        factors, combine = m.frozen(torch.bfloat16, mean, std, scale)
        got = combine(raw, factors(u, a))
    assert got.dtype == torch.float32
    assert (got - want).abs().max() <= 0.05 * want.abs().max()
    m.g_v.layers[0].weight.data += 1.0        # later training does not reach a frozen copy
    with torch.no_grad():
        torch.testing.assert_close(combine(raw, factors(u, a)), got)


def _proposition_1_system(n_units=30, steps=4000, seed=0):
    """The appendix's Proposition 1 example: a rank-3 system with agent latent g_n."""
    rng = np.random.default_rng(seed)
    g = rng.uniform(0.2, 2.0, n_units)
    unit = rng.integers(n_units, size=steps)
    s = rng.uniform([-1.2, -0.5], [0.6, 0.5], size=(steps, 2))
    a_idx = rng.integers(3, size=steps)
    a = a_idx - 1.0
    gn = g[unit]
    nxt = np.stack([s[:, 0] + s[:, 1] - gn * np.cos(3 * s[:, 0]) / 2 + a / 2,
                    s[:, 1] - gn * np.cos(3 * s[:, 0]) + a], axis=1)
    return Transitions(env_id="HeteroMountainCar-v0", obs=s.astype(np.float32), action=a_idx,
                       next_obs=nxt.astype(np.float32), reward=np.zeros(steps),
                       terminated=np.zeros(steps, bool), truncated=np.zeros(steps, bool),
                       unit=unit, units=[{"gravity": 0.001}] * n_units,
                       episode_start=np.array([0]))


def test_synthetic_low_rank_system_is_recovered():
    data = _proposition_1_system()
    g = np.random.default_rng(0).uniform(0.2, 2.0, 30)  # the agents' latent, as drawn above
    persim = api.fit(data, "persim", progress=False, rank=3, epochs=60, ensemble=2, batch_size=128)
    pooled = api.fit(data, "pooled", progress=False, rank=3, epochs=60, ensemble=2, batch_size=128)
    v_persim, v_pooled = min(persim.history.val_loss), min(pooled.history.val_loss)
    assert v_persim < 0.05 and v_pooled > 2.5 * v_persim, (v_persim, v_pooled)
    # the learned agent factors are an affine image of the true latent g_n (rank-3 structure found)
    for m in range(2):
        u = (persim.model.unit_table[m] + persim.model.unit_bias[m]).detach().numpy()
        x = np.c_[u, np.ones(len(g))]
        coef, *_ = np.linalg.lstsq(x, g, rcond=None)
        r2 = 1 - ((x @ coef - g) ** 2).sum() / ((g - g.mean()) ** 2).sum()
        assert r2 > 0.98, r2


def test_persim_beats_pooled_on_heterogeneous_cartpole(cartpole_data):
    kw = dict(progress=False, epochs=40, ensemble=2, batch_size=64, lr=1e-3)
    persim, pooled = api.fit(cartpole_data, "persim", **kw), api.fit(cartpole_data, "pooled", **kw)
    assert min(persim.history.val_loss) < 0.5 * min(pooled.history.val_loss)
    assert len(persim.history.val_loss) == 40 and len(persim.history.val_loss_members[0]) == 2


def test_same_seed_same_model_and_save_load_identical(cartpole_data, tmp_path):
    kw = dict(progress=False, epochs=3, ensemble=2)
    a, b = api.fit(cartpole_data, seed=4, **kw), api.fit(cartpole_data, seed=4, **kw)
    c = api.fit(cartpole_data, seed=5, **kw)
    for (k, va), vb, vc in zip(a.model.state_dict().items(), b.model.state_dict().values(),
                               c.model.state_dict().values()):
        assert torch.equal(va, vb), k
    assert not torch.equal(a.model.g_v.layers[0].weight, c.model.g_v.layers[0].weight)
    file = a.save(tmp_path / "sim")
    assert file.name == "simulator.pt" and not list(file.parent.glob("*.tmp"))
    back = PersonalizedSimulator.load(tmp_path / "sim")
    obs, act, unit = cartpole_data.obs[:50], cartpole_data.action[:50], cartpole_data.unit[:50]
    assert np.array_equal(a.predict(unit, obs, act), back.predict(unit, obs, act))
    assert back.units == cartpole_data.units and back.env_id == "HeteroCartPole-v0"
    roll = back.rollout(unit[:4], obs[:4], np.ones((4, 7), dtype=np.int64))
    assert roll.shape == (2, 4, 8, 4) and np.array_equal(roll[:, :, 0], np.broadcast_to(obs[:4], (2, 4, 4)))
    # one rollout step equals predict
    assert np.allclose(roll[:, :, 1], back.predict(unit[:4], obs[:4], np.ones(4, dtype=np.int64)))


def test_bad_checkpoints_are_refused_with_one_line(cartpole_data, tmp_path):
    sim = api.fit(cartpole_data, progress=False, epochs=1, ensemble=1)
    file = sim.save(tmp_path / "ok")
    raw = file.read_bytes()
    (tmp_path / "trunc").mkdir()
    (tmp_path / "trunc" / "simulator.pt").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(CheckpointError, match="truncated or corrupt") as e:
        PersonalizedSimulator.load(tmp_path / "trunc")
    assert "\n" not in str(e.value)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        PersonalizedSimulator.load(tmp_path / "junk.pt")
    with pytest.raises(CheckpointError, match="simulator of HeteroCartPole-v0, not of HeteroMountainCar-v0"):
        PersonalizedSimulator.load(file, env_id="HeteroMountainCar-v0")
    with pytest.raises(CheckpointError, match="no simulator checkpoint"):
        PersonalizedSimulator.load(tmp_path / "nothing-here")
    payload = torch.load(file, weights_only=True)
    payload["format_version"] = 99
    torch.save(payload, tmp_path / "v99.pt")
    with pytest.raises(CheckpointError, match="format version 99"):
        PersonalizedSimulator.load(tmp_path / "v99.pt")
    payload["format_version"] = 1
    payload["state_dim"] = 5
    torch.save(payload, tmp_path / "shape.pt")
    with pytest.raises(CheckpointError, match="do not match HeteroCartPole-v0"):
        PersonalizedSimulator.load(tmp_path / "shape.pt")
    assert main(["eval", "predict", "--model", str(tmp_path / "trunc")]) == 2


def test_wrong_shapes_and_units_are_clear_errors(cartpole_data):
    sim = api.fit(cartpole_data, progress=False, epochs=1, ensemble=1)
    with pytest.raises(ValueError, match=r"obs must have shape \(batch, 4\)"):
        sim.predict([0], np.zeros((1, 3)), [0])
    with pytest.raises(ValueError, match="unknown unit 60: this simulator has units 0..59"):
        sim.predict([60], np.zeros((1, 4)), [0])
    with pytest.raises(ValueError, match=r"actions must be integers in 0..1"):
        sim.predict([0], np.zeros((1, 4)), [2])
    with pytest.raises(ValueError, match=r"actions must have shape \(2, 5\)"):
        sim.rollout([0, 1], np.zeros((2, 4)), np.zeros((2, 6), dtype=np.int64)[:, :5, None])


def test_diverging_training_stops_with_a_clear_error(cartpole_data):
    with pytest.raises(TrainingDiverged, match=r"training loss became (nan|inf) at epoch \d+, batch \d+; "
                                               r"lower the learning rate"):
        api.fit(cartpole_data, progress=False, epochs=50, ensemble=1, lr=1e6)   # the most allowed
    cartpole_data.next_obs[10, 0] = np.nan
    with pytest.raises(ValueError, match="next_obs holds non-finite values \\(first at transition 10\\)"):
        api.fit(cartpole_data, progress=False, epochs=2, ensemble=1)


def test_early_stopping_restores_the_weights_of_the_best_validation_epoch(cartpole_data):
    from persim_agent.training import split_indices, validation_loss

    sim = api.fit(cartpole_data, progress=False, epochs=200, ensemble=2, patience=3, lr=0.05)
    h = sim.history
    assert h.stopped_early and h.epochs < 200 and h.best_epoch == int(np.argmin(h.val_loss))
    assert h.best_epoch < h.epochs - 1          # later epochs were worse, and were discarded
    # the weights kept score exactly the best epoch's validation loss, not the last epoch's
    _, va = split_indices(len(cartpole_data), sim.preset.val_fraction, 0)
    mean, std, dstd = sim.normaliser.tensors("cpu")
    obs = torch.as_tensor(cartpole_data.obs[va])
    x = (obs - mean) / std
    y = (torch.as_tensor(cartpole_data.next_obs[va]) - obs) / dstd
    val = validation_loss(sim.model, torch.as_tensor(cartpole_data.unit[va]), x,
                          torch.as_tensor(cartpole_data.action[va]).long(), y)
    assert float(val.mean()) == pytest.approx(min(h.val_loss), rel=1e-5)
    assert float(val.mean()) < h.val_loss[-1]


def test_training_on_every_transition_keeps_the_last_weights(cartpole_data):
    sim = api.fit(cartpole_data, progress=False, epochs=3, ensemble=1, val_fraction=0.0)
    h = sim.history
    assert h.epochs == 3 and h.val_loss == [] and h.best_epoch == 2
    assert sim.training_summary()["val_fraction"] == 0.0


def test_cli_train_and_eval_predict(cartpole_data, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "--dataset", "persim/cartpole/random-v0", "--out", str(out),
                 "--epochs", "2", "--ensemble", "2", "--rank", "4", "--lr-schedule", "cosine",
                 "--tensorboard", str(tmp_path / "tb")]) == 0
    assert "rank 4, 2 members" in capsys.readouterr().out
    assert main(["train", "--dataset", "persim/cartpole/random-v0", "--out", str(tmp_path / "narrow"),
                 "--epochs", "1", "--ensemble", "1", "--width", "32"]) == 0
    narrow = json.loads((tmp_path / "narrow" / "simulator.json").read_text())["preset"]
    assert narrow["state_hidden"] == [32] and narrow["action_hidden"] == []   # CartPole's depths: 1, 0
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    events = EventAccumulator(str(next((tmp_path / "tb").rglob("events.out.tfevents.*")).parent))
    events.Reload()
    assert {"train/loss", "val/loss", "train/learning_rate"} <= set(events.Tags()["scalars"])
    summary = json.loads((out / "simulator.json").read_text())
    assert [e.value for e in events.Scalars("train/loss")] == pytest.approx(summary["losses"]["train"])
    assert events.Scalars("train/learning_rate")[-1].value == pytest.approx(0.0, abs=1e-9)  # cosine
    assert summary["training"]["lr_schedule"] == "cosine"
    js = tmp_path / "pred.json"
    assert main(["eval", "predict", "--model", str(out), "--units", "0,3", "--episodes", "4",
                 "--json", str(js)]) == 0
    text = capsys.readouterr().out
    assert "paper RMSE" in text and "0.014" in text  # unit 0 of cartpole/random in Table 7
    assert "protocol paper (test epsilon 0.9, warm-up 9, 51 scored steps)" in text
    res = json.loads(js.read_text())
    assert res["env_id"] == "HeteroCartPole-v0" and [u["unit"] for u in res["units"]] == [0, 3]
    assert res["protocol"] == {"name": "paper", "warmup": 9, "horizon": 51, "test_epsilon": 0.9}
    assert all(np.isfinite(u["rmse"]) and u["episodes_scored"] + u["episodes_dropped"] == 4
               for u in res["units"])
    assert main(["eval", "predict", "--model", str(out), "--units", "0", "--episodes", "3",
                 "--protocol", "clean", "--json", str(js)]) == 0
    assert json.loads(js.read_text())["protocol"]["test_epsilon"] == 0.0
    capsys.readouterr()
    assert (out / "prediction.png").stat().st_size > 10_000
    assert main(["train", "--dataset", "persim/cartpole/none-v0", "--out", str(tmp_path / "new")]) == 2
    assert "no dataset 'persim/cartpole/none-v0'" in capsys.readouterr().err


def test_select_rank_picks_the_lowest_validation_error(cartpole_data, tmp_path, capsys):
    from persim_agent import choose_rank

    rank, scores = choose_rank(cartpole_data, epochs=2, ensemble=1, ranks=(1, 5))
    assert set(scores) == {1, 5} and rank == min(scores, key=scores.get)
    assert main(["train", "--dataset", "persim/cartpole/random-v0", "--out", str(tmp_path / "r"),
                 "--epochs", "1", "--ensemble", "1", "--select-rank"]) == 0
    out = capsys.readouterr().out
    assert "validation MSE by rank: r=3:" in out and "r=30:" in out


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message on a machine without CUDA")
def test_cuda_without_cuda_is_a_clear_error(cartpole_data):
    sim = api.fit(cartpole_data, progress=False, epochs=1, ensemble=1)
    with pytest.raises(ValueError, match="device 'cuda' asked for but CUDA is not available"):
        sim.to("cuda")
    with pytest.raises(ValueError, match="device must be 'cpu' or 'cuda"):
        api.fit(cartpole_data, progress=False, epochs=1, ensemble=1, device="gpu0")


def test_predictions_stay_inside_the_observation_space(cartpole_data):
    sim = api.fit(cartpole_data, progress=False, epochs=1, ensemble=2)
    far = np.array([[4.7, 50.0, 0.41, -50.0]] * 3, dtype=np.float32)
    roll = sim.rollout([0, 1, 2], far, np.ones((3, 30), dtype=np.int64))
    assert (np.abs(roll[..., 0]) <= 4.8).all() and (np.abs(roll[..., 2]) <= 0.42).all()


def test_mountaincar_wall_is_a_known_rule_left_out_of_training_and_applied_to_predictions(minari_root):
    from persim_gym import family

    datasets.build("HeteroMountainCar-v0", "pure", 20, seed=0, progress=False)
    data = datasets.load_transitions("persim/mountaincar/pure-v0")
    fam = family("HeteroMountainCar-v0")
    hits = fam.constraint_hit(data.obs, data.next_obs)
    assert hits.sum() > 0 and (data.next_obs[hits] == np.float32([-1.2, 0.0])).all()
    # the rule reproduces the env: unconstrained wall arrivals with leftward speed are stopped
    assert (fam.known_constraint(np.array([[-1.2, -0.03], [-1.2, 0.02]])) == [[-1.2, 0], [-1.2, 0.02]]).all()
    sim = api.fit(data, progress=False, epochs=2, ensemble=1)
    assert sim.history.excluded == int(hits.sum()) and sim.training_summary()["known_constraints"]
    nxt = sim.predict([0, 0], np.array([[-1.19, -0.05], [-1.19, -0.05]]), np.array([0, 0]))
    assert (nxt[..., 0] == np.float32(-1.2)).all() and (nxt[..., 1] == 0).all()
    off = api.fit(data, progress=False, epochs=2, ensemble=1, known_constraints=False)
    assert off.history.excluded == 0


def test_halfcheetah_simulator_sees_its_root_angle_modulo_two_pi(tmp_path, monkeypatch):
    """The root angle winds up by 2 pi with every somersault; the networks see it wrapped into
    [-pi, pi), so a state and the same state one or more turns later predict the same change."""
    from persim_gym import datasets, family

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    datasets.build("HeteroHalfCheetah-v0", "random", 6, seed=0, progress=False)
    data = datasets.load_transitions("persim/halfcheetah/random-v0")
    fam = family("HeteroHalfCheetah-v0")
    assert fam.angles == (2,) and fam.state_names[2] == "root angle"
    turned = data.obs.copy()
    turned[:, 2] += 2 * np.pi * np.array([-3, 1, 4])[np.arange(len(turned)) % 3]
    wrapped = fam.wrap_angles(turned)
    assert np.allclose(np.cos(wrapped[:, 2]), np.cos(data.obs[:, 2]), atol=1e-4)
    assert (wrapped[:, 2] >= -np.pi).all() and (wrapped[:, 2] < np.pi).all()
    assert torch.equal(fam.wrap_angles(torch.as_tensor(turned)), torch.as_tensor(wrapped))
    s, a, u = turned[:300].astype(np.float64), data.action[:300], data.unit[:300]
    base = s.copy()
    base[:, 2] = wrapped[:300, 2]
    results = {}
    for wrap in (True, False):
        sim = api.fit(data, progress=False, epochs=1, ensemble=2, wrap_angles=wrap, val_fraction=0.0,
                      state_hidden=(32, 32), action_hidden=(16,))
        seen = fam.wrap_angles(data.obs) if wrap else data.obs
        assert np.allclose(sim.normaliser.state_mean, seen.mean(0), atol=1e-4)
        results[wrap] = np.abs((sim.predict(u, s, a) - s) - (sim.predict(u, base, a) - base)).max()
        if wrap:
            f = sim.frozen()
            st, bt = (torch.as_tensor(x, dtype=torch.float32).expand(2, -1, -1) for x in (s, base))
            uw = f.factors(torch.as_tensor(u).expand(2, -1), torch.as_tensor(a).float().expand(2, -1, -1))
            assert ((f.step(st, uw) - st) - (f.step(bt, uw) - bt)).abs().max() < 1e-3
            sim.save(tmp_path / "hc")
            assert PersonalizedSimulator.load(tmp_path / "hc").preset.wrap_angles
    assert results[True] < 1e-3 < results[False]


def test_bf16_presets_train_in_bf16_only_where_it_is_native_and_say_which(cartpole_data, tmp_path):
    from persim_agent.hardware import fast_bf16

    native = fast_bf16("cpu")
    sim = api.fit(cartpole_data, progress=False, epochs=1, ensemble=1, bf16=True)
    assert sim.history.bf16 is native and sim.training_summary()["bf16"] is native
    sim.save(tmp_path / "m")
    assert json.loads((tmp_path / "m" / "simulator.json").read_text())["training"]["bf16"] is native
    assert PersonalizedSimulator.load(tmp_path / "m").history.bf16 is native
    fp32 = api.fit(cartpole_data, progress=False, epochs=1, ensemble=1)
    assert fp32.history.bf16 is False
    # where bf16 is not native, the bf16 preset trained exactly the float32 weights
    same = all(torch.equal(a, b) for a, b in zip(sim.model.state_dict().values(),
                                                 fp32.model.state_dict().values()))
    assert same is not native


def test_a_cpu_with_avx512_bf16_and_no_amx_counts_as_native_only_where_bf16_is_timed_faster(monkeypatch):
    """This session's AMD EPYC (AVX512-BF16, no AMX) runs bf16 matmuls about 4x faster than
    float32, an earlier AVX-512-BF16 CPU ran them slower: the flag alone does not decide."""
    from persim_agent import hardware

    for amx, avx512_bf16, expected in ((True, False, True), (False, False, False),
                                       (False, True, hardware._cpu_bf16_measured())):
        monkeypatch.setattr(hardware, "_cpu_has", lambda f, a=amx, b=avx512_bf16: a if f == "amx_tile" else b)
        assert hardware.fast_bf16("cpu") is expected
        assert (hardware.why_not_bf16("cpu") is None) is expected


def test_explicit_bf16_is_honoured_and_warned_about_where_it_is_emulated(cartpole_data):
    import warnings

    from persim_agent.hardware import fast_bf16

    sim = api.fit(cartpole_data, progress=False, epochs=1, ensemble=1)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        frozen = sim.frozen(bf16=True)
    slow = [w for w in caught if "no native bfloat16 matmuls" in str(w.message)]
    assert len(slow) == (0 if fast_bf16("cpu") else 1)
    if slow:
        assert "leave bf16 off" in str(slow[0].message) and slow[0].category is RuntimeWarning
    # honoured: bfloat16 rounding, not the float32 networks
    unit, state = torch.zeros(1, 8, dtype=torch.long), torch.randn(1, 8, 4)
    action = torch.randint(2, (1, 8))
    fp32 = sim.frozen()
    ref = fp32.step(state, fp32.factors(unit, action))
    out = frozen.step(state, frozen.factors(unit, action))
    assert not torch.equal(out, ref) and torch.allclose(out, ref, atol=0.05)


def test_two_trainings_with_the_same_inputs_write_the_same_bytes(tmp_path, monkeypatch):
    """No wall-clock value inside simulator.pt: the same data, settings and thread count give the
    same file; the training time is kept in simulator.json and read back from it."""
    import hashlib
    import json

    from persim_agent import api
    from persim_agent.simulator import PersonalizedSimulator
    from persim_gym import datasets

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    datasets.build("HeteroCartPole-v0", "random", 6, seed=0, progress=False)
    data = datasets.load_transitions("persim/cartpole/random-v0")
    digests = []
    for run in ("a", "b"):
        sim = api.fit(data, epochs=2, ensemble=2, progress=False)
        digests.append(hashlib.sha256(sim.save(tmp_path / run).read_bytes()).hexdigest())
    assert digests[0] == digests[1]
    seconds = json.loads((tmp_path / "a" / "simulator.json").read_text())["training"]["train_seconds"]
    assert seconds is not None and seconds >= 0
    assert PersonalizedSimulator.load(tmp_path / "a").training_summary()["train_seconds"] == seconds
    assert (tmp_path / "a" / "training.csv").read_text().startswith("epoch,train_loss,val_loss\n1,")


def test_patience_without_a_hold_out_is_refused_when_asked_but_a_saved_preset_still_loads():
    with pytest.raises(ValueError, match="--patience 3 stops on the validation error, and val_fraction 0"):
        preset("HeteroCartPole-v0", patience=3, val_fraction=0.0)
    saved = replace(preset("HeteroCartPole-v0"), patience=3, val_fraction=0.0)   # an older model's
    assert saved.override() == saved


def test_a_multi_step_loss_trains_on_stretches_of_one_episode_and_its_first_step_is_the_one_step_loss(
        cartpole_data, tmp_path):
    from persim_agent import training

    data = cartpole_data
    starts = training.rollout_starts(data, np.arange(len(data)), 4)
    assert len(starts) and len(starts) < len(data)
    for j in range(1, 4):   # every start's next three transitions continue its episode
        assert (data.unit[starts + j] == data.unit[starts]).all()
        assert (data.next_obs[starts + j - 1] == data.obs[starts + j]).all()
        assert not data.terminated[starts + j - 1].any() and not data.truncated[starts + j - 1].any()
    # a hole in the training set (a held-out transition) ends a stretch
    held = np.setdiff1d(np.arange(len(data)), [starts[0] + 2])
    assert starts[0] not in training.rollout_starts(data, held, 4)
    with pytest.raises(ValueError, match="loss_steps=100000: the dataset holds no 100000 consecutive"
                                         "|is more than the dataset's"):
        training.rollout_starts(data, np.arange(len(data)), 100000)
    # one step of the rollout loss is exactly the paper's one-step loss
    sim = api.fit(data, progress=False, epochs=1, ensemble=2)
    mean, std, dstd = sim.normaliser.tensors("cpu")
    obs, nobs = (torch.as_tensor(a, dtype=torch.float32) for a in (data.obs, data.next_obs))
    unit, action = torch.as_tensor(data.unit), torch.as_tensor(data.action).long()
    idx = torch.as_tensor(starts[:64]).expand(2, -1)
    fam = persim_gym.family(data.env_id)
    one = training._rollout_loss(sim.model, idx, 1, unit, action, obs, nobs, fam.wrap_angles,
                                 (mean, std, dstd), False)
    pred = sim.model(unit[idx], (fam.wrap_angles(obs[idx]) - mean) / std, action[idx])
    assert torch.allclose(one, (pred - (nobs[idx] - obs[idx]) / dstd).pow(2).mean())
    # a K-step training runs, records K and a model trained so loads back with it
    multi = api.fit(data, progress=False, epochs=2, ensemble=2, loss_steps=3)
    assert multi.preset.loss_steps == 3
    multi.save(tmp_path / "m")
    assert PersonalizedSimulator.load(tmp_path / "m").preset.loss_steps == 3
    # the paper's one-step loss leaves the field out of the record, as models saved before it
    assert "loss_steps" not in sim.preset.record()


def test_a_snapshot_ensemble_keeps_each_cosine_cycles_weights_as_members(cartpole_data, tmp_path):
    """``snapshots`` K: K cosine cycles, each member's weights at every cycle's end a member of the
    simulator. The first cycle is exactly a training of its epochs alone (the same shuffles and
    rates); an interrupted training resumes with the snapshots it had kept."""
    from persim_agent import training

    data = cartpole_data
    cosine = {"lr_schedule": "cosine", "val_fraction": 0.0, "ensemble": 2}
    first = api.fit(data, progress=False, epochs=2, **cosine)
    snap = api.fit(data, progress=False, epochs=4, snapshots=2, **cosine)
    assert snap.members == 4 and snap.preset.members == 4 and snap.preset.ensemble == 2
    for key, w in snap.model.state_dict().items():
        assert torch.equal(w[:2], first.model.state_dict()[key]), key
    assert not torch.equal(snap.model.g_v.layers[0].weight[:2], snap.model.g_v.layers[0].weight[2:])
    snap.save(tmp_path / "m")
    back = PersonalizedSimulator.load(tmp_path / "m")
    assert back.members == 4 and back.preset.snapshots == 2 and "snapshots" not in first.preset.record()
    # a checkpointed run, resumed from its last state, gives the same members
    p = preset(data.env_id).override(epochs=4, snapshots=2, **cosine)
    ckpt = tmp_path / "training-checkpoint.pt"
    model, _, _ = training.train_ensemble(data, p, num_actions=2, progress=False, checkpoint=ckpt)
    again, _, _ = training.train_ensemble(data, p, num_actions=2, progress=False, checkpoint=ckpt,
                                          resume=True)
    assert all(torch.equal(v, again.state_dict()[k]) for k, v in model.state_dict().items())
    with pytest.raises(ValueError, match="give --lr-schedule cosine and --val-fraction 0"):
        preset(data.env_id).override(snapshots=2, lr_schedule="step", val_fraction=0.0)
    with pytest.raises(ValueError, match="epochs=5 is not a multiple of 2"):
        api.fit(data, progress=False, epochs=5, snapshots=2, **cosine)


def test_an_open_loop_validation_holds_out_whole_stretches_and_scores_the_rollout(cartpole_data, tmp_path):
    """``val_steps`` K > 1: the hold-out is stretches of K consecutive transitions of one episode,
    none of them trained on, and the error is of the K-step open-loop rollout, whose first step is
    the one-step error of the predicted state."""
    from persim_agent import training

    data, k = cartpole_data, 5
    train, starts = training.split_windows(data, 0.2, k, seed=0)
    held = (starts[:, None] + np.arange(k)).ravel()
    assert len(np.intersect1d(train, held)) == 0 and len(train) + len(held) == len(data)
    assert abs(len(held) / len(data) - 0.2) < 0.02
    for j in range(1, k):   # each stretch continues its episode
        assert (data.unit[starts + j] == data.unit[starts]).all()
        assert (data.next_obs[starts + j - 1] == data.obs[starts + j]).all()
    assert (training.split_windows(data, 0.2, k, seed=0)[1] == starts).all()   # seeded
    with pytest.raises(ValueError, match="val_steps=100000 is more than the dataset.s"):
        training.split_windows(data, 0.2, 100000, seed=0)
    sim = api.fit(data, progress=False, epochs=1, ensemble=2)
    mean, std, dstd = sim.normaliser.tensors("cpu")
    obs, nobs = (torch.as_tensor(a, dtype=torch.float32) for a in (data.obs, data.next_obs))
    unit, action = torch.as_tensor(data.unit), torch.as_tensor(data.action).long()
    fam = persim_gym.family(data.env_id)
    va = torch.as_tensor(starts)
    one = training.open_loop_validation(sim.model, va, 1, unit, action, obs, nobs, fam.wrap_angles,
                                        (mean, std, dstd))
    idx = va.expand(2, -1)
    with torch.no_grad():
        pred = obs[idx] + sim.model(unit[idx], (fam.wrap_angles(obs[idx]) - mean) / std, action[idx]) * dstd
    want = ((pred - nobs[idx]) / nobs.std(0)).pow(2).mean(-1).mean(-1).numpy()
    assert np.allclose(one, want, rtol=1e-5)
    five = training.open_loop_validation(sim.model, va, k, unit, action, obs, nobs, fam.wrap_angles,
                                         (mean, std, dstd))
    assert (five > one).all()          # errors compound along an open-loop rollout
    # a training keeps its best epoch by it, records it, and loads back with it
    multi = api.fit(data, progress=False, epochs=3, ensemble=2, val_fraction=0.2, val_steps=k)
    assert multi.preset.val_steps == k and len(multi.history.val_loss) == 3
    assert multi.history.best_epoch == int(np.argmin(multi.history.val_loss))
    multi.save(tmp_path / "m")
    assert PersonalizedSimulator.load(tmp_path / "m").preset.val_steps == k
    assert "val_steps" not in sim.preset.record()
    with pytest.raises(ValueError, match="--val-steps 5 sets the validation error, and val_fraction 0"):
        api.fit(data, progress=False, epochs=1, val_fraction=0, val_steps=k)
