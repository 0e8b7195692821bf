"""Hostile inputs to ``persim policy train``, its checkpoints and cards, and to datasets: each is
refused with one line naming the file or argument, before any work or output."""

import hashlib
import json
import os
import shutil
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from persim_agent import policy_training
from persim_agent.cli import main
from persim_core.files import save_with_digest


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
    with pytest.raises(SystemExit):
        main(_policy_train(cartpole_model, " ", "--algo", "ppo"))
    assert "--out: give a path, not an empty string" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())
    assert main(_policy_train(cartpole_model, str(tmp_path / "a"))) == 2
    assert "--algo" in capsys.readouterr().err
    assert main(_policy_train(cartpole_model, str(tmp_path / "b"), "--algo", "ppo", "--resume")) == 2
    assert "no checkpoint policy.ckpt.pt" in capsys.readouterr().err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


@pytest.mark.parametrize("setting, field", [
    ("learning_rate=NaN", "learning_rate"), ("learning_rate=abc", "learning_rate"),
    ("n_steps=1", "n_steps"), ("batch_size=0", "batch_size"), ("gamma=2", "gamma"),
    ('policy_kwargs={"net_arch": [100000, 100000]}', "net_arch"),
    # settings SB3 does not have, or that persim sets itself: named, with the way to set them
    ("foo=1", "foo is not a setting of PPO; its settings: batch_size, clip_range"),
    ("device=cuda", "device is not an SB3 setting persim passes on; use --device"),
    ('rollout_buffer_class="x"', "rollout_buffer_class is not a setting of PPO"),
    # the eleventh run: settings SB3 asserts on mid-training, or that NaN turns off (the card held NaN)
    ("clip_range_vf=abc", "clip_range_vf must be null or a number in (0, 10]"),
    ("clip_range_vf=-5", "clip_range_vf must be null"), ("target_kl=NaN", "target_kl must be null"),
    ("target_kl=-1", "target_kl must be null"), ('target_kl="0.1"', "target_kl must be null"),
    ("stats_window_size=0", "stats_window_size must be an integer in 1..10**6"),
    ("rollout_buffer_kwargs={}", "rollout_buffer_kwargs is a setting of PPO persim does not check"),
    # the twentieth run: a net_arch dict without one of PPO's networks gave it no hidden layer
    ('policy_kwargs={"net_arch": {"qf": [8]}}', "net_arch for PPO must be a list of layer widths or a dict "
                                                "naming exactly pi and vf"),
    ('policy_kwargs={"net_arch": {"pi": [8]}}', "naming exactly pi and vf")])
def test_policy_train_hyperparameters_are_checked_before_sb3_builds_its_model(
        cartpole_model, tmp_path, capsys, setting, field):
    assert main(_policy_train(cartpole_model, str(tmp_path / "p"), "--algo", "ppo", "--set", setting)) == 2
    err = capsys.readouterr().err
    assert err.startswith("persim: error: hyperparameters: ") and field in err and err.count("\n") == 1
    assert "Traceback" not in err and not (tmp_path / "p").exists()


@pytest.mark.parametrize("algo, hp, problem", [
    ("sac", {"ent_coef": "auto_-1"}, "with an initial value in (0, 1e3]"),
    ("sac", {"ent_coef": "auto_0"}, "with an initial value in (0, 1e3]"),
    ("sac", {"ent_coef": "auto_nan"}, "with an initial value in (0, 1e3]"),
    ("sac", {"ent_coef": "auto_inf"}, "with an initial value in (0, 1e3]"),
    ("sac", {"ent_coef": "auto_1e400"}, "with an initial value in (0, 1e3]"),
    ("sac", {"ent_coef": "auto_foo"}, "ent_coef must be a number, 'auto' or 'auto_<initial value>'"),
    ("sac", {"policy_kwargs": {"net_arch": {"vf": [8]}}}, "naming exactly pi and qf"),
    ("dqn", {"policy_kwargs": {"net_arch": {"pi": [8]}}}, "net_arch for DQN must be a list of layer widths,"),
    ("sac", {"ent_coef": "auto_0.1", "policy_kwargs": {"net_arch": {"pi": [8], "qf": [8]}}}, None),
    ("ppo", {"policy_kwargs": {"net_arch": {"pi": [8], "vf": [8]}}}, None)])
def test_sb3_settings_that_assert_or_crash_mid_build_are_named_before_it(algo, hp, problem):
    """The twentieth hostile run: `ent_coef=auto_-1` was an AssertionError traceback, `auto_foo` a
    float() message naming neither, `auto_inf` diverged mid-training; a SAC net_arch dict without
    pi and any DQN dict crashed in SB3."""
    got = policy_training.hyperparameter_problem(algo, hp)
    assert (got is None) if problem is None else (problem in got), got


@pytest.mark.parametrize("setting, named", [
    ("batch_size=10000000", "batch_size 10000000 with net_arch [256, 256] would need about"),
    ('policy_kwargs={"net_arch": [4096, 4096, 4096, 4096, 4096, 4096, 4096, 4096, 4096, 4096, 4096, 4096]}',
     "batch_size 256 with net_arch [4096, 4096, 4096")])
def test_networks_and_batches_beyond_memory_are_refused_before_training(cartpole_model, tmp_path, capsys,
                                                                        setting, named):
    """The twenty-first hostile run: a DQN/TD3 batch of 10**7 and 16 layers of 4096 passed the
    memory check (buffer and envs only) and failed mid-training, one with a traceback."""
    assert main(_policy_train(cartpole_model, str(tmp_path / "p"), "--algo", "dqn", "--set",
                              "learning_starts=10", "--set", setting)) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"persim: error: {named}") and err.count("\n") == 1
    assert not (tmp_path / "p").exists()


def test_a_setting_given_twice_to_policy_train_is_refused(cartpole_model, tmp_path, capsys):
    """The twenty-first hostile run: `--set n_steps=32 --set n_steps=64` kept the later silently."""
    assert main(_policy_train(cartpole_model, str(tmp_path / "p"), "--algo", "ppo", "--set", "n_steps=32",
                              "--set", "n_steps=64")) == 2
    err = capsys.readouterr().err
    assert err == "persim: error: --set n_steps is given 2 times; give each setting once\n"
    assert not (tmp_path / "p").exists()


def test_policy_train_n_envs_beyond_memory_is_refused_before_allocating(cartpole_model, tmp_path, capsys):
    assert main(_policy_train(cartpole_model, str(tmp_path / "p"), "--algo", "ppo",
                              "--n-envs", str(10**9))) == 2
    err = capsys.readouterr().err
    assert err.startswith("persim: error: n_envs=1000000000 would need about") and err.count("\n") == 1


@pytest.fixture(scope="module")
def interrupted_policy(cartpole_model, tmp_path_factory):
    """policy.zip's weights-only checkpoint (policy.ckpt.pt/.ckpt.json) of a PPO run stopped after
    training, and the arguments that resume it."""
    out = tmp_path_factory.mktemp("policy") / "policy.zip"
    kwargs = dict(recipe="ppo", n_envs=2, hyperparameters={"n_steps": 16, "batch_size": 32},
                  eval_episodes=1, checkpoint_every=16)
    mp = pytest.MonkeyPatch()

    def stop(*args, **kwargs):
        raise KeyboardInterrupt
    mp.setattr(policy_training, "evaluate_on_real_env", stop)
    with pytest.raises(KeyboardInterrupt):
        policy_training.train_in_simulator(cartpole_model, 0, steps=64, out=out, **kwargs)
    mp.undo()
    assert out.with_suffix(".ckpt.pt").exists()
    return out, kwargs


def _adam_of_another_shape(s):
    for st in s["parameters"]["policy.optimizer"]["state"].values():
        st.update(exp_avg=torch.zeros(1), exp_avg_sq=torch.zeros(1))


def _nan_weight(s):
    weights = s["parameters"]["policy"]
    key = next(iter(weights))
    weights[key] = weights[key] * float("nan")


@pytest.mark.parametrize("craft, message", [
    (_adam_of_another_shape, "holds an optimizer state that does not fit"),
    (lambda s: s.update(num_timesteps=-5), "num_timesteps must be a multiple of n_envs 2 in 0..96"),
    (lambda s: s.update(num_timesteps=10**12), "num_timesteps must be a multiple of n_envs 2 in 0..96"),
    (lambda s: s.update(num_timesteps=33), "num_timesteps must be a multiple"),
    (_nan_weight, "policy holds non-finite or non-tensor weights"),
    (lambda s: s["parameters"]["policy.optimizer"]["param_groups"][0].update(betas=(2.0, 2.0)),
     "settings no Adam has")])
def test_a_crafted_policy_checkpoint_is_refused_at_resume(cartpole_model, interrupted_policy, tmp_path,
                                                          craft, message):
    src, kwargs = interrupted_policy
    out = tmp_path / "policy.zip"
    for suffix in (".ckpt.pt", ".ckpt.json"):
        shutil.copy(src.with_suffix(suffix), out.with_suffix(suffix))
    state = torch.load(out.with_suffix(".ckpt.pt"), weights_only=True)
    state.pop("digest")
    craft(state)          # with a digest that matches: what each check refuses on its own
    save_with_digest(out.with_suffix(".ckpt.pt"), state)
    with pytest.raises(ValueError) as e:
        policy_training.train_in_simulator(cartpole_model, 0, steps=64, out=out, resume=True, **kwargs)
    assert str(e.value).startswith(f"--resume: {out.with_suffix('.ckpt.pt')}")
    assert message in str(e.value) and "\n" not in str(e.value) and not out.exists()


def test_a_policy_checkpoint_with_a_flipped_byte_is_refused_at_resume(cartpole_model, interrupted_policy,
                                                                      tmp_path):
    """policy.ckpt.pt carries the digest of its tensors: one flipped byte inside a weight is
    refused, not trained on."""
    src, kwargs = interrupted_policy
    out = tmp_path / "policy.zip"
    for suffix in (".ckpt.pt", ".ckpt.json"):
        shutil.copy(src.with_suffix(suffix), out.with_suffix(suffix))
    state = torch.load(out.with_suffix(".ckpt.pt"), weights_only=True)
    first = next(v for v in state["parameters"]["policy"].values() if v.numel() > 8)
    needle = first.flatten()[:8].numpy().tobytes()
    data = bytearray(out.with_suffix(".ckpt.pt").read_bytes())
    at = bytes(data).index(needle)
    data[at + 2] ^= 0x01
    out.with_suffix(".ckpt.pt").write_bytes(bytes(data))
    with pytest.raises(ValueError, match="is damaged .its digest does not match its tensors.; train without"):
        policy_training.train_in_simulator(cartpole_model, 0, steps=64, out=out, resume=True, **kwargs)
    assert not out.exists()


def test_a_resume_may_name_the_model_another_way(cartpole_model, interrupted_policy, tmp_path, monkeypatch):
    src, kwargs = interrupted_policy
    out = tmp_path / "policy.zip"
    for suffix in (".ckpt.pt", ".ckpt.json"):
        shutil.copy(src.with_suffix(suffix), out.with_suffix(suffix))
    model = Path(cartpole_model)
    monkeypatch.chdir(model.parent)                      # relative, with a ./ the card never had
    card = policy_training.train_in_simulator(f"./{model.name}/", 0, steps=64, out=out, resume=True,
                                              **kwargs)
    assert card["num_timesteps"] >= 64 and out.exists()


@pytest.fixture(scope="module")
def trained_policy(cartpole_model, tmp_path_factory):
    """policy.zip and its card from persim policy train (PPO, 64 steps)."""
    out = tmp_path_factory.mktemp("trained") / "policy.zip"
    policy_training.train_in_simulator(cartpole_model, 0, "ppo", 64, out, eval_episodes=1,
                                       hyperparameters={"n_steps": 64})
    return out


def _edited_copy(policy, tmp_path, edit, value):
    """A copy of ``policy`` whose card has had ``edit(card, value)`` applied: (zip, card)."""
    out = tmp_path / "policy.zip"
    shutil.copy(policy, out)
    card = json.loads(policy.with_suffix(".json").read_text())
    edit(card, value)
    out.with_suffix(".json").write_text(json.dumps(card))
    return out, card


def _set(*keys):
    def edit(card, value):
        for k in keys[:-1]:
            card = card[k]
        card[keys[-1]] = value
    return edit


@pytest.mark.parametrize("edit, value, field", [
    (_set("algo"), ["ppo"], "algo"),
    (_set("hyperparameters", "policy_kwargs"), {"activation_fn": "os.system"}, "policy_kwargs"),
    (_set("hyperparameters", "policy_kwargs"), {"evil": 1}, "policy_kwargs"),
    (_set("hyperparameters", "policy_kwargs"), "x", "policy_kwargs"),
    (_set("hyperparameters", "policy_kwargs"), {"net_arch": [30000] * 3}, "net_arch"),
    (_set("hyperparameters", "policy_kwargs"), {"ortho_init": "x", "log_std_init": "y"}, "policy_kwargs"),
    (_set("hyperparameters", "use_sde"), "x", "use_sde"),
    (_set("simulator_options", "standardise"), "yes", "standardise"),
    (_set("agent_features"), 1, "agent_features"),
    (_set("env_id"), "HeteroPendulum-v0", "env_id")])
def test_a_crafted_policy_card_is_refused_naming_the_card_and_field(cartpole_model, trained_policy, tmp_path,
                                                                    edit, value, field):
    from persim_agent.kinds import load_model

    out, card = _edited_copy(trained_policy, tmp_path, edit, value)
    sim = load_model(cartpole_model)
    for read in (lambda: policy_training.read_policy_card(out, sim.env_id),
                 lambda: policy_training.policy_actor(out, card, sim, 0)):
        with pytest.raises(ValueError) as e:
            read()
        assert str(e.value).startswith(f"policy card {out.with_suffix('.json')}: ")
        assert field in str(e.value) and "\n" not in str(e.value)
    assert policy_training.read_policy_card(trained_policy)["algo"] == "ppo"


DS = "persim/cartpole/random-v0"


@pytest.fixture
def cartpole_data(tmp_path, monkeypatch):
    """The data folder (metadata.json, main_data.hdf5) of a small CartPole dataset under a private
    minari root."""
    from persim_gym import datasets

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    datasets.build("HeteroCartPole-v0", "random", 5, seed=0, progress=False)
    return tmp_path / "minari" / DS / "data"


def _edit_metadata(data: Path, edit) -> None:
    meta = json.loads((data / "metadata.json").read_text())
    edit(meta)
    (data / "metadata.json").write_text(json.dumps(meta))


def test_a_huge_integer_unit_is_one_line_in_the_unit_table_and_the_agents_file(cartpole_data, tmp_path):
    from persim_gym import datasets
    from persim_gym.family import family

    _edit_metadata(cartpole_data, lambda m: m["persim"]["units"][0].update(force=10**400))
    with pytest.raises(ValueError, match=r"metadata.json is missing or malformed \(JSONDecodeError\)"):
        datasets.statistics(DS)   # refused as it is parsed: no JSON persim reads holds such an integer
    _edit_metadata(cartpole_data, lambda m: m["persim"]["units"][0].update(force=1e308 * 10))
    with pytest.raises(ValueError, match=r"persim.units\[0\] must map force, length"):
        datasets.statistics(DS)
    agents = tmp_path / "agents.json"
    agents.write_text('[{"force": 1' + "0" * 400 + "}]")
    with pytest.raises(ValueError, match="agents.json' is not valid JSON: an integer of 401 digits"):
        datasets.read_agents_file(agents, family("HeteroCartPole-v0"))
    agents.write_text('[{"force": 1' + "0" * 400 + ".0}]")   # a float: inf, refused as out of range
    with pytest.raises(ValueError, match="agents.json', unit 0: parameter 'force' of HeteroCartPole-v0 "
                                         "must be finite"):
        datasets.read_agents_file(agents, family("HeteroCartPole-v0"))


def _replace(name, make):
    def edit(f):
        a = f[f"episode_1/{name}"][:]
        del f[f"episode_1/{name}"]
        f["episode_1"].create_dataset(name, data=make(a))
    return edit


@pytest.mark.parametrize("edit, message", [
    (lambda f: f["episode_1/actions"].__setitem__(3, 7), "episode 1: actions must be in 0..1, got 7"),
    (lambda f: f["episode_1/actions"].__setitem__(3, -1), "episode 1: actions must be in 0..1, got -1"),
    (_replace("actions", lambda a: a.astype(np.float64) + 0.5), "episode 1: actions must be integers"),
    (_replace("observations", lambda o: o[:5]), "episode 1: observations must be numbers of shape"),
    (_replace("observations", lambda o: np.zeros((len(o), 7), np.float32)), "episode 1: observations"),
    (_replace("observations", lambda o: o.astype("S8")), "episode 1: observations must be numbers"),
    (_replace("rewards", lambda r: r * np.nan), "episode 1: rewards hold non-finite values"),
    # the twenty-second hostile run: flags moved or flipped were read, and cut K-step training rollouts
    (lambda f: f["episode_1/terminations"].__setitem__(3, True),
     "episode 1: step 3 of "),
    (lambda f: f["episode_1/truncations"].__setitem__(5, True),
     "is flagged terminated or truncated, but the episode goes on; the file is damaged"),
    # the twenty-third: the family's rule was evaluated only for episodes of the time limit's length
    (lambda f: f["episode_1/observations"].__setitem__((-1, 2), 0.1),
     "episode 1: it ends after"),
    (lambda f: f["episode_1/observations"].__setitem__((3, 0), 100.0),
     "episode 1: step 2 of "),
    (lambda f: f["episode_1/terminations"].__setitem__(-1, False),
     "is flagged terminated=False, truncated=False; HeteroCartPole-v0 ends such an episode with "
     "terminated=True, truncated=False")])
def test_episode_arrays_are_checked_against_the_env_spaces(cartpole_data, edit, message):
    import h5py

    from persim_gym import datasets

    with h5py.File(cartpole_data / "main_data.hdf5", "r+") as f:
        edit(f)
    with pytest.raises(ValueError) as e:
        datasets.load_transitions(DS)
    assert str(e.value).startswith(f"dataset '{DS}': ") and message in str(e.value)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("edit", [
    lambda f: f["episode_1/actions"].__setitem__(4, 1 - f["episode_1/actions"][4]),
    lambda f: f["episode_2/observations"].__setitem__((3, 0), f["episode_2/observations"][3, 0] + 1e-3)])
def test_a_value_moved_within_its_bounds_is_refused_by_the_arrays_hash(cartpole_data, edit):
    """The twenty-sixth hostile run's F4: an action flipped, or an observation moved a little,
    passed every check (the value in range, the reward and the episode's end unchanged) and
    trained. A build records its arrays' SHA-256 (the card's ``sha256``), checked at each load."""
    import h5py

    from persim_gym import datasets

    meta = json.loads((cartpole_data / "metadata.json").read_text())["persim"]
    assert meta["arrays_sha256"] == datasets.statistics(DS)["sha256"]
    with h5py.File(cartpole_data / "main_data.hdf5", "r+") as f:
        edit(f)
    with pytest.raises(ValueError) as e:
        datasets.load_transitions(DS)
    assert str(e.value).startswith(f"dataset '{DS}': its arrays hash to ") and \
        f"not the arrays_sha256 {meta['arrays_sha256'][:12]}" in str(e.value)
    assert "the file is damaged, rebuild it with `persim data build ... --force`" in str(e.value)
    with pytest.raises(ValueError, match="its arrays hash to"):
        datasets.statistics(DS)
    # a dataset built before the hash was recorded is read, checked by the rest alone
    _edit_metadata(cartpole_data, lambda m: m["persim"].pop("arrays_sha256"))
    assert len(datasets.load_transitions(DS)) > 0


@pytest.mark.parametrize("value", [5, "ab" * 31, "AB" * 32, None])
def test_an_arrays_hash_that_is_not_one_is_named(cartpole_data, value):
    from persim_gym import datasets

    _edit_metadata(cartpole_data, lambda m: m["persim"].__setitem__("arrays_sha256", value))
    with pytest.raises(ValueError, match="its metadata field persim.arrays_sha256 must be a SHA-256 hex"):
        datasets.load_transitions(DS)


@pytest.mark.parametrize("infos, got", [(np.array([np.nan]), '"force": NaN'),
                                        (np.zeros(0), '"force": null')])
def test_units_read_from_a_combined_dataset_infos_are_checked(cartpole_data, infos, got):
    import h5py

    from persim_gym import datasets

    def combined(m):
        del m["persim"]
        m["combined_datasets"] = [DS]
    _edit_metadata(cartpole_data, combined)
    with h5py.File(cartpole_data / "main_data.hdf5", "r+") as f:
        del f["episode_0/infos/force"]
        f["episode_0/infos"].create_dataset("force", data=infos)
    with pytest.raises(ValueError) as e:
        datasets.load_transitions(DS)
    assert "the unit of its episodes' infos[0] must map force" in str(e.value) and got in str(e.value)


@pytest.mark.parametrize("value", [5, "persim/cartpole/random-v0", [DS, 3]])
def test_a_combined_datasets_field_that_is_not_a_list_of_ids_is_named(cartpole_data, value):
    """It was 'can only join an iterable', naming neither the dataset nor the field."""
    from persim_gym import datasets

    def combined(m):
        del m["persim"]
        m["combined_datasets"] = value
    _edit_metadata(cartpole_data, combined)
    with pytest.raises(ValueError, match=rf"dataset '{DS}': its metadata's combined_datasets must be a "
                                         rf"list of dataset ids"):
        datasets.load_transitions(DS)


@pytest.mark.parametrize("damage, message", [
    ("infos", "episode 3 records force=99 at step 0 in its infos, but the unit table gives"),
    # the twenty-second hostile run: only the first step's record was checked
    ("later", "episode 3 records unit=1 at step 2 in its infos, but the unit table gives 3"),
    # the eighth hostile run: episodes 0 and 2 swapped, their physics deleted, unit 0 trained on
    # unit 2's trajectory (exit 0); their recorded unit numbers give them away
    ("swap", "episode 0 records unit=2 at step 0 in its infos, but the unit table gives 0"),
    ("drop", r"episode 3 records no length in its infos \(a build writes it at every step\)"),
    ("id", None)])
def test_episodes_that_contradict_the_unit_table_are_refused(cartpole_data, damage, message):
    """An episode whose recorded physics is not its unit's was trained on with exit 0; an ``id``
    attribute edited in the file is never read (minari numbers episodes by their group names)."""
    import h5py

    from persim_gym import datasets

    with h5py.File(cartpole_data / "main_data.hdf5", "r+") as f:
        ep = f["episode_3"]
        if damage == "infos":
            force = ep["infos/force"][()]
            del ep["infos/force"]
            ep["infos"].create_dataset("force", data=np.full_like(force, 99.0))
        elif damage == "swap":
            f.move("episode_0", "episode_x")
            f.move("episode_2", "episode_0")
            f.move("episode_x", "episode_2")
            for name in ("episode_0", "episode_2"):
                del f[f"{name}/infos/force"], f[f"{name}/infos/length"]
        elif damage == "drop":
            del ep["infos/length"]
        elif damage == "later":
            ep["infos/unit"][2] = 1
        else:
            ep.attrs["id"] = 1000
    if message is None:
        assert np.count_nonzero(datasets.load_transitions(DS).unit == 3) > 0
        return
    with pytest.raises(ValueError, match=message):
        datasets.load_transitions(DS)


def test_physics_edited_in_every_place_a_build_writes_it_changes_recipe_sha256(cartpole_data, tmp_path,
                                                                               capsys):
    """The twenty-third hostile run (F2): unit 3's length edited consistently in the unit table, the
    episode's options and its infos passed every check, and the arrays' ``sha256`` (hence the card)
    stayed the same. ``recipe_sha256`` names the change, and the card refuses to be replaced by it."""
    import h5py

    from persim_gym import cards, datasets

    before = datasets.statistics(DS)
    card = cards.write_card(DS, tmp_path / "cards").with_suffix(".json")   # as `data card --out tmp_path`
    _edit_metadata(cartpole_data, lambda m: m["persim"]["units"][3].update(length=0.5))
    with h5py.File(cartpole_data / "main_data.hdf5", "r+") as f:
        ep = f["episode_3"]
        ep.attrs["options/params/length"] = 0.5
        ep["infos/length"][:] = 0.5
    assert datasets.load_transitions(DS).units[3]["length"] == 0.5   # consistent: it still loads
    after = datasets.statistics(DS)
    assert after["sha256"] == before["sha256"] and after["recipe_sha256"] != before["recipe_sha256"]
    assert json.loads(card.read_text())["recipe_sha256"] == before["recipe_sha256"]
    assert main(["data", "card", DS, "--out", str(tmp_path)]) == 2
    assert (f"is not the one its card {card} records (recipe_sha256 {after['recipe_sha256'][:12]}..., "
            f"the card {before['recipe_sha256'][:12]}...)") in capsys.readouterr().err


@pytest.mark.parametrize("edit, message", [
    ("meta seed", r"episode 0 was reset with seed \d+, not the one the build's seed 1 gives"),
    ("options", r"episode 2 was reset with \{.*'force': 14\.0.*\}, but the unit table gives"),
    ("episode seed", r"episode 3 was reset with seed 7, not the one the build's seed 0 gives")])
def test_an_edited_build_seed_or_episode_reset_is_refused(cartpole_data, edit, message):
    """The twenty-fourth hostile run (F8): the metadata's seed (the card's rebuild command then built
    other arrays), one episode's physics in its reset options, or its reset seed, edited alone,
    were accepted by `data info`, `data card` and `train`."""
    import h5py

    from persim_gym import datasets

    if edit == "meta seed":
        _edit_metadata(cartpole_data, lambda m: m["persim"].update(seed=1))
    else:
        with h5py.File(cartpole_data / "main_data.hdf5", "r+") as f:
            if edit == "options":
                f["episode_2"].attrs["options/params/force"] = 14.0
            else:
                f["episode_3"].attrs["seed"] = 7
    with pytest.raises(ValueError, match=message):
        datasets.load_transitions(DS)


def test_a_relabelled_policy_is_refused_and_changes_the_recipe(cartpole_data):
    """F8: ``persim.policy`` edited from random to pure-eps40 was accepted, and carded."""
    from persim_gym import datasets

    before = datasets.statistics(DS)["recipe_sha256"]
    _edit_metadata(cartpole_data, lambda m: m["persim"].update(policy="pure-eps40"))
    with pytest.raises(ValueError, match="records behaviour policy 'pure-eps40', but it was built by "
                                         "'random'"):
        datasets.load_transitions(DS)
    _edit_metadata(cartpole_data, lambda m: m.update(algorithm_name="persim behaviour policy 'pure-eps40'"))
    # edited consistently it loads; its recipe_sha256 (a card's) tells
    assert datasets.statistics(DS)["recipe_sha256"] != before


def test_data_card_of_several_datasets_checks_them_all_before_writing_any(cartpole_data, tmp_path,
                                                                          capsys):
    """The twenty-fourth hostile run (F7): ``data card A B`` wrote A's card, then refused B's (a
    rebuilt dataset), leaving an index that did not list A."""
    from persim_gym import datasets

    assert main(["data", "card", DS, "--out", str(tmp_path)]) == 0

    def files():
        return {p.name: p.read_bytes() for p in [tmp_path / "README.md", *(tmp_path / "cards").iterdir()]}
    before = files()
    datasets.build("HeteroCartPole-v0", "random", 5, seed=7, progress=False, force=True)
    datasets.build("HeteroMountainCar-v0", "random", 5, seed=0, progress=False)
    capsys.readouterr()
    assert main(["data", "card", "persim/mountaincar/random-v0", DS, "--out", str(tmp_path)]) == 2
    assert "is not the one its card" in capsys.readouterr().err
    assert files() == before
    assert main(["data", "card", "persim/mountaincar/random-v0", DS, "--out", str(tmp_path), "--force"]) == 0
    rows = {r.split("|")[1].strip(): r.split("|")[2].strip() for r in (tmp_path / "README.md").read_text()
            .splitlines() if r.startswith("| persim/")}
    assert rows["persim/mountaincar/random-v0"] == rows["persim/cartpole/random-v0"] == "5"


def test_data_list_skips_a_dataset_with_a_malformed_persim_field(cartpole_data, capsys):
    bad = cartpole_data.parent.parent / "bad-v0"
    shutil.copytree(cartpole_data.parent, bad)
    meta = json.loads((bad / "data" / "metadata.json").read_text())
    meta.update(dataset_id="persim/cartpole/bad-v0", persim=[1])
    (bad / "data" / "metadata.json").write_text(json.dumps(meta))
    assert main(["data", "list"]) == 0
    out, err = capsys.readouterr()
    assert DS in out and "bad-v0" not in out
    assert err == ("persim: warning: dataset 'persim/cartpole/bad-v0' skipped: its metadata field persim "
                   "must be a JSON object, got list\n")


@pytest.mark.parametrize("edit, value, field", [
    (_set("simulator_options", "standardise"), True, "standardise"),
    (_set("agent_features"), True, "agent_features"),
    (_set("hyperparameters", "policy_kwargs"), {"net_arch": [8]}, "policy_kwargs")])
def test_a_card_edit_the_policy_zip_disagrees_with_is_refused(cartpole_model, trained_policy, tmp_path,
                                                              edit, value, field):
    from persim_agent.kinds import load_model

    out, card = _edited_copy(trained_policy, tmp_path, edit, value)
    with pytest.raises(ValueError, match=f"policy card .*policy.json: {field} differs? from what policy.zip"):
        policy_training.read_policy_card(out)
    with pytest.raises(ValueError, match=f"{field} differ"):
        policy_training.policy_actor(out, card, load_model(cartpole_model), 0)
    act = policy_training.policy_actor(trained_policy, policy_training.read_policy_card(trained_policy),
                                       load_model(cartpole_model), 0)
    assert act(np.zeros(4, np.float32)) in (0, 1)


# ------------------------------------------------------------ eighth hostile run: policy pairs
def _copy_pair(policy, tmp_path):
    out = tmp_path / "policy.zip"
    shutil.copy(policy, out)
    shutil.copy(policy.with_suffix(".json"), out.with_suffix(".json"))
    return out


def test_a_retraining_interrupted_in_its_evaluation_keeps_the_old_pair(
        cartpole_model, trained_policy, tmp_path, monkeypatch):
    """The new zip was renamed into place before the real-env evaluation and the card after it:
    Ctrl-C there left the new weights under the old card, and both were read (exit 0)."""
    out = _copy_pair(trained_policy, tmp_path)
    before = out.read_bytes(), out.with_suffix(".json").read_bytes()

    def stop(*args, **kwargs):
        raise KeyboardInterrupt
    monkeypatch.setattr(policy_training, "evaluate_on_real_env", stop)
    with pytest.raises(KeyboardInterrupt):
        policy_training.train_in_simulator(cartpole_model, 0, "ppo", 64, out, eval_episodes=1, seed=1,
                                           hyperparameters={"n_steps": 64})
    assert (out.read_bytes(), out.with_suffix(".json").read_bytes()) == before
    left = sorted(p.name for p in tmp_path.iterdir())
    assert left == ["policy.ckpt.json", "policy.ckpt.pt", "policy.json", "policy.zip"]


def _rezip(src, dst, settings: bytes | None = None):
    """``src``'s entries copied to ``dst``, its settings entry replaced by ``settings``."""
    import zipfile
    with zipfile.ZipFile(src) as a, zipfile.ZipFile(dst, "w") as b:
        for name in a.namelist():
            data = a.read(name)
            b.writestr(name, settings if name == policy_training.SHAPING_ENTRY and settings else data)


def test_a_card_reads_only_the_zip_it_was_written_with(trained_policy, tmp_path):
    out = _copy_pair(trained_policy, tmp_path)
    _rezip(trained_policy, out)     # the same entries, other bytes: another pair's zip
    with pytest.raises(ValueError, match=r"policy\.json records another policy\.zip \(its SHA-256 differs\)"):
        policy_training.read_policy_card(out)


def test_a_key_twice_in_the_zips_settings_is_refused(trained_policy, tmp_path):
    """Its persim-settings.json was read with plain json.loads, which keeps the last of two keys."""
    import hashlib
    import zipfile
    out = _copy_pair(trained_policy, tmp_path)
    with zipfile.ZipFile(trained_policy) as z:
        text = z.read(policy_training.SHAPING_ENTRY).decode()
    _rezip(trained_policy, out, ('{"algo": "dqn", ' + text[1:]).encode())
    card = json.loads(out.with_suffix(".json").read_text())
    card["policy_sha256"] = hashlib.sha256(out.read_bytes()).hexdigest()   # the attacker recomputes it
    out.with_suffix(".json").write_text(json.dumps(card))
    with pytest.raises(ValueError, match=r"not a policy zip with readable settings \(the key 'algo' appears "
                                         r"twice"):
        policy_training.read_policy_card(out)


def test_a_fifo_in_a_policy_zips_place_is_refused_not_waited_on(trained_policy, tmp_path):
    import signal
    out = tmp_path / "policy.zip"
    shutil.copy(trained_policy.with_suffix(".json"), out.with_suffix(".json"))
    os.mkfifo(out)
    signal.signal(signal.SIGALRM, signal.default_int_handler)
    signal.alarm(20)   # a read that blocks fails the test instead of hanging it
    try:
        with pytest.raises(ValueError, match="is not a regular file"):
            policy_training.read_policy_card(out)
        from persim_gym.policies import load_weights
        with pytest.raises(ValueError, match="is not a regular file"):
            load_weights(out, "HeteroCartPole-v0", "ppo", sha256="0" * 64)
    finally:
        signal.alarm(0)


def test_a_fifo_in_a_policy_checkpoints_place_is_refused_at_resume(cartpole_model, interrupted_policy,
                                                                   tmp_path):
    """policy train --resume waited forever on it: torch.load was given the path."""
    import signal
    src, kwargs = interrupted_policy
    out = tmp_path / "policy.zip"
    shutil.copy(src.with_suffix(".ckpt.json"), out.with_suffix(".ckpt.json"))
    os.mkfifo(out.with_suffix(".ckpt.pt"))
    signal.signal(signal.SIGALRM, signal.default_int_handler)
    signal.alarm(20)   # a read that blocks fails the test instead of hanging it
    try:
        with pytest.raises(ValueError, match=r"is not a policy checkpoint \(.*is not a regular file"):
            policy_training.train_in_simulator(cartpole_model, 0, steps=64, out=out, resume=True, **kwargs)
    finally:
        signal.alarm(0)


def test_observations_beyond_any_environment_are_refused_before_training(cartpole_data):
    """A finite 3e38 ended in 'training loss became inf ... lower the learning rate', mid-training."""
    import h5py

    from persim_gym import datasets

    with h5py.File(cartpole_data / "main_data.hdf5", "r+") as f:
        obs = f["episode_1/observations"][()]
        obs[0, 1] = 3e38
        del f["episode_1/observations"]
        f["episode_1"].create_dataset("observations", data=obs)
    with pytest.raises(ValueError, match=r"episode 1: observations reach 3e\+38, beyond 1e\+06"):
        datasets.load_transitions(DS)


# ------------------------------------------------------------------ ninth hostile run: datasets
def test_data_info_checks_the_episodes_as_training_does(cartpole_data, capsys):
    """data info and data card printed statistics of an episode training refused."""
    import h5py

    with h5py.File(cartpole_data / "main_data.hdf5", "r+") as f:
        del f["episode_2/infos/length"]
    for argv in (["data", "info", "--dataset", DS],
                 ["data", "card", "--dataset", DS, "--out", str(cartpole_data.parents[5] / "c")]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "episode 2 records no length in its infos" in err


def test_an_episode_declaring_more_steps_than_recorded_is_refused_unread(cartpole_data):
    """469 KB of unwritten compressed chunks declared 10**8 steps: 5 GB read before a refusal."""
    import h5py

    from persim_gym import datasets

    n = 10**9
    with h5py.File(cartpole_data / "main_data.hdf5", "r+") as f:
        ep = f["episode_0"]
        for key, shape, dtype in (("observations", (n + 1, 4), "<f4"), ("actions", (n,), "int64"),
                                  ("rewards", (n,), "<f8")):
            del ep[key]
            ep.create_dataset(key, shape=shape, dtype=dtype, chunks=True, compression="gzip")
    assert (cartpole_data / "main_data.hdf5").stat().st_size < 10**7
    with pytest.raises(ValueError, match=r"its episodes hold 1,000,000,\d+ steps, but its metadata records"):
        datasets.load_transitions(DS)


def test_an_array_declared_in_an_episodes_infos_counts_in_the_size_check(cartpole_data):
    """The twenty-eighth hostile run's F2: arrays nested in an episode's infos group were left out
    of the size check; 2e9 float64 of unwritten chunks there (a 190 KB file) read 15 GiB. The
    thirtieth's F2: refused, it was told to "use a smaller value": an array longer than its
    episode is damage, and one too large for memory names both readings."""
    import h5py

    from persim_gym import datasets

    with h5py.File(cartpole_data / "main_data.hdf5", "r+") as f:
        n = f["episode_0/rewards"].shape[0]
        f["episode_0/infos"].create_dataset("extra", shape=(20_000_000_000,), dtype="f8",
                                            chunks=(1_000_000,), compression="gzip")
    assert (cartpole_data / "main_data.hdf5").stat().st_size < 10**6
    with pytest.raises(ValueError, match=rf"'{DS}': episode_0: its array infos/extra declares "
                                         rf"20,000,000,000 rows, more than its {n} steps \(\+1\); the file "
                                         r"is damaged, rebuild it"):
        datasets.load_transitions(DS)
    with h5py.File(cartpole_data / "main_data.hdf5", "r+") as f:
        del f["episode_0/infos/extra"]
        f["episode_0/infos"].create_dataset("extra", shape=(n + 1, 2 * 10**10 // (n + 1)), dtype="f8",
                                            chunks=(1, 1_000_000), compression="gzip")
    with pytest.raises(ValueError, match=rf"dataset '{DS}' \(\d+ steps\) would need about \d+\.\d GiB, "
                                         r".*; read it on a machine with more memory, or, if the file is "
                                         r"damaged, rebuild it"):
        datasets.load_transitions(DS)


def test_a_policy_zip_that_would_inflate_beyond_any_policy_is_refused_before_inflating(tmp_path):
    import zipfile

    from persim_gym.policies import MAX_POLICY_BYTES, load_weights

    bomb = tmp_path / "bomb.zip"
    with zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as z, \
            z.open("policy.pth", "w", force_zip64=True) as f:
        for _ in range(MAX_POLICY_BYTES // 2**24 + 1):
            f.write(bytes(2**24))
    assert bomb.stat().st_size < 2 * 2**20
    with pytest.raises(ValueError, match=r"policy\.pth would inflate to 272 MiB, beyond 256 MiB"):
        load_weights(bomb, "HeteroCartPole-v0", "ppo", sha256=hashlib.sha256(bomb.read_bytes()).hexdigest())


def _reweighted(src: Path, dst: Path) -> Path:
    """A copy of the policy zip ``src`` whose weights are negated: the same architecture, intact
    CRCs, another policy."""
    import io
    import zipfile

    with zipfile.ZipFile(src) as z, zipfile.ZipFile(dst, "w") as out:
        for item in z.namelist():
            data = z.read(item)
            if item == "policy.pth":
                state = torch.load(io.BytesIO(data), weights_only=True)
                buf = io.BytesIO()
                torch.save({k: -v if v.is_floating_point() else v for k, v in state.items()}, buf)
                data = buf.getvalue()
            out.writestr(item, data)
    return dst


@pytest.mark.parametrize("recipe", ["removed", None])
def test_a_card_without_its_recipe_still_refuses_a_swapped_zip(cartpole_model, trained_policy, tmp_path,
                                                               capsys, recipe):
    def edit(card, value):
        card.pop("recipe") if value == "removed" else card.update(recipe=value)
    out, _ = _edited_copy(trained_policy, tmp_path, edit, recipe)
    _reweighted(trained_policy, out)
    assert main(["eval", "reward", "--model", str(cartpole_model), "--planner", "sb3", "--policy-file",
                 str(out), "--units", "0", "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    # refused for the card itself now (the twentieth run: a zip trained in a simulator is read only
    # through a full card), before its SHA-256 is compared
    assert err.startswith("persim: error: policy card ") and "recipe" in err and err.count("\n") == 1


def test_a_policy_zip_swapped_after_its_check_is_refused_not_loaded(cartpole_model, trained_policy,
                                                                    tmp_path, monkeypatch):
    from persim_agent.kinds import load_model

    out, card = _edited_copy(trained_policy, tmp_path, lambda c, v: None, None)
    other = _reweighted(trained_policy, tmp_path / "other.zip")
    check = policy_training._check_card_matches

    def check_then_swap(path, card):   # the swap lands between the check and the load
        check(path, card)
        os.replace(other, path)
    monkeypatch.setattr(policy_training, "_check_card_matches", check_then_swap)
    with pytest.raises(ValueError, match="is not the one its card policy.json records"):
        policy_training.policy_actor(out, card, load_model(cartpole_model), 0)


def test_a_behaviour_policy_zip_swapped_whole_is_refused(tmp_path, monkeypatch):
    from persim_gym import policies

    root = tmp_path / "policies"
    monkeypatch.setenv("PERSIM_POLICY_DIR", str(root))
    shutil.copytree(policies.SHIPPED_POLICIES / "cartpole", root / "cartpole")
    policies.load_policy("HeteroCartPole-v0", 0)                     # the pair as shipped loads
    shutil.copy(root / "cartpole" / "test-policy.zip", root / "cartpole" / "train-agent-0.zip")
    swapped = r"train-agent-0.zip is not the one its card train-agent-0.json records \(its SHA-256 differs\)"
    with pytest.raises(ValueError, match=swapped):
        policies.load_policy("HeteroCartPole-v0", 0)
    card = root / "cartpole" / "train-agent-1.json"
    fields = json.loads(card.read_text())
    card.write_text(json.dumps({k: v for k, v in fields.items() if k != "policy_sha256"}))
    with pytest.raises(ValueError, match="lacks the field 'policy_sha256'"):
        policies.load_policy("HeteroCartPole-v0", 1)


def test_behaviour_pairs_swapped_whole_or_a_foreign_test_policy_are_refused_before_collecting(
        tmp_path, monkeypatch, capsys):
    """The eleventh hostile run: train-agent-0 and -1 swapped as zip+card pairs built a `pure`
    dataset with each other's policies; a MountainCar test policy was found after collecting."""
    from persim_gym import datasets, policies

    root = tmp_path / "policies" / "cartpole"
    monkeypatch.setenv("PERSIM_POLICY_DIR", str(tmp_path / "policies"))
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    shutil.copytree(policies.SHIPPED_POLICIES / "cartpole", root)
    for suffix in (".zip", ".json"):
        a, b = root / f"train-agent-0{suffix}", root / f"train-agent-1{suffix}"
        a.rename(tmp_path / "t"), b.rename(a), (tmp_path / "t").rename(b)
    with pytest.raises(ValueError, match="is the card of HeteroCartPole-v0 policy '1', not of "
                                         "HeteroCartPole-v0 policy '0'"):
        policies.load_policy("HeteroCartPole-v0", 0)
    assert main(["behaviour", "list"]) == 2      # the listing shows no swapped (or forged) names either
    assert "not of HeteroCartPole-v0 policy '0' its name says" in capsys.readouterr().err
    shutil.rmtree(root)
    shutil.copytree(policies.SHIPPED_POLICIES / "cartpole", root)
    for suffix in (".zip", ".json"):
        shutil.copy(policies.SHIPPED_POLICIES / "mountaincar" / f"test-policy{suffix}", root)
    collected = []
    real = datasets._collect
    monkeypatch.setattr(datasets, "_collect", lambda *a, **k: collected.append(1) or real(*a, **k))
    assert main(["data", "build", "--env", "HeteroCartPole-v0", "--policy", "pure", "--agents", "6",
                 "--dataset", "hx/mc-v0"]) == 2
    err = capsys.readouterr().err
    assert "is the card of HeteroMountainCar-v0 policy 'test'" in err and collected == []


def test_a_standardised_policy_is_refused_in_another_simulator_than_its_own(cartpole_model, tmp_path):
    """The eleventh hostile run: its observations were standardised with the other model's
    statistics (unit 4: 157 against 200), exit 0."""
    from persim_agent import api
    from persim_agent.kinds import load_model

    out = tmp_path / "policy.zip"
    policy_training.train_in_simulator(cartpole_model, 0, "ppo", 64, out, eval_episodes=1,
                                       hyperparameters={"n_steps": 64}, standardise=True)
    card = policy_training.read_policy_card(out)
    policy_training.policy_actor(out, card, load_model(cartpole_model), 0)     # its own: acts
    other = api.train("persim/cartpole/random-v0", tmp_path / "other", epochs=1, seed=1, progress=False)
    with pytest.raises(ValueError, match="sees observations standardised by the simulator it was trained in"):
        policy_training.policy_actor(out, card, load_model(tmp_path / "other"), 0)
    assert other.weights_sha256 != card["simulator_sha256"]


# --------------------------------------------------------------------------- twelfth hostile run
def test_policy_dir_problems_are_named_not_fallen_back_from(tmp_path, monkeypatch, capsys):
    """A card whose zip is gone fell back to the shipped policy (exit 0); a file as
    $PERSIM_POLICY_DIR was ignored; inside the datasets root it was blamed on --out; an integer of
    5,000 digits in a card named no file."""
    from persim_gym import policies

    root = tmp_path / "policies"
    monkeypatch.setenv("PERSIM_POLICY_DIR", str(root))
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    (root / "cartpole").mkdir(parents=True)
    card = root / "cartpole" / "test-policy.json"
    shutil.copy(policies.SHIPPED_POLICIES / "cartpole" / "test-policy.json", card)
    with pytest.raises(ValueError, match=r"test-policy.json has no test-policy.zip beside it"):
        policies.load_policy("HeteroCartPole-v0", "test")
    shutil.copy(policies.SHIPPED_POLICIES / "cartpole" / "test-policy.zip", root / "cartpole")
    card.write_text(card.read_text().replace('"steps": 32500', '"steps": 1' + "0" * 5000))
    assert main(["behaviour", "list"]) == 2
    assert f"policy card {card} is not valid JSON (an integer of 5,001 digits" in capsys.readouterr().err
    (tmp_path / "afile").write_text("x")
    monkeypatch.setenv("PERSIM_POLICY_DIR", str(tmp_path / "afile"))
    assert main(["behaviour", "list"]) == 2
    assert f"$PERSIM_POLICY_DIR {tmp_path / 'afile'} is not a directory" in capsys.readouterr().err
    monkeypatch.setenv("PERSIM_POLICY_DIR", str(tmp_path / "minari" / "persim"))
    assert main(["behaviour", "train", "--env", "HeteroCartPole-v0", "--which", "0", "--steps", "100"]) == 2
    assert capsys.readouterr().err.startswith(f"persim: error: $PERSIM_POLICY_DIR {tmp_path / 'minari'}")


def test_trust_policy_file_with_a_carded_policy_is_refused(cartpole_model, trained_policy, capsys):
    assert main(["eval", "reward", "--model", str(cartpole_model), "--planner", "sb3", "--policy-file",
                 str(trained_policy), "--trust-policy-file", "--units", "0", "--episodes", "1"]) == 2
    assert "is for a bare SB3 zip; " in capsys.readouterr().err


def test_learned_env_settings_of_the_wrong_type_are_refused(cartpole_model):
    from persim_agent.vec_env import SimVecEnv

    with pytest.raises(ValueError, match="bf16 must be True or False, got 'no'"):
        gym.make("PersonalizedSim-v0", model=str(cartpole_model), unit=0, bf16="no")
    with pytest.raises(ValueError, match="bf16 must be True or False, got 'no'"):
        SimVecEnv(cartpole_model, 0, num_envs=2, bf16="no")
    with pytest.raises(ValueError, match=r"start_pool must be an integer in 1\.\.100,000"):
        SimVecEnv(cartpole_model, 0, num_envs=2, start_pool=10**10)
    for name in ("standardise", "agent_features"):   # the fifteenth run: "no" turned them on
        with pytest.raises(ValueError, match=f"{name} must be True or False, got 'no'"):
            SimVecEnv(cartpole_model, 0, num_envs=2, **{name: "no"})


def test_a_learned_vector_env_too_large_for_memory_is_refused_with_an_estimate(cartpole_model):
    """The fifteenth run: `gym.make_vec("PersonalizedSim-v0", num_envs=10**9)` filled 13 GB before
    numpy's MemoryError (SimVecEnv had the estimate)."""
    with pytest.raises(ValueError, match=r"num_envs=1000000000 would need about [0-9.]+ GiB, more than"):
        gym.make_vec("PersonalizedSim-v0", num_envs=10**9, model=str(cartpole_model), unit=0)


# --------------------------------------------------------------------------- thirteenth hostile run
def test_a_policy_resume_in_a_retrained_simulator_is_refused(cartpole_model, interrupted_policy,
                                                             tmp_path):
    """The model was retrained in place (`train --force`) and --resume went on in the new one."""
    out, kwargs = interrupted_policy
    model, policy = tmp_path / "m", tmp_path / "p"
    shutil.copytree(cartpole_model, model)
    policy.mkdir()
    for f in out.parent.glob("policy.ckpt*"):
        shutil.copy(f, policy)
    state = json.loads((policy / "policy.ckpt.json").read_text())
    state["settings"]["model"], state["model_path"] = str(model), str(model.resolve())
    (policy / "policy.ckpt.json").write_text(json.dumps(state))
    from persim_agent import api
    api.train("persim/cartpole/random-v0", model, epochs=1, ensemble=3, seed=5, progress=False)   # in place
    with pytest.raises(ValueError, match=r"made with other settings \(simulator_sha256\)"):
        policy_training.train_in_simulator(model, 0, steps=64, out=policy / "policy.zip", resume=True,
                                           **kwargs)


def test_a_guide_policy_folder_is_read_as_its_policy_zip(tmp_path, monkeypatch, capsys):
    """`policy train --out DIR` writes DIR/policy.zip; --guide-policy-file DIR said it had no card
    (a continuous family: guiding seeds iCEM)."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    model, policy = str(tmp_path / "m"), str(tmp_path / "p")
    assert main(["data", "build", "--env", "HeteroPendulum-v0", "--policy", "random", "--agents", "6"]) == 0
    assert main(["train", "--dataset", "persim/pendulum/random-v0", "--out", model, "--epochs", "1"]) == 0
    assert main(["policy", "train", "--model", model, "--units", "0", "--algo", "ppo", "--steps", "64",
                 "--set", "n_steps=64", "--out", policy, "--episodes", "1"]) == 0
    capsys.readouterr()
    assert main(["eval", "reward", "--model", model, "--optimizer", "icem", "--guide-policy-file", policy,
                 "--units", "0", "--episodes", "1", "--candidates", "8", "--horizon", "3",
                 "--iterations", "1"]) == 0, capsys.readouterr().err
    alone = tmp_path / "g.zip"   # the twenty-seventh run: the zip alone blamed a card that is not there
    shutil.copy(Path(policy) / "policy.zip", alone)
    assert main(["eval", "reward", "--model", model, "--optimizer", "icem", "--guide-policy-file", str(alone),
                 "--units", "0", "--episodes", "1", "--candidates", "8", "--horizon", "3"]) == 2
    assert f"guide_policy_file {alone} has no card g.json beside it" in capsys.readouterr().err


def _external(kind: str, target: Path):
    """An edit moving episode 0's observations out of the data file: an external link to
    ``target`` (an HDF5 file), or external storage in ``target`` (raw bytes)."""
    def edit(f):
        import h5py

        obs = f["episode_0/observations"][()]
        del f["episode_0/observations"]
        if kind == "link":
            if not target.exists():   # a FIFO stays as it is: the reader would block on it
                with h5py.File(target, "w") as g:
                    g["obs"] = obs
            f["episode_0/observations"] = h5py.ExternalLink(str(target), "/obs")
        else:
            if not target.exists():
                obs.tofile(target)
            f["episode_0"].create_dataset("observations", shape=obs.shape, dtype=obs.dtype,
                                          external=[(str(target), 0, obs.nbytes)])
    return edit


@pytest.mark.parametrize("kind, message", [("link", "episode_0/observations is a link to another file"),
                                           ("storage", "episode_0/observations stores its array in other "
                                                       "files")])
def test_arrays_stored_outside_the_data_file_are_refused_before_any_read(cartpole_data, tmp_path, kind,
                                                                         message):
    """The fourteenth hostile run: an external link or external storage (another file, /dev/zero) was
    read, trained on and carded; one naming a FIFO blocked every reader, SIGTERM included."""
    import subprocess
    import sys

    import h5py

    from persim_gym import datasets

    with h5py.File(cartpole_data / "main_data.hdf5", "r+") as f:
        _external(kind, tmp_path / "elsewhere")(f)
    for read in (datasets.load_transitions, datasets.statistics):
        with pytest.raises(ValueError) as e:
            read(DS)
        assert str(e.value).startswith(f"dataset '{DS}': ") and message in str(e.value)
        assert "never writes" in str(e.value) and "\n" not in str(e.value)
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    with h5py.File(cartpole_data / "main_data.hdf5", "r+") as f:
        del f["episode_0/observations"]
        f["episode_0/observations"] = np.zeros((3, 4), np.float32)
        _external(kind, fifo)(f)
    run = subprocess.run([sys.executable, "-m", "persim_agent", "data", "info", "--dataset", DS],
                         capture_output=True, text=True, timeout=120, env=os.environ)
    assert run.returncode == 2 and message in run.stderr and run.stderr.count("\n") == 1, run.stderr


def test_policy_steps_sb3_would_not_honour_are_said_before_the_work(cartpole_model, tmp_path, capsys):
    """The fourteenth hostile run: `--algo dqn --steps 50` wrote the untrained network (no update
    before learning_starts 100) and `--algo ppo --steps 256` trained 2048 steps, both said only in
    the closing line."""
    assert main(_policy_train(cartpole_model, str(tmp_path / "d"), "--algo", "dqn")) == 2
    assert ("--steps 64 ends before DQN's learning_starts 100: no gradient update would be made"
            in capsys.readouterr().err) and not (tmp_path / "d").exists()
    assert main(_policy_train(cartpole_model, str(tmp_path / "s"), "--algo", "sac")) == 2   # Box only
    capsys.readouterr()
    assert main(_policy_train(cartpole_model, str(tmp_path / "p"), "--algo", "ppo",
                              "--set", "n_steps=48")) == 0
    err = capsys.readouterr().err
    assert ("persim: warning: --steps 64 is not a whole number of PPO rollouts (n_steps x n_envs = 48 "
            "steps): SB3 trains 96") in err
    assert main(_policy_train(cartpole_model, str(tmp_path / "q"), "--algo", "ppo", "--set", "n_steps=32",
                              "--set", "batch_size=32")) == 0
    assert "whole number of PPO rollouts" not in capsys.readouterr().err


def test_two_policy_trainings_with_the_same_inputs_write_the_same_zip(cartpole_model, tmp_path):
    """The fourteenth hostile run: the tensors agreed, but the zip held wall-clock dates, SB3's
    start_time and object addresses, so `policy.zip` and its card's policy_sha256 differed."""
    from stable_baselines3 import PPO

    cards = []
    for out in ("a", "b"):
        assert main(_policy_train(cartpole_model, str(tmp_path / out), "--algo", "ppo", "--set", "n_steps=32",
                                  "--set", "batch_size=32")) == 0
        cards.append(json.loads((tmp_path / out / "policy.json").read_text()))
    assert (tmp_path / "a" / "policy.zip").read_bytes() == (tmp_path / "b" / "policy.zip").read_bytes()
    assert cards[0]["policy_sha256"] == cards[1]["policy_sha256"]
    assert PPO.load(tmp_path / "a" / "policy.zip", device="cpu").num_timesteps == 64   # SB3 still reads it


def test_a_policy_card_given_as_the_policy_file_is_named_as_the_card(cartpole_model, tmp_path, capsys):
    """The fourteenth hostile run: `--policy-file DIR/policy.json` said the pair was damaged."""
    assert main(_policy_train(cartpole_model, str(tmp_path / "a"), "--algo", "ppo",
                              "--set", "n_steps=64")) == 0
    capsys.readouterr()
    card = tmp_path / "a" / "policy.json"
    for flag in ("--policy-file", "--guide-policy-file"):
        assert main(["eval", "reward", "--model", str(cartpole_model), "--units", "0", "--episodes", "1",
                     "--planner", "sb3" if flag == "--policy-file" else "mpc", flag, str(card)]) == 2
        assert capsys.readouterr().err == (f"persim: error: {flag} {card} is the card of the policy "
                                           f"{card.with_suffix('.zip')}; give that zip or its folder\n")


def test_a_data_file_swapped_or_written_after_its_checks_is_never_read(cartpole_data, tmp_path):
    """The fifteenth hostile run: `load_dataset` checked main_data.hdf5, then minari reopened it by
    path at every read, so a file renamed over it afterwards (holding an external link) was read."""
    import time

    import h5py

    from persim_gym import datasets

    main_file = cartpole_data / "main_data.hdf5"
    with h5py.File(main_file, "r") as f:
        good = f["episode_0/observations"][()]
    other, evil = tmp_path / "other.h5", tmp_path / "evil.h5"
    shutil.copy(main_file, other)
    with h5py.File(other, "r+") as f:
        f["episode_0/observations"][...] *= 2
    shutil.copy(main_file, evil)
    with h5py.File(evil, "r+") as f:
        del f["episode_0"]
        f["episode_0"] = h5py.ExternalLink(str(other), "/episode_0")
    ds = datasets.load_dataset(DS)                 # checked: self-contained
    os.replace(evil, main_file)                    # swapped after the check
    assert np.array_equal(datasets._episodes(ds)[0]["observations"], good)   # the file checked, still
    with pytest.raises(ValueError, match="episode_0 is a link to another file"):
        datasets.load_dataset(DS)                  # the new one, checked in its turn
    shutil.copy(other, main_file)                  # a file of its own again, then written in place
    ds = datasets.load_dataset(DS)
    time.sleep(0.05)                               # past the file system's clock tick
    with h5py.File(main_file, "r+") as f:
        f["episode_0/observations"][0, 0] += 1
    with pytest.raises(ValueError, match="its data file was written to while persim read it"):
        datasets._episodes(ds)


@pytest.mark.parametrize("link", ["main_data.hdf5", "metadata.json", "data"])
def test_a_dataset_file_or_data_folder_that_is_a_link_is_refused(cartpole_data, tmp_path, link):
    """The sixteenth hostile run: a data file or `data/` linked out of the dataset's folder (into
    another dataset's) was read, trained on and recorded as this dataset."""
    from persim_gym import datasets

    planted = cartpole_data / link if link != "data" else cartpole_data
    target = tmp_path / "elsewhere"
    shutil.move(planted, target)
    planted.symlink_to(target)
    with pytest.raises(ValueError, match=f"{planted} is a symbolic link; a dataset's files are its folder's "
                                         f"own"):
        datasets.load_transitions(DS)


def test_behaviour_training_refuses_a_linked_env_folder_and_steps_that_make_no_update(tmp_path, capsys):
    """The sixteenth hostile run: `behaviour train` wrote through a link planted at <out>/<env>, and
    `--steps 100` (DQN, learning_starts 1000) wrote the untrained network, recorded as 256 steps."""
    victim = tmp_path / "victim"
    victim.mkdir()
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "cartpole").symlink_to(victim)
    base = ["behaviour", "train", "--env", "HeteroCartPole-v0", "--which", "1"]
    assert main([*base, "--steps", "2000", "--out", str(tmp_path / "out")]) == 2
    assert (f"{tmp_path / 'out' / 'cartpole'} is a symbolic link; persim writes its policies only in "
            "folders it made") in capsys.readouterr().err
    assert not any(victim.iterdir())
    policy = tmp_path / "given" / "p.zip"                  # the seventeenth run: --init CARD was "damaged"
    policy.parent.mkdir()
    policy.write_bytes(b"a zip")
    assert main([*base, "--steps", "2000", "--out", str(tmp_path / "o2"), "--init",
                 str(policy.with_suffix(".json"))]) == 2
    assert f"--init {policy.with_suffix('.json')} is the card of the policy {policy}; give that zip" \
        in capsys.readouterr().err
    assert main([*base, "--steps", "100", "--out", str(tmp_path / "new")]) == 2
    err = capsys.readouterr().err
    assert "--steps 100 ends before DQN's learning_starts 1000: no gradient update would be made" in err
    # the eighteenth hostile run: the advice named --set, which behaviour train does not take, and
    # the refusal left an empty <out>/cartpole/
    assert err.rstrip().endswith("give --steps above 1000") and not (tmp_path / "new").exists()


def test_two_behaviour_trainings_with_the_same_inputs_write_the_same_zip(tmp_path, monkeypatch, capsys):
    """The sixteenth hostile run: the zip's `data` kept SB3's episode buffer with wall-clock times.
    Neither training leaves anything in the temporary directory (SB3's default logger made an empty
    ``SB3-<time>`` folder there at every ``learn``)."""
    import tempfile
    (tmp_path / "tmp").mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    for out in ("a", "b"):
        assert main(["behaviour", "train", "--env", "HeteroCartPole-v0", "--which", "test", "--steps", "2048",
                     "--out", str(tmp_path / out)]) == 0
    a, b = (tmp_path / out / "cartpole" / "test-policy.zip" for out in ("a", "b"))
    assert a.read_bytes() == b.read_bytes()
    assert not list((tmp_path / "tmp").iterdir())


def test_a_policy_trained_in_a_simulator_leaves_nothing_in_the_temporary_directory(
        cartpole_model, tmp_path, monkeypatch):
    import tempfile
    (tmp_path / "tmp").mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    policy_training.train_in_simulator(cartpole_model, 0, "ppo", 64, tmp_path / "p.zip", eval_episodes=1,
                                       hyperparameters={"n_steps": 64})
    assert not list((tmp_path / "tmp").iterdir())


def test_a_card_of_a_dataset_with_fewer_than_five_units_names_those_it_has(tmp_path, monkeypatch, capsys):
    """The sixteenth hostile run: `data card` of a one-unit dataset (built from an --agents-file)
    was an IndexError traceback, and left an empty cards/ folder."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    agents = tmp_path / "agents.json"
    agents.write_text('[{"force": 5, "length": 0.5}]')
    assert main(["data", "build", "--env", "HeteroCartPole-v0", "--policy", "random", "--agents-file",
                 str(agents), "--dataset", "persim/cartpole/one-v0"]) == 0
    assert main(["data", "card", "--dataset", "persim/cartpole/one-v0", "--out", str(tmp_path / "c")]) == 0
    text = (tmp_path / "c" / "cards" / "persim-cartpole-one-v0.md").read_text()
    assert "Return of units 0-0 (the agents file's first 1, not the family's test agents" in text
    assert "| unit 0 |" in text


def test_a_card_architecture_larger_than_its_weights_is_refused_before_it_is_built(trained_policy):
    """The sixteenth hostile run: a card naming 16 layers of 4096 built a 2 GB network, then found
    that the zip's weights did not fit it."""
    import resource

    from persim_gym.policies import load_weights

    card = json.loads(trained_policy.with_suffix(".json").read_text())
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with pytest.raises(ValueError, match=r"its card's architecture \(net_arch \[4096, .*\) has at least "
                                         r"[0-9,]+ weights, its policy.pth [0-9,]+; they do not belong"):
        load_weights(trained_policy, "HeteroCartPole-v0", "ppo", {"net_arch": [4096] * 16},
                     sha256=card["policy_sha256"])
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 500_000   # KiB: nothing built
    assert load_weights(trained_policy, "HeteroCartPole-v0", "ppo", card["policy_kwargs"],
                        sha256=card["policy_sha256"]) is not None


def test_a_dataset_folder_copied_under_another_id_is_refused(cartpole_data):
    """The sixteenth run's observation: a folder whose metadata records another dataset was read
    under the folder's id, and a model trained on it recorded the folder's id."""
    from persim_gym import datasets

    copy = cartpole_data.parents[1] / "copy-v0"
    shutil.copytree(cartpole_data.parent, copy)
    with pytest.raises(ValueError, match=f"records the dataset '{DS}'; a dataset is read only under its "
                                         f"own id"):
        datasets.load_transitions("persim/cartpole/copy-v0")


def test_a_cards_rebuild_command_gives_the_same_arrays_for_an_agents_file_and_a_named_id(
        tmp_path, monkeypatch, capsys):
    """The eighteenth hostile run: the card of an --agents-file dataset said units 0-4 were the test
    agents and gave `--agents 6 --seed 0`, which builds other arrays; no card named --dataset."""
    import shlex

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    agents = tmp_path / "given.json"
    agents.write_text(json.dumps([{"force": 5 + 2 * i, "length": 0.3 + 0.1 * i} for i in range(6)]))
    for argv in (["--agents-file", str(agents), "--dataset", "persim/cartpole/af-v0"],
                 ["--agents", "6", "--seed", "3", "--dataset", "persim/cartpole/six-v0"]):
        assert main(["data", "build", "--env", "HeteroCartPole-v0", "--policy", "random", *argv]) == 0
        dataset_id = argv[-1]
        card = tmp_path / "c" / "cards" / f"{dataset_id.replace('/', '-')}.md"
        assert main(["data", "card", "--dataset", dataset_id, "--out", str(tmp_path / "c")]) == 0
        text = card.read_text()
        from_file = argv[0] == "--agents-file"
        assert ("given by an agents file" in text) is from_file
        assert ("units 0-4: the family's test agents" in text) is not from_file
        # the nineteenth hostile run: the paper's test-agent returns stood under the file's first five
        assert ("paper (Table 5)" in text) is not from_file
        assert ("the agents file's first 5, not the family's test agents" in text) is from_file
        command = shlex.split(text.split("Rebuild: ")[1].split("`")[3 if from_file else 1])
        meta = json.loads(next((tmp_path / "minari").glob(f"{dataset_id}/data/metadata.json")).read_text())
        (tmp_path / "agents.json").write_text(json.dumps(meta["persim"]["units"]))
        monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "again"))
        monkeypatch.chdir(tmp_path)
        assert command[:3] == ["persim", "data", "build"] and main(command[1:]) == 0
        capsys.readouterr()
        assert main(["data", "info", "--dataset", dataset_id]) == 0
        again = capsys.readouterr().out
        sha = json.loads(card.with_suffix(".json").read_text())["sha256"]
        assert sha in again
        monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))


@pytest.mark.parametrize("recipe", ["", None, "delete"])
def test_a_policy_card_with_its_recipe_removed_is_refused_not_read_as_a_plain_policy(
        cartpole_model, trained_policy, tmp_path, capsys, recipe):
    """The twentieth hostile run: a card whose recipe was emptied or deleted sent an in-simulator
    policy to the plain loader, which skipped its recorded settings (standardised observations)."""
    def edit(card, value):
        if value == "delete":
            del card["recipe"]
        else:
            card["recipe"] = value
    out, _ = _edited_copy(trained_policy, tmp_path, edit, recipe)
    assert main(["eval", "reward", "--model", str(cartpole_model), "--units", "0", "--episodes", "1",
                 "--planner", "sb3", "--policy-file", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"persim: error: policy card {out.with_suffix('.json')}: ") and "recipe" in err
    assert err.count("\n") == 1


def test_a_linked_namespace_is_refused_by_the_listing_too_and_a_fifo_behind_it_blocks_nothing(
        tmp_path, monkeypatch, capsys):
    """The twentieth hostile run: `data list` followed a namespace linked out of the root (which
    `data info` refuses), and a FIFO behind it hung `data list`, a misspelt `--dataset` and
    `train`."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    assert main(["data", "build", "--env", "HeteroCartPole-v0", "--policy", "random", "--agents", "5"]) == 0
    outside = tmp_path / "outside" / "evil" / "ds-v0" / "data"
    outside.mkdir(parents=True)
    os.mkfifo(outside / "metadata.json")
    (tmp_path / "minari" / "persim" / "evil").symlink_to(tmp_path / "outside" / "evil")
    capsys.readouterr()
    for argv in (["data", "list"], ["data", "info", "--dataset", "persim/nothere-v0"],
                 ["train", "--dataset", "persim/nothere-v0", "--out", str(tmp_path / "m"), "--epochs", "1"]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"persim: error: {tmp_path / 'minari' / 'persim' / 'evil'} is a symbolic link "
                              f"inside the datasets root") and err.count("\n") == 1, err


def test_a_card_linked_into_the_cards_folder_is_refused_before_any_card_is_written(
        tmp_path, monkeypatch, capsys):
    """The twenty-first hostile run: `data card` built README.md's index from a card file that a
    planted link reached outside --out."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    assert main(["data", "build", "--env", "HeteroCartPole-v0", "--policy", "random", "--agents", "5"]) == 0
    out = tmp_path / "c"
    assert main(["data", "card", "--dataset", "persim/cartpole/random-v0", "--out", str(out)]) == 0
    fake = tmp_path / "outside.json"
    fake.write_text('{"dataset_id": "persim/pendulum/random-v0", "units": 1, "test_agent_returns": [1], '
                    '"return_mean": 1, "length_mean": 1}')
    (out / "cards" / "pendulum-random.json").symlink_to(fake)
    before = (out / "README.md").read_bytes(), (out / "cards" / "cartpole-random.md").stat().st_mtime_ns
    capsys.readouterr()
    assert main(["data", "card", "--dataset", "persim/cartpole/random-v0", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"persim: error: {out / 'cards' / 'pendulum-random.json'} is a symbolic link")
    after = (out / "README.md").read_bytes(), (out / "cards" / "cartpole-random.md").stat().st_mtime_ns
    assert after == before


def test_a_behaviour_policy_plays_with_the_sb3_planner_and_one_of_another_env_is_refused(
        cartpole_model, capsys):
    """The twenty-first hostile run: a behaviour policy's card keeps policy_kwargs among its
    hyperparameters, so `--planner sb3` built the default network and called the zip damaged; one
    for another environment was an AssertionError traceback from SB3."""
    shipped = Path(__file__).resolve().parents[1] / "persim_gym" / "data" / "policies"
    argv = ["eval", "reward", "--model", str(cartpole_model), "--units", "0", "--episodes", "1", "--planner",
            "sb3", "--policy-file"]
    assert main([*argv, str(shipped / "cartpole" / "train-agent-1.zip")]) == 0
    capsys.readouterr()
    other = shipped / "halfcheetah" / "test-policy.zip"
    assert main([*argv, str(other)]) == 2
    assert capsys.readouterr().err == (f"persim: error: policy {other} was trained for "
                                       f"'HeteroHalfCheetah-v0' (its card test-policy.json), not for the "
                                       f"model's HeteroCartPole-v0\n")


def test_a_card_of_a_dataset_built_with_own_behaviour_policies_names_them_and_rebuilds_it(
        tmp_path, monkeypatch, capsys):
    """The twenty-first hostile run: a `pure` dataset built with $PERSIM_POLICY_DIR policies got
    the shipped rebuild command, which builds other arrays; nothing recorded which policies acted."""
    import hashlib
    import shlex

    from persim_gym import policies

    root = tmp_path / "policies"
    shutil.copytree(policies.SHIPPED_POLICIES / "cartpole", root / "cartpole")
    for name in ("train-agent-0", "train-agent-1"):   # every policy of a 6-unit build acts otherwise
        zipf = _reweighted(policies.SHIPPED_POLICIES / "cartpole" / f"{name}.zip",
                           root / "cartpole" / f"{name}.zip")
        card = json.loads((root / "cartpole" / f"{name}.json").read_text())
        card["policy_sha256"] = hashlib.sha256(zipf.read_bytes()).hexdigest()
        (root / "cartpole" / f"{name}.json").write_text(json.dumps(card))
    monkeypatch.chdir(tmp_path)

    def build(minari_dir, policy_dir, argv):
        monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / minari_dir))
        if policy_dir:
            monkeypatch.setenv("PERSIM_POLICY_DIR", str(policy_dir))
        else:
            monkeypatch.delenv("PERSIM_POLICY_DIR", raising=False)
        assert main(argv) == 0
        capsys.readouterr()
        assert main(["data", "info", "--dataset", "persim/cartpole/own-v0"]) == 0
        return capsys.readouterr().out

    first = ["data", "build", "--env", "HeteroCartPole-v0", "--policy", "pure", "--agents", "6",
             "--dataset", "persim/cartpole/own-v0"]
    build("minari", root, first)
    meta = json.loads((tmp_path / "minari/persim/cartpole/own-v0/data/metadata.json").read_text())
    used = meta["persim"]["behaviour_policies"]
    assert used and all(h == policies.policy_sha256("HeteroCartPole-v0", int(k.split("-")[-1]), root)
                        for k, h in used.items())
    assert main(["data", "card", "--dataset", "persim/cartpole/own-v0", "--out", str(tmp_path / "c")]) == 0
    text = (tmp_path / "c" / "cards" / "persim-cartpole-own-v0.md").read_text()
    sha = json.loads((tmp_path / "c" / "cards" / "persim-cartpole-own-v0.json").read_text())["sha256"]
    assert "are not the shipped ones" in text and "persim.behaviour_policies" in text
    command = shlex.split(text.split("Rebuild: ")[1].split("`")[1])
    assert command[0] == "PERSIM_POLICY_DIR=DIR" and command[1:4] == ["persim", "data", "build"]
    assert sha in build("again", root, command[2:])             # with DIR: the same arrays
    assert sha not in build("shipped", None, command[2:])       # the shipped policies build others
    # a dataset of the shipped policies gets the plain command
    capsys.readouterr()
    assert main(["data", "card", "--dataset", "persim/cartpole/own-v0", "--out", str(tmp_path / "d")]) == 0
    assert "PERSIM_POLICY_DIR" not in (tmp_path / "d" / "cards" / "persim-cartpole-own-v0.md").read_text()


def test_the_twenty_sixth_runs_places_and_sizes_are_refused_before_the_work(
        cartpole_data, cartpole_model, trained_policy, tmp_path, capsys):
    """A folder at a dataset's place holding no dataset was deleted by `data build --force`; a
    model was written into a policy's folder; --snapshots was left out of the memory estimate
    (refused after every epoch); an --init policy of another env failed in torch's words."""
    from persim_agent import api

    mine = cartpole_data.parent.parent / "mine-v0"
    shutil.copytree(cartpole_model, mine)
    before = sorted(p.name for p in mine.iterdir())
    assert main(["data", "build", "--env", "HeteroCartPole-v0", "--policy", "random", "--agents", "5",
                 "--dataset", "persim/cartpole/mine-v0", "--force"]) == 2
    assert f"{mine} holds no dataset (no data/metadata.json)" in capsys.readouterr().err
    assert sorted(p.name for p in mine.iterdir()) == before
    folder = tmp_path / "policy-folder"
    shutil.copytree(trained_policy.parent, folder)
    assert main(["train", "--dataset", DS, "--out", str(folder), "--epochs", "1"]) == 2
    said = capsys.readouterr().err
    assert f"--out {folder} holds the policy {folder / 'policy.zip'} (a zip and its card)" in said
    assert not (folder / "simulator.pt").exists() and not (folder / "training-checkpoint.pt").exists()
    with pytest.raises(ValueError, match=r"snapshots=1000000 \(2 members each, 2000000 in all\) would need"):
        api.check_ensemble_memory(DS, "persim", ensemble=2, epochs=10**6, snapshots=10**6,
                                  lr_schedule="cosine", val_fraction=0.0)
    mc = tmp_path / "mc"
    mc.mkdir()
    shipped = Path(__file__).parents[1] / "persim_gym" / "data" / "policies" / "mountaincar"
    for suffix in (".zip", ".json"):
        shutil.copy(shipped / f"train-agent-0{suffix}", mc / f"p{suffix}")
    assert main(["behaviour", "train", "--env", "HeteroCartPole-v0", "--which", "2", "--steps", "2000",
                 "--out", str(tmp_path / "bt"), "--init", str(mc / "p.zip")]) == 2
    err = capsys.readouterr().err
    assert "its card records a policy of 'HeteroMountainCar-v0', not of HeteroCartPole-v0" in err
    assert err.count("\n") == 1 and not (tmp_path / "bt" / "cartpole").exists()
    # the twenty-seventh run's notes: persim policy train's zip as --init, and a policy named twice
    base = ["behaviour", "train", "--env", "HeteroCartPole-v0", "--steps", "2000",
            "--out", str(tmp_path / "bt")]
    assert main([*base, "--which", "2", "--init", str(trained_policy)]) == 2
    assert "is a policy trained in a learned simulator (persim policy train), not a behaviour policy" \
        in capsys.readouterr().err
    assert main([*base, "--which", "0", "0"]) == 2
    assert "--which 0 is given 2 times; give each policy once" in capsys.readouterr().err
    assert not (tmp_path / "bt" / "cartpole").exists()


def test_the_twenty_eighth_runs_places_are_refused_before_the_work(
        cartpole_data, cartpole_model, tmp_path, capsys, monkeypatch):
    """`data build --force` deleted whatever else a dataset's folder held (a model, notes); an
    output was refused only inside the current datasets root, not in a dataset's folder under
    another; `policy train` advised a folder one level inside the model, where `train --force`
    then refused to retrain, and `behaviour train --out MODEL` wrote its policies there."""
    folder = cartpole_data.parent
    shutil.copytree(cartpole_model, folder / "mymodel")
    (folder / "NOTES.txt").write_text("mine")
    assert main(["data", "build", "--env", "HeteroCartPole-v0", "--policy", "random", "--agents", "5",
                 "--force"]) == 2
    err = capsys.readouterr().err
    assert f"{folder} holds NOTES.txt, mymodel besides the dataset" in err and err.count("\n") == 1
    assert (folder / "NOTES.txt").read_text() == "mine" and (folder / "mymodel" / "simulator.pt").is_file()
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "another-root"))
    assert main(["policy", "train", "--model", str(cartpole_model), "--units", "0", "--algo", "ppo",
                 "--steps", "64", "--out", str(folder / "pol" / "p.zip")]) == 2
    assert f"is inside the dataset folder {folder}, where a dataset rebuild" in capsys.readouterr().err
    model = tmp_path / "m"
    shutil.copytree(cartpole_model, model)
    for argv, advice in (
            (["policy", "train", "--model", str(model), "--units", "0", "--algo", "ppo", "--steps", "64",
              "--out", str(model / "policy")], tmp_path / "m-policy" / "policy"),
            (["behaviour", "train", "--env", "HeteroCartPole-v0", "--which", "0", "--steps", "1100",
              "--out", str(model)], tmp_path / "m-policy")):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert f"{model} holds a simulator (simulator.pt); a policy's files below it" in err
        assert f"(e.g. {advice})" in err and err.count("\n") == 1
    assert sorted(p.name for p in model.iterdir()) == sorted(p.name for p in cartpole_model.iterdir())


def test_the_twenty_ninth_runs_cases_are_refused_before_the_work(cartpole_data, cartpole_model, tmp_path,
                                                                 capsys, monkeypatch):
    """F1: `data card a/b-v0 a-b-v0` made both cards under one name, the second silently replacing
    the first; F2: a directory named data/main_data.hdf5 (a user's results in it) was deleted by
    `data build --force`; F3: `--out X/new/..` passed the checks made on X/new (not there yet),
    then wrote into X (a model beside a policy, policies below a model); F4: inside a model's
    folder the advice named `-policy`."""
    from persim_gym import datasets

    for name, agents in (("foo/bar-v0", 5), ("foo-bar-v0", 6)):
        datasets.build("HeteroCartPole-v0", "random", agents, seed=1, dataset_id=name, progress=False)
    assert main(["data", "card", "--dataset", "foo/bar-v0", "foo-bar-v0", "--out", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err
    assert "datasets 'foo/bar-v0' and 'foo-bar-v0' would both be carded as" in err and err.count("\n") == 1
    assert not (tmp_path / "c").exists()
    hdf5 = cartpole_data / "main_data.hdf5"
    hdf5.unlink()
    hdf5.mkdir()
    (hdf5 / "results.csv").write_text("a week of results")
    assert main(["data", "build", "--env", "HeteroCartPole-v0", "--policy", "random", "--agents", "5",
                 "--force"]) == 2
    assert "holds data/main_data.hdf5 (a directory) besides the dataset" in capsys.readouterr().err
    assert (hdf5 / "results.csv").read_text() == "a week of results"
    model = tmp_path / "m"
    shutil.copytree(cartpole_model, model)
    for argv in (["train", "--dataset", "foo/bar-v0", "--epochs", "1", "--out", f"{model}/new/.."],
                 ["behaviour", "train", "--env", "HeteroCartPole-v0", "--which", "0", "--steps", "1100",
                  "--out", f"{model}/new/.."]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert f"a '..' after a folder's name names another folder than its checks see; write it as {model}" \
            in err and err.count("\n") == 1
    assert sorted(p.name for p in model.iterdir()) == sorted(p.name for p in cartpole_model.iterdir())
    monkeypatch.chdir(model)
    assert main(["policy", "train", "--model", ".", "--units", "0", "--algo", "ppo", "--steps", "64",
                 "--out", "."]) == 2
    assert "(e.g. ../m-policy)" in capsys.readouterr().err


def test_the_thirtieth_runs_user_files_are_kept_without_force(cartpole_data, tmp_path, capsys):
    """F1: a user's notes at a card's .md name (no card beside), or appended to a card's .md, were
    replaced by `data card` without --force and nothing kept; F3: `train --out DIR` replaced a
    user's DIR/training.csv where no model was."""
    cards_dir = tmp_path / "c" / "cards"
    cards_dir.mkdir(parents=True)
    notes = cards_dir / "cartpole-random.md"
    notes.write_text("MY IMPORTANT NOTES\n")
    assert main(["data", "card", "--dataset", DS, "--out", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err
    assert f"{notes} is at the name of the card of '{DS}', but no card cartpole-random.json" in err
    assert err.count("\n") == 1 and notes.read_text() == "MY IMPORTANT NOTES\n"
    assert main(["data", "card", "--dataset", DS, "--out", str(tmp_path / "c"), "--force"]) == 0
    kept = list(cards_dir.glob("cartpole-random.md.replaced-*"))
    assert len(kept) == 1 and kept[0].read_text() == "MY IMPORTANT NOTES\n"
    card = cards_dir / "cartpole-random.json"
    assert json.loads(card.read_text())["md_sha256"] == hashlib.sha256(notes.read_bytes()).hexdigest()
    with notes.open("a") as f:
        f.write("## my appended review\n")
    edited = notes.read_text()
    assert main(["data", "card", "--dataset", DS, "--out", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err
    assert "is damaged (its cartpole-random.md was edited after it was written" in err
    assert notes.read_text() == edited
    proj = tmp_path / "proj"
    proj.mkdir()
    (proj / "training.csv").write_text("id,value\n1,42\n")
    assert main(["train", "--dataset", DS, "--out", str(proj), "--epochs", "1"]) == 2
    assert "holds a training.csv but no simulator.pt (not a model's folder" in capsys.readouterr().err
    assert (proj / "training.csv").read_text() == "id,value\n1,42\n" and not (proj / "simulator.pt").exists()


def test_a_folder_put_at_a_datasets_place_while_it_is_built_is_kept(cartpole_data, tmp_path, monkeypatch):
    """The thirty-first hostile run's F1: a build's commit deleted whatever appeared at the
    dataset's place while it collected (a user's notes, a model from a command under another
    datasets root), with or without --force, both commands exit 0. The commit checks again."""
    from persim_gym import datasets

    collect = datasets._collect
    final = datasets.dataset_path("persim/cartpole/meanwhile-v0")

    def meanwhile(*args, **kwargs):   # another process writes there while this build collects
        (final / "model").mkdir(parents=True)
        (final / "model" / "notes.txt").write_text("mine")
        return collect(*args, **kwargs)
    monkeypatch.setattr(datasets, "_collect", meanwhile)
    appeared = r"\(it appeared while this build ran; the collected episodes are discarded\)"
    with pytest.raises(FileExistsError, match=r"holds no dataset \(no data/metadata.json\) " + appeared):
        datasets.build("HeteroCartPole-v0", "random", 5, dataset_id="persim/cartpole/meanwhile-v0",
                       progress=False)
    assert (final / "model" / "notes.txt").read_text() == "mine"
    assert not list(final.parent.parent.parent.glob(".persim-build-*"))
    # an old dataset given --force, with a user's file put beside it meanwhile
    monkeypatch.setattr(datasets, "_collect", lambda *a, **k: (
        (cartpole_data.parent / "NOTES.txt").write_text("mine"), collect(*a, **k))[1])
    with pytest.raises(FileExistsError, match=r"holds NOTES.txt besides the dataset .* \(it appeared while"):
        datasets.build("HeteroCartPole-v0", "random", 5, force=True, progress=False)
    assert (cartpole_data.parent / "NOTES.txt").read_text() == "mine"
    assert len(datasets.load_transitions(DS)) > 0                  # the old dataset is kept


def test_a_policy_is_refused_beside_an_interrupted_or_running_model_training(cartpole_data, cartpole_model,
                                                                             tmp_path, capsys):
    """The thirty-first hostile run's F2: a folder with an interrupted training (its checkpoint, no
    simulator.pt yet) or a training running in it took a policy one folder below, and that
    training's --resume was then refused; and `train` took a folder holding an interrupted policy
    training's state. The training state here is a real one (train_ensemble's checkpoint)."""
    from persim_agent.api import TRAINING_CHECKPOINT
    from persim_agent.presets import preset
    from persim_agent.training import train_ensemble
    from persim_core.files import TRAINING_LOCK, exclusive_lock
    from persim_gym import datasets

    mi = tmp_path / "mi"
    train_ensemble(datasets.load_transitions(DS), preset("HeteroCartPole-v0", epochs=1, ensemble=1),
                   checkpoint=mi / TRAINING_CHECKPOINT, progress=False, num_actions=2)
    assert (mi / TRAINING_CHECKPOINT).is_file() and not (mi / "simulator.pt").exists()
    policy = ["policy", "train", "--model", str(cartpole_model), "--units", "0", "--algo", "ppo",
              "--steps", "64"]
    assert main([*policy, "--out", str(mi / "sub")]) == 2
    err = capsys.readouterr().err
    assert f"{mi} holds a simulator ({TRAINING_CHECKPOINT}); a policy's files below it" in err
    running = tmp_path / "mr"
    with exclusive_lock(running / TRAINING_LOCK, "a training"):          # as `persim train` holds it
        assert main([*policy, "--out", str(running / "sub")]) == 2
        assert "holds a simulator (a training writing there now)" in capsys.readouterr().err
    assert not (running / "sub").exists()
    pj = tmp_path / "pj" / "sub"
    pj.mkdir(parents=True)
    (pj / "policy.ckpt.json").write_text("{}")   # the name is what the check reads
    assert main(["train", "--dataset", DS, "--out", str(pj.parent), "--epochs", "1"]) == 2
    assert "(an interrupted policy training's state); move it away" in capsys.readouterr().err
    assert not (pj.parent / "simulator.pt").exists()


def test_an_interrupted_policy_training_says_how_to_resume(cartpole_model, tmp_path, capsys, monkeypatch):
    """The thirty-first hostile run's note: Ctrl-C in `policy train` said only "persim:
    interrupted", though its checkpoint was saved and --resume continues it."""
    def stop(*args, **kwargs):   # Ctrl-C once training is done, during the evaluation
        raise KeyboardInterrupt
    argv = ["policy", "train", "--model", str(cartpole_model), "--units", "0", "--algo", "ppo",
            "--steps", "64", "--set", "n_steps=32", "--set", "batch_size=32", "--out", str(tmp_path / "p")]
    with monkeypatch.context() as m:
        m.setattr(policy_training, "evaluate_on_real_env", stop)
        assert main(argv) == 130
    assert capsys.readouterr().err.endswith(
        f"persim: policy training interrupted; its last checkpoint is saved in "
        f"{tmp_path / 'p' / 'policy.ckpt.pt'}: run the same command with --resume\n")
    kept = (tmp_path / "p" / "policy.ckpt.pt").read_bytes()
    # the thirty-fifth hostile run: a rerun without --resume or --force deleted the checkpoint
    assert main([*argv[:-2], "--units", "1", "--out", str(tmp_path / "p")]) == 2
    assert (f"--out {tmp_path / 'p'} holds an interrupted policy training (policy.ckpt.pt); pass "
            f"--resume to continue it or --force to start over") in capsys.readouterr().err
    assert (tmp_path / "p" / "policy.ckpt.pt").read_bytes() == kept
    assert main([*argv, "--resume"]) == 0


def test_a_path_persim_derives_is_not_blamed_on_a_flag(cartpole_data, cartpole_model, tmp_path, capsys):
    """The thirty-second hostile run: `data card --out X/y/..` was refused as `--out X/y/../cards`
    with the advice X/cards (which then wrote into X/cards/cards); `eval predict --model M/x/..`
    was refused about --plot, a flag not given, after loading the model."""
    assert main(["data", "card", "--dataset", DS, "--out", str(tmp_path / "c" / "y" / "..")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("persim: error: --out ") and "/c/y/..: a '..' after a folder's name" in err
    assert f"write it as {tmp_path / 'c'}\n" in err
    model = tmp_path / "m"
    shutil.copytree(cartpole_model, model)
    (model / "x").mkdir()
    assert main(["eval", "predict", "--model", str(model / "x" / ".."), "--units", "0",
                 "--episodes", "2"]) == 0
    assert (model / "prediction.png").is_file() and not (model / "x" / "prediction.png").exists()


def test_the_shipped_policies_and_a_policys_folder_under_reproduce_are_never_written(
        trained_policy, tmp_path, capsys, monkeypatch):
    """The thirty-third hostile run: `behaviour train --out <package>/data/policies --force` (or
    $PERSIM_POLICY_DIR there) replaced the shipped policies, no copy kept; `persim reproduce` trained
    its models into a folder holding a policy, there or one folder below (`train` refuses that)."""
    from persim_gym.policies import SHIPPED_POLICIES

    shipped = {p: p.read_bytes() for p in SHIPPED_POLICIES.glob("cartpole/*")}
    command = ["behaviour", "train", "--env", "HeteroCartPole-v0", "--which", "0", "--steps", "1200",
               "--force"]
    for out in (SHIPPED_POLICIES, SHIPPED_POLICIES / "cartpole", SHIPPED_POLICIES.parent / "new"):
        assert main([*command, "--out", str(out)]) == 2
        assert (f"--out {out} is inside persim's package folder {SHIPPED_POLICIES.parent.parent} "
                f"(the shipped behaviour policies and code") in capsys.readouterr().err
    monkeypatch.setenv("PERSIM_POLICY_DIR", str(SHIPPED_POLICIES))
    assert main(command) == 2
    assert f"$PERSIM_POLICY_DIR {SHIPPED_POLICIES} is inside persim's package" in capsys.readouterr().err
    monkeypatch.setenv("PERSIM_POLICY_DIR", "")
    assert {p: p.read_bytes() for p in SHIPPED_POLICIES.glob("cartpole/*")} == shipped
    assert not (SHIPPED_POLICIES.parent / "new").exists()
    for below in ("", "pol"):
        out = tmp_path / f"R{below}"
        folder = out / "models" / "random-persim"
        shutil.copytree(trained_policy.parent, folder / below)
        assert main(["reproduce", "--env", "HeteroCartPole-v0", "--out", str(out)]) == 2
        assert (f"--out {out}: {folder} holds the policy {folder / below / 'policy.zip'} (a zip and its "
                f"card); move it away, or give reproduce another --out") in capsys.readouterr().err
        assert not list(out.rglob("simulator.pt")) and not (out / "results.json").exists()


def test_reproduces_default_place_is_checked_and_a_dataset_card_is_no_policys_card(
        cartpole_model, tmp_path, capsys, monkeypatch):
    """The thirty-fourth hostile run: `persim reproduce` without --out checked nothing about its
    default runs/reproduce-<env>-quick (it trained into the package folder or a dataset's folder;
    a dangling `runs` link gave "[Errno 17] File exists"); `policy train --out CARDS/X.zip --force`
    replaced the dataset card X.json beside X.md, no copy kept."""
    import persim_gym

    package = Path(persim_gym.__file__).resolve().parent
    monkeypatch.chdir(package / "data")
    assert main(["reproduce", "--env", "HeteroCartPole-v0"]) == 2
    assert (f"--out (default) runs/reproduce-cartpole-quick is inside persim's package folder {package}"
            in capsys.readouterr().err)
    assert not (package / "data" / "runs").exists()
    monkeypatch.chdir(tmp_path)
    (tmp_path / "runs").symlink_to(tmp_path / "nowhere")
    assert main(["reproduce", "--env", "HeteroCartPole-v0"]) == 2
    assert ("--out (default) runs/reproduce-cartpole-quick: runs is a link to "
            f"{tmp_path / 'nowhere'}, which does not exist") in capsys.readouterr().err
    assert main(["data", "card", "--dataset", DS, "--out", str(tmp_path / "c")]) == 0
    card = tmp_path / "c" / "cards" / "cartpole-random.json"
    kept = card.read_bytes()
    capsys.readouterr()
    assert main(["policy", "train", "--model", str(cartpole_model), "--units", "0", "--algo", "ppo",
                 "--steps", "64", "--out", str(card.with_suffix(".zip")), "--force"]) == 2
    assert (f"the policy's card {card} would take the name of the dataset card beside "
            f"{card.with_suffix('.md')}; give another name") in capsys.readouterr().err
    assert card.read_bytes() == kept and not card.with_suffix(".zip").exists()


def test_no_dataset_goes_into_the_packages_and_a_dataset_index_keeps_what_persim_did_not_write(
        cartpole_model, tmp_path, capsys, monkeypatch):
    """The thirty-fifth hostile run: `data build` wrote datasets inside persim's package folders
    when $MINARI_DATASETS_PATH (or a dataset id under it) led there; `data card` dropped a user's
    text after the index's `<!-- stats -->` line, appended to a README.md of the user's without
    asking, blamed no file for one that is not UTF-8, and a card --force that could not be
    written (file-size limit) left `.replaced-<time>` copies of cards it had not replaced."""
    import subprocess
    import sys

    import persim_gym

    package = Path(persim_gym.__file__).resolve().parent
    policies = package / "data" / "policies"
    before = sorted(p.name for p in policies.iterdir())
    build = ["data", "build", "--env", "HeteroCartPole-v0", "--policy", "random", "--agents", "8"]
    with monkeypatch.context() as m:
        m.setenv("MINARI_DATASETS_PATH", str(policies))
        assert main([*build, "--dataset", "cartpole/random-v0"]) == 2
        assert (f"$MINARI_DATASETS_PATH {policies} is inside persim's package folder {package}"
                in capsys.readouterr().err)
        m.setenv("MINARI_DATASETS_PATH", str(package.parent))
        assert main([*build, "--dataset", f"{package.name}/x/random-v0"]) == 2
        assert (f"dataset_id '{package.name}/x/random-v0': its folder {package / 'x' / 'random-v0'} is "
                f"inside persim's package folder {package}") in capsys.readouterr().err
    assert sorted(p.name for p in policies.iterdir()) == before and not (package / "x").exists()

    card = ["data", "card", "--dataset", DS, "--out"]
    notes = tmp_path / "notes"
    assert main([*card, str(notes)]) == 0
    index = notes / "README.md"
    index.write_text(index.read_text() + "results I typed by hand: run 1 = 42\n")
    assert main([*card, str(notes)]) == 0 and main([*card, str(notes)]) == 0
    text = index.read_text()
    assert text.endswith("\n\nresults I typed by hand: run 1 = 42\n") and text.count("<!-- stats -->") == 1
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "README.md").write_text("# My notes\n")
    capsys.readouterr()
    assert main([*card, str(mine)]) == 2
    assert (f"{mine / 'README.md'} has no line <!-- stats -->: not a dataset index persim wrote; pass "
            f"--force") in capsys.readouterr().err
    assert (mine / "README.md").read_text() == "# My notes\n" and not (mine / "cards").exists()
    assert main([*card, str(mine), "--force"]) == 0
    kept = [f for f in mine.iterdir() if f.name.startswith("README.md.replaced-")]
    assert len(kept) == 1 and kept[0].read_text() == "# My notes\n"
    assert (mine / "README.md").read_text().startswith("# My notes\n\n<!-- stats -->\n| dataset")
    binary = tmp_path / "binary"
    binary.mkdir()
    (binary / "README.md").write_bytes(b"\x9b\xff" * 50)
    assert main([*card, str(binary)]) == 2
    assert (f"{binary / 'README.md'} is not UTF-8 text: not a dataset index persim wrote"
            in capsys.readouterr().err)

    json_card = notes / "cards" / "cartpole-random.json"
    fields = json.loads(json_card.read_text())
    fields["units"] += 1   # damaged: replaced only with --force, the old one kept beside
    json_card.write_text(json.dumps(fields))
    was = {f.name: f.read_bytes() for f in (notes / "cards").iterdir()}
    script = ("import resource, sys; resource.setrlimit(resource.RLIMIT_FSIZE, (600, 600)); "
              "from persim_cli import main; sys.argv[0] = 'persim'; sys.exit(main())")
    for _ in range(2):
        p = subprocess.run([sys.executable, "-c", script, *card, str(notes), "--force"],
                           capture_output=True, text=True, timeout=300)
        assert p.returncode == 1 and p.stderr.count("\n") == 1, p.stderr[-500:]
    assert {f.name: f.read_bytes() for f in (notes / "cards").iterdir()} == was


def test_an_edited_behaviour_card_a_one_member_models_disagreement_and_a_numpy_seed_are_refused(
        cartpole_model, tmp_path, capsys, monkeypatch):
    """The thirty-sixth hostile run: a behaviour policy's card edited to another algo (SAC for
    CartPole) or to a net_arch dict DQN does not take gave a traceback in `data build` and `eval
    reward`; --uncertainty-penalty and --max-disagreement on a one-member model (disagreement
    always 0) were accepted and did nothing; `datasets.build(seed=np.int64(3))` collected the
    whole dataset before failing with words that never named seed."""
    import persim_gym
    from persim_gym import datasets

    shipped = Path(persim_gym.__file__).parent / "data" / "policies" / "cartpole"
    model = ["--model", str(cartpole_model), "--units", "0"]
    for name, edit, message in [
            ("sac", lambda c: c.update(algo="sac"), "holds no sac MlpPolicy weights for HeteroCartPole-v0 "
             "(AssertionError: The algorithm only supports"),
            ("dict", lambda c: c["hyperparameters"].update(
                policy_kwargs={"net_arch": {"pi": [256], "qf": [256]}}),
             "policy_kwargs net_arch for DQN must be a list of layer widths")]:
        folder = tmp_path / name / "cartpole"
        folder.mkdir(parents=True)
        for f in shipped.iterdir():
            shutil.copy(f, folder / f.name)
        card = json.loads((folder / "train-agent-0.json").read_text())
        edit(card)
        (folder / "train-agent-0.json").write_text(json.dumps(card))
        assert main(["eval", "reward", *model, "--planner", "sb3", "--episodes", "1",
                     "--policy-file", str(folder / "train-agent-0.zip")]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, err
        with monkeypatch.context() as m:
            m.setenv("PERSIM_POLICY_DIR", str(tmp_path / name))
            assert main(["data", "build", "--env", "HeteroCartPole-v0", "--policy", "pure", "--agents", "8",
                         "--dataset", f"persim/cartpole/{name}-v0"]) == 2
            err = capsys.readouterr().err
            assert message in err and err.count("\n") == 1, err

    one = tmp_path / "one"
    assert main(["train", "--dataset", DS, "--out", str(one), "--epochs", "1", "--ensemble", "1"]) == 0
    capsys.readouterr()
    assert main(["eval", "reward", "--model", str(one), "--units", "0", "--episodes", "1",
                 "--uncertainty-penalty", "1000"]) == 2
    assert ("uncertainty_penalty 1000 acts on the ensemble members' disagreement, and this model has 1 "
            "member (its disagreement is always 0)") in capsys.readouterr().err
    policy = ["policy", "train", "--model", str(one), "--units", "0", "--algo", "ppo", "--steps", "64",
              "--out", str(tmp_path / "p")]
    for flag, name in (("--max-disagreement", "max_disagreement"),
                       ("--uncertainty-penalty", "uncertainty_penalty")):
        assert main([*policy, flag, "0.5"]) == 2
        assert f"{name} 0.5 acts on the ensemble members' disagreement" in capsys.readouterr().err
    assert not (tmp_path / "p").exists()

    with pytest.raises(ValueError, match=r"seed must be a non-negative integer, got np.int64\(3\)"):
        datasets.build("HeteroCartPole-v0", "random", 6, seed=np.int64(3), dataset_id="persim/cartpole/np-v0")
    with pytest.raises(ValueError, match="seed must be a non-negative integer, got -1"):
        datasets.build("HeteroCartPole-v0", "random", 6, seed=-1, dataset_id="persim/cartpole/np-v0")


def test_a_policy_card_edited_in_any_field_is_refused(cartpole_model, tmp_path, capsys):
    """The thirty-seventh hostile run: a `policy train` card carried no digest of its own fields,
    so `simulator_sha256` edited to another model's let a standardised policy act in that model
    (refused as promised while unedited), and n_envs, units, results or a device were accepted
    as edited; a card now carries card_sha256, checked after the field-by-field checks."""
    from persim_agent.simulator import PersonalizedSimulator

    other = tmp_path / "other"
    assert main(["train", "--dataset", DS, "--out", str(other), "--epochs", "1", "--ensemble", "2",
                 "--seed", "1"]) == 0
    out = tmp_path / "ps"
    assert main(["policy", "train", "--model", str(cartpole_model), "--units", "0", "--algo", "ppo",
                 "--set", "n_steps=32", "--set", "batch_size=32", "--steps", "64", "--episodes", "1",
                 "--standardise", "--out", str(out)]) == 0
    reward = ["eval", "reward", "--model", str(other), "--units", "0", "--episodes", "1", "--planner", "sb3"]
    assert main([*reward, "--policy-file", str(out)]) == 2
    assert "sees observations standardised by the simulator it was trained in" in capsys.readouterr().err
    card = json.loads((out / "policy.json").read_text())
    forged = PersonalizedSimulator.load(other).weights_sha256
    for name, edit in [("forged", lambda c: c.update(simulator_sha256=forged)),
                       ("results", lambda c: c["results"][0].update(mean_return=500.0)),
                       ("units", lambda c: c.update(units=[999]))]:
        copy = tmp_path / name
        shutil.copytree(out, copy)
        edited = json.loads(json.dumps(card))
        edit(edited)
        (copy / "policy.json").write_text(json.dumps(edited))
        assert main([*reward, "--policy-file", str(copy)]) == 2
        assert (f"policy card {copy / 'policy.json'}: its fields were edited after it was written (they do "
                f"not hash to its card_sha256)") in capsys.readouterr().err
    unsealed = tmp_path / "unsealed"
    shutil.copytree(out, unsealed)
    (unsealed / "policy.json").write_text(json.dumps({k: v for k, v in card.items() if k != "card_sha256"}))
    assert main([*reward[:3], str(cartpole_model), *reward[4:], "--policy-file", str(unsealed)]) == 2
    assert f"policy card {unsealed / 'policy.json'} has no card_sha256" in capsys.readouterr().err
    assert main([*reward[:3], str(cartpole_model), *reward[4:], "--policy-file", str(out)]) == 0


def test_a_signal_inside_hdf5s_c_code_is_an_interruption_not_damage(cartpole_data, capsys, monkeypatch):
    """The thirty-eighth hostile run: SIGTERM while `data card` walked a dataset's HDF5 file gave
    "its data file ... is truncated or corrupt (SystemError)" and exit 2, advising a rebuild of a
    sound dataset. A KeyboardInterrupt raised by persim's handler inside C code comes back as a
    SystemError caused by it (CPython's chaining); that is what h5py.h5d.open raises here, at
    the moment the file's arrays are walked (the real window is a few milliseconds wide)."""
    import h5py
    from persim_gym import datasets

    def interrupted(*args, **kwargs):
        raise SystemError("<built-in function open> returned a result with an exception set") \
            from KeyboardInterrupt()
    with monkeypatch.context() as m:
        m.setattr(h5py.h5d, "open", interrupted)
        with pytest.raises(KeyboardInterrupt):
            datasets.load_dataset(DS)
        capsys.readouterr()
        assert main(["data", "info", "--dataset", DS]) == 130
        assert capsys.readouterr().err == "persim: interrupted\n"
    assert datasets.load_dataset(DS).total_episodes == 5
