"""Ray backend: the same datasets (SHA-256) and returns as serial, also when a worker is killed
in the middle of a build. One local Ray cluster (2 CPUs) for the module."""

import os
import signal
import threading
import time
from pathlib import Path

import pytest

from persim_agent import api, decisions
from persim_agent.planning import RandomShootingSettings
from persim_agent.cli import main
from persim_gym import datasets
from persim_core.backend import run_tasks

ray = pytest.importorskip("ray", reason="the ray extra is not installed (pip install 'persim[ray]')")


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    mp.setenv("MINARI_DATASETS_PATH", str(tmp_path_factory.mktemp("minari")))
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield
    ray.shutdown()
    mp.undo()


def _busy_workers() -> list[int]:
    """PIDs of Ray workers running one of our tasks (their process title is ray::_call)."""
    pids = []
    for proc in Path("/proc").iterdir():
        try:
            if proc.name.isdigit() and (proc / "cmdline").read_bytes().startswith(b"ray::_call"):
                pids.append(int(proc.name))
        except OSError:
            continue
    return pids


def test_a_ray_build_is_byte_identical_even_when_a_worker_dies_midway(cluster):
    serial = datasets.build("HeteroMountainCar-v0", "random", 200, seed=3, dataset_id="rb/serial-v0",
                            progress=False)
    killed: list[int] = []
    done = threading.Event()

    def kill_one():
        while not done.is_set() and not killed:
            for pid in _busy_workers():
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
                break
            time.sleep(0.005)

    killer = threading.Thread(target=kill_one)
    killer.start()
    try:
        ds = datasets.build("HeteroMountainCar-v0", "random", 200, seed=3, dataset_id="rb/ray-v0",
                            progress=False, backend="ray")
    finally:
        done.set()
        killer.join()
    assert killed, "no worker was caught running a task"
    assert ds.total_episodes == serial.total_episodes == 200
    assert datasets.statistics("rb/ray-v0")["sha256"] == datasets.statistics("rb/serial-v0")["sha256"]


def test_ray_evaluations_give_the_serial_returns(cluster, tmp_path, capsys):
    datasets.build("HeteroCartPole-v0", "random", 30, seed=0, progress=False)
    sim = api.fit(datasets.load_transitions("persim/cartpole/random-v0"), progress=False, epochs=3,
                  ensemble=2, dataset_id="persim/cartpole/random-v0")
    settings = decisions.RewardSettings(plan=RandomShootingSettings(candidates=64, horizon=15),
                                        episodes=3, seed=5)
    serial = decisions.evaluate_reward(sim, settings, [0, 3], progress=False)
    on_ray = decisions.evaluate_reward(sim, settings, [0, 3], progress=False, backend="ray")
    assert [r.returns for r in on_ray] == [r.returns for r in serial]
    from persim_agent.evaluation import evaluate_prediction

    pred = [evaluate_prediction(sim, [0, 4], 20, seed=2, progress=False, backend=b)
            for b in ("serial", "ray")]
    assert [(p.rmse, p.r2_median) for p in pred[0]] == [(p.rmse, p.r2_median) for p in pred[1]]
    sim.save(tmp_path / "m")
    assert main(["eval", "reward", "--model", str(tmp_path / "m"), "--units", "1", "--episodes", "2",
                 "--candidates", "32", "--horizon", "10", "--backend", "ray"]) == 0
    assert "force=10, length=0.5" in capsys.readouterr().out


def test_backend_flags_are_checked(capsys):
    assert main(["data", "build", "--env", "HeteroCartPole-v0", "--policy", "random", "--address",
                 "localhost:6379"]) == 2
    assert "--address names a Ray cluster: give it with --backend ray" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["eval", "reward", "--model", "m", "--backend", "dask"])


def test_persim_backend_in_the_environment_sends_default_calls_to_ray(cluster, monkeypatch):
    from persim_core.backend import resolve_backend

    monkeypatch.setenv("PERSIM_BACKEND", "ray")
    assert resolve_backend(None) == ("ray", None)
    assert resolve_backend("serial") == ("serial", None)  # an explicit choice wins
    serial = datasets.build("HeteroCartPole-v0", "random", 30, seed=4, dataset_id="rb/env-a-v0",
                            progress=False, backend="serial")
    by_env = datasets.build("HeteroCartPole-v0", "random", 30, seed=4, dataset_id="rb/env-b-v0",
                            progress=False)
    assert serial.total_episodes == by_env.total_episodes == 30
    assert datasets.statistics("rb/env-a-v0")["sha256"] == datasets.statistics("rb/env-b-v0")["sha256"]


def test_sweep_fits_on_ray_give_the_serial_weights(cluster, tmp_path, capsys):
    """Rank selection (and the scarcity sweep through api.fit_all) trains one simulator per task;
    on Ray each comes back with the weights a one-thread serial fit gets."""
    import torch

    datasets.build("HeteroCartPole-v0", "random", 30, seed=1, dataset_id="rb/ranks-v0", progress=False)
    data = datasets.load_transitions("rb/ranks-v0")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        serial = api.choose_rank(data, epochs=2, ensemble=1, ranks=(2, 4))
    finally:
        torch.set_num_threads(threads)
    assert api.choose_rank(data, epochs=2, ensemble=1, ranks=(2, 4), backend="ray") == serial
    jobs = [{"data": data, "epochs": 1, "ensemble": 1, "seed": s, "dataset_id": "rb/ranks-v0"}
            for s in (0, 1)]
    fitted = api.fit_all(jobs, backend="ray")
    assert [s.dataset_id for s in fitted] == ["rb/ranks-v0"] * 2
    w = [next(iter(s.model.state_dict().values())) for s in fitted]
    assert not torch.equal(w[0], w[1])                  # each job's own seed
    assert main(["train", "--dataset", "rb/ranks-v0", "--out", str(tmp_path / "m"), "--epochs", "1",
                 "--ensemble", "1", "--select-rank", "--backend", "ray"]) == 0
    assert "-> rank" in capsys.readouterr().out
    assert main(["train", "--dataset", "rb/ranks-v0", "--out", str(tmp_path / "n"), "--backend", "ray"]) == 2
    assert "spread --select-rank's fits" in capsys.readouterr().err


def test_a_tasks_error_on_ray_is_its_own_one_line_error(cluster):
    """It came wrapped in Ray's RayTaskError, whose text is the remote traceback."""
    import operator

    assert run_tasks(operator.truediv, [(1,), (2,)], shared=1, backend="ray", progress=False) == [1, 0.5]
    with pytest.raises(ZeroDivisionError) as e:
        run_tasks(operator.truediv, [(1,), (0,)], shared=1, backend="ray", progress=False)
    assert str(e.value) == "division by zero"


def test_sigterm_once_ray_has_started_is_one_line_and_exit_130(tmp_path):
    """The eighteenth hostile run: Ray's core worker installs a C++ SIGTERM handler, and SIGTERM
    during `train --select-rank --backend ray` aborted with a stack dump (exit 134)."""
    import subprocess
    import sys

    script = tmp_path / "term.py"
    script.write_text(
        "import os, signal, sys, time\n"
        "from persim_agent.cli import _terminated\n"
        "from persim_core import backend\n"
        "signal.signal(signal.SIGTERM, _terminated)\n"
        "backend._ray(None)\n"
        "try:\n"
        "    os.kill(os.getpid(), signal.SIGTERM)\n"
        "    time.sleep(30)\n"
        "except KeyboardInterrupt:\n"
        "    print('persim: interrupted', file=sys.stderr)\n"
        "    sys.exit(130)\n")
    run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300,
                         cwd=tmp_path)
    assert run.returncode == 130, run.stderr[-800:]
    assert "SIGTERM received" not in run.stderr


def test_a_cluster_address_where_nothing_answers_is_refused_before_any_work(tmp_path, monkeypatch, capsys):
    """The eighteenth hostile run: `reproduce --backend ray --address nosuchhost:1` trained its
    first model in-process, then hung on Ray's connection retries for minutes."""
    import socket

    with socket.socket() as s:   # a port on this machine that nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "rp"
    assert main(["reproduce", "--env", "HeteroCartPole-v0", "--out", str(out), "--backend", "ray",
                 "--address", f"127.0.0.1:{port}"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"persim: error: --address 127.0.0.1:{port}: no Ray cluster answers there "
                          f"(Connection refused)") and err.count("\n") == 1
    assert not out.exists()
    assert main(["train", "--dataset", "persim/cartpole/random-v0", "--out", str(out), "--backend", "ray",
                 "--address", "head"]) == 2
    assert "--address must be HOST:PORT" in capsys.readouterr().err
    monkeypatch.setenv("PERSIM_BACKEND", "ray")
    monkeypatch.setenv("PERSIM_RAY_ADDRESS", f"127.0.0.1:{port}")
    assert main(["train", "--dataset", "persim/cartpole/random-v0", "--out", str(out)]) == 2
    assert capsys.readouterr().err.startswith("persim: error: $PERSIM_RAY_ADDRESS: --address")


def test_an_address_that_answers_without_grpc_or_auto_without_a_cluster_is_one_line(monkeypatch, capsys):
    """The nineteenth hostile run: a web server's port passed the connection check and hung on
    Ray's retries; `--address auto` with no cluster and a ray:// address ended in tracebacks."""
    import socket

    server = socket.create_server(("127.0.0.1", 0))
    port = server.getsockname()[1]

    def answer():   # a web server: it answers, in HTTP/1
        while True:
            try:
                conn, _ = server.accept()
            except OSError:
                return
            with conn:
                conn.recv(64)
                conn.sendall(b"HTTP/1.0 400 Bad Request\r\n\r\n")
    threading.Thread(target=answer, daemon=True).start()
    try:
        for address in (f"127.0.0.1:{port}", f"ray://127.0.0.1:{port}"):
            assert main(["data", "build", "--env", "HeteroCartPole-v0", "--policy", "random", "--agents", "6",
                         "--dataset", "persim/cartpole/x-v0", "--backend", "ray", "--address", address]) == 2
            err = capsys.readouterr().err
            assert err == (f"persim: error: --address {address}: something answers at 127.0.0.1:{port}, "
                           f"but not a Ray cluster (no gRPC); give the head's GCS port (6379 by default) "
                           f"or a Ray Client address ray://HOST:10001\n")
    finally:
        server.close()
    # auto is resolved as Ray resolves it ($RAY_ADDRESS first), then checked like any address
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        free = s.getsockname()[1]
    monkeypatch.setenv("RAY_ADDRESS", f"127.0.0.1:{free}")
    assert main(["data", "build", "--env", "HeteroCartPole-v0", "--policy", "random", "--agents", "6",
                 "--dataset", "persim/cartpole/x-v0", "--backend", "ray", "--address", "auto"]) == 2
    assert capsys.readouterr().err.startswith("persim: error: --address auto: no Ray cluster answers there")


def test_a_stale_ray_address_variable_and_malformed_hosts_are_one_line(monkeypatch, capsys):
    """The twenty-first hostile run: with no --address Ray joins $RAY_ADDRESS itself, and a stale
    one hung on its retries; `a..b:6379` and a malformed $RAY_ADDRESS gave messages naming neither."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        free = s.getsockname()[1]
    build = ["data", "build", "--env", "HeteroCartPole-v0", "--policy", "random", "--agents", "6",
             "--dataset", "persim/cartpole/x-v0", "--backend", "ray"]
    monkeypatch.setenv("RAY_ADDRESS", f"127.0.0.1:{free}")
    assert main(build) == 2
    assert capsys.readouterr().err.startswith(f"persim: error: $RAY_ADDRESS 127.0.0.1:{free}: no Ray "
                                              f"cluster answers there")
    monkeypatch.setenv("RAY_ADDRESS", "garbage")
    assert main([*build, "--address", "auto"]) == 2
    assert "--address auto: $RAY_ADDRESS 'garbage' is not a cluster address" in capsys.readouterr().err
    monkeypatch.delenv("RAY_ADDRESS")
    assert main([*build, "--address", "a..b:6379"]) == 2
    assert capsys.readouterr().err == "persim: error: --address a..b:6379: 'a..b' is not a host name\n"
