"""Bad command lines get one line naming the flag and what is allowed (exit 2), before any work."""

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from persim_agent.cli import main
from persim_agent.simulator import PersonalizedSimulator

REPO = Path(__file__).resolve().parents[1]

CASES = [
    (["eval", "predict", "--model", "m", "--episodes", "0"],
     "argument --episodes: must be an integer >= 1, got '0'"),
    (["eval", "predict", "--model", "m", "--scored-steps", "-3"],
     "argument --scored-steps: must be an integer >= 1, got '-3'"),
    (["eval", "reward", "--model", "m", "--seed", "-1"],
     "argument --seed: must be an integer in 0..4294967295, got '-1'"),
    (["--threads", "0", "envs"], "argument --threads: must be an integer >= 1, got '0'"),
    (["eval", "reward", "--model", "m", "--units", "a,b"],
     "argument --units: must be comma-separated unit ids"),
    # the nineteenth hostile run: int() and float() took other scripts' digits and 1_0
    (["train", "--dataset", "d", "--out", "o", "--epochs", "\uff12"],
     "argument --epochs: must be an integer >= 1"),
    (["train", "--dataset", "d", "--out", "o", "--loss-steps", "1_0"],
     "argument --loss-steps: must be an integer >= 1"),
    # the twenty-third hostile run: trained the whole policy, then an OverflowError traceback
    (["policy", "train", "--model", "m", "--units", "0", "--algo", "ppo", "--episodes",
      "9223372036854775808"], "argument --episodes: must be an integer in 1..100000"),
    (["train", "--dataset", "d", "--out", "o", "--lr", "1_0"], "argument --lr: invalid float value: '1_0'"),
    # a range is bounded before it is expanded (0-1000000000 filled memory)
    (["eval", "predict", "--model", "m", "--units", "0-1000000000"],
     "argument --units: unit ids go up to 9,999,999, got '0-1000000000'"),
    # and their count before they are expanded (40 ranges of 10**7 ended in a MemoryError)
    (["eval", "predict", "--model", "m", "--units", "0-999999,0-1"],
     "argument --units: names more than 1,000,000 unit ids, got '0-999999,0-1'"),
    # the fourteenth run: each ran (a reversed range beside another dropped, a unit scored twice,
    # 1_0 read as 10, an Arabic-Indic digit as 3)
    (["eval", "predict", "--model", "m", "--units", "0,19-10"],
     "argument --units: must be comma-separated unit ids >= 0 or ranges such as 0,3,4 or 10-19, each "
     "unit once; the range '19-10' runs high to low"),
    (["eval", "predict", "--model", "m", "--units", "3,0--1"], "; '0--1' is not an id or a range"),
    (["eval", "predict", "--model", "m", "--units", "0-"], "; '0-' is not an id or a range"),
    (["eval", "reward", "--model", "m", "--units", "0,1-3,2"], "; unit 2 is named twice in '0,1-3,2'"),
    (["eval", "predict", "--model", "m", "--units", "1_0"], "; '1_0' is not an id or a range"),
    (["eval", "predict", "--model", "m", "--units", "\u0663"], "is not an id or a range"),
    (["policy", "train", "--model", "m", "--units", "+1", "--out", "o"], "; '+1' is not an id or a range"),
    # a --set value is JSON as a file is: a key twice refused (the later one won), depth bounded
    (["policy", "train", "--model", "m", "--out", "o", "--set",
      'policy_kwargs={"net_arch": [64, 64], "net_arch": [1]}'],
     "argument --set: the key 'net_arch' appears twice in one object of --set policy_kwargs"),
    (["policy", "train", "--model", "m", "--out", "o", "--set", "policy_kwargs=" + "[" * 10**5 + "]" * 10**5],
     "argument --set: --set policy_kwargs is nested too deeply to read"),
    (["policy", "train", "--model", "m", "--eval-units", "5,99999999999", "--out", "o"],
     "argument --eval-units: unit ids go up to 9,999,999, got '99999999999'"),
    (["train", "--dataset", "d", "--out", "o", "--patience", "-2"],
     "argument --patience: must be an integer >= 0"),
    (["train", "--dataset", "d", "--out", "o", "--gradient-steps", "0"],
     "argument --gradient-steps: must be an integer >= 1"),
    (["data", "build", "--env", "HeteroCartPole-v0", "--policy", "random", "--agents", "0"],
     "argument --agents: must be an integer >= 1"),
    (["eval", "predict", "--model", "m", "--protocol", "strict"],
     "argument --protocol: invalid choice: 'strict'"),
    (["policy", "train", "--model", "m", "--units", "0", "--algo", "ppo", "--steps", "8", "--out", "o",
      "--episodes", "0"], "argument --episodes: must be an integer in 1..100000, got '0'"),
    (["behaviour", "train", "--env", "HeteroCartPole-v0", "--steps", "-5"],
     "argument --steps: must be an integer >= 1"),
    (["eval", "reward", "--model", "m", "--iterations", "-1"],
     "argument --iterations: must be an integer >= 0"),
    # a seed every library takes (torch overflowed past 2**64 with a message naming no flag)
    (["train", "--dataset", "d", "--out", "o", "--seed", "9" * 23],
     "argument --seed: must be an integer in 0..4294967295, got '99999999999999999999999'"),
    # devices: cpu or cuda[:N] only, on every subcommand that has --device
    (["train", "--dataset", "d", "--out", "o", "--device", "meta"],
     "argument --device: device must be 'cpu' or 'cuda[:N]', got 'meta'"),
    (["eval", "predict", "--model", "m", "--device", "meta"],
     "argument --device: device must be 'cpu' or 'cuda[:N]', got 'meta'"),
    (["eval", "reward", "--model", "m", "--device", "mps"],
     "argument --device: device must be 'cpu' or 'cuda[:N]', got 'mps'"),
    (["eval", "reward", "--model", "m", "--device", "cuda:x"],
     "argument --device: device must be 'cpu' or 'cuda[:N]', got 'cuda:x'"),
]

#: refused by the command before its work (exit 2, one line), not by the parser
REFUSED = [
    # a setting the chosen planner has no use for, a policy a family does not have
    (["eval", "reward", "--model", "m", "--planner", "true-mpc", "--bf16"],
     "bf16 runs the learned simulator's networks; planner 'true-mpc' has none to run"),
    (["behaviour", "train", "--env", "HeteroCartPole-v0", "--which", "evil", "--out", "o"],
     "--which 'evil': not a policy of HeteroCartPole-v0; give agent indices 0..4 and/or 'test'"),
    # a device or FIFO at an output name is never replaced by a file (it once turned /dev/full into one)
    (["eval", "predict", "--model", "m", "--json", "/dev/null"],
     "--json: /dev/null is a device, FIFO or socket, not a file persim may replace"),
    # names longer than the file system takes (255 bytes; files also need room for their temporary name)
    (["eval", "predict", "--model", "m", "--json", "a" * 300 + ".json"],
     "is 305 bytes; at most 241 are allowed"),
    (["eval", "reward", "--model", "m", "--json", "a" * 240 + ".json"],
     "is 245 bytes; at most 241 are allowed"),
    (["train", "--dataset", "d", "--out", "b" * 256], "is 256 bytes; at most 255 are allowed"),
    (["policy", "train", "--model", "m", "--units", "0", "--steps", "8", "--out", "c" * 300],
     "is 300 bytes; at most 255 are allowed"),
    (["reproduce", "--env", "HeteroCartPole-v0", "--out", "d" * 300],
     "is 300 bytes; at most 255 are allowed"),
    (["data", "card", "--dataset", "persim/cartpole/random-v0", "--out", "e" * 300],
     "is 300 bytes; at most 255"),
    # --policy-file is the sb3 planner's: with mpc it would be ignored
    (["eval", "reward", "--model", "m", "--policy-file", "p.zip"],
     "policy_file and trust_policy_file (--policy-file, --trust-policy-file) are read by planner sb3 "
     "only; planner 'mpc' plans its own actions and would ignore them"),
    (["eval", "reward", "--model", "m", "--planner", "true-mpc", "--trust-policy-file"],
     "are read by planner sb3 only; planner 'true-mpc'"),
]


@pytest.mark.parametrize("argv, message", CASES, ids=[" ".join(a[:3]) + " " + a[-2] for a, _ in CASES])
def test_bad_flags_get_one_line(argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1 and message in err[0], err   # no usage block


@pytest.mark.parametrize("argv", [
    ["train", "--dataset", "persim/cartpole/random-v0", "--out", "o", "--epochs", "0"],
    ["train", "--dataset", "persim/cartpole/random-v0", "--out", "o", "--device", "tpu"],
    ["data", "build", "--env", "HeteroCartPole-v0", "--policy", "random", "--agents", "-3"],
    ["eval", "predict", "--model", "m", "--units", ""],
    ["eval", "reward", "--model", "m", "--candidates", "0"],
    ["bogus"]])
def test_a_value_the_parser_refuses_is_one_line_without_the_usage_block(argv, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.count("\n") == 1 and ": error: " in err and "--help)" in err, err


@pytest.mark.parametrize("argv", [
    ["train", "--dataset", "persim/cartpole/random-v0", "--out", ""],
    ["eval", "reward", "--model", "m", "--json", ""],
    ["eval", "predict", "--model", "", "--units", "0"],
    ["data", "build", "--env", "HeteroCartPole-v0", "--policy", "random", "--agents-file", ""],
    # the twentieth hostile run: an empty guide was silently no guide
    ["eval", "reward", "--model", "m", "--guide-policy-file", ""]])
def test_an_empty_path_is_refused_not_taken_for_the_current_directory(argv, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as e:
        main(argv)
    flag = argv[argv.index("") - 1]
    err = capsys.readouterr().err
    assert e.value.code == 2 and f"argument {flag}: give a path, not an empty string" in err
    assert not list(tmp_path.iterdir())


def test_train_refuses_to_overwrite_a_model_without_force(tmp_path, capsys):
    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "simulator.pt").write_bytes(b"x")
    assert main(["train", "--dataset", "persim/cartpole/random-v0", "--out", str(tmp_path / "m")]) == 2
    assert "already holds a simulator; pass --force to replace it" in capsys.readouterr().err
    (tmp_path / "f").write_text("")
    assert main(["train", "--dataset", "persim/cartpole/random-v0", "--out", str(tmp_path / "f")]) == 2
    assert "is a file; give a directory" in capsys.readouterr().err


def _one_line_refusal(argv, message, capsys):
    """``main(argv)`` exits 2 with ``message`` on one line of stderr and no output (no work done)."""
    assert main(argv) == 2
    out, err = capsys.readouterr()
    assert out == "" and len(err.strip().splitlines()) == 1 and message in err, err


@pytest.mark.parametrize("argv, message", REFUSED, ids=[" ".join(a[:2]) + " " + a[-2] for a, _ in REFUSED])
def test_bad_outputs_and_ignored_flags_get_one_line(argv, message, capsys):
    _one_line_refusal(argv, message, capsys)


def test_a_name_too_long_for_its_temporary_name_is_refused(tmp_path, capsys):
    name = "p" * 235 + ".zip"   # 239 bytes: it fits, its checkpoint's (.ckpt.pt, 243) would not
    assert main(["policy", "train", "--model", "m", "--units", "0", "--steps", "8", "--out",
                 str(tmp_path / name)]) == 2   # the deprecated --out FILE.zip
    warning, error = capsys.readouterr().err.strip().splitlines()
    assert warning.startswith("persim: warning: --out FILE.zip is deprecated")
    assert f"the name {'p' * 20 + '...' + 'p' * 12 + '.ckpt.pt'!r} is 243 bytes; at most 241 are " \
        "allowed here (the file system's 255, less 14 for the temporary name it is first written " \
        "under)" in error


def test_an_empty_datasets_root_variable_is_refused(monkeypatch, capsys):
    monkeypatch.setenv("MINARI_DATASETS_PATH", "")
    message = "$MINARI_DATASETS_PATH is set but empty; unset it (Minari then uses ~/.minari/datasets)"
    for argv in (["data", "build", "--env", "HeteroCartPole-v0", "--policy", "random", "--agents", "5"],
                 ["data", "list"], ["train", "--dataset", "persim/cartpole/random-v0", "--out", "o"]):
        _one_line_refusal(argv, message, capsys)


def _unprivileged() -> list[str]:
    """A command prefix under which a directory without write permission refuses new files: none
    for an ordinary user, ``setpriv`` dropping root's permission override for root."""
    if os.geteuid() != 0:
        return []
    if shutil.which("setpriv") is None:
        pytest.skip("running as root without setpriv: a read-only directory would take files")
    return ["setpriv", "--bounding-set=-dac_override,-dac_read_search"]


def test_a_read_only_datasets_root_refuses_a_build_in_one_line_and_still_serves_reads(tmp_path):
    root = tmp_path / "minari"
    root.mkdir()
    root.chmod(0o555)
    env = {**os.environ, "MINARI_DATASETS_PATH": str(root),
           "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    try:
        build = subprocess.run([*_unprivileged(), sys.executable, "-m", "persim_agent", "data", "build",
                                "--env", "HeteroCartPole-v0", "--policy", "random", "--agents", "5"],
                               capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120)
        listing = subprocess.run([*_unprivileged(), sys.executable, "-m", "persim_agent", "data", "list"],
                                 capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120)
    finally:
        root.chmod(0o755)
    assert build.returncode == 2 and build.stdout == "" and build.stderr.strip().splitlines() == [
        f"persim: error: $MINARI_DATASETS_PATH {root}: cannot write a dataset under {root} "
        f"(Permission denied); set it to a writable directory"]
    assert listing.returncode == 0 and "| dataset |" in listing.stdout
    assert list(root.iterdir()) == []


def test_plot_is_checked_before_the_work_and_a_directory_gets_prediction_png(
        cartpole_model, tmp_path, capsys):
    (tmp_path / "file").write_text("")
    base = ["eval", "predict", "--model", str(cartpole_model), "--units", "0", "--episodes", "2"]
    for bad in (tmp_path / "missing" / "p.png", tmp_path / "file" / "p.png"):
        _one_line_refusal([*base, "--plot", str(bad)], f"--plot {bad}: the directory {bad.parent} does "
                          f"not exist; create it or give a path in an existing directory", capsys)
    assert main([*base, "--plot", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert out.strip().splitlines()[-1] == f"wrote {tmp_path / 'prediction.png'}"
    assert (tmp_path / "prediction.png").stat().st_size > 0


TOO_BIG = [
    (["eval", "predict", "--episodes", "1000000000"], "episodes=1000000000 of 51 scored steps"),
    (["eval", "reward", "--episodes", "1000000000"], "episodes=1000000000 (5 units)"),
    (["eval", "reward", "--candidates", "1000000000"], "--candidates 1000000000 with --horizon 50"),
    (["eval", "reward", "--planner", "true-mpc", "--candidates", "1000000000"],
     "--candidates 1000000000 with --horizon 50"),
    # the seventeenth run: a horizon alone named "candidates=1000 (horizon 100000000)"
    (["eval", "reward", "--horizon", "100000000"], "--candidates 1000 with --horizon 100000000"),
    (["train", "--ensemble", "100000", "--rank", "1000"],
     "ensemble=100000 (members of rank 1000, batch 256, 40 units)"),
    # episodes planned together: named as such, and never more of them than there are episodes
    (["eval", "reward", "--episodes", "1000", "--lockstep", "1000000000", "--candidates", "5000"],
     "lockstep=1000000000 (5000 episodes planned together, candidates 5000, horizon 50)"),
]


@pytest.mark.parametrize("argv, name", TOO_BIG, ids=[" ".join(a) for a, _ in TOO_BIG])
def test_sizes_that_cannot_fit_in_memory_are_refused_before_allocation(cartpole_model, argv, name, capsys):
    where = (["--dataset", "persim/cartpole/random-v0", "--out", str(cartpole_model.parent / "big")]
             if argv[0] == "train" else ["--model", str(cartpole_model)])
    argv = [*argv[:1 + (argv[0] == "eval")], *where, *argv[1 + (argv[0] == "eval"):]]
    total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    _one_line_refusal(argv, f"persim: error: {name} would need about ", capsys)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"GiB, more than 50% of this machine's {total:.1f} GiB; use a smaller value" in err


def test_a_plan_longer_than_an_episode_is_said_after_every_check_and_before_the_work(cartpole_model, capsys):
    """The seventeenth hostile run: `--horizon 10000` on CartPole (episodes of 200 steps) ran
    without a word. A horizon too large for memory stays a one-line refusal (above)."""
    argv = ["eval", "reward", "--model", str(cartpole_model), "--units", "0", "--episodes", "1",
            "--candidates", "2", "--horizon", "400"]
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert ("persim: warning: --horizon 400 is longer than HeteroCartPole-v0's episodes (200 steps): every "
            "plan looks past the episode's end, at 2x the work of a 200-step horizon") in err
    assert main([*argv[:-1], "200"]) == 0
    assert "warning" not in capsys.readouterr().err


def test_a_training_estimate_counts_a_batchs_activations_not_only_the_weights(cartpole_model):
    """The tenth hostile run: --ensemble 100000 passed (weights: about 5 GiB), then asked the
    allocator for 26 GB of one layer's outputs."""
    from persim_agent import api

    with pytest.raises(ValueError, match=r"ensemble=100000 \(members of rank 5, batch 256, 40 units\) "
                                         r"would need about [0-9.]+ GiB"):
        api.check_ensemble_memory("persim/cartpole/random-v0", ensemble=100000)
    api.check_ensemble_memory("persim/cartpole/random-v0", ensemble=10)


def test_the_memory_check_honours_the_process_address_space_limit(cartpole_model, tmp_path):
    """The tenth hostile run: under `ulimit -v 4000000` a size within half the machine's memory
    passed the check and ended in the allocator's traceback."""
    import resource

    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    argv = ["eval", "reward", "--model", str(cartpole_model), "--units", "0", "--episodes", "1",
            "--candidates", "200000", "--horizon", "100"]
    run = subprocess.run([sys.executable, "-m", "persim_agent", *argv],
                         capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300,
                         preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_AS, (4 * 10**9, 4 * 10**9)))
    assert run.returncode == 2, run.stderr[-500:]
    assert re.fullmatch(r"persim: error: --candidates 200000 with --horizon 100 would need about [0-9.]+ "
                        r"GiB, more than the [0-9.]+ GiB this process may still map \(ulimit -v\); use a "
                        r"smaller value\n", run.stderr), run.stderr[-500:]


@pytest.mark.parametrize("flag, variable", [(["--threads", "50000"], None), ([], "50000"),
                                            (["envs", "--threads", "100000"], None)])
def test_a_thread_count_above_the_cap_is_one_line_not_a_crash(flag, variable):
    cap = max(64, 4 * os.cpu_count())
    env = {k: v for k, v in os.environ.items() if k != "PERSIM_THREADS"}
    env |= {"PERSIM_THREADS": variable} if variable else {}
    argv = flag if flag[:1] == ["envs"] else [*flag, "envs"]
    run = subprocess.run([sys.executable, "-m", "persim_agent", *argv], capture_output=True, text=True,
                         env=env, timeout=300)
    assert run.returncode == 2, (run.returncode, run.stderr[-300:])  # -11 is the segfault
    name, value = ("$PERSIM_THREADS", "'50000'") if variable else ("--threads", flag[-1])
    assert run.stderr == (f"persim: error: {name} must be a positive integer no larger than {cap} "
                          f"(4 per CPU core here, at least 64){' (torch CPU threads)' if variable else ''}, "
                          f"got {value}\n")


def test_a_parameter_named_twice_is_refused(cartpole_model, capsys):
    assert main(["eval", "predict", "--model", str(cartpole_model), "--params", "force=5,force=6"]) == 2
    assert "--params names 'force' twice" in capsys.readouterr().err


def test_a_second_policy_training_on_the_same_out_is_refused(cartpole_model, tmp_path, capsys):
    from persim_core.files import exclusive_lock

    out = tmp_path / "p.zip"
    with exclusive_lock(out.with_name(".persim-train.lock"), "held"):
        assert main(["policy", "train", "--model", str(cartpole_model), "--units", "0", "--algo", "ppo",
                     "--steps", "64", "--out", str(out)]) == 2
    assert "is in use by another process" in capsys.readouterr().err and not out.exists()


def test_the_learned_env_names_a_bad_unit_or_model(cartpole_model):
    import gymnasium as gym

    import persim_agent  # noqa: F401  (registers PersonalizedSim-v0)

    for unit in ("x", 1.5, True):
        with pytest.raises(ValueError, match=rf"units must be an integer unit id \(0\.\.39\), "
                                             rf"got \[{re.escape(repr(unit))}\]"):
            gym.make("PersonalizedSim-v0", model=str(cartpole_model), unit=unit)
    with pytest.raises(ValueError, match="unknown unit 1000000: this simulator has units 0..39"):
        gym.make("PersonalizedSim-v0", model=str(cartpole_model), unit=10**6)
    with pytest.raises(ValueError, match="model must be a simulator directory .* got None"):
        gym.make("PersonalizedSim-v0", model=None, unit=0)


def test_a_summary_that_is_a_fifo_or_a_device_is_refused_not_read(cartpole_model, tmp_path, capsys):
    """Reading a FIFO blocked forever and /dev/zero filled memory; both are one line now."""
    for name, make in (("fifo", os.mkfifo), ("zero", lambda p: os.symlink("/dev/zero", p))):
        model = tmp_path / name
        model.mkdir()
        shutil.copy(cartpole_model / "simulator.pt", model)
        make(model / "simulator.json")
        assert main(["check", "--model", str(model)]) == 2
        err = capsys.readouterr().err
        assert "simulator.json is not a regular file" in err and len(err.strip().splitlines()) == 1


def test_an_agents_file_too_large_to_build_is_refused_before_its_units_are_checked(tmp_path, capsys):
    """The twenty-fifth hostile run: a 60 MB agents file had every unit checked (a minute, more than
    1 GiB) before the memory refusal its size alone decides; the last unit here is invalid, and the
    size is what is refused."""
    from persim_gym import datasets

    memory = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    n = int(0.5 * memory / datasets._bytes_per_episode("HeteroCartPole-v0")) + 1
    if n > 1_500_000:   # the file would pass the 64 MiB cap on JSON files
        pytest.skip(f"{memory / 2**30:.0f} GiB of memory: the file that overfills it is too large")
    agents = tmp_path / "agents.json"
    agents.write_text("[" + '{"force": 3.0, "length": 0.5}, ' * (n - 1) + '{"force": "x"}]')
    _one_line_refusal(["data", "build", "--env", "HeteroCartPole-v0", "--policy", "random", "--agents-file",
                       str(agents), "--dataset", "persim/cartpole/big-v0"],
                      f"agents file {str(agents)!r} ({n} units) would need about", capsys)


def test_a_fifo_in_place_of_a_file_persim_reads_is_one_line_not_a_wait(tmp_path, monkeypatch, capsys):
    """An agents file or a dataset's metadata.json that is a FIFO blocked forever."""
    os.mkfifo(tmp_path / "agents.json")
    assert main(["data", "build", "--env", "HeteroCartPole-v0", "--policy", "random", "--agents-file",
                 str(tmp_path / "agents.json"), "--dataset", "persim/cartpole/fifo-v0"]) == 2
    assert "agents.json is not a regular file" in capsys.readouterr().err
    root = tmp_path / "root"
    (root / "persim" / "cartpole" / "fifo-v0" / "data").mkdir(parents=True)
    os.mkfifo(root / "persim" / "cartpole" / "fifo-v0" / "data" / "metadata.json")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    for argv in (["data", "list"], ["data", "info", "--dataset", "persim/cartpole/fifo-v0"]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert "metadata.json is not a regular file" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("name", ["a" * 300, "a" * 211])
def test_a_dataset_id_too_long_for_its_build_directory_is_refused_first(tmp_path, monkeypatch, capsys, name):
    """211: the twenty-second hostile run, an id whose build fitted and whose card's kept copy
    (`data card --force`) did not."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    assert main(["data", "build", "--env", "HeteroCartPole-v0", "--policy", "random", "--agents", "5",
                 "--dataset", f"persim/cartpole/{name}-v0"]) == 2
    err = capsys.readouterr().err
    assert (f"is {len(name) + 19} bytes; at most 222 are allowed (its build directory and its card's kept "
            f"copy add up to 33") in err
    assert list(tmp_path.iterdir()) in ([], [tmp_path / ".persim-lock-none"]) or not any(
        p.name.startswith(".persim-build") for p in tmp_path.iterdir())


def test_a_validation_share_that_leaves_nothing_to_train_on_is_refused(cartpole_model, tmp_path, capsys):
    assert main(["train", "--dataset", "persim/cartpole/random-v0", "--out", str(tmp_path / "m"),
                 "--val-fraction", "0.999999"]) == 2
    err = capsys.readouterr().err
    assert "val_fraction=0.999999 leaves none of the dataset's" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "m" / "simulator.pt").exists()


@pytest.mark.parametrize("field, value, allowed", [
    ("beta", float("inf"), r"\[0, 10\]"), ("decay", float("inf"), r"\[1, 1000\]"),
    ("init_std", 1e308, r"\[0, 1000\]"), ("alpha", float("nan"), r"\[0, 1\)")])
def test_a_planner_setting_out_of_range_names_its_flag_and_a_finite_range(field, value, allowed):
    """'must be a number in [0, inf], got inf' refused what it said was allowed; 1e308 overflowed."""
    from persim_agent.planning import planner_settings

    flag = "--" + field.replace("_", "-")
    with pytest.raises(ValueError, match=rf"ICEMSettings\.{field} \({flag}\) must be a finite number in "
                                         rf"{allowed}, got {re.escape(repr(value))}"):
        planner_settings(False, "icem", **{field: value})


def test_tensorboard_dir_is_checked_before_training(tmp_path, capsys):
    (tmp_path / "file").write_text("keep")
    for tb, message in ((tmp_path / "file", "--tensorboard"), (tmp_path / ("t" * 300), "is 300 bytes")):
        assert main(["train", "--dataset", "persim/cartpole/random-v0", "--out", str(tmp_path / "m"),
                     "--tensorboard", str(tb)]) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1
    assert (tmp_path / "file").read_text() == "keep" and not (tmp_path / "m").exists()


_READ_ONLY = """
set -e
mount -t tmpfs -o size=4m tmpfs "$1"
cp -r "$2" "$1/m"
cp -r "$2" "$1/g"
sed -i 's/"kind": "persim"/"kind": "x"/' "$1/m/simulator.json"
mount -o remount,ro "$1"
set +e
for cmd in "check --model $1/m --repair" "latent fit --model $1/g"; do
    "$3" -c "import sys; from persim_cli import main; sys.exit(main())" $cmd 2>&1 | tail -n 3
    echo "rc=${PIPESTATUS[0]}"
done
"""


def test_a_read_only_model_folder_is_one_line_before_the_work(cartpole_model, tmp_path):
    """check --repair and latent fit write beside the weights: EROFS was a traceback after the fit."""
    if shutil.which("unshare") is None:
        pytest.skip("no unshare(1) to mount a private tmpfs")
    (tmp_path / "ro").mkdir()
    (tmp_path / "ro.sh").write_text(_READ_ONLY)
    p = subprocess.run(["unshare", "--user", "--map-root-user", "--mount", "bash", str(tmp_path / "ro.sh"),
                        str(tmp_path / "ro"), str(cartpole_model), sys.executable],
                       capture_output=True, text=True, timeout=300, cwd=REPO,
                       env={**os.environ, "PYTHONPATH": str(REPO)})
    if "mount" in p.stderr and "rc=" not in p.stdout:
        pytest.skip(f"cannot mount a tmpfs here: {p.stderr.strip()}")
    out = p.stdout.strip().splitlines()
    assert len(out) == 4 and out[1] == out[3] == "rc=2", (out, p.stderr[-500:])
    for line in (out[0], out[2]):
        assert line.startswith("persim: error: --model ") and "cannot write" in line, out


def test_scored_steps_beyond_the_episode_limit_are_refused(cartpole_model, capsys):
    """300 was reported as '300 scored steps' of 200-step episodes; 100000 stepped finished envs."""
    assert main(["eval", "predict", "--model", str(cartpole_model), "--scored-steps", "300"]) == 2
    assert "scored steps (--scored-steps, horizon) must be at most 191: HeteroCartPole-v0's episodes " \
           "end at 200 steps, 9 of them the warm-up; got 300" in capsys.readouterr().err


def test_policy_train_keeps_a_policy_without_force_and_train_leaves_no_empty_out(
        cartpole_model, tmp_path, capsys):
    (tmp_path / "p").mkdir()
    (tmp_path / "p" / "policy.zip").write_bytes(b"an earlier policy")
    assert main(["policy", "train", "--model", str(cartpole_model), "--units", "0", "--algo", "ppo",
                 "--steps", "64", "--out", str(tmp_path / "p")]) == 2
    assert "already holds a policy (policy.zip); pass --force" in capsys.readouterr().err
    assert (tmp_path / "p" / "policy.zip").read_bytes() == b"an earlier policy"
    assert main(["train", "--dataset", "persim/cartpole/random-v0", "--out", str(tmp_path / "m"),
                 "--lr", "nan"]) == 2
    assert "lr must be a finite number > 0 and at most 1e6, got nan" in capsys.readouterr().err
    for lr in ("inf", "1e300"):   # the seventeenth run: 1e300 began training and diverged at batch 1
        assert main(["train", "--dataset", "persim/cartpole/random-v0", "--out", str(tmp_path / "m"),
                     "--lr", lr]) == 2
        assert f"lr must be a finite number > 0 and at most 1e6, got {float(lr)!r}" in capsys.readouterr().err
    assert not (tmp_path / "m").exists()


def test_policy_train_refuses_a_model_folder_as_out_and_unknown_eval_units_before_training(
        cartpole_model, tmp_path, capsys):
    """--out MODEL/simulator.zip (the deprecated spelling) wrote its card over MODEL/simulator.json;
    an unknown --eval-units was refused after the whole training, leaving a card-less policy."""
    m = tmp_path / "m"
    shutil.copytree(cartpole_model, m)
    summary = (m / "simulator.json").read_bytes()
    for out in (m / "simulator.zip", m):
        assert main(["policy", "train", "--model", str(m), "--units", "0", "--algo", "ppo", "--steps", "64",
                     "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert "holds a simulator (simulator.pt); a policy's files there could replace the model's" in err
    assert (m / "simulator.json").read_bytes() == summary and not (m / "simulator.zip").exists()
    (tmp_path / "d").mkdir()     # the other order: a policy card named simulator.json
    (tmp_path / "d" / "simulator.json").write_text('{"algo": "ppo"}')
    assert main(["train", "--dataset", "persim/cartpole/random-v0", "--out", str(tmp_path / "d")]) == 2
    assert "holds a simulator.json but no simulator.pt" in capsys.readouterr().err
    assert (tmp_path / "d" / "simulator.json").read_text() == '{"algo": "ppo"}'
    out = tmp_path / "p"
    assert main(["policy", "train", "--model", str(m), "--units", "0", "--algo", "ppo", "--steps", "64",
                 "--eval-units", "999", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "eval_units (--eval-units): " in err and "999" in err and err.count("\n") == 1
    assert not out.exists()
    # the eighteenth hostile run: --units 999 was named eval_units, a flag not given
    assert main(["policy", "train", "--model", str(m), "--units", "999", "--algo", "ppo", "--steps", "64",
                 "--out", str(out)]) == 2
    assert "persim: error: units (--units): " in capsys.readouterr().err
    # ... and --plot DIR/ of a missing folder asked for a name ending in .png
    assert main(["eval", "predict", "--model", str(m), "--plot", str(tmp_path / "nowhere") + "/"]) == 2
    assert "nowhere/: no such folder; create it" in capsys.readouterr().err


@pytest.mark.parametrize("flag", ["--json", "--plot"])
def test_an_output_under_a_dangling_link_is_refused_before_the_work(cartpole_model, tmp_path, capsys, flag):
    """The whole evaluation ran, then mkdir met the link: '[Errno 17] File exists', no flag named."""
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere" / "new")
    out = tmp_path / "dangling" / ("out.json" if flag == "--json" else "p.png")
    assert main(["eval", "predict", "--model", str(cartpole_model), "--units", "0", "--episodes", "2",
                 flag, str(out)]) == 2
    err = capsys.readouterr().err
    assert f"{flag} {out}: {tmp_path / 'dangling'} is a link to {tmp_path / 'nowhere' / 'new'}, which " \
           f"does not exist" in err and err.count("\n") == 1
    assert "RMSE" not in capsys.readouterr().out and not (tmp_path / "nowhere").exists()


def test_api_sizes_and_shapes_are_refused_by_name():
    """gym.make_vec's max_episode_steps (-1 and 0.5 truncated every step, NaN never), SimVecEnv's
    num_envs (10**10 ran out of memory) and a preset's layer widths (errors deep in torch)."""
    import gymnasium as gym

    import persim_agent

    for bad in (-1, 0, 0.5, float("nan")):
        with pytest.raises(ValueError, match=rf"max_episode_steps must be a positive integer or None "
                                             rf"\(the family's 200\), got {re.escape(repr(bad))}"):
            gym.make_vec("HeteroCartPole-v0", num_envs=2, max_episode_steps=bad)
    for bad in ((-1,), (0,), (2.5,), ()):
        with pytest.raises(ValueError, match="state_hidden must be a non-empty tuple of layer widths"):
            persim_agent.preset("HeteroCartPole-v0", state_hidden=bad)


def test_a_library_error_of_many_lines_is_printed_as_one(cartpole_model, tmp_path, capsys, monkeypatch):
    """SB3's distributions raise ValueErrors that print the refused tensors (66 lines seen by the
    hostile run, from a crafted checkpoint); the error is injected here where that one was."""
    from persim_agent import policy_training

    def many_lines(*args, **kwargs):
        raise ValueError("Expected parameter loc of shape (1, 2) to satisfy the constraint Real(), "
                         "but found invalid values:\ntensor([[nan, nan],\n        [nan, nan]])")
    monkeypatch.setattr(policy_training, "train_in_simulator", many_lines)
    assert main(["policy", "train", "--model", str(cartpole_model), "--units", "0", "--algo", "ppo",
                 "--steps", "64", "--out", str(tmp_path / "p")]) == 2
    assert capsys.readouterr().err == ("persim: error: Expected parameter loc of shape (1, 2) to satisfy the "
                                       "constraint Real(), but found invalid values (and 2 more lines)\n")


def test_a_report_replaces_no_weights_card_or_dataset_file(tmp_path, monkeypatch, capsys):
    """The eighth hostile run pointed --json and --plot at a model's simulator.pt (weights became
    448 bytes of JSON, exit 0), at a dataset's main_data.hdf5, and put --tensorboard and data
    card's --out inside a dataset: each is refused before the work, the file kept."""
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    data = root / "persim" / "cartpole" / "random-v0" / "data"
    data.mkdir(parents=True)
    model, policy = tmp_path / "m", tmp_path / "p"
    cards = tmp_path / "cards"
    for d, names in ((model, ["simulator.pt", "simulator.json"]),
                     (policy, ["policy.zip", "policy.json", "policy.ckpt.json", "policy.ckpt.pt"]),
                     (data, ["main_data.hdf5", "metadata.json"]), (cards, ["d-v0.md", "d-v0.json"])):
        d.mkdir(exist_ok=True)
        for n in names:
            (d / n).write_bytes(b"kept")
    cases = [
        (["eval", "predict", "--model", str(model), "--json", str(model / "simulator.pt")],
         "--json writes a .json file; give a name ending in .json"),
        (["eval", "predict", "--model", str(model), "--plot", str(model / "simulator.pt")],
         "--plot writes a .png file; give a name ending in .png"),
        (["eval", "reward", "--model", str(model), "--json", str(model / "simulator.json")],
         "simulator.json is a model's own file; give another name"),
        (["eval", "reward", "--model", str(model), "--json", str(policy / "policy.json")],
         f"it is the card of the policy {policy / 'policy.zip'}"),
        # the tenth: an interrupted policy training's state (its --resume was then refused)
        (["eval", "predict", "--model", str(model), "--json", str(policy / "policy.ckpt.json")],
         "the name of an interrupted training's state, which --resume reads"),
        (["eval", "reward", "--model", str(model), "--json", str(cards / "d-v0.json")],
         f"it is the card beside {cards / 'd-v0.md'}"),
        (["eval", "reward", "--model", str(model), "--json", str(data / "metadata.json")],
         "is inside the Minari datasets root"),
        (["train", "--dataset", "persim/cartpole/random-v0", "--out", str(tmp_path / "o"),
          "--tensorboard", str(data.parent / "tb")],
         f"--tensorboard {data.parent / 'tb'} is inside the Minari datasets root"),
        (["data", "card", "--dataset", "persim/cartpole/random-v0", "--out", str(data)],
         "is inside the Minari datasets root")]
    for argv, message in cases:
        _one_line_refusal(argv, message, capsys)
    assert all(f.read_bytes() == b"kept" for d in (model, policy, data, cards) for f in d.iterdir())
    assert not (data / "cards").exists() and not (data.parent / "tb").exists()


def test_a_policy_and_a_model_training_share_their_folders_lock(cartpole_model, tmp_path, capsys):
    """`persim train --out m` and `policy train --out m/simulator.zip` at once both exited 0, the
    policy's card over the model's simulator.json: they took different locks."""
    from persim_core.files import exclusive_lock

    m = tmp_path / "m"
    with exclusive_lock(m / ".persim-train.lock", "held"):   # persim train --out m, running
        assert main(["policy", "train", "--model", str(cartpole_model), "--units", "0", "--algo", "ppo",
                     "--steps", "64", "--out", str(m / "simulator.zip")]) == 2
    warning, error = capsys.readouterr().err.strip().splitlines()   # the deprecated spelling's warning
    assert "is in use by another process" in error and sorted(p.name for p in m.iterdir()) == []


def test_behaviour_train_replaces_a_policy_only_with_force_and_holds_a_lock(tmp_path, capsys):
    from persim_core.files import exclusive_lock
    from persim_gym.policies import policy_path

    target = policy_path("HeteroCartPole-v0", 0, tmp_path)
    target.parent.mkdir(parents=True)
    target.write_bytes(b"kept")
    argv = ["behaviour", "train", "--env", "HeteroCartPole-v0", "--which", "0", "--out", str(tmp_path)]
    _one_line_refusal(argv, f"already holds the policy {target}; pass --force to replace it", capsys)
    with exclusive_lock(tmp_path / ".persim-train.lock", "held"):
        _one_line_refusal([*argv, "--force"], "is in use by another process", capsys)
    assert target.read_bytes() == b"kept"


def test_bad_input_paths_and_variables_are_one_line(cartpole_model, tmp_path, monkeypatch, capsys):
    """The eighth hostile run's tracebacks and unclear lines: a name too long for the file system,
    a link loop or a path through a file as an input; a newline or a link loop in
    $MINARI_DATASETS_PATH; an unknown $PERSIM_BACKEND."""
    loop = tmp_path / "loop"
    loop.symlink_to(loop)
    (tmp_path / "file").write_text("x")
    for path, why in (("n" * 300, "File name too long"), (str(loop), "Too many levels of symbolic links"),
                      (str(tmp_path / "file" / "a.json"), "Not a directory")):
        _one_line_refusal(["data", "build", "--env", "HeteroCartPole-v0", "--policy", "random",
                           "--agents-file", path], f"{path}: {why}", capsys)
        _one_line_refusal(["check", "--model", path], f"{path}", capsys)
    (tmp_path / "a\nb").write_text("a file, not a folder")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "a\nb"))
    _one_line_refusal(["data", "list"], "a\\nb is not a directory", capsys)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(loop))
    _one_line_refusal(["data", "list"], f"$MINARI_DATASETS_PATH {loop} is a link that leads nowhere", capsys)
    monkeypatch.delenv("MINARI_DATASETS_PATH")
    monkeypatch.setenv("PERSIM_BACKEND", "bogus")
    _one_line_refusal(["eval", "predict", "--model", str(cartpole_model), "--units", "0", "--episodes", "1",
                       "--json", str(tmp_path / "p.json")], "$PERSIM_BACKEND: backend must be one of", capsys)


def test_the_learned_env_names_an_impossible_thread_count_or_device(cartpole_model):
    """threads=10**6 made torch segfault (exit 139); cuda:7 was blamed on the model's file."""
    import gymnasium as gym

    with pytest.raises(ValueError, match=r"threads must be an integer in 1\.\.\d+ or None"):
        gym.make("PersonalizedSim-v0", model=str(cartpole_model), unit=0, threads=10**6)
    with pytest.raises(ValueError, match=r"device 'cuda:7' asked for but"):
        gym.make("PersonalizedSim-v0", model=str(cartpole_model), unit=0, device="cuda:7")


# ------------------------------------------------------------------ ninth hostile run
def test_an_os_error_at_the_end_is_one_line_not_a_traceback(cartpole_model, tmp_path, monkeypatch, capsys):
    """An immutable simulator.json (EPERM) under check --repair ended in a traceback."""
    import shutil

    m = tmp_path / "m"
    shutil.copytree(cartpole_model, m)
    summary = (m / "simulator.json").read_text()
    (m / "simulator.json").write_text(summary.replace('"kind": "persim"', '"kind": "pooled"'))

    def immutable(*args, **kwargs):
        raise PermissionError(1, "Operation not permitted", str(m / "simulator.json"))
    monkeypatch.setattr(os, "link", immutable)
    assert main(["check", "--model", str(m), "--repair"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Operation not permitted" in err[0] and "simulator.json" in err[0], err


def test_reproduce_refuses_a_link_inside_its_out_and_a_second_run(tmp_path, capsys):
    from persim_core.files import exclusive_lock

    out, elsewhere = tmp_path / "R", tmp_path / "elsewhere"
    out.mkdir()
    elsewhere.mkdir()
    (out / "models").symlink_to(elsewhere)
    _one_line_refusal(["reproduce", "--env", "HeteroCartPole-v0", "--out", str(out)],
                      f"{out / 'models'} is a symbolic link inside {out}", capsys)
    (out / "models").unlink()
    with exclusive_lock(out / ".persim-train.lock", "held"):
        _one_line_refusal(["reproduce", "--env", "HeteroCartPole-v0", "--out", str(out)],
                          "is in use by another process", capsys)
    assert not list(elsewhere.iterdir())


def test_reproduce_and_a_training_never_write_one_model_folder_together(tmp_path, capsys, monkeypatch):
    """The twenty-second hostile run: reproduce locked only its --out, so a `persim train --out
    OUT/models/random-persim` ran beside it, both exit 0, each replacing the other's model."""
    from persim_agent import reproduce
    from persim_core.files import exclusive_lock

    out = tmp_path / "R"
    folder = out / "models" / "random-persim"
    with exclusive_lock(folder / ".persim-train.lock", "held"):     # a training writing there
        _one_line_refusal(["reproduce", "--env", "HeteroCartPole-v0", "--out", str(out)],
                          f"{folder} (a training writing there) is in use by another process", capsys)
    assert not (out / "results.json").exists()
    during = []

    def run_a_training_meanwhile(*args):   # reproduce's work, its model folders held
        during.append(main(["train", "--dataset", "persim/cartpole/random-v0", "--out", str(folder),
                            "--epochs", "1", "--force"]))
        return out / "report.md"
    monkeypatch.setattr(reproduce, "_reproduce", run_a_training_meanwhile)
    reproduce.reproduce("HeteroCartPole-v0", "quick", out, progress=False)
    assert during == [2] and "is in use by another process" in capsys.readouterr().err
    assert not (folder / "simulator.pt").exists()


def test_latent_fit_replaces_a_map_only_with_force_and_checks_its_flags_first(
        cartpole_model, tmp_path, capsys):
    import shutil

    from persim_core.files import exclusive_lock

    m = tmp_path / "m"
    shutil.copytree(cartpole_model, m)
    (m / "latent.pt").write_bytes(b"kept")
    _one_line_refusal(["latent", "fit", "--model", str(m)], "already holds a covariate map (latent.pt); "
                      "pass --force to replace it", capsys)
    with exclusive_lock(m / ".persim-train.lock", "held"):
        _one_line_refusal(["latent", "fit", "--model", str(m), "--force"], "is in use by another process",
                          capsys)
    assert (m / "latent.pt").read_bytes() == b"kept"
    for bad in ("0", "-1", "1.5", "nan", "inf"):
        with pytest.raises(SystemExit):
            main(["latent", "fit", "--model", str(m), "--fraction", bad])
        assert "argument --fraction: must be a number in (0, 1]" in capsys.readouterr().err


def test_repair_of_another_file_than_the_folders_simulator_is_refused(cartpole_model, tmp_path, capsys):
    """check --repair --model DIR/other.pt rewrote DIR's summary and training.csv from other.pt."""
    import shutil

    import torch

    from persim_agent import load_model

    m = tmp_path / "m"
    shutil.copytree(cartpole_model, m)
    other = load_model(m)
    with torch.no_grad():
        other.model.unit_table += 0.5       # another model's weights
    shutil.copy(other.save(tmp_path / "o"), m / "other.pt")
    before = {p.name: p.read_bytes() for p in m.iterdir()}
    _one_line_refusal(["check", "--model", str(m / "other.pt"), "--repair"],
                      "--repair re-summarises a model folder's simulator.pt", capsys)
    assert {p.name: p.read_bytes() for p in m.iterdir()} == before


def test_the_python_api_refuses_non_finite_states_and_names_a_count_mismatch(cartpole_model):
    import numpy as np

    from persim_agent import latent, load_model

    sim = load_model(cartpole_model)
    for bad in (np.nan, np.inf):
        with pytest.raises(ValueError, match="obs must be finite numbers; row 0 is not"):
            sim.rollout([3], np.full((1, 4), bad, np.float32), np.ones((1, 5), np.int64))
    with pytest.raises(ValueError, match=r"got \[3, 4\] \(2 ids for 1 states\)"):
        sim.rollout([3, 4], np.zeros((1, 4), np.float32), np.ones((1, 5), np.int64))
    with pytest.raises(ValueError, match="a covariate map is fitted on at least 2 units; this simulator "
                                         "has 1"):
        latent.fit_covariate_map(sim, exclude=tuple(range(1, len(sim.units))))
    keep = tuple(range(8, len(sim.units)))   # 8 units to fit on: the least fraction said is accepted
    with pytest.raises(ValueError, match="fraction 0.18 of 8 units leaves fewer than the 2 .* give at least "
                                         "0.1875$"):
        latent.fit_covariate_map(sim, fraction=0.18, exclude=keep)
    assert len(latent.fit_covariate_map(sim, fraction=0.1875, exclude=keep).train_units) == 2


def test_params_on_a_model_without_agent_factors_says_so(tmp_path, monkeypatch, capsys):
    """It advised `persim latent fit`, which then refused a pooled model in turn."""
    from persim_agent import api
    from persim_gym import datasets

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    datasets.build("HeteroCartPole-v0", "random", 5, progress=False)
    sim = api.fit(datasets.load_transitions("persim/cartpole/random-v0"), "pooled", progress=False,
                  epochs=1, ensemble=1, dataset_id="persim/cartpole/random-v0")
    sim.save(tmp_path / "pooled")
    _one_line_refusal(["eval", "predict", "--model", str(tmp_path / "pooled"), "--params", "force=7.5"],
                      "--params: a pooled simulator has no agent factors", capsys)


def test_a_warning_is_one_line_as_errors_are(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    agents = tmp_path / "agents.json"
    agents.write_text('[{"force": 25, "length": 0.5}, {"force": 10, "length": 0.5}]')
    assert main(["data", "build", "--env", "HeteroCartPole-v0", "--policy", "random",
                 "--agents-file", str(agents), "--dataset", "persim/cartpole/warned-v0"]) == 0
    warned = [line for line in capsys.readouterr().err.splitlines() if "force" in line]
    # Python's own format is two lines: "FILE:LINE: OutOfTrainingRangeWarning: ..." and the source
    line = ("persim: warning: parameter 'force' of HeteroCartPole-v0 = 25 is outside the training range "
            "[2, 18]: the offline datasets hold no agent like this")
    assert warned and set(warned) == {line}   # above the progress bar, never on its line


def test_a_reader_that_leaves_early_gets_no_traceback_and_the_files_are_written(cartpole_model, tmp_path):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    js, png = tmp_path / "r.json", tmp_path / "r.png"
    for argv in (["envs"], ["eval", "predict", "--model", str(cartpole_model), "--units", "0", "--episodes",
                            "2", "--json", str(js), "--plot", str(png)]):
        run = subprocess.Popen([sys.executable, "-m", "persim_agent", *argv], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, env=env, cwd=tmp_path)
        run.stdout.close()          # `persim ... | head -c1`: the reader is gone before the table
        err = run.stderr.read().decode()
        assert run.wait(timeout=120) == 141 and "Error" not in err and "persim:" not in err, err   # as `cat`
    assert json.loads(js.read_text())["units"][0]["unit"] == 0 and png.stat().st_size > 1000


@pytest.mark.parametrize("flags, message", [
    (["--val-fraction", "0", "--patience", "1"],
     "--patience 1 stops on the validation error, and val_fraction 0 holds no validation set out"),
    (["--select-rank", "--rank", "3"], "--rank 3 and --select-rank: the rank is either given or chosen"),
    (["--kind", "cadm", "--select-rank"], "--select-rank chooses the tensor rank of persim and pooled "
                                          "models; a cadm model has none"),
    (["--kind", "cadm", "--width", "64"], "--width 64 sets the tensor model's factor networks (--kind "
                                          "persim or pooled); --kind cadm has CaDM's networks"),
    (["--kind", "cadm-pets", "--loss-steps", "2"], "--loss-steps 2 sets the tensor model's training loss "
                                                   "(--kind persim or pooled); --kind cadm-pets trains on "
                                                   "CaDM's own loss"),
    (["--kind", "cadm", "--val-steps", "30"], "--val-steps 30 sets the tensor model's validation error "
                                              "(--kind persim or pooled); --kind cadm trains on CaDM's own"),
    (["--val-fraction", "0", "--val-steps", "30"],
     "--val-steps 30 sets the validation error, and val_fraction 0 holds no validation set out"),
    (["--kind", "cadm", "--snapshots", "2"], "--snapshots 2 sets the tensor model's members"),
    (["--snapshots", "2", "--lr-schedule", "step", "--val-fraction", "0"],
     "--snapshots 2 keeps each cosine cycle's last weights: give --lr-schedule cosine and --val-fraction 0"),
    (["--snapshots", "2", "--lr-schedule", "cosine", "--val-fraction", "0"],   # --epochs 1
     "snapshots=2 cycles need a whole number of epochs each, and epochs=1 is not a multiple of 2"),
    (["--val-fraction", "0.2", "--val-steps", "100000"], "val_steps=100000 is more than the dataset's"),
    (["--val-fraction", "0.2", "--val-steps", "200"],
     "val_steps=200: the dataset's episodes hold no 200 consecutive transitions"),
    # the twenty-third hostile run: an OverflowError traceback
    (["--val-fraction", "0.2", "--val-steps", "9223372036854775808"],
     "val_steps=9223372036854775808 is more than the dataset's")])
def test_train_flags_that_would_be_ignored_are_refused_before_the_work(cartpole_model, tmp_path, capsys,
                                                                       flags, message):
    """The tenth hostile run: each trained with exit 0 (or named a --rank never given, late)."""
    out = tmp_path / "o"
    _one_line_refusal(["train", "--dataset", "persim/cartpole/random-v0", "--out", str(out), "--epochs", "1",
                       *flags], message, capsys)
    assert not out.exists()


def test_repair_says_what_it_kept_and_keeps_a_linked_summary_as_a_link(cartpole_model, tmp_path, capsys):
    """The twelfth hostile run: a summary that was a link (or missing) was reported "kept beside
    it", and nothing was kept."""
    model = tmp_path / "m"
    shutil.copytree(cartpole_model, model)
    victim = tmp_path / "victim.json"
    victim.write_text((model / "simulator.json").read_text().replace('"kind": "persim"', '"kind": "x"'))
    (model / "simulator.json").unlink()
    (model / "simulator.json").symlink_to(victim)
    assert main(["check", "--model", str(model), "--repair"]) == 0
    kept = next(model.glob("simulator.json.replaced-*"))
    assert f"the old one kept as {kept.name}" in capsys.readouterr().out
    assert kept.is_symlink() and os.readlink(kept) == str(victim) and "x" in victim.read_text()
    (model / "simulator.json").unlink()
    assert main(["check", "--model", str(model), "--repair"]) == 0
    assert "simulator.json written from simulator.pt, where there was none" in capsys.readouterr().out


def test_a_batch_larger_than_the_dataset_is_named_not_clamped_silently(cartpole_model, tmp_path, capsys):
    """The twelfth run's minor observation: `--batch-size 10^9` trained without a word."""
    assert main(["train", "--dataset", "persim/cartpole/random-v0", "--out", str(tmp_path / "o"),
                 "--epochs", "1", "--ensemble", "1", "--batch-size", "1000000000"]) == 0
    err = capsys.readouterr().err
    assert "persim: warning: --batch-size 1000000000 is more than the dataset's" in err
    assert "transitions: each gradient step takes all of them" in err
    # the eighteenth hostile run: the CaDM kinds said nothing
    for kind in ("cadm", "cadm-pets"):
        assert main(["train", "--dataset", "persim/cartpole/random-v0", "--out", str(tmp_path / kind),
                     "--kind", kind, "--epochs", "1", "--batch-size", "1000000000"]) == 0
        err = capsys.readouterr().err
        assert "persim: warning: --batch-size 1000000000 is more than the dataset's" in err


def test_repair_waits_for_no_training_it_refuses_one_in_progress(cartpole_model, tmp_path, capsys):
    """The twelfth run's minor observation: `check --repair` took no lock, so it could write a
    summary beside weights a training was replacing."""
    from persim_core.files import exclusive_lock

    model = tmp_path / "m"
    shutil.copytree(cartpole_model, model)
    (model / "simulator.json").unlink()
    with exclusive_lock(model / ".persim-train.lock", "held"):   # persim train --out m --force, running
        assert main(["check", "--model", str(model), "--repair"]) == 2
    assert "is in use by another process" in capsys.readouterr().err
    assert not (model / "simulator.json").exists()
    assert main(["check", "--model", str(model), "--repair"]) == 0


# ------------------------------------------------------------------ twenty-fourth hostile run
def test_train_out_named_like_a_weights_file_is_the_folder_that_holds_them(cartpole_model, tmp_path, capsys):
    """F1: ``--out m.pt`` trained every epoch, then refused: the folder it made was taken for the
    weights file."""
    out = tmp_path / "m_x.pt"
    assert main(["train", "--dataset", "persim/cartpole/random-v0", "--out", str(out), "--epochs", "1"]) == 0
    assert (out / "simulator.pt").is_file() and PersonalizedSimulator.load(out).members == 5


@pytest.mark.parametrize("node", ["dir", "fifo"])
def test_a_behaviour_policys_card_place_is_checked_before_it_trains(tmp_path, capsys, node):
    """F2: a directory or FIFO at the card's name was refused after the training, leaving a zip
    without its card."""
    folder = tmp_path / "bp" / "cartpole"
    folder.mkdir(parents=True)
    card = folder / "train-agent-0.json"
    card.mkdir() if node == "dir" else os.mkfifo(card)
    _one_line_refusal(["behaviour", "train", "--env", "HeteroCartPole-v0", "--which", "0", "--steps", "2000",
                       "--out", str(tmp_path / "bp")], f"{card} is a ", capsys)
    assert sorted(p.name for p in folder.iterdir()) == ["train-agent-0.json"]


def test_a_users_file_at_a_policys_card_name_is_kept_without_force(cartpole_model, tmp_path, capsys):
    """The twenty-fifth hostile run: a report at ``DIR/policy.json`` or ``X.json`` beside
    ``--out X.zip``, and notes at a behaviour policy's card, were replaced by the policy's card."""
    for out, card in ((tmp_path / "pt", tmp_path / "pt" / "policy.json"),
                      (tmp_path / "exp" / "run1.zip", tmp_path / "exp" / "run1.json")):
        card.parent.mkdir(parents=True)
        card.write_text('{"my": "report"}')
        assert main(["policy", "train", "--model", str(cartpole_model), "--units", "0", "--algo", "ppo",
                     "--steps", "512", "--episodes", "2", "--out", str(out)]) == 2
        out_text, err = capsys.readouterr()   # (and --out X.zip's deprecation warning)
        assert out_text == "" and "persim: error: " in err and err.count("persim: error") == 1
        assert f"already holds {card.name}, which the policy's card would replace; pass --force" in err
        assert [p.name for p in card.parent.iterdir()] == [card.name] and "report" in card.read_text()
    notes = tmp_path / "bp" / "cartpole" / "train-agent-0.json"
    notes.parent.mkdir(parents=True)
    notes.write_text('{"my": "notes"}')
    _one_line_refusal(["behaviour", "train", "--env", "HeteroCartPole-v0", "--which", "0", "--steps", "2000",
                       "--out", str(tmp_path / "bp")], f"already holds the policy {notes}; pass --force",
                      capsys)
    assert [p.name for p in notes.parent.iterdir()] == [notes.name] and "notes" in notes.read_text()


def test_a_policys_card_place_is_checked_before_it_trains(cartpole_model, tmp_path, capsys):
    """F3: a directory at ``--out DIR``'s policy.json was refused after training and evaluation."""
    (tmp_path / "pt" / "policy.json").mkdir(parents=True)
    _one_line_refusal(["policy", "train", "--model", str(cartpole_model), "--units", "0", "--algo", "ppo",
                       "--steps", "512", "--episodes", "2", "--out", str(tmp_path / "pt")],
                      "policy.json is a directory", capsys)
    assert [p.name for p in (tmp_path / "pt").iterdir()] == ["policy.json"]
