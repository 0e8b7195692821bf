"""Where independent tasks run: in this process (``serial``) or on a Ray cluster (``ray``).

``run_tasks(fn, tasks, shared)`` calls ``fn(shared, *task)`` for every task and returns the results
in task order, whatever the backend, so a result never depends on scheduling: every task derives
its randomness from its own arguments (seed, unit, episode). With Ray, ``shared`` (a model's bytes,
say) goes to the object store once; :func:`worker_cached` rebuilds what it describes once per
worker process, not once per task; a task whose worker dies is retried (Ray's ``max_retries``).
``ray`` needs the optional extra (``pip install "persim[ray]"``); ``address=None`` starts a local
cluster on this machine's cores, ``address="HOST:PORT"`` (or ``"auto"``) joins a running one.
``backend=None`` (every default) means ``$PERSIM_BACKEND``, else ``serial``, and ``address=None``
means ``$PERSIM_RAY_ADDRESS``: so ``PERSIM_BACKEND=ray python benchmarks/...`` runs any script's
builds and evaluations on Ray without a flag of its own.
"""

from __future__ import annotations

import os
import signal
import socket
import threading
from collections import OrderedDict
from collections.abc import Callable, Sequence
from typing import Any

from tqdm.auto import tqdm

BACKENDS = ("serial", "ray")
MAX_RETRIES = 3

_cache: OrderedDict[Any, Any] = OrderedDict()
_CACHE_SIZE = 8


def resolve_backend(backend: str | None, address: str | None = None) -> tuple[str, str | None]:
    """``(backend, address)`` with the environment's defaults filled in, checked."""
    given, given_address = backend, address
    backend = backend or os.environ.get("PERSIM_BACKEND") or "serial"
    if address is None and backend == "ray":
        address = os.environ.get("PERSIM_RAY_ADDRESS") or None
    try:
        check_backend(backend, address)
        if backend == "ray" and address is None and os.environ.get("RAY_ADDRESS"):
            check_reachable(os.environ["RAY_ADDRESS"], "$RAY_ADDRESS")   # Ray joins it when given none
    except ValueError as e:
        if given_address is None and address is not None and str(e).startswith("--address"):
            raise ValueError(f"$PERSIM_RAY_ADDRESS: {e}") from None
        if given is None and os.environ.get("PERSIM_BACKEND"):
            raise ValueError(f"$PERSIM_BACKEND: {e}") from None
        raise
    return backend, address


def check_backend(backend: str, address: str | None = None) -> None:
    """A one-line error for an unknown backend, an address without Ray, or Ray not installed."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if backend == "serial" and address is not None:
        raise ValueError("--address names a Ray cluster: give it with --backend ray")
    if backend == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            raise ValueError('backend "ray" needs Ray: pip install "persim[ray]"') from None
        if address is not None:
            check_reachable(address)


#: seconds a cluster's address has to answer before the work (Ray itself retries for minutes)
CONNECT_TIMEOUT = 5.0
#: an HTTP/2 client's opening and an empty SETTINGS frame: a gRPC server (Ray's GCS, its client
#: server) answers with its own SETTINGS frame
_HTTP2_HELLO = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + bytes([0, 0, 0, 4, 0, 0, 0, 0, 0])


def check_reachable(address: str, name: str = "--address") -> None:
    """Refuse, in one line, a cluster address that is malformed, where nothing answers within
    :data:`CONNECT_TIMEOUT`, or where what answers speaks no gRPC (a web server, say: Ray would
    retry it for minutes); ``auto`` is first resolved as Ray resolves it (``RAY_ADDRESS``, or a
    cluster ``ray start`` began on this machine)."""
    if address in _ANSWERED:   # once per process: every build, fit and evaluation resolves its backend
        return
    given = address
    if address == "auto":
        address = _auto_address(name)
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not (port.isascii() and port.isdigit()) or not 1 <= int(port) <= 65535:
        raise ValueError(f"{name} must be HOST:PORT (a Ray cluster's head, e.g. 10.0.0.1:6379) or "
                         f"auto, got {given!r}")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=CONNECT_TIMEOUT) as conn:
            conn.sendall(_HTTP2_HELLO)
            reply = b""
            while len(reply) < 9 and (part := conn.recv(9 - len(reply))):
                reply += part
    except UnicodeError:   # a host name no resolver takes (an empty or 64-character label)
        raise ValueError(f"{name} {given}: {host!r} is not a host name") from None
    except OSError as e:
        leave = "leave --address out" if name == "--address" else f"unset {name}"
        raise ValueError(f"{name} {given}: no Ray cluster answers there "
                         f"({e.strerror or e or 'timed out'}); start one (ray start --head) or {leave} "
                         f"for a local cluster on this machine") from None
    if len(reply) < 9 or reply[3] != 4:   # byte 3: the frame's type, 4 = SETTINGS
        raise ValueError(f"{name} {given}: something answers at {host}:{port}, but not a Ray cluster "
                         f"(no gRPC); give the head's GCS port (6379 by default) or a Ray Client "
                         f"address ray://HOST:10001")
    _ANSWERED.add(given)


#: the cluster addresses that answered :func:`check_reachable` in this process
_ANSWERED: set[str] = set()


def _auto_address(name: str = "--address") -> str:
    """The cluster ``address="auto"`` joins, as Ray finds it; a one-line error where there is none."""
    from ray._private import services

    try:
        found = services.canonicalize_bootstrap_address("auto")
    except ConnectionError:
        found = None
    except ValueError as e:   # $RAY_ADDRESS malformed
        raise ValueError(f"{name} auto: $RAY_ADDRESS {os.environ.get('RAY_ADDRESS', '')!r} is not a "
                         f"cluster address ({e})") from None
    if not found:
        raise ValueError(f"{name} auto: no running Ray cluster found ($RAY_ADDRESS unset, none started "
                         f"with `ray start` on this machine); start one, or leave --address out for a "
                         f"local cluster")
    return found


def _ray(address: str | None):
    import ray

    if not ray.is_initialized():  # workers run the installed persim; no dashboard, no log spam
        main = threading.current_thread() is threading.main_thread()
        handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)} if main else {}
        try:
            ray.init(address=address, include_dashboard=False, log_to_driver=False, configure_logging=False)
        except SystemExit as e:   # Ray's own SIGTERM handler while it starts: sys.exit(15)
            if e.code == signal.SIGTERM:
                raise KeyboardInterrupt from None
            raise
        except ConnectionError as e:   # the cluster went away since the check, say
            raise ValueError(f"--address {address}: Ray could not connect "
                             f"({str(e).splitlines()[0]})") from None
        finally:
            # Ray's core worker installs a C++ handler that aborts on SIGTERM (a stack dump, exit
            # 134): the caller's handlers come back, so SIGTERM ends a command in one line
            for sig, handler in handlers.items():
                if handler is not None:
                    signal.signal(sig, handler)
    return ray


def run_tasks(fn: Callable[..., Any], tasks: Sequence[tuple], shared: Any = None,
              backend: str | None = None, address: str | None = None, desc: str = "tasks",
              progress: bool = True) -> list[Any]:
    """``[fn(shared, *task) for task in tasks]`` on ``backend`` (results in task order)."""
    backend, address = resolve_backend(backend, address)
    if backend == "serial":
        return [fn(shared, *t) for t in tqdm(tasks, desc=desc, disable=not progress)]
    ray = _ray(address)
    remote = ray.remote(num_cpus=1, max_retries=MAX_RETRIES)(_call)
    ref = ray.put(shared)
    pending = {remote.remote(fn, ref, *t): i for i, t in enumerate(tasks)}
    results: list[Any] = [None] * len(tasks)
    with tqdm(total=len(tasks), desc=f"{desc} (ray)", disable=not progress) as bar:
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for r in done:
                try:
                    results[pending.pop(r)] = ray.get(r)
                except ray.exceptions.RayTaskError as e:   # the task's own error, as serial gives it
                    if isinstance(getattr(e, "cause", None), Exception):
                        raise e.cause from None
                    raise
                bar.update()
    return results


def _call(fn: Callable[..., Any], shared: Any, *task: Any) -> Any:
    import torch

    torch.set_num_threads(1)  # one task per CPU: the cluster's CPUs are the parallelism
    return fn(shared, *task)


def worker_cached(key: Any, build: Callable[[], Any]) -> Any:
    """``build()`` once per process for ``key`` (a model rebuilt from its bytes, a policy), then
    the same object for every later task of this worker."""
    if key not in _cache:
        _cache[key] = build()
        while len(_cache) > _CACHE_SIZE:
            _cache.popitem(last=False)
    _cache.move_to_end(key)
    return _cache[key]


def forget(token: Any) -> None:
    """Drop this process's cached objects whose key names ``token`` (a finished evaluation's)."""
    for key in [k for k in _cache if isinstance(k, tuple) and token in k]:
        del _cache[key]
