"""Hostile model files: a simulator.pt, training-checkpoint.pt or latent.pt of the right format
(digests recomputed) whose fields are of the wrong type or value, or a FIFO in a file's place,
is refused in one line naming the file and the field; never a traceback, a hang, or a value used."""

import os
from pathlib import Path
import shutil

import pytest
import torch

from conftest import small_cartpole_run
from persim_agent import latent
from persim_agent.cli import main
from persim_agent.presets import preset
from persim_agent.simulator import CHECKPOINT_NAME, CheckpointError, PersonalizedSimulator
from persim_agent.training import train_ensemble
from persim_core.files import read_regular_file, save_with_digest

DS = "persim/cartpole/random-v0"


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """(model dir, simulator, transitions) of a 2-member CartPole simulator."""
    from persim_gym import datasets

    mp, _, model, sim = small_cartpole_run(tmp_path_factory, ensemble=2)
    yield model, sim, datasets.load_transitions(DS)
    mp.undo()


def crafted(model, tmp_path, change):
    """A copy of ``model`` whose simulator.pt payload ``change`` mutated (simulator.json kept)."""
    out = tmp_path / "crafted"
    shutil.copytree(model, out)
    payload = torch.load(out / CHECKPOINT_NAME, weights_only=True)
    change(payload)
    torch.save(payload, out / CHECKPOINT_NAME)
    return out


def _set(key, value):
    return lambda p: p.__setitem__(key, value)


def _units(**extra):
    return lambda p: [u.update(extra) for u in p["units"]]


@pytest.mark.parametrize("change", [
    _set("units", "abcdefgh"), _set("units", []), _set("units", [1, 2]),
    _units(max_episode_steps=3), _units(vectorization_mode="async"), _units(force=float("nan")),
    _units(force=10**400), _units(force="x"), lambda p: [u.pop("force") for u in p["units"]]],
    ids=["string", "empty", "ints", "max_episode_steps", "vectorization_mode", "nan", "bigint",
         "str-value", "no-covariate"])
def test_a_checkpoints_unit_table_is_checked(run, tmp_path, change):
    m = crafted(run[0], tmp_path, change)
    with pytest.raises(CheckpointError, match=r"simulator\.pt: field units"):
        PersonalizedSimulator.load(m)


def test_a_sound_unit_table_still_loads(run, tmp_path):
    m = crafted(run[0], tmp_path, lambda p: None)
    assert PersonalizedSimulator.from_bytes((m / CHECKPOINT_NAME).read_bytes()).units == run[1].units


def _history(key, value):
    return lambda p: p["history"].__setitem__(key, value)


@pytest.mark.parametrize("change, field", [
    (_set("history", [1]), "history"), (_set("preset", [1]), "preset"),
    (_set("normaliser", [1]), "normaliser"), (_set("state_dict", [1]), "state_dict"),
    (_set("num_actions", 0), "num_actions"), (_set("num_actions", None), "num_actions"),
    (_set("num_actions", 3), "num_actions"), (_set("kind", ["persim"]), "kind"),
    (_set("kind", {"a": 1}), "kind"), (_set("state_dim", "4"), "state_dim"),
    (_set("dataset_id", 5), "dataset_id"), (_set("dataset_recipe_sha256", "ab"), "dataset_recipe_sha256"),
    (_set("dataset_recipe_sha256", None), "dataset_recipe_sha256"),
    (_set("dataset_sha256", 5), "dataset_sha256"),
    (_history("best_epoch", "x"), "history.best_epoch"),
    (_history("best_epoch", 99), "history.best_epoch"), (_history("train_loss", "abc"), "history.train_loss"),
    (lambda p: p["normaliser"].__setitem__("state_mean", "abcd"), "normaliser state_mean")])
def test_payload_fields_of_the_wrong_type_are_named(run, tmp_path, capsys, change, field):
    m = crafted(run[0], tmp_path, change)
    with pytest.raises(CheckpointError, match=rf"simulator\.pt: field {field}\b"):
        PersonalizedSimulator.load(m)
    assert main(["check", "--model", str(m)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("persim: error: ") and err.count("\n") == 1 and "Traceback" not in err


def _preset(key, value):
    return lambda p: p["preset"].__setitem__(key, value)


@pytest.mark.parametrize("change, message", [
    (_preset("state_hidden", [0]), "state_hidden must be a non-empty tuple of layer widths"),
    (_preset("state_hidden", []), "state_hidden must be a non-empty tuple of layer widths"),
    (_preset("action_hidden", [-3]), "action_hidden must be a tuple of layer widths"),
    (_preset("rank", 0), "rank must be a positive integer"),
    (_preset("ensemble", True), "ensemble must be a positive integer"),
    (_preset("lr", float("nan")), "lr must be a finite number > 0 and at most 1e6")])
def test_a_checkpoints_preset_is_checked_as_a_flag_would_be(run, tmp_path, capsys, change, message):
    """A crafted architecture (a zero-width layer divided by zero inside the model) is one line
    naming the file, from the weights alone and through ``persim check``."""
    m = crafted(run[0], tmp_path, change)
    refused = rf"simulator\.pt: its recorded architecture is refused: {message}"
    with pytest.raises(CheckpointError, match=refused):
        PersonalizedSimulator.from_bytes((m / CHECKPOINT_NAME).read_bytes(), origin=m / CHECKPOINT_NAME)
    assert main(["check", "--model", str(m)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("persim: error: ") and err.count("\n") == 1 and "Traceback" not in err


def _norm(key, value):
    return lambda p: p["normaliser"].__setitem__(key, [value] * p["state_dim"])


def _big_weight(p):
    key = next(k for k, v in p["state_dict"].items() if v.is_floating_point() and v.dim() > 1)
    p["state_dict"][key] = p["state_dict"][key].clone().fill_(3e38)


def _one_weight(value):
    """One weight of the first layer: the eighth hostile run put 3e38 on an input that is 0 at the
    mean state, where the load probe looks, so the model loaded and predicted NaN elsewhere."""
    def change(p):
        key = next(k for k, v in p["state_dict"].items() if v.is_floating_point() and v.dim() > 1)
        p["state_dict"][key] = p["state_dict"][key].clone()
        p["state_dict"][key].view(-1)[0] = value
    return change


@pytest.mark.parametrize("change, message", [
    (_norm("state_std", 5e-324), "field normaliser state_std must be 4 finite values > 0"),
    (_norm("delta_std", 1e308), "field normaliser delta_std must be 4 finite values > 0"),
    (_norm("state_mean", 1e308), "field normaliser state_mean must be 4 finite values"),
    (_big_weight, r"reaches 3e\+38, beyond 10000 \(trained simulators' weights stay below 10\)"),
    (_one_weight(3e38), r"reaches 3e\+38, beyond 10000"),
    (_one_weight(1e5), r"reaches 1e\+05, beyond 10000")],
    ids=["tiny-std", "huge-delta-std", "huge-mean", "weight-3e38", "one-weight-3e38", "one-weight-1e5"])
def test_values_finite_in_float64_but_not_in_float32_are_refused(run, tmp_path, change, message):
    """They passed every check and every prediction came out NaN, with exit 0."""
    m = crafted(run[0], tmp_path, change)
    with pytest.raises(CheckpointError, match=message):
        PersonalizedSimulator.from_bytes((m / CHECKPOINT_NAME).read_bytes(), origin=m / CHECKPOINT_NAME)


def test_a_tensor_declaring_more_elements_than_it_stores_is_refused_unallocated(run, tmp_path, capsys):
    """The tenth hostile run: a 136 KB simulator.pt whose one tensor declares 10**11 elements over
    one (stride 0) crashed check, eval and the learned env in the allocator (400 GB asked)."""
    def change(p):
        p["state_dict"]["action_table"] = torch.zeros(1).as_strided((10**11,), (0,))
    m = crafted(run[0], tmp_path, change)
    assert (m / CHECKPOINT_NAME).stat().st_size < 2**20
    assert main(["check", "--model", str(m)]) == 2
    err = capsys.readouterr().err
    assert "declares 100,000,000,000 elements over a storage of 1 (a stride trick" in err
    assert err.count("\n") == 1


def test_repair_refuses_a_history_of_strings_and_leaves_the_files(run, tmp_path, capsys):
    m = crafted(run[0], tmp_path, _history("train_loss", "abc"))
    before = sorted(os.listdir(m))
    assert main(["check", "--model", str(m), "--repair"]) == 2
    err = capsys.readouterr().err
    assert "field history.train_loss" in err and "format code" not in err
    assert sorted(os.listdir(m)) == before


def test_repair_with_a_directory_as_the_summary_is_one_line(run, tmp_path, capsys):
    m = crafted(run[0], tmp_path, lambda p: None)
    (m / "simulator.json").unlink()
    (m / "simulator.json").mkdir()
    assert main(["check", "--model", str(m), "--repair"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("persim: error: ") and "is a directory, FIFO or device" in err
    assert "Traceback" not in err and not [f for f in os.listdir(m) if "replaced" in f]


# ---------------------------------------------------------------------------- training state
@pytest.fixture(scope="module")
def training(run, tmp_path_factory):
    """(transitions, preset, checkpoint file) of a finished 2-epoch training."""
    data, p = run[2], preset("HeteroCartPole-v0", epochs=2, ensemble=2)
    file = tmp_path_factory.mktemp("train") / "training-checkpoint.pt"
    train_ensemble(data, p, num_actions=2, progress=False, checkpoint=file)
    return data, p, file


def resume(training, tmp_path, change):
    """Resume ``training`` from a copy of its checkpoint that ``change`` mutated (digest
    recomputed)."""
    data, p, file = training
    st = torch.load(file, weights_only=True)
    st.pop("digest")
    change(st)
    out = save_with_digest(tmp_path / "training-checkpoint.pt", st)
    return train_ensemble(data, p, num_actions=2, progress=False, checkpoint=out, resume=True)


def _lr(st):
    st["optimizer"]["param_groups"][0]["lr"] = "x"


def _negative_second_moment(st):   # a mean of squares below zero: Adam's step is NaN
    for s in st["optimizer"]["state"].values():
        s["exp_avg_sq"] = s["exp_avg_sq"] - 1.0


def _betas(*betas):
    return lambda st: st["optimizer"]["param_groups"][0].__setitem__("betas", betas)


def _huge_weights(key):   # finite, so no finiteness check sees them; float32 overflows on them
    def change(st):
        if st[key] is None:      # no hold-out: the best epoch's weights are the last ones
            st[key] = {k: v.clone() for k, v in st["model"].items()}
        next(v for v in st[key].values() if v.is_floating_point()).fill_(3e38)
    return change


@pytest.mark.parametrize("change, words", [
    (lambda st: st["history"].__setitem__("bf16", "yes"), "history.bf16 = 'yes'"),
    (lambda st: st["history"].__setitem__("stopped_early", "x"), "history.stopped_early"),
    (_lr, "optimizer.param_groups[0].lr = 'x'"),
    (lambda st: st["scheduler"].__setitem__("base_lrs", ["x"]), "scheduler.base_lrs[0] = 'x'"),
    (lambda st: st["scheduler"].__setitem__("last_epoch", -3), "scheduler.last_epoch = -3"),
    (lambda st: st["scheduler"].pop("_last_lr"), "scheduler = "),
    (lambda st: st.__setitem__("seconds", float("nan")), "impossible best loss or time"),
    (lambda st: st.__setitem__("seconds", float("inf")), "impossible best loss or time"),
    (lambda st: st.__setitem__("seconds", -1.0), "impossible best loss or time"),
    (lambda st: st["history"].__setitem__("seconds", float("nan")), "history.seconds"),
    (lambda st: st.__setitem__("best", -1.0), "impossible best loss or time"),
    (_negative_second_moment, "optimizer state that does not fit"),
    (_betas(2.0, 2.0), "settings no Adam has"), (_betas(0.9, float("nan")), "settings no Adam has"),
    (lambda st: st["scheduler"].__setitem__("last_epoch", 10**6), "scheduler.last_epoch = 1000000, but"),
    (lambda st: st["scheduler"].__setitem__("base_lrs", [0.5]), "scheduler.base_lrs = [0.5], but"),
    (lambda st: st["history"].__setitem__("batches_per_epoch", 7), "history.batches_per_epoch = 7, but"),
    (_huge_weights("model"), "weights whose predictions are not finite"),
    (_huge_weights("best_state"), "weights whose predictions are not finite")])
def test_a_training_states_fields_are_checked_at_resume(training, tmp_path, change, words):
    with pytest.raises(ValueError, match=r"^--resume: .*training-checkpoint\.pt holds ") as e:
        resume(training, tmp_path, change)
    assert words in str(e.value)


@pytest.mark.parametrize("damage", ["truncated", "raw pickle"])
def test_a_truncated_or_foreign_training_state_is_one_error_naming_it(training, tmp_path, damage):
    """A cut checkpoint was 'negative seek value -3212' (no file named); a raw pickle added torch's
    warning lines before the error (warnings are errors here, so either fails the test)."""
    import pickle
    import warnings

    data, p, file = training
    out = tmp_path / "training-checkpoint.pt"
    out.write_bytes(file.read_bytes()[:50_000] if damage == "truncated"
                    else pickle.dumps({"fingerprint": "x"}, protocol=4))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ValueError, match=r"^--resume: .*training-checkpoint\.pt is damaged or "
                                             r"truncated \(\w+\); train without --resume$"):
            train_ensemble(data, p, num_actions=2, progress=False, checkpoint=out, resume=True)


def test_a_sound_training_state_resumes(training, tmp_path):
    assert resume(training, tmp_path, lambda st: None)[2].epochs == 2


# ---------------------------------------------------------------------------- covariate map
@pytest.fixture(scope="module")
def cmap_state(run):
    """The saved state of a covariate map of the run's simulator (digest removed)."""
    file = latent.fit_covariate_map(run[1], fraction=0.5, epochs=5).save(run[0].parent / "latent.pt")
    d = torch.load(file, weights_only=True)
    d.pop("digest")
    return d


def _latent(key, value):
    return lambda s: s.__setitem__(key, value)


@pytest.mark.parametrize("change, field", [
    (_latent("covariates", ["evil", "x"]), "covariates"), (_latent("covariates", ["masspole", "masscart"]),
                                                           "covariates"),
    (_latent("covariates", "fl"), "covariates"), (_latent("covariates", ["length", "force"]), "covariates"),
    (_latent("covariates", ["force", "force"]), "covariates"), (_latent("fraction", "x"), "fraction"),
    (_latent("fraction", 0.0), "fraction"), (_latent("fraction", float("nan")), "fraction"),
    (_latent("train_units", "x"), "train_units"), (_latent("train_units", [0, 999]), "train_units"),
    (_latent("train_units", [1, 1]), "train_units"), (_latent("members", "2"), "members"),
    (_latent("simulator_sha256", None), "simulator_sha256")])
def test_a_covariate_maps_fields_are_checked(run, cmap_state, tmp_path, change, field):
    import copy
    d = copy.deepcopy(cmap_state)
    change(d)
    save_with_digest(tmp_path / latent.LATENT_NAME, d)
    with pytest.raises(ValueError, match=rf"latent\.pt: field {field} = "):
        latent.CovariateMap.load(tmp_path / latent.LATENT_NAME, run[1])


def test_a_sound_covariate_map_loads(run, cmap_state, tmp_path):
    save_with_digest(tmp_path / latent.LATENT_NAME, dict(cmap_state))
    cmap = latent.CovariateMap.load(tmp_path / latent.LATENT_NAME, run[1])
    assert cmap.covariates == ("force", "length")


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_a_covariate_map_with_non_finite_weights_is_refused(run, cmap_state, tmp_path, bad):
    """What a diverged fit would save, digest and all: refused, never planned with."""
    import copy
    d = copy.deepcopy(cmap_state)
    next(iter(d["state_dict"].values()))[0] = bad
    save_with_digest(tmp_path / latent.LATENT_NAME, d)
    with pytest.raises(ValueError, match=r"latent\.pt holds non-finite weights"):
        latent.CovariateMap.load(tmp_path / latent.LATENT_NAME, run[1])


def test_a_covariate_map_with_huge_finite_weights_is_refused(run, cmap_state, tmp_path):
    """3e38 is finite, so the weights pass; the factors it gives overflow float32 (they were NaN)."""
    import copy
    d = copy.deepcopy(cmap_state)
    next(iter(d["state_dict"].values())).fill_(3e38)
    save_with_digest(tmp_path / latent.LATENT_NAME, d)
    with pytest.raises(ValueError, match=r"latent\.pt: its factors are not finite over the training ranges"):
        latent.CovariateMap.load(tmp_path / latent.LATENT_NAME, run[1])


@pytest.mark.parametrize("value", [3e38, 1e20, float("nan")])
def test_factors_far_beyond_the_learned_ones_add_no_unit(run, value):
    """Finite but huge factors gave states of 1e37 (CartPole's bounds clamp only the positions)."""
    sim = run[1]
    n, table = len(sim.units), sim.model.unit_table.detach().clone()
    factors = torch.full((sim.members, sim.model.rank), value)
    with pytest.raises(ValueError, match=r"reach (nan|inf|\S+e\+\d+), beyond 1000 times the learned units'"):
        latent.add_agent(sim, {"force": 10.0, "length": 0.5}, factors)
    assert len(sim.units) == n == sim.model.num_units and torch.equal(sim.model.unit_table, table)


def test_a_covariate_map_of_another_simulator_of_the_same_shape_is_refused(run, cmap_state, tmp_path):
    """Its factors live in that model's latent space: the shapes agreeing is not enough."""
    save_with_digest(tmp_path / latent.LATENT_NAME, {**cmap_state, "simulator_sha256": "0" * 64})
    with pytest.raises(ValueError, match=r"latent\.pt was fitted for another simulator \(its weights' "
                                         r"SHA-256 000000000000\.\.\., this one's [0-9a-f]{12}"):
        latent.CovariateMap.load(tmp_path / latent.LATENT_NAME, run[1])
    assert cmap_state["simulator_sha256"] == run[1].weights_sha256


# ---------------------------------------------------------------------------- FIFOs
def test_binary_files_are_read_only_from_regular_files(run, training, tmp_path):
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    for path in (fifo, tmp_path):
        with pytest.raises(ValueError, match="is not a regular file"):
            read_regular_file(path, "weights")
    (tmp_path / "big").write_bytes(b"x" * 10)
    with pytest.raises(ValueError, match="is 10 bytes"):
        read_regular_file(tmp_path / "big", "weights", max_bytes=9)
    m = tmp_path / "m"
    m.mkdir()
    os.mkfifo(m / CHECKPOINT_NAME)
    with pytest.raises(CheckpointError, match="not a regular file"):
        PersonalizedSimulator.load(m)
    os.mkfifo(m / latent.LATENT_NAME)
    with pytest.raises(ValueError, match="latent.pt is not a regular file"):
        latent.CovariateMap.load(m / latent.LATENT_NAME, run[1])
    data, p, _ = training
    os.mkfifo(m / "training-checkpoint.pt")
    with pytest.raises(ValueError, match="^--resume: training checkpoint .* is not a regular file"):
        train_ensemble(data, p, num_actions=2, progress=False, checkpoint=m / "training-checkpoint.pt",
                       resume=True)


# ---------------------------------------------------------------------------- interrupted saves
def test_ctrl_c_between_a_models_renames_waits_for_the_last(run, tmp_path, monkeypatch):
    """The eighth hostile run sent SIGINT at the first rename of a --force save: the new
    simulator.json sat beside the old simulator.pt, so neither model loaded. The signal now takes
    effect after the last rename: the new pair, whole, then the interruption."""
    import copy
    import signal

    from persim_core import files

    sim = copy.deepcopy(run[1])
    sim.save(tmp_path / "m")
    with torch.no_grad():
        sim.model.unit_table += 0.25          # the retrained weights
    real, renames = os.replace, []

    def interrupted(src, dst):
        renames.append(Path(dst).name)
        if len(renames) == 1:
            signal.raise_signal(signal.SIGINT)   # arrives in the middle of the group
        real(src, dst)
    monkeypatch.setattr(files.os, "replace", interrupted)
    with pytest.raises(KeyboardInterrupt):
        sim.save(tmp_path / "m")
    monkeypatch.setattr(files.os, "replace", real)
    assert sorted(renames) == ["simulator.json", "simulator.pt", "training.csv"]
    loaded = PersonalizedSimulator.load(tmp_path / "m")
    assert torch.equal(loaded.model.unit_table, sim.model.unit_table)
