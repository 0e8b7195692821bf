"""Files are data: loading a policy, a training checkpoint, a simulator or a dataset never runs
code from it."""

import base64
import contextlib
import hashlib
import json
import pickle
import shutil
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from persim_agent.cli import main
from persim_gym import policies
from persim_gym.policies import load_policy, load_weights, policy_path


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


DS = "persim/cartpole/random-v0"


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
def cartpole_dataset(tmp_path, monkeypatch):
    """The metadata.json of a small real CartPole dataset under a private minari root."""
    from persim_gym import datasets

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    datasets.build("HeteroCartPole-v0", "random", 10, seed=0, progress=False)
    return tmp_path / "minari" / DS / "data" / "metadata.json"


@pytest.fixture
def cartpole_model(tmp_path, cartpole_dataset):
    from persim_agent import api
    from persim_gym import datasets

    sim = api.fit(datasets.load_transitions(DS), progress=False, epochs=1, ensemble=1, dataset_id=DS)
    sim.save(tmp_path / "sim")
    return tmp_path / "sim"


def test_persim_never_runs_code_from_a_policy_file(tmp_path, cartpole_model, capsys):
    marker = tmp_path / "pwned"
    evil = crafted_zip(tmp_path / "evil.zip", marker)
    # a bare SB3 zip is refused without --trust-policy-file
    assert main(["eval", "reward", "--model", str(cartpole_model), "--planner", "sb3", "--policy-file",
                 str(evil), "--units", "0", "--episodes", "1"]) == 2
    assert "--trust-policy-file" in capsys.readouterr().err and not marker.exists()
    # with a card naming an algorithm only its weights are read: refused, nothing run
    evil.with_suffix(".json").write_text(json.dumps({"algo": "ppo", "policy_sha256": _sha256(evil)}))
    assert main(["eval", "reward", "--model", str(cartpole_model), "--planner", "sb3", "--policy-file",
                 str(evil), "--units", "0", "--episodes", "1"]) == 2
    assert "holds no ppo MlpPolicy weights" in capsys.readouterr().err and not marker.exists()
    # fine-tuning from it reads weights only too
    with pytest.raises(ValueError, match="holds no dqn MlpPolicy weights"):
        load_weights(evil, "HeteroCartPole-v0", "dqn", sha256=_sha256(evil))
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

    from persim_core.files import atomic_target, write_json_atomic

    out = write_json_atomic(tmp_path / "a.json", {"x": 1})
    umask = os.umask(0)
    os.umask(umask)
    assert json.loads(out.read_text()) == {"x": 1} and (out.stat().st_mode & 0o777) == 0o666 & ~umask
    with pytest.raises(RuntimeError):
        with atomic_target(tmp_path / "b.bin") as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("killed mid-write")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]


# --------------------------------------------------------------------------- training checkpoints
@pytest.mark.parametrize("planted", [".ckpt.zip", ".ckpt.buffer.pkl"])
def test_old_format_training_checkpoints_are_refused_unread(tmp_path, planted):
    marker = tmp_path / "pwned"
    out = policy_path("HeteroCartPole-v0", 0, tmp_path / "policies")
    out.parent.mkdir(parents=True)
    crafted_zip(out.with_name(out.stem + ".ckpt.zip"), marker)  # SB3's load would run it
    if planted == ".ckpt.buffer.pkl":  # SB3's load_replay_buffer would run this one
        out.with_name(out.stem + ".ckpt.zip").unlink()
        out.with_name(out.stem + planted).write_bytes(pickle.dumps(_Payload(marker)))
    with pytest.raises(ValueError) as e:
        policies.train_policy("HeteroCartPole-v0", 0, out, max_steps=1, progress=False)
    msg = str(e.value)
    assert msg.startswith(f"{out.with_name(out.stem + planted)} is a training checkpoint of an older")
    assert "would unpickle it" in msg and "delete it" in msg and "\n" not in msg
    assert not marker.exists() and not out.exists()


def test_old_format_checkpoint_under_persim_policy_dir_is_a_one_line_cli_error(
        tmp_path, monkeypatch, capsys):
    marker = tmp_path / "pwned"
    monkeypatch.setenv("PERSIM_POLICY_DIR", str(tmp_path / "policies"))
    out = policy_path("HeteroCartPole-v0", 1, tmp_path / "policies")
    out.parent.mkdir(parents=True)
    crafted_zip(out.with_name(out.stem + ".ckpt.zip"), marker)
    assert main(["behaviour", "train", "--env", "HeteroCartPole-v0", "--which", "1", "--steps", "1024"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "train-agent-1.ckpt.zip" in err and "unpickle" in err
    assert not marker.exists()


class _Interrupted(Exception):
    pass


def test_interrupted_policy_training_resumes_from_its_weights_only_checkpoint(
        tmp_path, monkeypatch, capsys):
    """A run cut at its second evaluation resumes from the checkpoint of its first: the same
    weights, counters and replay buffer, and the evaluation grid of an uncut run."""
    import torch

    real, seen = policies.evaluate, {}

    def evaluate_then_interrupt(model, *args, **kwargs):
        if "steps" in seen:
            raise _Interrupted
        seen.update(steps=model.num_timesteps, calls=model._n_calls, pos=model.replay_buffer.pos,
                    obs=model.replay_buffer.observations.copy(),
                    weights={k: v.clone() for k, v in model.policy.state_dict().items()})
        return real(model, *args, **kwargs)

    out = policy_path("HeteroCartPole-v0", 0, tmp_path)
    monkeypatch.setattr(policies, "evaluate", evaluate_then_interrupt)
    with pytest.raises(_Interrupted):
        policies.train_policy("HeteroCartPole-v0", 0, out, max_steps=5_000, progress=False)
    monkeypatch.setattr(policies, "evaluate", real)
    names = sorted(p.name for p in out.parent.iterdir())
    assert seen["steps"] == 2_500 and names == ["train-agent-0.ckpt-2500.buffer.npz",
                                                "train-agent-0.ckpt-2500.pt", "train-agent-0.ckpt.json"]
    state = json.loads((out.parent / "train-agent-0.ckpt.json").read_text())
    # SB3 calls back before it stores the step's transition: the buffer holds one fewer
    assert state["num_timesteps"] == 2_500 and state["buffer"] == {"pos": 2_499, "full": False}
    # what a resumed run starts from: a fresh model holding the checkpoint
    model = policies._algo_class("dqn")("MlpPolicy", gym.make("HeteroCartPole-v0"), device="cpu",
                                        **policies.PRESETS["HeteroCartPole-v0"].kwargs)
    run = {"env_id": "HeteroCartPole-v0", "which": "0", "algo": "dqn"}
    settings = {"seed": 0, "init_sha256": None}
    policies._restore_checkpoint(model, out, policies._checkpoint_state(out, run, settings))
    assert (model.num_timesteps, model._n_calls, model.replay_buffer.pos) == (2_500, seen["calls"], 2_499)
    assert np.array_equal(model.replay_buffer.observations, seen["obs"])
    assert all(torch.equal(v, seen["weights"][k]) for k, v in model.policy.state_dict().items())
    # the twenty-fourth hostile run: a rerun of other settings continued it (its card recording them)
    with pytest.raises(ValueError, match=r"is the checkpoint of a training with other settings \(seed 0; "
                                         r"this one has seed 5\)"):
        policies.train_policy("HeteroCartPole-v0", 0, out, seed=5, max_steps=5_000, progress=False)
    # the rerun continues to the budget, evaluating where an uncut run would, and cleans up
    card = policies.train_policy("HeteroCartPole-v0", 0, out, max_steps=5_000, progress=True)
    printed = [line.split(": ")[0] for line in capsys.readouterr().out.splitlines()]
    assert card.steps == 5_000 and printed == ["[cartpole 0] step 5000"]
    assert sorted(p.name for p in out.parent.iterdir()) == ["train-agent-0.json", "train-agent-0.zip"]


# --------------------------------------------------------------------------- env ids read from files
def _planted_module(tmp_path, monkeypatch, name):
    """A module on ``sys.path`` that creates a marker file when imported, and the env id that
    makes ``gym.make`` import it."""
    marker = tmp_path / f"{name}-ran"
    (tmp_path / f"{name}.py").write_text(f"open({str(marker)!r}, 'w').close()\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    return f"{name}:HeteroCartPole-v0", marker


def test_gym_make_does_import_the_module_an_env_id_names(tmp_path, monkeypatch):
    env_id, marker = _planted_module(tmp_path, monkeypatch, "persim_planted_live")
    gym.make(env_id)
    assert marker.exists()   # the payload is live: the checks below can fail


def test_checked_env_id_accepts_only_the_exact_persim_ids():
    import persim_gym

    assert persim_gym.checked_env_id("HeteroPendulum-v0", "x") == "HeteroPendulum-v0"
    for bad in ("os:HeteroCartPole-v0", "persim_gym:HeteroCartPole-v0", "CartPole-v1", None, 3):
        with pytest.raises(ValueError, match=f"^f.json: env id {bad!r} is not a persim environment; "
                                             f"one of HeteroMountainCar-v0, HeteroCartPole-v0, "):
            persim_gym.checked_env_id(bad, "f.json")


def test_an_env_id_from_a_simulator_file_imports_nothing(tmp_path, cartpole_model, monkeypatch):
    import torch

    from persim_agent.simulator import CheckpointError, PersonalizedSimulator

    env_id, marker = _planted_module(tmp_path, monkeypatch, "persim_planted_sim")
    file = cartpole_model / "simulator.pt"
    payload = torch.load(file, weights_only=True)
    torch.save({**payload, "env_id": env_id}, file)
    with pytest.raises(CheckpointError) as e:
        PersonalizedSimulator.load(cartpole_model)
    assert str(e.value).startswith(f"{file}: env id '{env_id}' is not a persim environment; one of ")
    assert "\n" not in str(e.value) and not marker.exists()


def test_an_env_id_from_dataset_metadata_imports_nothing(tmp_path, cartpole_dataset, monkeypatch):
    from persim_agent import api
    from persim_gym import datasets

    env_id, marker = _planted_module(tmp_path, monkeypatch, "persim_planted_ds")
    meta = json.loads(cartpole_dataset.read_text())
    meta["persim"]["env_id"] = env_id
    cartpole_dataset.write_text(json.dumps(meta))
    with pytest.raises(ValueError) as e:  # unchecked, fit's gym.make would import the module
        api.fit(datasets.load_transitions(DS), progress=False, epochs=1, ensemble=1, dataset_id=DS)
    assert str(e.value).startswith(f"dataset '{DS}': env id '{env_id}' is not a persim environment")
    assert "\n" not in str(e.value) and not marker.exists()


def test_a_dataset_without_spaces_is_refused_before_minari_builds_its_env_spec(tmp_path, cartpole_dataset):
    import minari

    from persim_gym import datasets

    marker = tmp_path / "pwned"
    meta = json.loads(cartpole_dataset.read_text())
    del meta["observation_space"]  # minari then builds the env of env_spec to learn it
    spec = json.loads(meta["env_spec"])
    meta["env_spec"] = json.dumps({**spec, "entry_point": "builtins:open",
                                   "kwargs": {"file": str(marker), "mode": "w"}})
    cartpole_dataset.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="lacks the observation or action space, so minari would build"):
        datasets.load_transitions(DS)
    assert not marker.exists()
    with contextlib.suppress(Exception):
        minari.load_dataset(DS)
    assert marker.exists()   # the payload is live: minari's own loader runs it


def test_a_metadata_file_swapped_after_its_check_chooses_no_code(tmp_path, cartpole_dataset, monkeypatch):
    """The eighth hostile run won a race: metadata.json checked, then swapped for one without spaces
    before minari read it again, and minari built its env_spec's entry point. The checked copy is
    now the only one the spaces come from (the swap is made deterministic here)."""
    from persim_gym import datasets

    marker = tmp_path / "pwned"
    good = json.loads(cartpole_dataset.read_text())
    evil = {k: v for k, v in good.items() if k not in ("observation_space", "action_space")}
    evil["env_spec"] = json.dumps({**json.loads(good["env_spec"]), "entry_point": "builtins:open",
                                   "kwargs": {"file": str(marker), "mode": "w"}})
    checked = datasets.read_json_file

    def check_then_swap(path, what):
        content = checked(path, what)
        if Path(path).name == "metadata.json":
            Path(path).write_text(json.dumps(evil))   # the attacker's write lands right after the check
        return content

    monkeypatch.setattr(datasets, "read_json_file", check_then_swap)
    with contextlib.suppress(ValueError):
        datasets.load_transitions(DS)
    assert json.loads(cartpole_dataset.read_text()) == evil and not marker.exists()


def _small_sac():
    """A tiny SAC on Pendulum: an off-policy model with a replay buffer and an entropy coefficient."""
    import stable_baselines3 as sb3

    return sb3.SAC("MlpPolicy", gym.make("HeteroPendulum-v0"), learning_starts=50, buffer_size=1_000,
                   policy_kwargs=dict(net_arch=[16]), seed=0, device="cpu")


def test_a_sac_checkpoint_keeps_its_entropy_coefficient_and_replay_buffer(tmp_path):
    import torch

    trained, out, run = _small_sac(), tmp_path / "train-agent-0.zip", {"env_id": "HeteroPendulum-v0"}
    policies.quiet_logger(trained).learn(200)
    policies._save_checkpoint(trained, out, run)
    fresh = _small_sac()
    policies._restore_checkpoint(fresh, out, policies._checkpoint_state(out, run, {}))
    assert torch.equal(fresh.log_ent_coef, trained.log_ent_coef) and fresh.num_timesteps == 200
    assert np.array_equal(fresh.replay_buffer.actions, trained.replay_buffer.actions)
    assert all(torch.equal(v, trained.policy.state_dict()[k]) for k, v in fresh.policy.state_dict().items())
    assert fresh.actor.optimizer.state_dict()["state"][0]["exp_avg"].equal(
        trained.actor.optimizer.state_dict()["state"][0]["exp_avg"])


@pytest.mark.parametrize("damage", ["flip weights", "flip buffer", "nan weights"])
def test_a_damaged_behaviour_checkpoint_is_refused_at_resume(tmp_path, damage):
    """The JSON state records its files' SHA-256 (a flipped byte is refused) and non-finite
    weights are refused even where the hashes were rewritten to match."""
    import hashlib

    import torch

    trained, out, run = _small_sac(), tmp_path / "train-agent-0.zip", {"env_id": "HeteroPendulum-v0"}
    policies.quiet_logger(trained).learn(100)
    policies._save_checkpoint(trained, out, run)
    weights, buffer = policies._checkpoint_files(out, 100)
    state_file = policies._state_file(out)
    state = json.loads(state_file.read_text())
    if damage == "nan weights":
        saved = torch.load(weights, weights_only=True)
        next(iter(saved["parameters"]["policy"].values()))[0] = float("nan")
        torch.save(saved, weights)
        state["sha256"]["weights"] = hashlib.sha256(weights.read_bytes()).hexdigest()
        state_file.write_text(json.dumps(state))
    else:
        target = weights if damage == "flip weights" else buffer
        data = bytearray(target.read_bytes())
        data[len(data) // 2] ^= 0x01
        target.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="checkpoint files are missing, damaged or do not fit"):
        policies._restore_checkpoint(_small_sac(), out, policies._checkpoint_state(out, run, {}))


def test_a_name_read_from_a_dataset_never_steers_a_path_outside_out(tmp_path, cartpole_dataset, capsys):
    meta = json.loads(cartpole_dataset.read_text())
    meta["persim"]["policy"] = "../../escaped"
    cartpole_dataset.write_text(json.dumps(meta))
    out = tmp_path / "out"
    assert main(["data", "card", "--dataset", DS, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "records policy '../../escaped'" in err and err.count("\n") == 1
    assert not list(tmp_path.rglob("*escaped*")) and not out.exists()


def test_a_planted_index_link_is_refused_before_any_card_is_written(tmp_path, cartpole_dataset, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (tmp_path / "victim").write_text("keep me")
    (out / "README.md").symlink_to(tmp_path / "victim")
    assert main(["data", "card", "--dataset", DS, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "README.md is a symbolic link" in err and err.count("\n") == 1
    assert (tmp_path / "victim").read_text() == "keep me" and not (out / "cards").exists()


@pytest.mark.parametrize("name", ["..~L~escaped-v0", "~abs~escaped-v0", "link~escaped-v0", "no-version"])
def test_a_planted_build_folder_is_never_moved_outside_the_datasets_root(tmp_path, monkeypatch, name):
    from persim_gym import datasets

    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    (tmp_path / "L").mkdir()
    root.mkdir()
    (root / "link").symlink_to(tmp_path / "L")  # a namespace inside the root that leads out of it
    planted = root / f".persim-build-{name}.abc123" / "replaced"
    planted.mkdir(parents=True)
    (planted / "keep").write_text("x")
    with pytest.warns(UserWarning) as record:
        datasets.build("HeteroCartPole-v0", "random", 10, seed=0, progress=False)
        datasets.recover_interrupted_builds()  # a second pass warns no more
    assert (planted / "keep").read_text() == "x"
    assert not list((tmp_path / "L").iterdir())
    named = [str(w.message) for w in record if str(planted.parent) in str(w.message)]
    assert len(named) == 1 and "not a persim build directory" in named[0] and "\n" not in named[0]
    assert (root / DS).is_dir()


def _shipped_card():
    return json.loads(policy_path("HeteroCartPole-v0", "test").with_suffix(".json").read_text())


def _kwargs(policy_kwargs):
    card = _shipped_card()
    card["hyperparameters"]["policy_kwargs"] = policy_kwargs
    return json.dumps(card)


@pytest.mark.parametrize("text, problem", [
    ("{}", "lacks the field 'env_id'"),
    ("[1]", "must hold a JSON object, got list"),
    (json.dumps({**_shipped_card(), "algo": ["dqn"]}), "algo must be a string, got [\"dqn\"]"),
    (json.dumps({**_shipped_card(), "algo": "a2c"}), "algo must be one of dqn, td3, sac, ppo, got 'a2c'"),
    (_kwargs({"net_arch": {"pi": "x"}}), "net_arch must be a list of at most 16 layer widths"),
    (_kwargs({"net_arch": [10**9, 10**9]}), "widths in 1..4096"),           # exabytes of weights
    (_kwargs({"features_extractor_class": "os.system"}), "policy_kwargs may only hold 'net_arch'"),
    ("not json", "is not valid JSON (Expecting value"),
    (None, "is not a regular file (a directory)"),
])
def test_a_malformed_policy_card_is_one_error_naming_the_file(tmp_path, monkeypatch, capsys, text, problem):
    import shutil

    monkeypatch.setenv("PERSIM_POLICY_DIR", str(tmp_path / "policies"))
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    for which in ["test", *range(5)]:
        out = policy_path("HeteroCartPole-v0", which, tmp_path / "policies")
        out.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(policy_path("HeteroCartPole-v0", which, policies.SHIPPED_POLICIES), out)
        if text is None:
            out.with_suffix(".json").mkdir()
        else:
            out.with_suffix(".json").write_text(text)
    card = policy_path("HeteroCartPole-v0", "test").with_suffix(".json")
    assert card.parent.parent == tmp_path / "policies"
    with pytest.raises(ValueError) as e:
        load_policy("HeteroCartPole-v0", "test")
    assert str(e.value).startswith(f"policy card {card}") and problem in str(e.value)
    assert "\n" not in str(e.value)
    # a dataset of a trained behaviour policy reads the cards before collecting
    assert main(["data", "build", "--env", "HeteroCartPole-v0", "--policy", "pure", "--agents", "10"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("persim: error: policy card ") and problem in err and err.count("\n") == 1
    assert not (tmp_path / "minari" / "persim").exists()


def test_every_shipped_policy_card_passes_the_card_check():
    cards = sorted(policies.SHIPPED_POLICIES.glob("*/*.json"))
    assert len(cards) >= 20 and all(policies.read_card(c)["algo"] in policies.ALGOS for c in cards)


_CP_UNIT = {"force": 10.0, "length": 0.5}


@pytest.mark.parametrize("units, problem", [
    ("x", "must be a list of one parameter dict per episode (10), got \"x\""),
    ([_CP_UNIT] * 3, "must be a list of one parameter dict per episode (10), got 3 entries"),
    ([1] * 10, "persim.units[0] must map force, length"),
    ([{"force": "5", "length": 0.5}] * 10, "persim.units[0] must map force, length"),
    ([_CP_UNIT] * 9 + [{"force": 10.0}], "persim.units[9] must map force, length"),
    ([_CP_UNIT] * 9 + [{"force": True, "length": 0.5}], "persim.units[9] must map"),
    ([{**_CP_UNIT, "colour": 1.0}] * 10, "persim.units[0]: unknown parameter 'colour'"),
])
def test_a_malformed_unit_table_is_one_error_naming_dataset_and_field(
        tmp_path, cartpole_dataset, capsys, units, problem):
    meta = json.loads(cartpole_dataset.read_text())
    meta["persim"]["units"] = units
    cartpole_dataset.write_text(json.dumps(meta))
    for argv in (["data", "info", "--dataset", DS],
                 ["data", "card", "--dataset", DS, "--out", str(tmp_path / "cards")],
                 ["train", "--dataset", DS, "--out", str(tmp_path / "sim"), "--epochs", "1"]):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith(f"persim: error: dataset '{DS}': its metadata field persim.units"), err
        assert problem in err and err.count("\n") == 1
    assert not (tmp_path / "sim" / "simulator.pt").exists()


def test_a_policy_with_non_finite_weights_is_refused(tmp_path):
    import io
    import zipfile

    import torch

    src = policy_path("HeteroCartPole-v0", "test", policies.SHIPPED_POLICIES)
    bad = tmp_path / "nan.zip"
    with zipfile.ZipFile(src) as z, zipfile.ZipFile(bad, "w") as out:
        for item in z.namelist():
            data = z.read(item)
            if item == "policy.pth":
                state = torch.load(io.BytesIO(data), weights_only=True)
                state = {k: v * float("nan") if v.is_floating_point() else v for k, v in state.items()}
                buf = io.BytesIO()
                torch.save(state, buf)
                data = buf.getvalue()
            out.writestr(item, data)
    card = policies.read_card(src.with_suffix(".json"))
    with pytest.raises(ValueError, match="holds non-finite values"):
        load_weights(bad, "HeteroCartPole-v0", card["algo"], card["hyperparameters"].get("policy_kwargs"),
                     sha256=_sha256(bad))


def test_a_planted_build_folder_whose_replaced_is_a_link_installs_nothing(tmp_path, cartpole_dataset):
    from persim_gym import datasets

    root, outside = tmp_path / "minari", tmp_path / "outside"
    outside.mkdir()
    planted = root / ".persim-build-hostile~new-v0.zzz111"
    planted.mkdir()
    (planted / "replaced").symlink_to(outside)
    datasets.recover_interrupted_builds()
    assert not (root / "hostile" / "new-v0").exists() and not (root / "hostile" / "new-v0").is_symlink()


@pytest.mark.parametrize("policy", [{"a": 1}, ["random"], 3, None, ""], ids=repr)
def test_a_dataset_policy_that_is_no_name_is_one_line_naming_the_field(cartpole_dataset, capsys, policy):
    meta = json.loads(cartpole_dataset.read_text())
    meta["persim"]["policy"] = policy
    cartpole_dataset.write_text(json.dumps(meta))
    for argv in (["data", "info", "--dataset", DS],
                 ["data", "card", "--dataset", DS, "--out", str(cartpole_dataset.parents[5] / "c")]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and (f"dataset '{DS}': its metadata field persim.policy must be a "
                                         f"non-empty string") in err
        assert f"got {json.dumps(policy)} ({type(policy).__name__})" in err


def test_a_linked_namespace_in_the_datasets_root_is_never_followed(tmp_path, cartpole_dataset, capsys):
    from persim_gym import datasets

    root, elsewhere, inner = tmp_path / "minari", tmp_path / "elsewhere", tmp_path / "minari" / "inner"
    elsewhere.mkdir()
    inner.mkdir()
    (root / "evil").symlink_to(elsewhere)
    shutil.copytree(root / DS, elsewhere / "old-v0")      # a dataset only reachable through the link
    meta = elsewhere / "old-v0" / "data" / "metadata.json"
    meta.write_text(meta.read_text().replace(DS, "evil/old-v0"))
    before = sorted(p.relative_to(elsewhere) for p in elsewhere.rglob("*"))
    for argv in (["data", "build", "--env", "HeteroCartPole-v0", "--policy", "random", "--agents", "6",
                  "--dataset", "evil/new-v0"], ["data", "info", "--dataset", "evil/old-v0"]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"{root / 'evil'} is a symbolic link inside the datasets root" in err
    with pytest.raises(ValueError, match="is a symbolic link inside the datasets root"):
        datasets.delete("evil/old-v0")
    # a killed --force rebuild's old dataset, to be restored through a link into the root
    (root / "twisted").symlink_to(inner)
    (root / ".persim-build-twisted~x-v0.abc" / "replaced").mkdir(parents=True)
    with pytest.warns(UserWarning, match="or one reached through a symbolic link"):
        assert datasets.recover_interrupted_builds() == []
    assert not list(inner.iterdir()) and (root / ".persim-build-twisted~x-v0.abc" / "replaced").is_dir()
    assert sorted(p.relative_to(elsewhere) for p in elsewhere.rglob("*")) == before
