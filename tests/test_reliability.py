"""Reliability: nothing is lost when a process is killed, two builds of one id never race, bad or
poisoned inputs are refused in one line, and PersonalizedSim-v0 behaves as a Gymnasium env.
Kills and signals are real (subprocesses), as are the datasets, checkpoints and envs."""

import hashlib
import io
import copy
import itertools
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import warnings

import gymnasium as gym
import h5py
import minari
import numpy as np
import pytest
from conftest import small_cartpole_run
import torch
from gymnasium.wrappers import RecordVideo, TimeAwareObservation

from persim_agent import api, latent
from persim_agent.cli import main
from persim_agent.model import TensorDynamicsModel
from persim_agent.reproduce import _check_protocol_dataset
from persim_agent.simulator import CheckpointError, PersonalizedSimulator
from persim_gym import cards, datasets
from persim_core.files import LockedError, exclusive_lock

DS = "persim/cartpole/random-v0"


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    """A Minari root holding a 40-unit CartPole dataset, and a small model with its latent.pt."""
    mp, path, model, sim = small_cartpole_run(tmp_path_factory, ensemble=2)
    latent.fit_covariate_map(sim, epochs=100).save(model)
    yield path, model
    mp.undo()


def _env(root_path):
    return {**os.environ, "MINARI_DATASETS_PATH": str(root_path)}


def _persim(args, root_path, **kw):
    return subprocess.Popen([sys.executable, "-m", "persim_agent.cli", *args], env=_env(root_path),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def _wait_for(predicate, timeout=120.0):
    t0 = time.monotonic()
    while not predicate():
        if time.monotonic() - t0 > timeout:
            raise TimeoutError("condition not reached")
        time.sleep(0.05)


# --------------------------------------------------------------------------- concurrency and kills
def test_a_second_build_of_the_same_id_is_refused(root):
    path, _ = root
    with exclusive_lock(datasets._lock_path("rel/locked-v0"), "dataset 'rel/locked-v0'"):
        p = _persim(["data", "build", "--env", "HeteroCartPole-v0", "--policy", "random", "--agents",
                     "6", "--dataset", "rel/locked-v0"], path)
        out, err = p.communicate(timeout=300)
        assert p.returncode == 2
        assert f"dataset 'rel/locked-v0' is in use by another process (pid {os.getpid()})" in err
        with pytest.raises(LockedError):
            datasets.build("HeteroCartPole-v0", "random", 6, dataset_id="rel/locked-v0", progress=False)
    assert not (path / "rel" / "locked-v0").exists()
    assert datasets.build("HeteroCartPole-v0", "random", 6, dataset_id="rel/locked-v0",
                          progress=False).total_episodes == 6


def test_a_lock_follows_no_planted_link_and_leaves_no_file(tmp_path):
    target = tmp_path / "precious.txt"
    target.write_text("keep me")
    link = tmp_path / ".persim-lock-x"
    link.symlink_to(target)
    with pytest.raises(ValueError, match="is a symbolic link; a lock is never taken through one"):
        with exclusive_lock(link, "x"):
            pass
    os.link(target, tmp_path / ".persim-lock-y")                 # a hard link to another file
    with pytest.raises(ValueError, match="not a plain file of its own"):
        with exclusive_lock(tmp_path / ".persim-lock-y", "y"):
            pass
    assert target.read_text() == "keep me"
    with exclusive_lock(tmp_path / ".persim-lock-z", "z"):
        assert (tmp_path / ".persim-lock-z").read_text() == str(os.getpid())
    assert not (tmp_path / ".persim-lock-z").exists()           # removed when released


def test_plots_and_reports_replace_a_planted_link_instead_of_writing_through_it(root, tmp_path):
    from persim_agent import evaluation
    from persim_core.files import write_json_atomic, write_text_atomic

    _, model = root
    sim = PersonalizedSimulator.load(model)
    res = evaluation.evaluate_prediction(sim, units=[0], episodes=2, progress=False)
    target = tmp_path / "precious.txt"
    target.write_text("keep me")
    writers = {"prediction.png": lambda f: evaluation.plot_predictions(res, sim.env_id, f),
               "factors.png": lambda f: evaluation.plot_agent_factors(sim, f),
               "report.md": lambda f: write_text_atomic(f, "# report\n"),
               "results.json": lambda f: write_json_atomic(f, {"a": 1})}
    for name, write in writers.items():
        (tmp_path / name).symlink_to(target)
        write(tmp_path / name)
        assert not (tmp_path / name).is_symlink() and (tmp_path / name).stat().st_size > 0, name
    assert target.read_text() == "keep me"


def test_ctrl_c_or_sigterm_at_any_moment_is_one_line_and_exit_130(tmp_path):
    """While the libraries load, while a build collects, while it writes: never a traceback (and
    SIGTERM while the libraries load was once a silent exit 143)."""
    launch = "import sys; from persim_cli import main; sys.exit(main())"  # the console script's call
    args = ["data", "build", "--env", "HeteroCartPole-v0", "--policy", "random", "--agents", "4000",
            "--dataset", "rel/sigint-v0", "--force"]
    outcomes = []
    moments = [(signal.SIGINT, d) for d in (0.3, 0.35, 0.45, 0.55, 0.8, 1.5, 2.5, 4.0, 6.0)]
    for sig, delay in moments + [(signal.SIGTERM, d) for d in (0.2, 0.6, 1.5)]:
        p = subprocess.Popen([sys.executable, "-c", launch, *args], env=_env(tmp_path / "m"),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             # as from a terminal: a background job's shell would have it ignored
                             preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        time.sleep(delay)
        if p.poll() is None:
            p.send_signal(sig)
        _, err = p.communicate(timeout=120)
        said = [x for x in err.replace("\r", "\n").splitlines() if "persim" in x or "Trace" in x]
        outcomes.append((sig, delay, p.returncode, said))   # (the progress bar's redraws aside)
        assert p.returncode == 130 and said == ["persim: interrupted"], outcomes
    assert not list((tmp_path / "m").glob(".persim-build-*"))


def test_an_interrupt_python_would_drop_in_a_finaliser_still_ends_the_command(monkeypatch, capsys):
    """The fourteenth hostile run: a SIGTERM that landed in a weakref callback printed "Exception
    ignored ... KeyboardInterrupt" and was lost (the command went on)."""
    from persim_agent import cli

    class Finalised:
        def __del__(self):
            raise KeyboardInterrupt   # as the SIGTERM handler raises, inside a finaliser

    def command(args):
        Finalised()                   # dropped at once: Python reports the exception and goes on
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:   # where the command runs, the interrupt arrives again
            pass
        return 0

    monkeypatch.setattr(cli, "_cmd_envs", command)
    assert cli.main(["envs"]) == 130
    assert capsys.readouterr().err == "persim: interrupted\n"


def test_a_deleted_current_directory_is_one_line_not_a_library_that_failed_to_load(tmp_path):
    """The sixteenth hostile run: every command said "Intel oneMKL FATAL ERROR: Cannot load
    libtorch_cpu.so" from a deleted working directory."""
    gone = tmp_path / "gone"
    gone.mkdir()
    launch = (f"import os, sys; os.chdir({str(gone)!r}); os.rmdir({str(gone)!r}); "
              "from persim_cli import main; sys.exit(main())")
    run = subprocess.run([sys.executable, "-c", launch, "envs"], capture_output=True, text=True,
                         timeout=120, env=_env(tmp_path / "m"))
    assert run.returncode == 2, run.stderr
    assert run.stderr == "persim: error: the current directory no longer exists; cd to one that does\n"


_FULL_DISK = r"""
import json, os, subprocess, sys, time
from pathlib import Path
disk = Path(sys.argv[1])
os.environ["MINARI_DATASETS_PATH"] = str(disk / "minari")
env = dict(os.environ)
def persim(*args, fill=None):
    p = subprocess.Popen([sys.executable, "-m", "persim_agent", "--threads", "1", *args], env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    if fill:  # fill the device once the command has started writing where `fill` looks
        while p.poll() is None and not list((disk / "minari").glob(fill)):
            time.sleep(0.01)
        with open(disk / "filler", "wb") as f:
            try:
                while True:
                    f.write(b"x" * 65536); f.flush()
            except OSError:
                pass
    out, err = p.communicate(timeout=600)
    (disk / "filler").unlink(missing_ok=True)
    return {"rc": p.returncode, "err": [x for x in err.replace("\r", "\n").splitlines()
                                        if x.startswith("persim") or "Trace" in x or "Error" in x]}
build = ["data", "build", "--env", "HeteroCartPole-v0", "--policy", "random", "--dataset"]
r = {"small": persim(*build, "full/small-v0", "--agents", "5"),
     "too_big": persim(*build, "full/big-v0", "--agents", "3000"),
     "mid_write": persim(*build, "full/small-v0", "--agents", "12", "--force", fill=".persim-build-*"),
     "train": persim("train", "--dataset", "full/small-v0", "--out", str(disk / "m"), "--epochs", "2",
                     fill="../m/.persim-train.lock")}
model, reports = disk.parent / "model", disk / "reports"
r["model"] = persim("train", "--dataset", "full/small-v0", "--out", str(model), "--epochs", "1")
reports.mkdir()
(reports / "p.json").write_text("old")
with open(disk / "filler", "wb", buffering=0) as f:  # room for the JSON, not for the picture
    try:
        while True:
            f.write(b"x" * 4096)
    except OSError:
        pass
    f.truncate(max(0, f.tell() - 24 * 1024))
p = subprocess.run([sys.executable, "-m", "persim_agent", "--threads", "1", "eval", "predict", "--model",
                    str(model), "--units", "0,1", "--episodes", "1", "--json", str(reports / "p.json"),
                    "--plot", str(reports / "p.png")], env=env, capture_output=True, text=True)
(disk / "filler").unlink()
r["pair"] = {"rc": p.returncode, "err": [x for x in p.stderr.splitlines() if x.startswith("persim:")],
             "left": {f.name: f.read_text() if f.suffix == ".json" else "" for f in reports.iterdir()}}
with open(disk / "stuffing", "wb", buffering=0) as f:  # the device full: an empty file still fits
    try:
        while True:
            f.write(b"x" * 4096)
    except OSError:
        pass
r["full_out"] = persim("train", "--dataset", "full/small-v0", "--out", str(disk / "m2"), "--epochs", "1")
r["full_tb"] = persim("train", "--dataset", "full/small-v0", "--out", str(disk.parent / "m3"),
                      "--epochs", "1", "--tensorboard", str(disk / "tb"))
(disk / "stuffing").unlink()
r["tb_mid"] = persim("train", "--dataset", "full/small-v0", "--out", str(disk.parent / "m4"), "--epochs",
                     "300", "--tensorboard", str(disk / "tb2"), fill="../tb2/events.out.tfevents.*")
import minari
r["kept_episodes"] = minari.load_dataset("full/small-v0").total_episodes
r["left"] = sorted(p.name for p in (disk / "minari").iterdir()) + (
    sorted(p.name for p in (disk / "m").iterdir()) if (disk / "m").exists() else [])
r["out_kept"] = (disk / "m").exists()
print(json.dumps(r))
"""


def test_a_full_disk_is_one_line_and_keeps_what_was_there(tmp_path):
    """On a real 3 MiB tmpfs (a private mount namespace): a build that cannot fit is refused before
    the work; a build or a training that fills the device says so in one line, leaves no partial
    file, and the old dataset stays; a report whose picture does not fit keeps the old report."""
    import shutil
    if shutil.which("unshare") is None:
        pytest.skip("no unshare(1) to mount a private tmpfs")
    disk = tmp_path / "disk"
    disk.mkdir()
    script = tmp_path / "full.py"
    script.write_text(_FULL_DISK)
    cmd = f"mount -t tmpfs -o size=3m tmpfs {disk} && exec {sys.executable} {script} {disk}"
    p = subprocess.run(["unshare", "--user", "--map-root-user", "--mount", "sh", "-c", cmd],
                       capture_output=True, text=True, timeout=900)
    if "mount" in p.stderr and not p.stdout:
        pytest.skip(f"cannot mount a tmpfs here: {p.stderr.strip()}")
    r = json.loads(p.stdout.splitlines()[-1])
    assert r["small"]["rc"] == 0
    assert r["too_big"]["rc"] == 2 and len(r["too_big"]["err"]) == 1
    assert "agents=3000 needs about" in r["too_big"]["err"][0] and "MiB free" in r["too_big"]["err"][0]
    assert r["mid_write"] == {"rc": 1, "err": [
        "persim: error: No space left on device writing dataset 'full/small-v0' under "
        f"{disk}/minari; nothing was written, the old dataset is kept"]}
    assert r["kept_episodes"] == 5
    assert r["train"]["rc"] == 1 and len(r["train"]["err"]) == 1
    assert r["train"]["err"][0].startswith("persim: error: No space left on device writing ")
    assert r["left"] == ["full"]                      # no build directory, lock, or partial file
    assert not r["out_kept"]                          # nor the --out the refused training made
    # a report and its picture are renamed together: no room for the PNG keeps the old JSON
    assert r["model"]["rc"] == 0
    assert r["pair"]["rc"] == 1 and len(r["pair"]["err"]) == 1, r["pair"]
    assert r["pair"]["err"][0].startswith(
        f"persim: error: No space left on device writing {disk}/reports/p.png")
    assert r["pair"]["left"] == {"p.json": "old"}
    # a full device where an empty file still fits: refused before the work, naming the flag
    # (the lock's pid was the first byte written); a TensorBoard log that fills it is one line
    for case, flag in (("full_out", "--out"), ("full_tb", "--tensorboard")):
        assert r[case]["rc"] == 2 and len(r[case]["err"]) == 1, r[case]
        said = r[case]["err"][0]
        assert said.startswith(f"persim: error: {flag} ") and "No space left" in said
    assert r["tb_mid"] == {"rc": 1, "err": [
        f"persim: error: could not write the TensorBoard log in {disk}/tb2 (No space left on device)"]}


def test_a_build_killed_midway_leaves_no_dataset_and_its_directory_is_cleaned(root):
    path, _ = root
    p = _persim(["data", "build", "--env", "HeteroCartPole-v0", "--policy", "random", "--agents",
                 "3000", "--dataset", "rel/killed-v0"], path)
    _wait_for(lambda: list(path.glob(".persim-build-rel~killed-v0.*")))
    p.send_signal(signal.SIGKILL)
    p.wait(timeout=60)
    assert not (path / "rel" / "killed-v0").exists()
    # a live build's directory is left alone; the dead one's is removed
    live = path / ".persim-build-rel~live-v0.abc"
    live.mkdir()
    with exclusive_lock(datasets._lock_path("rel/live-v0"), "live"):
        datasets.recover_interrupted_builds()
        assert live.exists()
    assert not list(path.glob(".persim-build-rel~killed-v0.*"))
    datasets.recover_interrupted_builds()
    assert not live.exists()


def test_a_force_rebuild_killed_between_its_renames_gives_the_old_dataset_back(root):
    path, _ = root
    datasets.build("HeteroCartPole-v0", "random", 6, seed=0, dataset_id="rel/force-v0", progress=False)
    before = datasets.statistics("rel/force-v0")["sha256"]
    script = (
        "import os\n"
        "from persim_gym import datasets\n"
        "real = os.replace\n"
        "def replace(src, dst):\n"
        "    real(src, dst)\n"
        "    if str(dst).endswith('replaced'):\n"
        "        os._exit(9)  # killed with the old dataset moved aside, the new one not in place\n"
        "datasets.os.replace = replace\n"
        "datasets.build('HeteroCartPole-v0', 'random', 6, seed=1, dataset_id='rel/force-v0', "
        "force=True, progress=False)\n")
    p = subprocess.run([sys.executable, "-c", script], env=_env(path), capture_output=True, timeout=300)
    assert p.returncode == 9
    assert not (path / "rel" / "force-v0").exists()
    with pytest.warns(UserWarning, match="restored dataset 'rel/force-v0'"):
        assert datasets.statistics("rel/force-v0")["sha256"] == before
    assert not list(path.glob(".persim-build-*"))


def test_weights_and_summary_that_disagree_are_refused_and_kept_until_repaired(root, tmp_path):
    _, model = root
    a, b = tmp_path / "a", tmp_path / "b"
    shutil.copytree(model, a)
    other = api.fit(datasets.load_transitions(DS), seed=1, progress=False, epochs=1, ensemble=2)
    other.save(b)
    shutil.copy(b / "simulator.pt", a / "simulator.pt")  # what a kill between the two writes leaves
    before = (a / "simulator.json").read_bytes()
    with pytest.raises(CheckpointError, match=r"simulator.json disagree \(weights_sha256.*--repair"):
        PersonalizedSimulator.load(a)
    assert (a / "simulator.json").read_bytes() == before  # the evidence is not rewritten
    p = subprocess.run([sys.executable, "-m", "persim_agent", "check", "--model", str(a), "--repair"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0 and "simulator.json written from simulator.pt, the old one kept as" in p.stdout
    summary = json.loads((a / "simulator.json").read_text())
    assert summary["weights_sha256"] == hashlib.sha256((b / "simulator.pt").read_bytes()).hexdigest()
    kept = list(a.glob("simulator.json.replaced-*"))
    assert len(kept) == 1 and kept[0].read_bytes() == before
    PersonalizedSimulator.load(a)


def test_one_flipped_byte_in_the_weights_is_refused(root, tmp_path):
    _, model = root
    shutil.copytree(model, tmp_path / "m")
    file = tmp_path / "m" / "simulator.pt"
    data = bytearray(file.read_bytes())
    payload = torch.load(io.BytesIO(bytes(data)), weights_only=True)
    weight = next(v for v in payload["state_dict"].values() if v.numel() > 16)
    at = bytes(data).find(weight.numpy().tobytes()[:16])  # a byte inside the tensor data
    assert at > 0
    data[at + 3] ^= 0x01
    file.write_bytes(bytes(data))
    PersonalizedSimulator.from_bytes(bytes(data))  # it still loads as a checkpoint ...
    with pytest.raises(CheckpointError, match="weights_sha256"):  # ... but not as this model's
        PersonalizedSimulator.load(tmp_path / "m")
    p = subprocess.run([sys.executable, "-m", "persim_agent", "check", "--model", str(tmp_path / "m")],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "--repair" in p.stderr


def test_an_edited_summary_whose_hash_still_matches_is_refused_field_by_field(root, tmp_path):
    _, model = root
    shutil.copytree(model, tmp_path / "m")
    summary = json.loads((tmp_path / "m" / "simulator.json").read_text())
    summary["preset"]["rank"] += 2
    summary["units"][0]["force"] = 3.25
    (tmp_path / "m" / "simulator.json").write_text(json.dumps(summary))
    with pytest.raises(CheckpointError, match=r"preset.rank: recorded \d+, weights say \d+"):
        PersonalizedSimulator.load(tmp_path / "m")
    summary["preset"]["rank"] -= 2
    (tmp_path / "m" / "simulator.json").write_text(json.dumps({**summary, "package_version": "9.9.9"}))
    with pytest.raises(CheckpointError, match="package_version: recorded"):   # who wrote it, too
        PersonalizedSimulator.load(tmp_path / "m")
    intact = json.loads((model / "simulator.json").read_text())
    text = json.dumps(intact)     # a key twice: which one a reader keeps differs between readers
    (tmp_path / "m" / "simulator.json").write_text(text.replace('"kind": "persim"',
                                                                '"kind": "pooled", "kind": "persim"', 1))
    with pytest.raises(CheckpointError, match="the key 'kind' appears twice in one object"):
        PersonalizedSimulator.load(tmp_path / "m")
    for field, value in (("format_version", True), ("state_dim", 4.0)):   # == in Python, not in JSON
        assert intact[field] == value and type(intact[field]) is not type(value)
        (tmp_path / "m" / "simulator.json").write_text(json.dumps({**intact, field: value}))
        with pytest.raises(CheckpointError, match=rf"{field}: recorded {json.dumps(value)}, weights say"):
            PersonalizedSimulator.load(tmp_path / "m")
    summary["preset"]["rank"] += 2
    lost = {k: v for k, v in intact.items() if k not in ("training", "losses", "dataset_id")}
    lost["preset"] = {k: v for k, v in intact["preset"].items() if k != "lr"}
    (tmp_path / "m" / "simulator.json").write_text(json.dumps(lost))
    with pytest.raises(CheckpointError, match="dataset_id: missing; preset.lr: missing; training: missing"):
        PersonalizedSimulator.load(tmp_path / "m")          # fields deleted are damage too
    for damage in ({}, {k: v for k, v in summary.items() if k != "weights_sha256"}, None):
        if damage is None:
            (tmp_path / "m" / "simulator.json").unlink()   # no summary: nothing to check against
        else:
            (tmp_path / "m" / "simulator.json").write_text(json.dumps(damage))
        with pytest.raises(CheckpointError, match="missing|no simulator.json"):
            PersonalizedSimulator.load(tmp_path / "m")
    for _ in range(2):    # two repairs within a second keep both old summaries
        (tmp_path / "m" / "simulator.json").write_text("{}")
        PersonalizedSimulator.load(tmp_path / "m", repair=True)
    assert len(list((tmp_path / "m").glob("simulator.json.replaced-*"))) == 2
    written = json.loads((tmp_path / "m" / "simulator.json").read_text())
    assert written["preset"]["rank"] == summary["preset"]["rank"] - 2


def test_sigterm_during_training_saves_a_checkpoint_and_resume_gives_the_same_weights(root, tmp_path):
    path, _ = root
    args = ["--threads", "1", "train", "--dataset", DS, "--epochs", "400", "--ensemble", "2"]
    whole = _persim([*args, "--out", str(tmp_path / "whole")], path)
    cut = _persim([*args, "--out", str(tmp_path / "cut")], path)
    _wait_for(lambda: (tmp_path / "cut" / "training-checkpoint.pt").exists())
    time.sleep(0.5)
    cut.send_signal(signal.SIGTERM)
    _, err = cut.communicate(timeout=120)
    assert cut.returncode == 130 and "run the same command with --resume" in err
    assert not (tmp_path / "cut" / "simulator.pt").exists()
    again = _persim([*args, "--out", str(tmp_path / "cut")], path)
    assert again.wait(timeout=120) == 2 and "pass --resume to continue it" in again.stderr.read()
    resumed = _persim([*args, "--out", str(tmp_path / "cut"), "--resume"], path)
    # communicate, not wait: a 400-epoch progress bar can fill an unread stderr pipe and stall
    for p in (resumed, whole):
        p.communicate(timeout=900)
    assert resumed.returncode == 0 and whole.returncode == 0
    assert not (tmp_path / "cut" / "training-checkpoint.pt").exists()
    w1 = torch.load(tmp_path / "whole" / "simulator.pt", weights_only=True)["state_dict"]
    w2 = torch.load(tmp_path / "cut" / "simulator.pt", weights_only=True)["state_dict"]
    assert all(torch.equal(w1[k], w2[k]) for k in w1)
    wrong = _persim([*args[:-1], "3", "--out", str(tmp_path / "cut2"), "--resume"], path)
    assert wrong.wait(timeout=120) == 2 and "no training checkpoint" in wrong.stderr.read()


def test_an_interrupted_select_rank_names_the_command_that_resumes_it(root, tmp_path):
    """The twenty-fifth hostile run: after Ctrl-C in --select-rank's final fit the advice was the
    same command with --resume, which that command refuses."""
    path, _ = root
    args = ["--threads", "1", "train", "--dataset", DS, "--epochs", "400", "--ensemble", "1",
            "--out", str(tmp_path / "m")]
    cut = _persim([*args, "--select-rank"], path)
    _wait_for(lambda: (tmp_path / "m" / "training-checkpoint.pt").exists(), timeout=600)
    cut.send_signal(signal.SIGINT)
    out, err = cut.communicate(timeout=120)
    rank = re.search(r"-> rank (\d+)", out)[1]
    assert cut.returncode == 130 and err.strip().splitlines()[-1].endswith(
        f"run the same command with --rank {rank} --resume in place of --select-rank"), err
    resumed = _persim([*args, "--rank", rank, "--resume"], path)
    resumed.communicate(timeout=900)
    assert resumed.returncode == 0 and (tmp_path / "m" / "simulator.pt").exists()


# --------------------------------------------------------------------------- one-line refusals
def _damaged(root_path, tmp, what):
    """A damaged copy of the dataset or model, named for the case; returns the CLI arguments."""
    src_ds, model = root_path
    if what.startswith("dataset"):
        ds = src_ds / "rel" / f"{what}-v0"
        shutil.copytree(src_ds / "persim" / "cartpole" / "random-v0", ds)
        meta = ds / "data" / "metadata.json"
        meta.write_text(meta.read_text().replace(DS, f"rel/{what}-v0"))
        data = ds / "data" / "main_data.hdf5"
        if what == "dataset-truncated":
            data.write_bytes(data.read_bytes()[:3000])
        elif what == "dataset-empty":
            data.write_bytes(b"")
        elif what == "dataset-metadata":
            meta.write_text("{not json")
        return ["data", "info", "--dataset", f"rel/{what}-v0"]
    m = tmp / what
    shutil.copytree(model, m)
    payload = torch.load(m / "simulator.pt", weights_only=True)
    if what == "ckpt-missing-keys":
        del payload["normaliser"], payload["units"]
    elif what == "ckpt-unknown-env":
        payload["env_id"] = "Pong-v9"
    elif what == "ckpt-nan-weights":
        key = next(iter(payload["state_dict"]))
        payload["state_dict"][key] = payload["state_dict"][key] * float("nan")
    elif what == "ckpt-zero-normaliser":
        payload["normaliser"]["delta_std"] = [0.0] * payload["state_dim"]
    elif what == "latent-damaged":
        (m / "latent.pt").write_bytes(b"\x80garbage")
    elif what == "latent-foreign":   # a sound covariate map, of another simulator
        cmap = latent.CovariateMap.load(m / "latent.pt")
        cmap.env_id = "HeteroMountainCar-v0"
        cmap.save(m / "latent.pt")
    if what.startswith("ckpt"):
        torch.save(payload, m / "simulator.pt")
    if what.startswith("latent"):
        return ["eval", "predict", "--model", str(m), "--params", "force=5", "--episodes", "1"]
    return ["eval", "predict", "--model", str(m), "--episodes", "1"]


DAMAGED = [
    ("dataset-truncated", "is truncated or corrupt"),
    ("dataset-empty", "is truncated or corrupt"),
    ("dataset-metadata", "metadata.json is missing or malformed"),
    ("ckpt-missing-keys", "lacks units, normaliser"),
    ("ckpt-unknown-env", "env id 'Pong-v9' is not a persim environment; one of HeteroMountainCar-v0"),
    ("ckpt-nan-weights", "holds non-finite values (NaN or inf)"),
    ("ckpt-zero-normaliser", "normaliser delta_std must be 4 finite values > 0"),
    ("latent-damaged", "is damaged or not a persim covariate map"),
    ("latent-foreign", "was fitted for another simulator (HeteroMountainCar-v0"),
]


@pytest.mark.parametrize("what, message", DAMAGED, ids=[w for w, _ in DAMAGED])
def test_damaged_files_are_one_line_errors(root, tmp_path, capsys, what, message):
    argv = _damaged(root, tmp_path, what)
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1 and err.startswith("persim: error:")


RUNTIME = [
    (["data", "build", "--env", "HeteroCartPole-v0", "--policy", "random", "--agents-file", "{tmp}"],
     "is not a regular file (a directory); give a JSON file"),
    (["data", "build", "--env", "HeteroCartPole-v0", "--policy", "random", "--dataset", "persim/x"],
     "dataset_id must look like [namespace/]name-vN"),
    (["data", "build", "--env", "HeteroCartPole-v0", "--policy", "random", "--dataset", ""],
     "dataset_id must look like [namespace/]name-vN"),
    # the twenty-second hostile run: built, then refused by `data card`, which is named by it
    (["data", "build", "--env", "HeteroCartPole-v0", "--policy", "random", "--dataset", "persim/x/\u00e4-v0"],
     "dataset_id 'persim/x/\u00e4-v0': each part must be ASCII letters, digits"),
    (["data", "build", "--env", "HeteroCartPole-v0", "--policy", "random", "--agents", "3",
      "--agents-file", "{tmp}/a.json"], "give --agents (a number of sampled units) or --agents-file"),
    (["data", "build", "--env", "HeteroCartPole-v0", "--policy", "random", "--agents", "1000000000"],
     "agents=1000000000 would need about"),
    (["train", "--dataset", DS, "--out", "{tmp}/m", "--rank", "1000000"],
     "rank=1000000 (5 members, 40 units) would need"),
    (["train", "--dataset", DS, "--out", "{tmp}/m", "--kind", "cadm-pets", "--ensemble", "100000"],
     "ensemble=100000 (CaDM members) would need about"),
    (["train", "--dataset", DS, "--out", "/proc/persim-model"],
     "--out /proc/persim-model: cannot write under /proc"),
    (["eval", "predict", "--model", "{model}", "--json", "/proc/x/p.json"],
     "--json /proc/x/p.json: cannot write"),
    (["eval", "reward", "--model", "{model}", "--iterations", "2"],
     "iterations: not a setting of random-shooting (its settings: candidates, horizon)"),
    (["policy", "train", "--model", "{model}", "--units", "0", "--algo", "ppo", "--steps", "8",
      "--out", "/proc/persim-policy"],
     "--out /proc/persim-policy: cannot write under /proc"),
    (["behaviour", "train", "--env", "HeteroCartPole-v0", "--which", "0", "--init", "missing.zip",
      "--out", "{tmp}"], "--init missing.zip: no such policy file"),
]


@pytest.mark.parametrize("argv, message", RUNTIME, ids=[" ".join(a[:2]) + " " + a[-2] for a, _ in RUNTIME])
def test_bad_runs_get_one_line_before_any_work(root, tmp_path, capsys, argv, message):
    _, model = root
    argv = [a.format(tmp=tmp_path, model=model) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1, err


def test_sizes_are_checked_before_allocating():
    with pytest.raises(ValueError, match=r"network=\(rank 1000000, state_hidden \[256, 256, 256, 256\], "
                                         r"action_hidden \[256, 256\], 5 members, 500 units\) would "
                                         r"need about"):
        TensorDynamicsModel(num_units=500, state_dim=18, rank=1_000_000, state_hidden=(256,) * 4,
                            action_dim=6, action_hidden=(256, 256))
    with pytest.raises(ValueError, match="agents=1000000000 would need about"):
        datasets.build("HeteroHalfCheetah-v0", "random", 1_000_000_000, progress=False)


# --------------------------------------------------------------------------- poisoned values
@pytest.mark.parametrize("env_id, state, message", [
    ("HeteroCartPole-v0", [0.0, np.nan, 0.0, 0.0], r"state\[1\] \(cart velocity\) = nan is impossible"),
    ("HeteroCartPole-v0", [9.0, 0.0, 0.0, 0.0], r"state\[0\] \(cart position\) = 9.0 is impossible"),
    ("HeteroMountainCar-v0", [-0.5, 0.5], r"state\[1\] \(velocity\) = 0.5 is impossible"),
    ("HeteroMountainCar-v0", [np.inf, 0.0], r"state\[0\] \(position\) = inf is impossible"),
    ("HeteroPendulum-v0", [0.5, 0.5, 0.0], r"state\[0:2\] \(cos angle, sin angle\) = \(0.5, 0.5\) is "
     r"impossible: cos\^2 \+ sin\^2 must be 1"),
])
def test_set_state_refuses_impossible_states(env_id, state, message):
    env = gym.make(env_id).unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        env.set_state(state)
    vec = gym.make_vec(env_id, num_envs=3)
    vec.reset(seed=0)
    batch = np.tile(vec.unwrapped.get_state()[0], (3, 1))
    batch[2] = state
    with pytest.raises(ValueError, match=message.replace(r"state\[", r"state\[2, ")):
        vec.unwrapped.set_state(batch)


def test_half_cheetah_set_state_refuses_non_finite_states():
    env = gym.make("HeteroHalfCheetah-v0").unwrapped
    env.reset(seed=0)
    s = env.get_state()
    s[3] = np.nan
    with pytest.raises(ValueError, match=r"state\[3\] = nan is impossible"):
        env.set_state(s)


@pytest.mark.parametrize("env_id, corners", [
    ("HeteroCartPole-v0", {"force": (0, 1000), "length": (1e-3, 100), "masspole": (1e-3, 100),
                           "masscart": (1e-3, 100)}),
    ("HeteroHalfCheetah-v0", {"mass_scale": (1e-3, 10), "damping_scale": (0, 10)})])
def test_every_corner_of_the_valid_range_keeps_the_state_finite(env_id, corners):
    """A dataset built anywhere in the valid range holds finite observations (training refuses
    others as damage); below the range, the env refuses the parameter by name."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")       # outside the training range, said once per make
        for values in itertools.product(*corners.values()):
            env = gym.make(env_id, **dict(zip(corners, values)))
            obs, _ = env.reset(seed=0)
            push = np.ones_like(env.action_space.sample())
            for t in range(100):
                obs, reward, term, trunc, _ = env.step(env.action_space.sample() if t % 2 else push)
                assert np.isfinite(obs).all() and np.isfinite(reward), (values, t)
                if term or trunc:
                    break
    name = next(iter(k for k, (low, _) in corners.items() if low > 0 and k != "force"))
    with pytest.raises(ValueError, match=rf"'{name}' of {env_id} must .* \[0.001, "):
        gym.make(env_id, **{name: 1e-300})


@pytest.mark.parametrize("option, value, message", [
    ("uncertainty_penalty", float("inf"), r"uncertainty_penalty must be a number in \[0, 1e\+06\]"),
    ("uncertainty_penalty", 1e300, r"uncertainty_penalty must be a number in \[0, 1e\+06\]"),
    ("max_disagreement", float("inf"), "max_disagreement must be a finite number > 0"),
    ("threads", 0, r"threads must be an integer in 1\.\.\d+ or None"),
    ("render_mode", "ansi", "render_mode must be None or 'rgb_array'"),
])
def test_personalized_sim_refuses_poisoning_options(root, option, value, message):
    _, model = root
    with pytest.raises(ValueError, match=message):
        gym.make("PersonalizedSim-v0", model=str(model), unit=0, **{option: value})


# --------------------------------------------------------------------------- PersonalizedSim-v0
def test_personalized_sim_is_a_gymnasium_citizen(root, tmp_path):
    _, model = root
    env = gym.make("PersonalizedSim-v0", model=str(model), unit=3)
    assert env.spec.max_episode_steps == 200  # the real env's limit, visible in the spec
    obs, _ = TimeAwareObservation(env).reset(seed=0)
    assert obs.shape == (5,)
    short = gym.make("PersonalizedSim-v0", model=str(model), unit=3, max_episode_steps=3)
    assert short.spec.max_episode_steps == 3
    short.reset(seed=0)
    for t in range(1, 10):
        _, _, term, trunc, _ = short.step(t % 2)
        if term or trunc:
            break
    assert t <= 3 and (term or t == 3)  # cut at 3 steps by gym.make's TimeLimit unless it fell first
    env.reset(seed=0)
    assert env.step(1.0)[0].shape == (4,)  # an integral float is an action, as for the real env
    with pytest.raises(ValueError, match=r"action must be an integer in \{0, ..., 1\}"):
        env.step(0.5)
    threads = torch.get_num_threads()
    env.step(0)
    assert torch.get_num_threads() == threads  # one thread while stepping, the caller's after


def test_reset_params_switches_the_agent_or_is_refused(root, tmp_path):
    _, model = root
    env = gym.make("PersonalizedSim-v0", model=str(model), unit=3)
    env.reset(seed=0, options={"params": {"force": 5.0, "length": 0.3}})
    assert env.unwrapped.params["force"] == 5.0 and env.unwrapped.params["length"] == 0.3
    assert env.unwrapped.core.unit == 40  # a new unit after the 40 of the data
    with pytest.raises(ValueError, match="reset options may hold 'params' only"):
        env.reset(options={"gravity": 1})
    bare = tmp_path / "bare"
    bare.mkdir()
    for name in ("simulator.pt", "simulator.json"):
        shutil.copy(model / name, bare / name)
    with pytest.raises(FileNotFoundError, match="no covariate map"):
        gym.make("PersonalizedSim-v0", model=str(bare), unit=3).reset(options={"params": {"force": 5.0}})


def test_render_draws_the_prediction_and_record_video_films_it(root, tmp_path):
    _, model = root
    env = gym.make("PersonalizedSim-v0", model=str(model), unit=3, render_mode="rgb_array")
    env.reset(seed=0)
    obs = env.step(1)[0]
    frame = env.render()
    real = gym.make("HeteroCartPole-v0", render_mode="rgb_array", **env.unwrapped.params)
    real.reset(seed=0)
    real.unwrapped.set_state(obs)
    assert frame.shape == (400, 600, 3) and np.array_equal(frame, real.render())
    video = RecordVideo(gym.make("PersonalizedSim-v0", model=str(model), unit=3, render_mode="rgb_array"),
                        str(tmp_path / "video"), disable_logger=True)
    video.reset(seed=0)
    for _ in range(10):
        if any(video.step(1)[2:4]):
            break
    video.close()
    assert [f.stat().st_size > 0 for f in (tmp_path / "video").glob("*.mp4")] == [True]
    vec = gym.make_vec("PersonalizedSim-v0", num_envs=3, model=str(model), unit=3, render_mode="rgb_array")
    vec.reset(seed=0)
    frames = vec.render()
    assert len(frames) == 3 and frames[0].shape == (400, 600, 3)


def _one_epoch_simulator(env_id, tmp_path, monkeypatch):
    """A one-member, one-epoch simulator of a 6-agent random dataset of ``env_id``."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    ds = datasets.build(env_id, "random", 6, seed=0, progress=False).spec.dataset_id
    return api.fit(datasets.load_transitions(ds), progress=False, epochs=1, ensemble=1, dataset_id=ds)


def test_box_actions_are_clipped_for_the_dynamics_and_charged_as_given(tmp_path, monkeypatch):
    sim = _one_epoch_simulator("HeteroHalfCheetah-v0", tmp_path, monkeypatch)
    env = gym.make("PersonalizedSim-v0", model=sim, unit=4)
    obs, _ = env.reset(seed=0)
    inside, r_in = env.step(np.ones(6))[:2]
    env.reset(seed=0)
    outside, r_out = env.step(np.full(6, 3.0))[:2]
    assert np.array_equal(inside, outside)  # the dynamics saw the clipped action
    assert r_in - r_out == pytest.approx(0.1 * 6 * (9 - 1))  # the control cost the given one
    with pytest.raises(ValueError, match="action must be a finite array of shape"):
        env.step(np.full(6, np.nan))
    # an action whose control cost overflows float64: refused by the learned env as by the real one,
    # before either moves, instead of a reward of -inf
    real = gym.make("HeteroHalfCheetah-v0", **env.unwrapped.params).unwrapped
    real.reset(seed=0)
    for e in (env.unwrapped, real):
        before = e._obs.copy() if e is env.unwrapped else real.get_state()
        with pytest.raises(ValueError, match=r"is too large: .* overflows float64"):
            e.step(np.full(6, 1e200))
        assert np.array_equal(before, e._obs if e is env.unwrapped else real.get_state())
        for bad in (np.inf, np.nan):
            with pytest.raises(ValueError, match="action must be a finite array of shape"):
                e.step(np.full(6, bad))
        assert np.isfinite(e.step(np.full(6, 1e100))[1])   # large but finite cost: charged as given


@pytest.mark.parametrize("num_envs", [0, -3, 2.5, True, "4"])
def test_the_learned_vector_env_refuses_a_number_of_envs_that_is_not_a_positive_integer(root, num_envs):
    _, model = root
    with pytest.raises(ValueError, match=rf"^num_envs must be a positive integer \(sub-envs stepped as one "
                                         rf"batch\), got {re.escape(repr(num_envs))}$"):
        gym.make_vec("PersonalizedSim-v0", num_envs=num_envs, model=str(model), unit=0)


def test_a_learned_pendulum_clips_a_huge_torque_as_the_real_pendulum_does(tmp_path, monkeypatch):
    sim = _one_epoch_simulator("HeteroPendulum-v0", tmp_path, monkeypatch)
    env = gym.make("PersonalizedSim-v0", model=sim, unit=1)
    real = gym.make("HeteroPendulum-v0", **env.unwrapped.params)
    for e in (env, real):
        e.reset(seed=0)
        huge = e.step(np.array([1e200]))
        e.reset(seed=0)
        limit = e.step(np.array([2.0]))
        assert np.isfinite(huge[1]) and huge[1] == limit[1] and np.array_equal(huge[0], limit[0])


# --------------------------------------------------------------------------- Minari metadata
def test_datasets_carry_an_eval_env_reference_scores_and_a_permalink(root):
    path, _ = root
    ds = minari.load_dataset(DS)
    meta = ds.storage.metadata
    assert ds.recover_environment(eval_env=True).unwrapped.params == {
        "force": 10.0, "length": 0.5, "masspole": 0.1, "masscart": 1.0}  # default physics
    lo, hi = meta["ref_min_score"], meta["ref_max_score"]
    assert lo < hi and minari.get_normalized_score(ds, np.array([lo, hi])).tolist() == [0.0, 1.0]
    refs = meta["persim"]["reference_returns"]
    assert len(refs) == 5 and refs[1]["random"] == lo and refs[1]["test_policy"] == hi
    assert "persim_gym/datasets.py" in meta["code_permalink"] and meta["author"] == {"persim developers"}
    assert not meta["code_permalink"].startswith(("/", ".", "~", "file:"))  # no local path of ours


def test_combined_datasets_keep_their_units_apart(root):
    a = datasets.build("HeteroCartPole-v0", "random", 7, seed=1, dataset_id="rel/a-v0", progress=False)
    b = datasets.build("HeteroCartPole-v0", "random", 6, seed=2, dataset_id="rel/b-v0", progress=False)
    minari.combine_datasets([a, b], "rel/ab-v0")
    ab, ta, tb = (datasets.load_transitions(f"rel/{n}-v0") for n in ("ab", "a", "b"))
    assert len(ab.units) == 13 and sorted(set(ab.unit.tolist())) == list(range(13))
    assert ab.units[5] == ta.units[5] and ab.units[7 + 5] == tb.units[5] and ta.units[5] != tb.units[5]
    assert np.array_equal(ab.obs[ab.unit == 12], tb.obs[tb.unit == 5])


def test_reproduce_warns_about_a_dataset_that_is_not_the_protocol_one(root):
    meta = datasets.persim_metadata(datasets.load_dataset(DS))
    with pytest.warns(UserWarning, match="holds 40 units .* not the 500-agent protocol dataset"):
        assert not _check_protocol_dataset(DS, meta)


def test_cem_allows_zero_refinement_rounds_and_icem_needs_one():
    from persim_agent.planning import CEM, ICEM

    assert CEM(iterations=0).sequences_per_step == 200
    with pytest.raises(ValueError, match=r"ICEMSettings.iterations must be an integer >= 1, got 0"):
        ICEM(iterations=0)


def test_half_cheetah_pickles_and_copies_with_its_parameters():
    import copy
    import pickle

    env = gym.make("HeteroHalfCheetah-v0", mass_scale=1.4, damping_scale=0.5).unwrapped
    for clone in (pickle.loads(pickle.dumps(env)), copy.deepcopy(env)):
        assert clone.params == env.params
        assert np.array_equal(clone.model.body_mass, env.model.body_mass)


def test_half_cheetah_copies_carry_the_agent_switched_to_at_reset_and_the_state():
    import copy
    import pickle

    env = gym.make("HeteroHalfCheetah-v0", mass_scale=1.4).unwrapped
    env.reset(seed=0, options={"params": {"mass_scale": 0.5, "damping_scale": 0.3}})
    env.step(np.full(6, 0.5))
    for clone in (copy.deepcopy(env), pickle.loads(pickle.dumps(env))):
        assert clone.params == {"mass_scale": 0.5, "damping_scale": 0.3}
        assert np.array_equal(clone.model.body_mass, env.model.body_mass)
        assert np.array_equal(clone.model.dof_damping, env.model.dof_damping)
        assert np.array_equal(clone.get_state(), env.get_state())
        twin = copy.deepcopy(env)   # the clone and the original step and reset alike from here
        assert np.array_equal(clone.step(np.full(6, 0.3))[0], twin.step(np.full(6, 0.3))[0])
        assert np.array_equal(clone.reset()[0], twin.reset()[0])
        clone.reset(options={"params": {}})   # names left out: the made-with values
        assert clone.params == {"mass_scale": 1.4, "damping_scale": 1.0}


def test_a_training_holds_its_out_and_never_writes_into_the_datasets_root(tmp_path, monkeypatch, capsys):
    from persim_agent.cli import main

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    (tmp_path / "minari").mkdir()
    assert main(["train", "--dataset", "x/y-v0", "--out", str(tmp_path / "minari" / "model")]) == 2
    assert "is inside the Minari datasets root" in capsys.readouterr().err
    out = tmp_path / "run"
    with exclusive_lock(out / ".persim-train.lock", "held"):        # a training writing there
        assert main(["train", "--dataset", "x/y-v0", "--out", str(out)]) == 2
    assert "is in use by another process" in capsys.readouterr().err
    assert not (out / ".persim-train.lock").exists()


# --------------------------------------------------------------------------- a hostile run's cases
def test_a_damaged_training_state_is_refused_by_resume(root, tmp_path):
    from persim_agent.presets import preset
    from persim_agent.training import train_ensemble
    from persim_core.files import tensor_digest

    data = datasets.load_transitions(DS)
    p = preset("HeteroCartPole-v0", epochs=3, ensemble=2)
    ck = tmp_path / "state.pt"
    train_ensemble(data, p, checkpoint=ck, progress=False, num_actions=2)
    good = torch.load(ck, weights_only=True)

    def write(forged: bool, **changes):
        st = {k: v for k, v in good.items() if k != "digest"}
        st.update(changes)
        torch.save({**st, "digest": tensor_digest(st) if forged else good["digest"]}, ck)

    nan_model = {k: v * float("nan") if v.is_floating_point() else v for k, v in good["model"].items()}
    cases = [(dict(forged=False, epochs_done=2), "was changed after it was written"),
             (dict(forged=True, epochs_done=10**9), "impossible counters"),
             (dict(forged=True, epochs_done=-5), "impossible counters"),
             (dict(forged=True, history=[1, 2]), "no history"),
             (dict(forged=True, model=nan_model), "non-finite weights")]
    for changes, message in cases:
        write(**changes)
        with pytest.raises(ValueError, match=message):
            train_ensemble(data, p, checkpoint=ck, resume=True, progress=False, num_actions=2)


def test_latent_pt_damage_is_refused_and_its_bytes_are_reproducible(root, tmp_path):
    _, model = root
    cmap = latent.CovariateMap.load(model / "latent.pt")
    a, b = cmap.save(tmp_path / "a.pt"), cmap.save(tmp_path / "b.pt")
    assert a.read_bytes() == b.read_bytes()        # no temporary name inside the archive
    data = bytearray(a.read_bytes())
    weight = next(iter(cmap.net.state_dict().values())).numpy().tobytes()[:16]
    data[bytes(data).find(weight) + 2] ^= 0x01
    a.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="changed after it was written"):
        latent.CovariateMap.load(a)


def test_card_outputs_follow_no_planted_link_and_a_damaged_card_is_one_line(root, tmp_path, capsys):
    secret, elsewhere = tmp_path / "secret.txt", tmp_path / "elsewhere"
    secret.write_text("do not copy me")
    elsewhere.mkdir()
    for planted, message in (("cards", "cards is a symbolic link"),
                             ("README.md", "README.md is a symbolic link")):
        out = tmp_path / f"out-{planted}"
        out.mkdir()
        (out / planted).symlink_to(elsewhere if planted == "cards" else secret)
        assert main(["data", "card", "--dataset", DS, "--out", str(out)]) == 2
        assert message in capsys.readouterr().err
    assert not list(elsewhere.iterdir()) and secret.read_text() == "do not copy me"
    out = tmp_path / "out-bad"
    (out / "cards").mkdir(parents=True)
    (out / "cards" / "mountaincar-random.json").write_text("{}")
    assert main(["data", "card", "--dataset", DS, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "mountaincar-random.json is damaged (KeyError" in err   # the 27th run: its dataset may be absent
    assert "--force` where that dataset is built, or remove the card" in err
    assert err.count("\n") == 1


def test_a_directory_at_an_output_name_is_one_line_and_changes_nothing(root, tmp_path, capsys):
    _, model = root
    shutil.copytree(model, tmp_path / "m")
    before = (tmp_path / "m" / "simulator.pt").read_bytes()
    (tmp_path / "m" / "training.csv").unlink()
    (tmp_path / "m" / "training.csv").mkdir()
    assert main(["train", "--dataset", DS, "--out", str(tmp_path / "m"), "--epochs", "1",
                 "--ensemble", "1", "--force"]) == 2
    assert "training.csv is a directory" in capsys.readouterr().err
    assert (tmp_path / "m" / "simulator.pt").read_bytes() == before
    assert not (tmp_path / "m" / "training-checkpoint.pt").exists()    # refused before any epoch


def test_a_file_size_limit_is_one_line_and_leaves_nothing(root, tmp_path):
    path, _ = root
    script = ("import resource, sys; resource.setrlimit(resource.RLIMIT_FSIZE, (20000, 20000)); "
              "from persim_cli import main; sys.exit(main())")
    p = subprocess.run([sys.executable, "-c", script, "--threads", "1", "train", "--dataset", DS,
                        "--out", str(tmp_path / "m"), "--epochs", "1", "--ensemble", "2"],
                       env=_env(path), capture_output=True, text=True, timeout=300)
    said = [x for x in p.stderr.replace("\r", "\n").splitlines() if x.startswith("persim") or "Trace" in x]
    assert p.returncode == 1 and said and said[-1].startswith("persim: error: could not write "), said
    assert len(said) == 1 and not list((tmp_path / "m").glob("*.pt"))


def test_a_second_hostile_runs_cases_are_one_line(root, tmp_path, capsys):
    """Directories at a lock, a checkpoint and a README; a JSON file nested 100,000 deep; a
    file-size limit below a dataset's size (HDF5 would crash)."""
    path, model = root
    m = tmp_path / "m"
    shutil.copytree(model, m)
    (m / ".persim-train.lock").mkdir()
    assert main(["train", "--dataset", DS, "--out", str(m), "--epochs", "1", "--force"]) == 2
    assert ".persim-train.lock is a directory" in capsys.readouterr().err
    shutil.rmtree(m / "simulator.pt") if (m / "simulator.pt").is_dir() else (m / "simulator.pt").unlink()
    (m / "simulator.pt").mkdir()
    assert main(["check", "--model", str(m)]) == 2
    assert "simulator.pt is not a regular file" in capsys.readouterr().err
    (tmp_path / "cards-out" / "README.md").mkdir(parents=True)
    assert main(["data", "card", "--dataset", DS, "--out", str(tmp_path / "cards-out")]) == 2
    assert "README.md is a directory" in capsys.readouterr().err
    assert not (tmp_path / "cards-out" / "cards").exists()           # refused before any card
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    assert main(["data", "build", "--env", "HeteroCartPole-v0", "--policy", "random",
                 "--agents-file", str(deep), "--dataset", "rel/deep-v0"]) == 2
    err = capsys.readouterr().err   # the file named (the fourteenth run: "an input file")
    assert f"agents file {deep} is nested too deeply to read" in err and err.count("\n") == 1
    script = ("import resource, sys; resource.setrlimit(resource.RLIMIT_FSIZE, (100_000, 100_000)); "
              "from persim_cli import main; sys.exit(main())")
    p = subprocess.run([sys.executable, "-c", script, "data", "build", "--env", "HeteroCartPole-v0",
                        "--policy", "random", "--agents", "40", "--dataset", "rel/fsize-v0"],
                       env=_env(path), capture_output=True, text=True, timeout=300)
    assert p.returncode == 2 and "(ulimit -f)" in p.stderr and p.stderr.count("\n") == 1, p.stderr[-500:]
    assert not (path / "rel" / "fsize-v0").exists() and not list(path.glob(".persim-build-rel~fsize*"))


@pytest.mark.parametrize("env_id", ["HeteroCartPole-v0", "HeteroPendulum-v0", "HeteroMountainCar-v0"])
def test_the_disk_estimate_bounds_the_file_and_a_size_limit_past_it_is_one_line(root, tmp_path, env_id):
    """The twenty-eighth hostile run's F4: the estimate (a third of the build's memory) was below
    the file HDF5 writes for short episodes (Pendulum, 8 agents: 150 KiB against 310 KB), so a
    `ulimit -f` between the two passed the check, and HDF5 crashed (SIGSEGV) or raised EFBIG as a
    traceback. The estimate now bounds the file, so a limit at the file's own size is refused first;
    EFBIG raised by HDF5 is one line."""
    path, _ = root
    name = f"size/{env_id.lower()}-v0"
    datasets.build(env_id, "random", 8, seed=3, dataset_id=name, progress=False)
    real = (datasets.dataset_path(name) / "data" / "main_data.hdf5").stat().st_size
    assert datasets._file_bytes(env_id, 8) >= real

    def build_under(limit, before=""):   # the same build in a process with a file-size limit
        script = (f"import resource, sys; {before}resource.setrlimit(resource.RLIMIT_FSIZE, ({limit},) * 2); "
                  "from persim_cli import main; sys.exit(main())")
        return subprocess.run([sys.executable, "-c", script, "data", "build", "--env", env_id, "--policy",
                               "random", "--agents", "8", "--seed", "3", "--dataset", "size/limited-v0"],
                              env=_env(path), capture_output=True, text=True, timeout=300)
    p = build_under(real)
    assert p.returncode == 2 and "(ulimit -f)" in p.stderr and p.stderr.count("\n") == 1, p.stderr[-500:]
    if env_id != "HeteroCartPole-v0":
        return
    # a limit met in HDF5's last writes (the check switched off: it refuses this limit) raises
    # EFBIG: one line, exit 1, nothing left (met earlier, HDF5 itself crashes: what the check is for)
    p = build_under(real - 2000, "import persim_gym.datasets as d; d.check_disk = lambda *a: None; ")
    assert p.returncode == 1 and p.stderr.endswith(
        f"persim: error: could not write dataset 'size/limited-v0' under {path} (File too large: a "
        f"file-size limit, ulimit -f); nothing was written\n") and "Trace" not in p.stderr, p.stderr[-800:]
    assert not (path / "size" / "limited-v0").exists() and not list(path.glob(".persim-build-size~limited*"))


def test_a_forged_training_state_with_impossible_fields_is_refused(root, tmp_path):
    from persim_agent.presets import preset
    from persim_agent.training import train_ensemble
    from persim_core.files import tensor_digest

    data = datasets.load_transitions(DS)
    p = preset("HeteroCartPole-v0", epochs=3, ensemble=2)
    ck = tmp_path / "state.pt"
    train_ensemble(data, p, checkpoint=ck, progress=False, num_actions=2)
    good = {k: v for k, v in torch.load(ck, weights_only=True).items() if k != "digest"}
    for changes, message in ((dict(best=float("nan")), "impossible best loss"),
                             (dict(seconds="x"), "impossible best loss or time"),
                             (dict(history={**good["history"], "__class__": 1}), "no history")):
        st = {**good, **changes}
        torch.save({**st, "digest": tensor_digest(st)}, ck)
        with pytest.raises(ValueError, match=message):
            train_ensemble(data, p, checkpoint=ck, resume=True, progress=False, num_actions=2)


# --------------------------------------------------------------------------- issue 27's leftovers
def test_a_card_under_a_file_size_limit_writes_both_of_its_files_or_neither(root, tmp_path):
    path, _ = root
    whole = tmp_path / "whole"
    assert main(["data", "card", "--dataset", DS, "--out", str(whole)]) == 0
    json_size = (whole / "cards" / "cartpole-random.json").stat().st_size
    assert (whole / "cards" / "cartpole-random.md").stat().st_size > json_size + 100
    out = tmp_path / "out"
    (out / "cards").mkdir(parents=True)
    older = json.loads((whole / "cards" / "cartpole-random.json").read_text())   # an older persim's
    del older["card_sha256"], older["md_sha256"]                                 # card: no digests
    older["return_mean"] += 1
    old = {"cartpole-random.json": json.dumps(older, indent=2) + "\n", "cartpole-random.md": "the old card\n"}
    for name, text in old.items():
        (out / "cards" / name).write_text(text)
    script = (f"import resource, sys; resource.setrlimit(resource.RLIMIT_FSIZE, ({json_size + 50},) * 2); "
              "from persim_cli import main; sys.exit(main())")     # room for the .json, not the .md
    p = subprocess.run([sys.executable, "-c", script, "data", "card", "--dataset", DS, "--out", str(out)],
                       env=_env(path), capture_output=True, text=True, timeout=300)
    assert p.returncode == 1 and p.stderr.count("\n") == 1, p.stderr
    assert p.stderr.startswith("persim: error: could not write ") and "cartpole-random.md" in p.stderr
    assert {f.name: f.read_text() for f in (out / "cards").iterdir()} == old


@pytest.mark.parametrize("field, value, allowed", [
    ("planned_epochs", "3", "an int >= 0"), ("planned_epochs", 3.0, "an int >= 0"),
    ("planned_epochs", True, "an int >= 0"), ("steps", -1, "an int >= 0"),
    ("best_epoch", None, "an int >= 0"), ("stopped_early", 0, "a bool"), ("bf16", "no", "a bool or None"),
    ("seconds", [1], "a finite number >= 0 or None"),
    ("val_loss_members", [["x"]], "a list of lists of numbers"),
])
def test_a_training_state_with_a_history_field_of_the_wrong_type_is_refused(root, tmp_path, field, value,
                                                                            allowed):
    from persim_agent.presets import preset
    from persim_agent.training import train_ensemble
    from persim_core.files import tensor_digest

    data = datasets.load_transitions(DS)
    p = preset("HeteroCartPole-v0", epochs=3, ensemble=2)
    ck = tmp_path / "training-checkpoint.pt"
    train_ensemble(data, p, checkpoint=ck, progress=False, num_actions=2)
    good = {k: v for k, v in torch.load(ck, weights_only=True).items() if k != "digest"}
    st = {**good, "history": {**good["history"], field: value}}
    torch.save({**st, "digest": tensor_digest(st)}, ck)
    with pytest.raises(ValueError, match=rf"^--resume: {re.escape(str(ck))} holds history\.{field} = "
                                         rf".* \({type(value).__name__}\); it must be {allowed}; train"):
        train_ensemble(data, p, checkpoint=ck, resume=True, progress=False, num_actions=2)
    st = {**good, "history": {**good["history"], "planned_epochs": 7}}    # an int, not this schedule's
    torch.save({**st, "digest": tensor_digest(st)}, ck)
    with pytest.raises(ValueError, match=r"holds history\.planned_epochs = 7, but this training plans 3"):
        train_ensemble(data, p, checkpoint=ck, resume=True, progress=False, num_actions=2)


def test_a_training_state_whose_adam_moments_do_not_fit_is_refused_not_loaded(root, tmp_path):
    """Moments of the wrong shape, under a recomputed digest, made torch segfault on resume."""
    from persim_agent.presets import preset
    from persim_agent.training import train_ensemble
    from persim_core.files import tensor_digest

    data = datasets.load_transitions(DS)
    p = preset("HeteroCartPole-v0", epochs=3, ensemble=2)
    ck = tmp_path / "training-checkpoint.pt"
    train_ensemble(data, p, checkpoint=ck, progress=False, num_actions=2)
    good = {k: v for k, v in torch.load(ck, weights_only=True).items() if k != "digest"}
    for damage in ("shape", "dtype", "groups"):
        st = copy.deepcopy(good)
        first = st["optimizer"]["state"][0]
        if damage == "shape":
            first["exp_avg"] = torch.zeros(1)
        elif damage == "dtype":
            first["exp_avg_sq"] = first["exp_avg_sq"].double()
        else:
            st["optimizer"]["param_groups"] = []
        torch.save({**st, "digest": tensor_digest(st)}, ck)
        with pytest.raises(ValueError, match="holds an optimizer state that does not fit this model"):
            train_ensemble(data, p, checkpoint=ck, resume=True, progress=False, num_actions=2)


def test_the_batched_learned_env_refuses_an_overflowing_action_as_the_single_one_does(tmp_path, monkeypatch):
    from persim_agent.vec_env import SimVecEnv

    sim = _one_epoch_simulator("HeteroHalfCheetah-v0", tmp_path, monkeypatch)
    venv = SimVecEnv(sim, units=[4], num_envs=2, seed=0)
    venv.reset()
    state, t = venv._state.clone(), venv._t.copy()
    for big in (1e200, 1e30):     # finite in float64, an infinite reward in SimVecEnv's float32
        with pytest.raises(ValueError, match=r"\(sub-env 1\) is too large: its reward is -inf \(the control "
                                             r"cost of HeteroHalfCheetah-v0 overflows float32.*about 1e18"):
            venv.step(np.stack([np.ones(6), np.full(6, big)]))
        assert torch.equal(venv._state, state) and np.array_equal(venv._t, t)   # nothing moved
    for bad in (np.inf, np.nan):
        with pytest.raises(ValueError, match=r"actions must be a finite array of shape \(2, 6\); got one "
                                             r"non-finite at env 0"):
            venv.step(np.full((2, 6), bad))
    rewards = []
    for a in (1.0, 3.0, 1e18):    # clipped for the dynamics, charged as given, as PersonalizedSim-v0
        venv.seed(0)
        venv.reset()
        obs, r = venv.step(np.full((2, 6), a))[:2]
        rewards.append(r)
        assert np.isfinite(r).all()
    assert rewards[0] - rewards[1] == pytest.approx(np.full(2, 0.1 * 6 * (9 - 1)), rel=1e-4)


def test_an_impossible_cadm_ensemble_is_refused_before_its_data_is_read(root):
    for kind in ("cadm", "cadm-pets"):
        with pytest.raises(ValueError, match=r"^ensemble=100000 \(CaDM members\) would need about"):
            api.check_ensemble_memory(DS, kind, ensemble=100_000)
    api.check_ensemble_memory(DS, "cadm-pets")     # the paper's five members fit


def test_two_saves_of_a_behaviour_policy_checkpoint_are_the_same_bytes(tmp_path):
    import stable_baselines3 as sb3
    from persim_gym import policies

    agent = sb3.SAC("MlpPolicy", gym.make("HeteroPendulum-v0"), learning_starts=50, buffer_size=1_000,
                    policy_kwargs=dict(net_arch=[16]), seed=0, device="cpu")
    policies.quiet_logger(agent).learn(100)
    run = {"env_id": "HeteroPendulum-v0"}
    saved = []
    for name in ("a", "b"):
        (tmp_path / name).mkdir()
        policies._save_checkpoint(agent, tmp_path / name / "train-agent-0.zip", run)
        saved.append({f.name: f.read_bytes() for f in (tmp_path / name).iterdir()})
        time.sleep(2.1 if name == "a" else 0)    # a zip's clock resolution is 2 s: no time inside either
    assert sorted(saved[0]) == ["train-agent-0.ckpt-100.buffer.npz", "train-agent-0.ckpt-100.pt",
                                "train-agent-0.ckpt.json"]
    assert saved[0] == saved[1]


def test_a_signal_while_the_command_shuts_down_is_ignored(root):
    """Once the command is over, the interpreter's teardown (torch's finalisers) takes most of a
    second; SIGINT or SIGTERM then ended it with a traceback or a silent death by the signal."""
    path, _ = root
    launch = "import sys; from persim_cli import main; sys.exit(main())"  # the console script's call
    outcomes = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        for delay in (0.05, 0.3):
            p = subprocess.Popen([sys.executable, "-u", "-c", launch, "data", "info", "--dataset", DS],
                                 env=_env(path),
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                 preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
            for line in p.stdout:
                if line.startswith("| sha256"):     # the command's last line: it is returning
                    break
            time.sleep(delay)
            p.send_signal(sig)
            _, err = p.communicate(timeout=120)
            outcomes.append((sig, delay, p.returncode, err[-200:]))
    assert all(rc == 0 and not err for *_, rc, err in outcomes), outcomes


# --------------------------------------------------------------------------- fourth hostile run
def test_two_datasets_of_one_env_and_policy_get_two_cards(root, tmp_path):
    """Both were once written to cartpole-random.*, the second silently replacing the first."""
    path, _ = root
    other = "persim/cartpole/other-v0"
    datasets.build("HeteroCartPole-v0", "random", 6, seed=5, dataset_id=other, progress=False)
    assert main(["data", "card", "--dataset", DS, other, "--out", str(tmp_path)]) == 0
    names = sorted(p.name for p in (tmp_path / "cards").iterdir())
    assert names == ["cartpole-random.json", "cartpole-random.md",
                     "persim-cartpole-other-v0.json", "persim-cartpole-other-v0.md"]


def test_two_dataset_ids_that_name_one_card_file_do_not_replace_each_other(root, tmp_path, capsys):
    """The tenth hostile run: persim/cartpole-other-v0 and persim-cartpole/other-v0 both name
    persim-cartpole-other-v0.*, and the second replaced the first, both saying "wrote"."""
    first, second = "persim/cartpole/other-v0", "persim/cartpole-other-v0"
    for dataset_id, seed in ((first, 5), (second, 6)):
        if dataset_id not in datasets.local_datasets():
            datasets.build("HeteroCartPole-v0", "random", 6, seed=seed, dataset_id=dataset_id, progress=False)
    assert main(["data", "card", "--dataset", first, "--out", str(tmp_path)]) == 0
    card = (tmp_path / "cards" / "persim-cartpole-other-v0.json").read_bytes()
    assert main(["data", "card", "--dataset", second, "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert f"is the card of dataset {first!r}, not of {second!r}" in err and err.count("\n") == 1
    assert (tmp_path / "cards" / "persim-cartpole-other-v0.json").read_bytes() == card
    assert main(["data", "card", "--dataset", first, "--out", str(tmp_path)]) == 0   # its own: replaced


def test_a_fifo_among_the_cards_is_one_line_not_a_wait(root, tmp_path, monkeypatch, capsys):
    (tmp_path / "cards").mkdir()
    os.mkfifo(tmp_path / "cards" / "pendulum-pure.json")        # another dataset's card
    assert main(["data", "card", "--dataset", DS, "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "pendulum-pure.json is not a regular file" in err and len(err.strip().splitlines()) == 1
    (tmp_path / "policies" / "cartpole").mkdir(parents=True)
    os.mkfifo(tmp_path / "policies" / "cartpole" / "x.json")   # a behaviour policy's card
    monkeypatch.setenv("PERSIM_POLICY_DIR", str(tmp_path / "policies"))
    assert main(["behaviour", "list"]) == 2
    err = capsys.readouterr().err
    assert "policy card" in err and "x.json is not a regular file" in err
    assert len(err.strip().splitlines()) == 1


# --------------------------------------------------------------------------- tenth hostile run
@pytest.mark.parametrize("block", ["file-in-a-folders-place", "directory-at-the-commit-lock"])
def test_a_blocked_dataset_place_is_refused_before_collecting(tmp_path, monkeypatch, capsys, block):
    """Both were reported only after the whole collection, the first as a bare [Errno 17]."""
    from persim_gym import datasets as ds_module

    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    (root / "hx").mkdir(parents=True)
    if block == "file-in-a-folders-place":
        (root / "hx" / "afile").write_text("hi")
        dataset_id = "hx/afile/y-v0"
        message = f"dataset_id 'hx/afile/y-v0': {root / 'hx' / 'afile'} is a file"
    else:
        (root / ds_module.COMMIT_LOCK).mkdir()
        dataset_id, message = "hx/lockdir-v0", "is a directory, where persim keeps a lock file"
    collected = []
    real = ds_module._collect
    monkeypatch.setattr(ds_module, "_collect", lambda *a, **k: collected.append(1) or real(*a, **k))
    assert main(["data", "build", "--env", "HeteroCartPole-v0", "--policy", "random", "--agents", "6",
                 "--dataset", dataset_id]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and collected == []


# --------------------------------------------------------------------------- eleventh hostile run
def test_a_card_of_other_arrays_is_replaced_only_with_force_and_kept(root, tmp_path, capsys):
    """An observation edited in the HDF5 file, then `data card`: the card's SHA-256 was rewritten
    to the damaged dataset's, the old record lost (a reward no step gives is refused outright)."""
    path, _ = root
    other = "persim/cartpole/carded-v0"
    datasets.build("HeteroCartPole-v0", "random", 6, seed=8, dataset_id=other, progress=False)
    assert main(["data", "card", "--dataset", other, "--out", str(tmp_path)]) == 0
    card = tmp_path / "cards" / "persim-cartpole-carded-v0.json"
    before = card.read_bytes()
    with h5py.File(datasets.dataset_path(other) / "data" / "main_data.hdf5", "r+") as f:
        f["episode_3"]["rewards"][0] = 5.0
    assert main(["data", "info", "--dataset", other]) == 2
    assert "episode 3: step 0's reward is 5, which HeteroCartPole-v0 gives as 1" in capsys.readouterr().err
    with h5py.File(datasets.dataset_path(other) / "data" / "main_data.hdf5", "r+") as f:
        f["episode_3"]["rewards"][0] = 1.0
        f["episode_3"]["observations"][1, 0] += 1e-3
    assert main(["data", "card", "--dataset", other, "--out", str(tmp_path)]) == 2
    assert "its arrays hash to" in capsys.readouterr().err    # the build's own record refuses it
    assert card.read_bytes() == before
    meta_file = datasets.dataset_path(other) / "data" / "metadata.json"   # a dataset of an older
    meta = json.loads(meta_file.read_text())                              # persim records no hash:
    del meta["persim"]["arrays_sha256"]                                   # its card still tells
    meta_file.write_text(json.dumps(meta))
    assert main(["data", "card", "--dataset", other, "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert f"dataset {other!r} is not the one its card {card} records" in err and err.count("\n") == 1
    assert card.read_bytes() == before
    assert main(["data", "card", "--dataset", other, "--out", str(tmp_path), "--force"]) == 0
    kept = sorted(p.name for p in card.parent.glob("*.replaced-*"))
    assert len(kept) == 2 and (card.parent / kept[0]).read_bytes() == before and card.read_bytes() != before


@pytest.mark.parametrize("damage", ["truncated", "a key twice", "no string", "numbers edited"])
def test_a_damaged_card_is_replaced_only_with_force_and_kept(root, tmp_path, capsys, damage):
    """The twenty-fifth hostile run: a card truncated, with a key given twice or its hash edited to
    a number was replaced without --force and no copy kept (the only record of the old arrays);
    the twenty-eighth's N3: a card whose numbers were edited, its hashes kept, likewise (a card
    records the SHA-256 of its own fields, ``card_sha256``)."""
    assert main(["data", "card", "--dataset", DS, "--out", str(tmp_path)]) == 0
    card = tmp_path / "cards" / "cartpole-random.json"
    text = card.read_text()
    damaged = {"truncated": text[:300], "a key twice": '{"units": 8, ' + text.lstrip()[1:],
               "no string": text.replace('"sha256": "', '"sha256": 1, "x": "'),
               "numbers edited": json.dumps({**json.loads(text), "return_mean": 99.0}, indent=2)}[damage]
    card.write_text(damaged)
    capsys.readouterr()
    assert main(["data", "card", "--dataset", DS, "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert f"dataset card {card} is damaged (" in err and "pass --force" in err and err.count("\n") == 1
    assert card.read_text() == damaged
    assert main(["data", "card", "--dataset", DS, "--out", str(tmp_path), "--force"]) == 0
    kept = sorted(card.parent.glob("cartpole-random.json.replaced-*"))
    assert len(kept) == 1 and kept[0].read_text() == damaged and json.loads(card.read_text())["sha256"]


def test_an_edited_card_is_not_copied_into_the_index(root, tmp_path, capsys):
    """The twenty-eighth hostile run's F6: a card's numbers edited (its hashes kept) went into the
    index that the next `data card` of another dataset wrote, the card's own .md still right."""
    assert main(["data", "card", "--dataset", DS, "--out", str(tmp_path)]) == 0
    card = tmp_path / "cards" / "cartpole-random.json"
    fields = json.loads(card.read_text())
    assert fields["card_sha256"] == cards.card_digest(fields)
    card.write_text(json.dumps({**fields, "return_mean": 99.0, "test_agent_returns": [200.0] * 5}, indent=2))
    index = (tmp_path / "README.md").read_bytes()
    other = "persim/cartpole/index-v0"
    datasets.build("HeteroCartPole-v0", "random", 6, seed=8, dataset_id=other, progress=False)
    capsys.readouterr()
    assert main(["data", "card", "--dataset", other, "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert f"dataset card {card} is damaged (ValueError: its fields were edited after it was written" in err
    assert err.count("\n") == 1 and (tmp_path / "README.md").read_bytes() == index
    assert not (tmp_path / "cards" / "persim-cartpole-index-v0.json").exists()


def test_data_card_takes_a_lock_on_its_folder(root, tmp_path, capsys):
    """The twenty-fifth hostile run: two `data card` into one --out both succeeded, and the index
    written last called the other's dataset "not built" beside its card."""
    with exclusive_lock(tmp_path / "out" / cards.CARDS_LOCK, "held"):
        assert main(["data", "card", "--dataset", DS, "--out", str(tmp_path / "out")]) == 2
    assert "(a data card writing there) is in use by another process" in capsys.readouterr().err
    assert not list((tmp_path / "out").iterdir())          # nothing written
    assert main(["data", "card", "--dataset", DS, "--out", str(tmp_path / "out")]) == 0
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["README.md", "cards"]


def test_data_card_refuses_a_combined_dataset_before_any_card_and_writes_before_printing(root, tmp_path):
    path, _ = root
    combined = "persim/cartpole/combined-v0"
    if combined not in datasets.local_datasets():
        minari.combine_datasets([datasets.load_dataset(DS), datasets.load_dataset(DS)], combined)
    assert main(["data", "card", "--dataset", DS, combined, "--out", str(tmp_path / "a")]) == 2
    assert not (tmp_path / "a" / "cards").exists() or not any((tmp_path / "a" / "cards").iterdir())
    run = subprocess.Popen([sys.executable, "-m", "persim_agent", "data", "card", "--dataset", DS,
                            "--out", str(tmp_path / "b")], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           env=_env(path))
    run.stdout.close()       # `persim data card ... | true`: the cards and the index were cut short
    assert run.wait(timeout=300) == 141
    assert sorted(p.name for p in (tmp_path / "b").rglob("*") if p.is_file()) == [
        "README.md", "cartpole-random.json", "cartpole-random.md"]


def test_a_dataset_rebuilt_under_its_model_is_refused_for_starts_and_scales(root, tmp_path):
    """The eleventh hostile run: after `data build --force --seed 1`, start="unit"/"dataset" and
    MOReL's disagreement scale used other agents' states, exit 0."""
    from persim_agent import api, morel
    from persim_agent.vec_env import SimVecEnv

    rebuilt = "persim/cartpole/rebuilt-v0"
    datasets.build("HeteroCartPole-v0", "random", 8, seed=1, dataset_id=rebuilt, progress=False)
    api.train(rebuilt, tmp_path / "m", epochs=1, ensemble=2, progress=False)
    gym.make("PersonalizedSim-v0", model=str(tmp_path / "m"), unit=6, start="unit").reset(seed=0)
    datasets.build("HeteroCartPole-v0", "random", 8, seed=2, dataset_id=rebuilt, force=True, progress=False)
    other = "holds other agents than this model was trained on"
    with pytest.raises(ValueError, match=other):
        gym.make("PersonalizedSim-v0", model=str(tmp_path / "m"), unit=6, start="unit").reset(seed=0)
    with pytest.raises(ValueError, match=other):
        SimVecEnv(tmp_path / "m", units=[6], num_envs=2, start="dataset", seed=0).reset()
    with pytest.raises(ValueError, match=other):
        morel.train_morel(tmp_path / "m", 6, "ppo", 64, tmp_path / "p", kappa=3.0)
    gym.make("PersonalizedSim-v0", model=str(tmp_path / "m"), unit=6).reset(seed=0)   # start="env": no data
    # the twenty-sixth run: fewer units of the same draw passed (the model's units began with them)
    datasets.build("HeteroCartPole-v0", "random", 6, seed=1, dataset_id=rebuilt, force=True, progress=False)
    with pytest.raises(ValueError, match=other):
        gym.make("PersonalizedSim-v0", model=str(tmp_path / "m"), unit=3, start="unit").reset(seed=0)
    # the twenty-sixth run's F3: the same units with another seed passed (other transitions);
    # the model now records its dataset's recipe_sha256, in its summary too
    units = datasets.load_transitions(rebuilt).units
    datasets.build("HeteroCartPole-v0", "random", units, seed=1, dataset_id=rebuilt, force=True,
                   progress=False)
    api.train(rebuilt, tmp_path / "m2", epochs=1, ensemble=2, progress=False)
    stats = datasets.statistics(rebuilt)
    summary = json.loads((tmp_path / "m2" / "simulator.json").read_text())
    assert summary["dataset_recipe_sha256"] == stats["recipe_sha256"]
    assert summary["dataset_sha256"] == stats["sha256"]
    gym.make("PersonalizedSim-v0", model=str(tmp_path / "m2"), unit=3, start="unit").reset(seed=0)
    datasets.build("HeteroCartPole-v0", "random", units, seed=2, dataset_id=rebuilt, force=True,
                   progress=False)
    assert datasets.load_transitions(rebuilt).units == units
    rebuilt_since = "was rebuilt after this model was trained on it"
    with pytest.raises(ValueError, match=rebuilt_since):
        gym.make("PersonalizedSim-v0", model=str(tmp_path / "m2"), unit=3, start="unit").reset(seed=0)
    with pytest.raises(ValueError, match=rebuilt_since):
        SimVecEnv(tmp_path / "m2", units=[3], num_envs=2, start="dataset", seed=0).reset()
    # the twenty-eighth run's F1: the same recipe with other behaviour-policy files gave other
    # arrays, and passed; the model records its dataset's arrays' sha256 too. The same recipe
    # rebuilt here gives the same arrays (accepted); other arrays under it (here: a dataset of an
    # older persim, without its own hash, edited) are refused
    datasets.build("HeteroCartPole-v0", "random", units, seed=1, dataset_id=rebuilt, force=True,
                   progress=False)
    gym.make("PersonalizedSim-v0", model=str(tmp_path / "m2"), unit=3, start="unit").reset(seed=0)
    data = datasets.dataset_path(rebuilt) / "data"
    meta = json.loads((data / "metadata.json").read_text())
    del meta["persim"]["arrays_sha256"]
    (data / "metadata.json").write_text(json.dumps(meta))
    with h5py.File(data / "main_data.hdf5", "r+") as f:
        f["episode_3"]["observations"][1, 0] += 1e-3
    with pytest.raises(ValueError, match="holds other transitions than this model was trained on"):
        gym.make("PersonalizedSim-v0", model=str(tmp_path / "m2"), unit=3, start="unit").reset(seed=0)


def test_a_repair_that_cannot_write_leaves_no_copy_of_the_old_summary(root, tmp_path):
    """The eighteenth hostile run: each `check --repair` that failed under `ulimit -f` left one
    more simulator.json.replaced-<time> link beside the summary it had not replaced."""
    path, model = root
    a = tmp_path / "a"
    shutil.copytree(model, a)
    summary = json.loads((a / "simulator.json").read_text())
    summary["training"]["epochs_trained"] += 1
    (a / "simulator.json").write_text(json.dumps(summary))
    before = (a / "simulator.json").read_bytes()
    script = ("import resource, sys; resource.setrlimit(resource.RLIMIT_FSIZE, (1000, 1000)); "
              "from persim_cli import main; sys.exit(main())")
    for _ in range(2):
        p = subprocess.run([sys.executable, "-c", script, "check", "--model", str(a), "--repair"],
                           env=_env(path), capture_output=True, text=True, timeout=300)
        assert p.returncode == 1 and p.stderr.count("\n") == 1, p.stderr[-500:]
    assert sorted(f.name for f in a.iterdir() if "simulator.json" in f.name) == ["simulator.json"]
    assert (a / "simulator.json").read_bytes() == before
