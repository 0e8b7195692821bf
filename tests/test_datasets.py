"""Offline datasets: built with real envs and policies into a temporary Minari root, read back
with minari, replayed against the recorded physics."""

import json

import gymnasium as gym
import minari
import numpy as np
import pytest

import persim_gym
from persim_agent.cli import main
from persim_gym import datasets
from persim_gym.policies import POLICY_NAMES, BehaviourPolicy, policy_path


@pytest.fixture(autouse=True)
def minari_root(tmp_path, monkeypatch):
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


def _entries(root):
    return sorted(str(p.relative_to(root)) for p in root.rglob("*")) if root.exists() else []


def test_build_load_and_unit_table_round_trip():
    ds = datasets.build("HeteroCartPole-v0", "random", 20, seed=0, progress=False)
    again = minari.load_dataset("persim/cartpole/random-v0")
    assert again.total_episodes == ds.total_episodes == 20
    fam = persim_gym.family("HeteroCartPole-v0")
    meta = again.storage.metadata["persim"]
    assert meta["units"] == fam.sample_agents(20, seed=0)
    assert meta["units"][:5] == [dict(a) for a in fam.test_agents]
    assert meta["policy"] == "random" and meta["seed"] == 0
    assert meta["package_version"] == persim_gym.__version__
    ep_meta = list(again.storage.get_episode_metadata(range(20)))
    for unit, (m, ep) in enumerate(zip(ep_meta, again.iterate_episodes())):
        assert ep.id == unit and m["options"]["params"] == meta["units"][unit]
        assert (ep.infos["unit"] == unit).all()
        assert (ep.infos["force"] == meta["units"][unit]["force"]).all()


def test_recorded_physics_produced_the_data():
    datasets.build("HeteroCartPole-v0", "random", 12, seed=3, progress=False)
    ds = minari.load_dataset("persim/cartpole/random-v0")
    ep_meta = list(ds.storage.get_episode_metadata(range(12)))
    for m, ep in zip(ep_meta, ds.iterate_episodes()):
        env = ds.recover_environment(**m["options"]["params"])
        obs, _ = env.reset(seed=m["seed"])
        assert np.array_equal(obs, ep.observations[0])
        for t, a in enumerate(ep.actions):
            obs, r, term, trunc, _ = env.step(a)
            assert np.array_equal(obs, ep.observations[t + 1]) and r == ep.rewards[t]
            assert term == ep.terminations[t] and trunc == ep.truncations[t]
    # and another agent's physics would not have: unit 0 (force 2) replayed with force 18
    m, ep = ep_meta[0], next(ds.iterate_episodes([0]))
    env = ds.recover_environment(force=18.0, length=0.5)
    env.reset(seed=m["seed"])
    other = np.array([env.step(a)[0] for a in ep.actions[:5]])
    assert not np.array_equal(other, ep.observations[1:6])


def test_a_built_datasets_recipe_sha256_is_that_of_its_recipe_and_every_committed_card_records_its_own():
    """``recipe_sha256`` hashes env, policy, seed and the physics of every unit: a build's is the
    hash of the family's draw, so the committed cards (whose rebuild command is ``--agents N --seed
    S``) can be checked without their datasets."""
    from pathlib import Path

    from persim_gym import family

    datasets.build("HeteroCartPole-v0", "random", 6, seed=3, progress=False)
    st = datasets.statistics("persim/cartpole/random-v0")
    draw = family("HeteroCartPole-v0").sample_agents(6, 3)
    want = datasets.recipe_sha256("HeteroCartPole-v0", "random", 3, draw)
    assert st["recipe_sha256"] == want != datasets.recipe_sha256("HeteroCartPole-v0", "random", 3, draw[::-1])
    assert want != datasets.recipe_sha256("HeteroCartPole-v0", "random", 4, draw)
    assert want != datasets.recipe_sha256("HeteroCartPole-v0", "pure", 3, draw)
    cards = sorted((Path(__file__).parents[1] / "datasets" / "cards").glob("*.json"))
    assert len(cards) == 16
    for file in cards:
        card = json.loads(file.read_text())
        assert f"--agents {card['units']} --seed {card['seed']}" in file.with_suffix(".md").read_text()
        draw = family(card["env_id"]).sample_agents(card["units"], card["seed"])
        want = datasets.recipe_sha256(card["env_id"], card["policy"], card["seed"], draw)
        assert card["recipe_sha256"] == want, file.name
        assert f"| recipe_sha256   | {want} |" in file.with_suffix(".md").read_text(), file.name


def test_recover_environment_gives_the_agent_asked_for():
    ds = datasets.build("HeteroMountainCar-v0", "random", 5, seed=0, progress=False)
    assert ds.recover_environment().unwrapped.params == {"gravity": 0.0025}
    assert ds.recover_environment(gravity=0.001).unwrapped.params == {"gravity": 0.001}
    ds = datasets.build("HeteroCartPole-v0", "random", 5, seed=0, progress=False)
    assert ds.recover_environment(force=2.0).unwrapped.params["force"] == 2.0


def test_same_seed_same_arrays_other_seed_other_arrays():
    datasets.build("HeteroCartPole-v0", "pure-eps20", 10, seed=1, dataset_id="test/run-a-v0", progress=False)
    datasets.build("HeteroCartPole-v0", "pure-eps20", 10, seed=1, dataset_id="test/run-b-v0", progress=False)
    datasets.build("HeteroCartPole-v0", "pure-eps20", 10, seed=2, dataset_id="test/run-c-v0", progress=False)
    a, b, c = (datasets.statistics(f"test/run-{x}-v0") for x in "abc")
    assert a["sha256"] == b["sha256"] != c["sha256"]
    ta, tb = datasets.load_transitions("test/run-a-v0"), datasets.load_transitions("test/run-b-v0")
    for key in ("obs", "action", "next_obs", "reward", "terminated", "unit"):
        assert np.array_equal(getattr(ta, key), getattr(tb, key))


def test_load_transitions_arrays():
    datasets.build("HeteroMountainCar-v0", "random", 6, seed=0, progress=False)
    tr = datasets.load_transitions("persim/mountaincar/random-v0")
    n = len(tr)
    lengths = [len(ep.rewards)
               for ep in minari.load_dataset("persim/mountaincar/random-v0").iterate_episodes()]
    assert n == sum(lengths)
    assert tr.obs.shape == tr.next_obs.shape == (n, 2) and tr.action.shape == (n,)
    assert tr.unit.dtype.kind == "i" and list(np.unique(tr.unit)) == list(range(6))
    assert len(tr.units) == 6 and tr.units[3] == {"gravity": 0.0025}
    fam = persim_gym.family("HeteroMountainCar-v0")
    np.testing.assert_array_equal(fam.reward(tr.obs, tr.action, tr.next_obs), tr.reward)
    # consecutive transitions of a unit chain up; the first of each unit is its episode start
    same = tr.unit[1:] == tr.unit[:-1]
    assert np.array_equal(tr.next_obs[:-1][same], tr.obs[1:][same])
    assert list(tr.episode_start) == list(np.cumsum([0] + lengths[:-1]))
    assert tr.terminated.sum() == sum(n < 500 for n in lengths)  # episodes end at the flag or the limit


@pytest.mark.parametrize("env_id", [f.env_id for f in persim_gym.families()])
def test_pure_policies_load_and_act(env_id):
    fam = persim_gym.family(env_id)
    for i, agent in enumerate(fam.policy_training_agents):
        assert policy_path(env_id, i).exists()
        pol = BehaviourPolicy(env_id, "pure", agent)
        assert pol.source == i
        env = gym.make(env_id, **agent)
        obs, _ = env.reset(seed=0)
        rng = np.random.default_rng(0)
        for _ in range(5):
            a = pol(obs, rng)
            assert env.action_space.contains(np.asarray(a, dtype=env.action_space.dtype)
                                             if env.action_space.shape else int(a))
            obs, *_ = env.step(a)
    assert policy_path(env_id, "test").exists()
    card = json.loads(policy_path(env_id, "test").with_suffix(".json").read_text())
    assert card["eval_episodes"] >= 20 and card["agent"] == {p.name: p.default for p in fam.params
                                                             if p.varied}


def test_pure_and_eps_policies_differ_in_behaviour():
    stats = {p: datasets.build("HeteroCartPole-v0", p, 12, seed=0, progress=False) for p in POLICY_NAMES}
    ret = {p: np.mean([ep.rewards.sum() for ep in ds.iterate_episodes()]) for p, ds in stats.items()}
    assert ret["pure"] > ret["pure-eps40"] and ret["pure"] > 2 * ret["random"]


def test_halfcheetah_dataset_small():
    ds = datasets.build("HeteroHalfCheetah-v0", "pure", 5, seed=0, progress=False)
    ep = next(ds.iterate_episodes())
    assert ep.observations.shape == (1001, 18) and ep.actions.shape == (1000, 6)
    assert ds.recover_environment(mass_scale=0.3, damping_scale=1.7).unwrapped.params["mass_scale"] == 0.3


# ---------------------------------------------------------------- the CLI and bad input

def test_cli_build_info_list_and_agents_file(tmp_path, capsys, minari_root):
    agents = [{"force": 3.0, "length": 0.3}, {"force": 17.0, "length": 0.8}, {"force": 9.0}]
    f = tmp_path / "agents.json"
    f.write_text(json.dumps(agents))
    assert main(["data", "build", "--env", "HeteroCartPole-v0", "--policy", "random",
                 "--agents-file", str(f), "--dataset", "mine/pop-v0"]) == 0
    units = minari.load_dataset("mine/pop-v0").storage.metadata["persim"]["units"]
    assert units == [{"force": 3.0, "length": 0.3}, {"force": 17.0, "length": 0.8},
                     {"force": 9.0, "length": 0.5}]
    assert main(["data", "info", "--dataset", "mine/pop-v0"]) == 0
    out = capsys.readouterr().out
    assert "| units" in out and "| transitions" in out and "sha256" in out
    assert main(["data", "list"]) == 0
    assert "mine/pop-v0" in capsys.readouterr().out


def test_force_replaces_and_without_it_an_existing_id_is_refused(capsys, minari_root):
    args = ["data", "build", "--env", "HeteroCartPole-v0", "--policy", "random", "--agents", "6"]
    assert main(args) == 0
    before = datasets.statistics("persim/cartpole/random-v0")["sha256"]
    assert main(args + ["--seed", "5"]) == 2
    assert "already exists" in capsys.readouterr().err
    assert datasets.statistics("persim/cartpole/random-v0")["sha256"] == before
    assert main(args + ["--seed", "5", "--force"]) == 0
    after = datasets.statistics("persim/cartpole/random-v0")
    assert after["sha256"] != before and after["seed"] == 5
    assert [e for e in _entries(minari_root) if "persim-build" in e] == []


def test_dataset_ids_whose_folders_nest_are_refused(capsys, minari_root):
    """Minari's ids may nest; a build inside another dataset's folder broke it, and --force on
    the outer id deleted the inner dataset."""
    args = ["data", "build", "--env", "HeteroCartPole-v0", "--policy", "random", "--agents", "5"]
    assert main(args + ["--dataset", "hx/b-v0"]) == 0
    before = datasets.statistics("hx/b-v0")["sha256"]
    for inner in ("hx/b-v0/c-v0", "hx/b-v0/data/x-v0"):
        assert main(args + ["--dataset", inner]) == 2
        err = capsys.readouterr().err
        assert f"dataset_id {inner!r}: its folder would lie inside dataset 'hx/b-v0''s" in err
    assert datasets.statistics("hx/b-v0")["sha256"] == before
    assert main(args + ["--dataset", "hy/b-v0/c-v0"]) == 0
    for force in ([], ["--force"]):
        assert main(args + ["--dataset", "hy/b-v0", *force]) == 2
        assert "its folder holds dataset 'hy/b-v0/c-v0', which a build there would delete" in \
            capsys.readouterr().err
    assert datasets.statistics("hy/b-v0/c-v0")["units"] == 5
    for spelling in ("hy//b-v0/c-v0", "hy///b-v0/c-v0"):   # one folder, another lock: refused
        assert main(args + ["--dataset", spelling, "--force"]) == 2
        assert f"dataset_id {spelling!r} has an empty, '.' or '..' part; write it as 'hy/b-v0/c-v0'" in \
            capsys.readouterr().err


def test_a_nested_id_built_while_another_builds_is_not_deleted_by_it(minari_root, monkeypatch):
    """The eighth hostile run built hz/a-v0 and hz/a-v0/b-v0 at once: both exited 0 and b-v0 was
    gone (each checked the nesting under its own lock; a-v0's commit moved the folder b-v0 had made
    for itself aside). The commit now checks again, one build at a time."""
    collect, calls = datasets._collect, []

    def inner_build_meanwhile(*args, **kwargs):
        calls.append(1)
        if len(calls) == 1:   # the outer build is collecting: the inner one runs to its end
            datasets.build("HeteroCartPole-v0", "random", 5, dataset_id="hz/a-v0/b-v0", progress=False)
        return collect(*args, **kwargs)
    monkeypatch.setattr(datasets, "_collect", inner_build_meanwhile)
    with pytest.raises(ValueError, match=r"dataset_id 'hz/a-v0': its folder holds dataset 'hz/a-v0/b-v0', "
                                         r"which a build there would delete \(built while this one ran\)"):
        datasets.build("HeteroCartPole-v0", "random", 5, dataset_id="hz/a-v0", progress=False)
    assert datasets.statistics("hz/a-v0/b-v0")["units"] == 5
    assert not [e for e in _entries(minari_root) if "persim-build" in e or "persim-lock" in e]


@pytest.mark.parametrize("extra,message", [
    (["--env", "Pendulum-v1", "--policy", "random"], "unknown environment 'Pendulum-v1'"),
    (["--env", "HeteroCartPole-v0", "--policy", "expert"], "policy must be one of random, pure"),
    (["--env", "HeteroCartPole-v0", "--policy", "random", "--agents", "3"],
     "agents=3 cannot hold the 5 test agents of HeteroCartPole-v0 (units 0-4); use agents >= 5"),
    (["--env", "HeteroCartPole-v0", "--policy", "random", "--agents-file", "BAD"], "is not valid JSON"),
    (["--env", "HeteroCartPole-v0", "--policy", "random", "--agents-file", "LIST"], "non-empty JSON list"),
    (["--env", "HeteroCartPole-v0", "--policy", "random", "--agents-file", "RANGE"],
     "unit 1: parameter 'length'"),
    (["--env", "HeteroCartPole-v0", "--policy", "random", "--agents-file", "MISSING"], "does not exist"),
    (["--env", "HeteroCartPole-v0", "--policy", "random", "--agents-file", "BINARY"],
     "is not text (not UTF-8)"),
])
def test_bad_input_exits_nonzero_and_writes_nothing(extra, message, tmp_path, capsys, minari_root):
    files = {"BAD": "[{not json", "LIST": '{"force": 3}', "RANGE": '[{"force": 3}, {"length": -1}]'}
    extra = [str(tmp_path / x) if x in files or x == "MISSING" else x for x in extra]
    for name, text in files.items():
        (tmp_path / name).write_text(text)
    (tmp_path / "BINARY").write_bytes(b"\xff\xfe[]")
    extra = [str(tmp_path / x) if x == "BINARY" else x for x in extra]
    before = _entries(minari_root)
    assert main(["data", "build"] + extra) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert _entries(minari_root) == before


def test_failed_build_leaves_nothing_and_blocks_no_id(monkeypatch, minari_root):
    real = minari.create_dataset_from_buffers

    def write_then_fail(*args, **kwargs):
        real(*args, **kwargs)
        raise OSError("disk full (injected)")

    monkeypatch.setattr(datasets.minari, "create_dataset_from_buffers", write_then_fail)
    with pytest.raises(OSError, match="injected"):
        datasets.build("HeteroCartPole-v0", "random", 6, seed=0, progress=False)
    left = _entries(minari_root)
    assert not any("random-v0" in e or "persim-build" in e or "persim-lock" in e for e in left)
    monkeypatch.setattr(datasets.minari, "create_dataset_from_buffers", real)
    assert datasets.build("HeteroCartPole-v0", "random", 6, seed=0, progress=False).total_episodes == 6


def test_unknown_dataset_is_a_clear_error():
    with pytest.raises(FileNotFoundError, match="no dataset 'persim/cartpole/nope-v0'.*persim data build"):
        datasets.load_transitions("persim/cartpole/nope-v0")


def test_policy_training_refuses_unknown_agents_and_never_writes_the_shipped_policies(capsys, tmp_path,
                                                                                      monkeypatch):
    assert main(["behaviour", "train", "--env", "HeteroHalfCheetah-v0", "--which", "7", "--out",
                 str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "--which '7': not a policy of HeteroHalfCheetah-v0; give agent indices 0..3" in err
    monkeypatch.delenv("PERSIM_POLICY_DIR", raising=False)
    assert main(["behaviour", "train", "--env", "HeteroCartPole-v0", "--which", "0"]) == 2
    assert "give --out DIR for the trained policies" in capsys.readouterr().err


def test_policy_training_reaches_its_target_and_writes_a_card(tmp_path):
    from persim_gym.policies import train_policy

    out = tmp_path / "cp.zip"
    card = train_policy("HeteroCartPole-v0", 2, max_steps=30_000, out=out, progress=False)
    saved = json.loads(out.with_suffix(".json").read_text())
    assert out.exists() and saved["return_mean"] == card.return_mean and saved["eval_episodes"] == 20
    assert card.steps <= 30_000 and card.seed == 2 and card.agent == {"force": 10.0, "length": 0.5}
    # it stopped because an evaluation reached the target, and holds it over 20 fresh episodes
    assert card.steps < 30_000 and card.return_mean >= card.target == 120.0
    assert not list(tmp_path.glob("*.ckpt*")) and not list(tmp_path.glob("*.tmp*"))
