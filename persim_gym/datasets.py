"""The offline datasets: one trajectory per agent (unit), published as Minari datasets.

``build(env_id, policy, agents=500, seed=0)`` writes ``persim/<env>/<policy>-v0`` (the CLI's
``persim data build``); :func:`load_transitions` reads any of them back as flat arrays for
training. Units 0-4 are the family's test agents, the rest drawn by its sampler (or given
explicitly). Each episode records its unit id and parameters (episode metadata and per-step
infos); the dataset metadata holds the unit table, the policy, the seed and the package version.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import io
import json
import math
import os
import re
import shutil
import stat
import tempfile
import time
import warnings
import weakref
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import minari
import numpy as np
from minari.data_collector import EpisodeBuffer
from minari.dataset.minari_storage import MinariStorage
from minari.serialization import deserialize_space
from minari.storage import get_dataset_path

import persim_gym
from persim_gym.family import Family, checked_env_id, family
from persim_core.backend import resolve_backend, run_tasks, worker_cached
from persim_core.files import (DiskFull, WriteFailed, check_disk, check_memory, check_outside_packages,
                               exclusive_lock, is_disk_full, is_file_too_large, is_sha256,
                               raise_if_interrupted, read_json_file)
from persim_gym.policies import POLICY_NAMES, SHORT_NAMES, BehaviourPolicy

REFERENCE_EPISODES = 5
_BUILD_PREFIX = ".persim-build-"  # + the dataset id with '/' as '~' + '.' + a random suffix
_REPLACED = "replaced"  # inside a build directory: the dataset a --force rebuild replaces


def default_dataset_id(env_id: str, policy: str) -> str:
    return f"persim/{SHORT_NAMES[family(env_id).env_id]}/{policy}-v0"


def unit_record(fam: Family, agent: Mapping[str, object]) -> dict[str, float]:
    """One unit's row of the unit table: its covariates (defaults filled in) plus any fixed
    parameter it sets explicitly; checked against the family's declarations."""
    full = fam.validate(agent)
    return {k: v for k, v in full.items() if k in fam.covariates or k in agent}


def read_agents_file(path: str | Path, fam: Family) -> list[dict[str, float]]:
    """A JSON list of parameter dicts (one per unit, in file order), each checked."""
    try:
        data = read_json_file(path, "agents file")      # never a read that blocks (a FIFO)
    except FileNotFoundError:
        raise FileNotFoundError(f"agents file {str(path)!r} does not exist") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"agents file {str(path)!r} is not valid JSON: {e}") from None
    except UnicodeDecodeError:
        raise ValueError(f"agents file {str(path)!r} is not text (not UTF-8); give a JSON file") from None
    except ValueError as e:
        raise ValueError(f"{e}; give a JSON file") from None
    if not isinstance(data, list) or not data or not all(isinstance(a, dict) for a in data):
        raise ValueError(f"agents file {str(path)!r} must hold a non-empty JSON list of parameter "
                         f"dicts like {json.dumps(dict(fam.test_agents[0]))}")
    check_memory("agents", len(data), len(data) * _bytes_per_episode(fam.env_id),   # before the checks
                 label=f"agents file {str(path)!r} ({len(data)} units)")
    agents = []
    for i, a in enumerate(data):
        try:
            agents.append(unit_record(fam, a))
        except OverflowError:
            raise ValueError(f"agents file {str(path)!r}, unit {i}: a value is too large for a float, "
                             f"got {json.dumps(a)[:80]}; give finite numbers in range") from None
        except (TypeError, ValueError) as e:
            raise type(e)(f"agents file {str(path)!r}, unit {i}: {e}") from None
    return agents


ROOT_VARIABLE = "MINARI_DATASETS_PATH"


def _root_path() -> Path | None:
    """The datasets root as ``$MINARI_DATASETS_PATH`` names it (else Minari's default), without
    creating it as minari's ``get_dataset_path`` does; ``None`` where the variable is empty."""
    text = os.environ.get(ROOT_VARIABLE)
    if text is not None and not text.strip():
        return None
    return Path(text).expanduser() if text is not None else Path.home() / ".minari" / "datasets"


def check_datasets_root(write: bool = False) -> Path:
    """The Minari datasets root (``$MINARI_DATASETS_PATH``, else ``~/.minari/datasets``), checked
    before any work: a variable set to the empty string, a root that is a file, and with ``write``
    a root (or, not made yet, its nearest existing parent) that takes no new file are refused with
    one ValueError naming the variable, the path and what is allowed."""
    import tempfile

    root = _root_path()
    if root is None:
        raise ValueError(f"${ROOT_VARIABLE} is set but empty; unset it (Minari then uses "
                         f"~/.minari/datasets) or set it to a directory")
    if root.exists() and not root.is_dir():
        raise ValueError(f"${ROOT_VARIABLE} {root} is not a directory; set it to a directory")
    if root.is_symlink() and not root.exists():
        raise ValueError(f"${ROOT_VARIABLE} {root} is a link that leads nowhere (a loop or a missing "
                         f"target); set it to a directory")
    if write:
        here = next((p for p in (root, *root.parents) if p.exists()), Path("."))
        try:
            with tempfile.TemporaryFile(dir=here):
                pass
        except OSError as e:
            raise ValueError(f"${ROOT_VARIABLE} {root}: cannot write a dataset under {here} "
                             f"({e.strerror}); set it to a writable directory") from None
    return root


def check_outside_datasets_root(flag: str, out: str | Path) -> None:
    """Refuse an output directory ``out`` inside the Minari datasets root, where a dataset rebuild
    (``--force``) would delete it (what ``persim train`` refuses for its ``--out``)."""
    root = _root_path()
    if root is None:                       # no root (refused by the commands that read one)
        return
    try:
        root, here = root.resolve(), Path(out).resolve()
    except (OSError, RuntimeError):        # a link loop: the write check names it
        return
    if here == root or root in here.parents:
        raise ValueError(f"{flag} {out} is inside the Minari datasets root {root}, where a dataset "
                         f"rebuild (--force) would delete it; choose a directory outside it")
    for folder in (here, *here.parents):   # a dataset's folder under another root
        if (folder / "data" / "metadata.json").is_file():
            raise ValueError(f"{flag} {out} is inside the dataset folder {folder}, where a dataset "
                             f"rebuild (--force) would delete it; choose a directory outside it")


@contextlib.contextmanager
def _datasets_root(path: Path) -> Iterator[None]:
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(path)
    try:
        yield
    finally:
        if old is None:
            del os.environ["MINARI_DATASETS_PATH"]
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


#: units per collection task: enough to amortise loading the behaviour policies
CHUNK_UNITS = 25


def _collect(env_id: str, policy: str, agents: Sequence[Mapping[str, float]], seed: int,
             progress: bool, backend: str | None = None, address: str | None = None,
             used: Mapping[str, str] | None = None) -> list[EpisodeBuffer]:
    """One episode buffer per unit, collected in chunks of units on ``backend``; each unit's
    episode depends only on (seed, unit), so every backend gives the same buffers. ``used``: the
    behaviour policies' SHA-256 by name (``train-agent-N``) that every worker must find."""
    chunks = [(i, min(i + CHUNK_UNITS, len(agents))) for i in range(0, len(agents), CHUNK_UNITS)]
    shared = (env_id, policy, [dict(a) for a in agents], seed, dict(used or {}))
    parts = run_tasks(_collect_chunk, chunks, shared, backend, address, desc=f"{env_id} {policy}",
                      progress=progress)
    return [b for part in parts for b in part]


def _collect_chunk(shared: tuple, start: int, stop: int) -> list[EpisodeBuffer]:
    import torch

    from persim_gym.policies import policy_sha256

    env_id, policy, agents, seed, used = shared
    env = worker_cached(("env", env_id), lambda: gym.make(env_id))
    # policies loaded once per worker and set of files: a later build with other files never
    # reuses them, and a worker that finds other files than the build checked is refused
    models = worker_cached(("policies", env_id, tuple(sorted(used.items()))), dict)
    if not models:
        for name, sha in used.items():
            if (found := policy_sha256(env_id, int(name.removeprefix("train-agent-")))) != sha:
                raise ValueError(f"behaviour policy {name} of {env_id} is not the one the build checked "
                                 f"(SHA-256 {found[:12]}..., checked {sha[:12]}...): its file changed "
                                 f"during the build, or a worker sees another $PERSIM_POLICY_DIR")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one observation at a time: extra threads only cost (10x here)
    try:
        return [_collect_unit(env, env_id, policy, unit, agents[unit], seed, models)
                for unit in range(start, stop)]
    finally:
        torch.set_num_threads(threads)


def _collect_unit(env: gym.Env, env_id: str, policy: str, unit: int, agent: Mapping[str, float],
                  seed: int, models: dict[int, Any]) -> EpisodeBuffer:
    act = BehaviourPolicy(env_id, policy, agent, models)
    rng = np.random.default_rng([seed, unit])
    ep_seed = int(np.random.SeedSequence([seed, unit]).generate_state(1)[0])
    obs, _ = env.reset(seed=ep_seed, options={"params": dict(agent)})
    observations, actions, rewards, terms, truncs = [obs], [], [], [], []
    while True:
        a = act(obs, rng)
        obs, r, term, trunc, _ = env.step(a)
        observations.append(obs)
        actions.append(a)
        rewards.append(r)
        terms.append(term)
        truncs.append(trunc)
        if term or trunc:
            break
    steps = len(rewards) + 1
    infos = {"unit": np.full(steps, unit, dtype=np.int64)}
    infos |= {k: np.full(steps, float(v)) for k, v in agent.items()}
    return EpisodeBuffer(
        id=unit, seed=ep_seed, options={"params": {k: float(v) for k, v in agent.items()}},
        observations=np.array(observations), actions=np.array(actions),
        rewards=list(map(float, rewards)), terminations=list(map(bool, terms)),
        truncations=list(map(bool, truncs)), infos=infos,
    )


@functools.lru_cache(maxsize=1)
def code_permalink() -> str:
    """Where the code that built a dataset lives: the git remote (a URL; a local path is replaced
    by the package version) and commit of this checkout (``+dirty`` with uncommitted changes),
    else the installed package version."""
    import subprocess

    here = Path(__file__).resolve().parent

    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", str(here), *args], capture_output=True, text=True,
                              timeout=10).stdout.strip()
    try:
        commit = git("rev-parse", "HEAD")
        remote = git("remote", "get-url", "origin")
        dirty = "+dirty" if git("status", "--porcelain", "--untracked-files=no") else ""
    except (OSError, subprocess.SubprocessError):
        commit = ""
    if not commit:
        return f"persim=={persim_gym.__version__} persim_gym/datasets.py"
    if not re.match(r"(https?|ssh|git)://|[\w.-]+@[\w.-]+:", remote):  # a local path says nothing elsewhere
        remote = f"persim=={persim_gym.__version__}"
    return f"{remote}@{commit}{dirty}#persim_gym/datasets.py"


def _bytes_per_episode(env_id: str) -> int:
    """An upper bound of one trajectory's memory while a dataset is built (buffers, HDF5 copy)."""
    env = gym.make(env_id)
    width = env.observation_space.shape[0] + int(np.prod(env.action_space.shape or (1,))) + 8
    return 3 * 8 * width * (env.spec.max_episode_steps or 1000)


def _file_bytes(env_id: str, episodes: int) -> int:
    """An upper bound of a built dataset's HDF5 file: one copy of each trajectory's arrays (a third
    of :func:`_bytes_per_episode`), HDF5's own records of each episode's groups, arrays and infos
    (22-33 KiB measured) and the file's."""
    return episodes * (_bytes_per_episode(env_id) // 3 + 48 * 2**10) + 2**20


def _safe(dataset_id: str) -> str:
    return dataset_id.replace("/", "~")


def _linked_directory(dataset_id: str) -> Path | None:
    """The first directory below the datasets root on the way to ``dataset_id``'s (itself
    included) that is a symbolic link, or ``None``."""
    here = get_dataset_path()
    for part in Path(dataset_id).parts:
        here = here / part
        if here.is_symlink():
            return here
    return None


def dataset_path(dataset_id: str) -> Path:
    """``get_dataset_path(dataset_id)``, refused in one ValueError where a directory on the way
    (a namespace, the dataset's own) is a symbolic link: persim never reads or writes a dataset
    through one, so a planted link cannot send a build, a recovery or a removal elsewhere."""
    link = _linked_directory(dataset_id)
    if link is not None:
        raise ValueError(f"dataset {dataset_id!r}: {link} is a symbolic link inside the datasets root "
                         f"{get_dataset_path()}; persim keeps datasets only in the root's own "
                         f"directories, so remove the link (or set ${ROOT_VARIABLE} to where it points)")
    return get_dataset_path(dataset_id)


#: a dataset id's part, and a file name made from data: ASCII, no separator, not hidden
PLAIN_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")
#: minari's ``algorithm_name`` of a build, before the policy's quoted name
_ALGORITHM = "persim behaviour policy "
#: what the longest names made from a dataset id add to it: its build directory
#: (``.persim-build-<id>.<8 random>``) and its card's kept copy (``<id>.json.replaced-<time>-NN``)
_ID_NAME_EXTRA = max(len(_BUILD_PREFIX) + 9, len(".json.replaced-20261225T000000-99"))


def _check_replaceable(dataset_id: str, final: Path, force: bool, when: str = "") -> None:
    """Refuse a build whose commit would replace, at the dataset's place ``final``, anything but a
    dataset of its own two files, or a dataset without ``force``; ``when`` ends the message."""
    if final.is_dir() and not (final / "data" / "metadata.json").is_file():   # --force deletes it
        raise FileExistsError(f"dataset_id {dataset_id!r}: {final} holds no dataset (no "
                              f"data/metadata.json){when}, and persim replaces only a dataset; move "
                              f"it away or choose another id")
    if final.exists() and not force:
        raise FileExistsError(f"dataset {dataset_id!r} already exists at {final}{when}; pass --force "
                              f"(force=True) to replace it")
    if final.is_dir() and (others := _not_dataset_files(final)):   # --force replaces all of it
        raise FileExistsError(f"dataset_id {dataset_id!r}: {final} holds {others} besides the "
                              f"dataset (data/metadata.json and data/main_data.hdf5){when}, and "
                              f"persim replaces only a dataset; move {'it' if ',' not in others else 'them'} "
                              f"away first")


def _not_dataset_files(folder: Path) -> str:
    """What ``folder`` (a dataset's) holds besides the dataset's two files, named (at most three),
    or ``""``: a model or notes put there would be deleted with the old dataset."""
    data = folder / "data"
    found = [p.name for p in sorted(folder.iterdir()) if p.name != "data" or not p.is_dir() or p.is_symlink()]
    if data.is_dir() and not data.is_symlink():   # the two files, each a regular file of its own
        found += [f"data/{p.name}" + ("" if p.name not in ("metadata.json", "main_data.hdf5") else
                                      " (a link)" if p.is_symlink() else " (a directory)")
                  for p in sorted(data.iterdir()) if p.name not in ("metadata.json", "main_data.hdf5")
                  or p.is_symlink() or not p.is_file()]
    return ", ".join(found[:3]) + (f" and {len(found) - 3} more" if len(found) > 3 else "")


def _check_id_length(dataset_id: str, root: Path) -> None:
    """Refuse an id whose longest derived name (:data:`_ID_NAME_EXTRA`) would be longer than the
    file system under ``root`` takes."""
    try:
        limit = os.pathconf(root if root.exists() else root.parent, "PC_NAME_MAX")
    except (OSError, ValueError):
        limit = 255
    extra = _ID_NAME_EXTRA
    size = len(_safe(dataset_id).encode(errors="surrogateescape"))
    if size + extra > limit:
        raise ValueError(f"dataset_id {dataset_id[:30]!r}... is {size} bytes; at most {limit - extra} "
                         f"are allowed (its build directory and its card's kept copy add up to {extra} "
                         f"to it and the file system takes {limit})")


def _overlapping_dataset(dataset_id: str, root: Path) -> str | None:
    """Why ``dataset_id``'s folder overlaps another dataset's (``None``: it does not): it lies
    inside one (``a/b-v0/data/c-v0`` writes into ``a/b-v0``'s files), or holds one (``--force``
    on ``a/b-v0`` would delete ``a/b-v0/c-v0``). Minari's ids may nest; persim's may not."""
    parts = Path(dataset_id).parts
    for i in range(1, len(parts)):
        if (root.joinpath(*parts[:i]) / "data" / "metadata.json").exists():
            return f"its folder would lie inside dataset {'/'.join(parts[:i])!r}'s"
    final = root / dataset_id
    if final.is_dir():
        for meta in sorted(final.rglob("metadata.json")):
            if meta.parent.name == "data" and meta.parent.parent != final:
                return (f"its folder holds dataset {meta.parent.parent.relative_to(root).as_posix()!r}, "
                        f"which a build there would delete")
    return None


#: held by every build for its final renames (a moment), so that overlapping ids cannot both commit
COMMIT_LOCK = ".persim-lock-commit"


def _lock_path(dataset_id: str) -> Path:
    return get_dataset_path() / f".persim-lock-{_safe(dataset_id)}"


#: build directories already warned about as not persim's (each is named once per process)
_FOREIGN_BUILDS: set[str] = set()


def _build_dataset_id(tmp: Path, root: Path) -> str | None:
    """The dataset id a build directory's name records, or ``None`` (one warning naming the
    directory) where it is no real directory or the id is no valid Minari id whose dataset path
    lies inside ``root``: such a folder is not one of persim's builds and is never moved."""
    dataset_id = tmp.name[len(_BUILD_PREFIX):].rsplit(".", 1)[0].replace("~", "/")
    try:
        minari.dataset.minari_dataset.parse_dataset_id(dataset_id)
        parts = Path(dataset_id).parts
        final = get_dataset_path(dataset_id).resolve()
        ok = (not tmp.is_symlink() and tmp.is_dir() and ".." not in parts
              and not Path(dataset_id).is_absolute() and final.is_relative_to(root.resolve())
              and final != root.resolve() and _linked_directory(dataset_id) is None)
    except (ValueError, TypeError, OSError):  # minari raises TypeError when the version is missing
        ok = False
    if not ok and str(tmp) not in _FOREIGN_BUILDS:
        _FOREIGN_BUILDS.add(str(tmp))
        warnings.warn(f"{tmp} is not a persim build directory (its name records no valid dataset id "
                      f"inside {root}, or one reached through a symbolic link); left alone", stacklevel=3)
    return dataset_id if ok else None


def recover_interrupted_builds() -> list[str]:
    """Clean up after builds that were killed: remove their build directories and, where a killed
    ``--force`` rebuild had already moved the old dataset aside, put the old dataset back. Builds
    still running (their dataset's lock is held) are left alone, and so is a folder whose name
    records no valid dataset id inside the root (:func:`_build_dataset_id`). Returns the ids
    restored."""
    restored = []
    root = get_dataset_path()
    for tmp in sorted(root.glob(f"{_BUILD_PREFIX}*")):
        dataset_id = _build_dataset_id(tmp, root)
        if dataset_id is None:
            continue
        try:
            with exclusive_lock(_lock_path(dataset_id), dataset_id):
                old, final = tmp / _REPLACED, dataset_path(dataset_id)
                if old.is_dir() and not old.is_symlink() and not final.exists():
                    final.parent.mkdir(parents=True, exist_ok=True)
                    os.replace(old, final)
                    restored.append(dataset_id)
                    warnings.warn(f"restored dataset {dataset_id!r}, which an interrupted --force "
                                  f"rebuild had moved aside", stacklevel=2)
                shutil.rmtree(tmp, ignore_errors=True)
        except FileExistsError:  # its build is still running
            continue
    return restored


@functools.lru_cache(maxsize=None)
def reference_returns(env_id: str, episodes: int = REFERENCE_EPISODES, seed: int = 0
                      ) -> tuple[dict[str, float], ...]:
    """Mean return of uniform random actions and of the family's test policy on each test agent
    (``episodes`` seeded episodes each): the reference scores of every dataset of the family.
    Empty when the test policy was never trained."""
    from persim_gym import policies

    fam = family(env_id)
    try:
        test = policies.load_policy(fam.env_id, "test")
    except FileNotFoundError:
        return ()
    return tuple({"unit": unit, **{k: float(v) for k, v in agent.items()},
                  "random": float(policies.evaluate(None, fam.env_id, agent, episodes, seed).mean()),
                  "test_policy": float(policies.evaluate(test, fam.env_id, agent, episodes, seed).mean())}
                 for unit, agent in enumerate(fam.test_agents))


def eval_unit(env_id: str) -> int:
    """The test agent that is the datasets' eval env: the one with the family's default
    (standard Gymnasium) physics."""
    fam = family(env_id)
    return fam.nearest(fam.defaults, fam.test_agents)


def reference_scores(env_id: str) -> dict[str, float]:
    """Minari's ``ref_min_score`` / ``ref_max_score`` (for ``minari.get_normalized_score``):
    random and test-policy returns on the eval env (:func:`eval_unit`)."""
    ref = reference_returns(family(env_id).env_id)
    if not ref:
        return {}
    row = ref[eval_unit(env_id)]
    return {"ref_min_score": row["random"], "ref_max_score": row["test_policy"]}


def build(env_id: str, policy: str, agents: int | Sequence[Mapping[str, float]] = 500, seed: int = 0,
          dataset_id: str | None = None, force: bool = False, progress: bool = True,
          backend: str | None = None, address: str | None = None) -> minari.MinariDataset:
    """Collect one trajectory per unit with behaviour ``policy`` and publish a Minari dataset.

    ``agents`` is a number of units (units 0-4 the test agents, the rest sampled with ``seed``) or
    the explicit list of parameter dicts. The build is atomic: it is written under a temporary
    root and moved into place only when complete, so a failure leaves nothing behind; an existing
    id is refused unless ``force``. ``backend="ray"`` collects chunks of units on a Ray cluster
    (:mod:`persim_core.backend`); the dataset is the same, byte for byte.
    """
    if type(seed) is not int or seed < 0:   # a numpy integer would fail only at the metadata's write
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    root = check_datasets_root(write=True)
    check_outside_packages(f"${ROOT_VARIABLE}", root)   # the shipped policies' folder is no root
    backend, address = resolve_backend(backend, address)
    fam = family(env_id)
    if policy not in POLICY_NAMES:
        raise ValueError(f"policy must be one of {', '.join(POLICY_NAMES)}, got {policy!r}")
    if isinstance(agents, (int, np.integer)) and not isinstance(agents, bool):
        check_memory("agents", int(agents), int(agents) * _bytes_per_episode(fam.env_id))
        if int(agents) < len(fam.test_agents):
            raise ValueError(f"agents={agents} cannot hold the {len(fam.test_agents)} test agents of "
                             f"{fam.env_id} (units 0-{len(fam.test_agents) - 1}); use agents >= "
                             f"{len(fam.test_agents)}, or an agents file")
        units = fam.sample_agents(int(agents), seed)
    elif isinstance(agents, Sequence) and agents and all(isinstance(a, Mapping) for a in agents):
        units = [unit_record(fam, a) for a in agents]
    else:
        raise ValueError(f"agents must be a number of units or a non-empty list of parameter "
                         f"dicts, got {agents!r}")
    check_memory("agents", len(units), len(units) * _bytes_per_episode(fam.env_id))
    # HDF5 crashes rather than fail cleanly on some full disks and file-size limits, so the space
    # is checked before, against an upper bound of the file
    check_disk("agents", len(units), get_dataset_path(), _file_bytes(fam.env_id, len(units)))
    if not units:
        raise ValueError("agents must be at least 1 unit")
    dataset_id = default_dataset_id(fam.env_id, policy) if dataset_id is None else dataset_id
    try:
        minari.dataset.minari_dataset.parse_dataset_id(dataset_id)
    except (ValueError, TypeError):  # minari raises TypeError when the version is missing
        raise ValueError(f"dataset_id must look like [namespace/]name-vN (e.g. persim/cartpole/"
                         f"random-v0), got {dataset_id!r}") from None
    if any(part in ("", ".", "..") for part in dataset_id.split("/")):   # one folder, one spelling
        raise ValueError(f"dataset_id {dataset_id!r} has an empty, '.' or '..' part; write it as "
                         f"{'/'.join(p for p in dataset_id.split('/') if p not in ('', '.', '..'))!r}")
    if not all(PLAIN_NAME.fullmatch(part) for part in dataset_id.split("/")):
        # its card is named by it (persim data card), as are its folders
        raise ValueError(f"dataset_id {dataset_id!r}: each part must be ASCII letters, digits, '.', '_' "
                         f"and '-', beginning with a letter or digit (e.g. persim/cartpole/random-v0)")
    check_outside_packages(f"dataset_id {dataset_id!r}: its folder", root / dataset_id)
    root = get_dataset_path()
    _check_id_length(dataset_id, root)
    final = dataset_path(dataset_id)
    recover_interrupted_builds()
    with exclusive_lock(_lock_path(dataset_id), f"dataset {dataset_id!r}"):
        if (other := _overlapping_dataset(dataset_id, root)) is not None:
            raise ValueError(f"dataset_id {dataset_id!r}: {other}; ids whose folders nest are not "
                             f"allowed, choose another id")
        _check_replaceable(dataset_id, final, force)
        for folder in [final, *final.parents]:    # a file in a folder's place, found only at the end
            if folder == root:
                break
            if folder.exists() and not folder.is_dir():
                raise ValueError(f"dataset_id {dataset_id!r}: {folder} is a file, where the dataset's "
                                 f"folder must be; remove it or choose another id")
        with exclusive_lock(root / COMMIT_LOCK, "the datasets root's commit lock", wait=True):
            pass   # a directory or link at the commit lock: refused now, not after collecting
        from persim_gym.policies import behaviour_sources, load_policy, policy_path, policy_sha256

        used: dict[str, str] = {}   # the behaviour policies' hashes: what a rebuild must find
        if policy != "random":  # fail before collecting if a policy file is missing
            for src in behaviour_sources(fam.env_id, units):
                BehaviourPolicy(fam.env_id, policy, fam.policy_training_agents[src])
                used[f"train-agent-{src}"] = policy_sha256(fam.env_id, src)

        if policy_path(fam.env_id, "test").exists():   # the reference scores' policy, too
            load_policy(fam.env_id, "test")
        # the build directory exists for the whole build: a killed build leaves it for
        # recover_interrupted_builds, which knows its dataset from its name
        tmp = Path(tempfile.mkdtemp(prefix=f"{_BUILD_PREFIX}{_safe(dataset_id)}.", dir=root))
        try:
            t0 = time.perf_counter()
            buffers = _collect(fam.env_id, policy, units, seed, progress, backend, address, used)
            with _datasets_root(tmp), warnings.catch_warnings():
                warnings.filterwarnings("ignore", message=".*author_email.*", category=UserWarning)
                ds = minari.create_dataset_from_buffers(
                    dataset_id=dataset_id, buffer=buffers, env=gym.make(fam.env_id),
                    eval_env=gym.make(fam.env_id, **fam.test_agents[eval_unit(fam.env_id)]),
                    algorithm_name=f"{_ALGORITHM}{policy!r}",
                    author={"persim developers"}, code_permalink=code_permalink(),
                    description=f"{fam.env_id}: one trajectory for each of {len(units)} agents with "
                                f"their own physics, behaviour policy {policy!r}, seed {seed}.",
                    requirements=[f"persim=={persim_gym.__version__}"],
                    **reference_scores(fam.env_id),
                )
                ds.storage.update_metadata({"persim": {
                    "env_id": fam.env_id, "policy": policy, "seed": seed,
                    "units": [{k: float(v) for k, v in a.items()} for a in units],
                    "package_version": persim_gym.__version__,
                    "reference_returns": list(reference_returns(fam.env_id)),
                    "build_seconds": round(time.perf_counter() - t0, 2),
                    **({"behaviour_policies": used} if used else {}),
                }})
                # the arrays as the file gives them back, checked at every load
                ds.storage.update_metadata({"persim": {**ds.storage.metadata["persim"],
                                                       "arrays_sha256": arrays_sha256(_episodes(ds))}})
                built = get_dataset_path(dataset_id)
            dataset_path(dataset_id)   # no link planted on the way while the build ran
            # builds of other ids commit one at a time, the overlap checked again: a nested id
            # built meanwhile would otherwise be deleted with this one's old folder
            with exclusive_lock(root / COMMIT_LOCK, "the datasets root's commit lock", wait=True):
                if (other := _overlapping_dataset(dataset_id, root)) is not None:
                    raise ValueError(f"dataset_id {dataset_id!r}: {other} (built while this one "
                                     f"ran); ids whose folders nest are not allowed, choose another id")
                final.parent.mkdir(parents=True, exist_ok=True)
                # again: something may have been put there while this build collected
                _check_replaceable(dataset_id, final, force, " (it appeared while this build ran; "
                                   "the collected episodes are discarded)")
                if final.exists():  # --force: the old dataset waits inside the build directory ...
                    os.replace(final, tmp / _REPLACED)
                os.replace(built, final)  # ... until the new one is in place
        except Exception as e:
            kept = ", the old dataset is kept" if final.exists() else ""
            if is_disk_full(e, root):
                raise DiskFull(f"No space left on device writing dataset {dataset_id!r} under "
                               f"{root}; nothing was written{kept}") from None
            if is_file_too_large(e):
                raise WriteFailed(f"could not write dataset {dataset_id!r} under {root} (File too "
                                  f"large: a file-size limit, ulimit -f); nothing was "
                                  f"written{kept}") from None
            raise
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return load_dataset(dataset_id)


@dataclass
class Transitions:
    """All transitions of a dataset as flat arrays (row i: one step of unit ``unit[i]``)."""

    env_id: str
    obs: np.ndarray
    action: np.ndarray
    next_obs: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    unit: np.ndarray
    units: list[dict[str, float]]
    episode_start: np.ndarray  # index of each unit's first transition
    #: what the build was asked for (:func:`recipe_sha256`; None for a combined dataset) and the
    #: arrays it gave (:func:`arrays_sha256`): a model trained on these transitions records both,
    #: so a rebuild under it is noticed
    recipe_sha256: str | None = None
    sha256: str | None = None

    def __len__(self) -> int:
        return len(self.reward)


def local_datasets() -> dict[str, dict[str, Any]]:
    """``minari.list_local_datasets()``, once every ``metadata.json`` under the root is known to
    be a regular file (minari reads each, and a FIFO in its place would block the listing)."""
    root = get_dataset_path()
    for folder, dirs, names in os.walk(root):   # minari's listing follows links; this walk does not
        for name in dirs + names:
            if (Path(folder) / name).is_symlink():
                raise ValueError(f"{Path(folder) / name} is a symbolic link inside the datasets root "
                                 f"{root}; persim lists and reads datasets only in their own folders, so "
                                 f"remove the link")
    for meta in root.rglob("metadata.json"):
        if not meta.is_file():
            raise ValueError(f"{meta} is not a regular file (a FIFO, device or directory); remove "
                             f"it or rebuild that dataset")
    return minari.list_local_datasets()


def load_dataset(dataset_id: str) -> minari.MinariDataset:
    """``minari.load_dataset`` with one-line errors for an unknown id and for a damaged
    ``metadata.json`` or data file (first recovering a dataset an interrupted rebuild moved aside)."""
    path = dataset_path(dataset_id)
    if not path.exists():
        recover_interrupted_builds()
    if not path.exists():
        local = sorted(k for k in local_datasets() if k.startswith("persim/"))
        raise FileNotFoundError(f"no dataset {dataset_id!r} under {get_dataset_path()}; build it "
                                f"with `persim data build` (local persim datasets: "
                                f"{', '.join(local) or 'none'})")
    meta = path / "data" / "metadata.json"
    try:
        for f in (path / "data", *(path / "data").iterdir()):   # the folder's own regular files
            if f.is_symlink():
                raise ValueError(f"{f} is a symbolic link; a dataset's files are its folder's own "
                                 f"(persim never links them), so remove the link")
            if f != path / "data" and not f.is_file():   # a FIFO is refused, never waited on
                raise ValueError(f"dataset file {f} is not a regular file (a FIFO, device or directory)")
        raw = read_json_file(meta, "dataset file")
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"dataset {dataset_id!r}: {meta} is missing or malformed "
                         f"({type(e).__name__}); rebuild it with `persim data build ... --force`") from None
    except ValueError as e:
        raise ValueError(f"dataset {dataset_id!r}: {e}; rebuild it with `persim data build ... "
                         f"--force`") from None
    if not (isinstance(raw, dict) and raw.get("observation_space") and raw.get("action_space")):
        # minari would then gym.make the file's env_spec, whose entry point names any callable
        raise ValueError(f"dataset {dataset_id!r}: {meta} lacks the observation or action space, so "
                         f"minari would build the environment its env_spec names, which can run code; "
                         f"not read (rebuild it with `persim data build ... --force`)")
    if raw.get("dataset_id") != dataset_id:   # a folder copied under another name serves another dataset
        raise ValueError(f"dataset {dataset_id!r}: {meta} records the dataset "
                         f"{str(raw.get('dataset_id'))[:60]!r}; a dataset is read only under its own id "
                         f"(rebuild it with `persim data build ... --force`)")
    if raw.get("data_format") != "hdf5":
        raise ValueError(f"dataset {dataset_id!r}: {meta} records data_format "
                         f"{str(raw.get('data_format'))[:40]!r}; persim datasets are 'hdf5' (rebuild it "
                         f"with `persim data build ... --force`)")
    pinned = _pin(path / "data" / "main_data.hdf5", dataset_id)
    try:
        _check_self_contained(pinned, dataset_id, path / "data" / "main_data.hdf5")
        try:
            storage = _storage(path / "data", raw)
            storage._file_path = pinned   # minari's reads open the very file checked (a private field)
            storage._persim_pin = pinned, _identity(os.fstat(pinned.fileno()))
            ds = minari.MinariDataset(storage)
            ds.storage.get_episodes([0])  # opens the data file
        except Exception as e:  # h5py, minari and json raise several types for damaged files
            raise_if_interrupted(e)
            raise ValueError(f"dataset {dataset_id!r}: its data under {path / 'data'} is truncated or "
                             f"corrupt ({type(e).__name__}: {str(e)[:100]}); rebuild it with "
                             f"`persim data build ... --force`") from None
    except BaseException:
        pinned.close()
        raise
    weakref.finalize(ds.storage, pinned.close)
    return ds


def _identity(st: os.stat_result) -> tuple[int, ...]:
    return st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns


def _pin(file: Path, dataset_id: str) -> io.BufferedReader:
    """``file`` opened for the dataset's life: h5py reads the open file (its file-object driver),
    so a file renamed over it after the checks is never read. Closed when the dataset's storage
    goes."""
    try:
        fd = os.open(file, os.O_RDONLY | os.O_NONBLOCK | os.O_NOFOLLOW)   # nor a FIFO or a link swapped in
    except OSError as e:
        raise ValueError(f"dataset {dataset_id!r}: its data file {file} cannot be read ({e.strerror}); "
                         f"rebuild it with `persim data build ... --force`") from None
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise ValueError(f"dataset {dataset_id!r}: its data file {file} is not a regular file (a FIFO, "
                         f"device or directory)")
    return os.fdopen(fd, "rb")


def _check_unchanged(ds: minari.MinariDataset) -> None:
    """Refuse arrays read from a data file that was written to since it was checked (its size or
    modification time moved): they may hold what the check refused."""
    file, identity = getattr(ds.storage, "_persim_pin", (None, None))
    if file is not None and _identity(os.fstat(file.fileno())) != identity:
        raise ValueError(f"dataset {ds.spec.dataset_id!r}: its data file was written to while persim "
                         f"read it; nothing read is used (run the command again once the writer is done)")


def _check_self_contained(file: io.BufferedReader, dataset_id: str, where: Path) -> None:
    """Refuse a data file (``file``, open; ``where``, its path) whose arrays live elsewhere, before
    anything reads them: an external link or external storage names another path (any file, or
    a FIFO that blocks the reader), a virtual dataset maps other files; and a filter beyond
    HDF5's own (an unknown filter id loads a plugin). The walk reads links and array headers
    only, through HDF5's own visitors, which follow no soft or external link."""
    import h5py
    from h5py import h5d, h5l, h5o, h5z

    filters = {h5z.FILTER_DEFLATE, h5z.FILTER_SHUFFLE, h5z.FILTER_FLETCHER32, 32000}   # 32000: lzf

    def link(name: bytes, info: Any) -> str | None:
        return f"{name.decode(errors='replace')} is a link to another file" \
            if info.type == h5l.TYPE_EXTERNAL else None

    def array(name: bytes, info: Any) -> str | None:
        if info.type != h5o.TYPE_DATASET:
            return None
        where = name.decode(errors="replace")
        d = h5d.open(f.id, name)
        plist = d.get_create_plist()
        if plist.get_external_count() or plist.get_layout() == h5d.VIRTUAL:
            return f"{where} stores its array in other files"
        if any(plist.get_filter(i)[0] not in filters for i in range(plist.get_nfilters())):
            return f"{where} uses an HDF5 filter plugin"
        return None

    try:
        with h5py.File(file, "r") as f:
            problem = f.id.links.visit(link, info=True) or h5o.visit(f.id, array, info=True)
    except Exception as e:   # h5py raises several types for a damaged file
        raise_if_interrupted(e)
        raise ValueError(f"dataset {dataset_id!r}: its data file {where} is truncated or corrupt "
                         f"({type(e).__name__}); rebuild it with `persim data build ... --force`") from None
    if problem:
        raise ValueError(f"dataset {dataset_id!r}: {where}: {problem[:160]}, which `persim data build` "
                         f"never writes (its arrays would come from outside the dataset); not read, "
                         f"rebuild it with `persim data build ... --force`")


def _storage(data: Path, raw: dict) -> MinariStorage:
    """The dataset's storage from the metadata persim checked: the spaces come from that copy, so
    minari never reads the file again to decide whether to build its ``env_spec``'s environment
    (a file swapped between the check and such a read could name any callable)."""
    from minari.dataset._storages import get_minari_storage   # minari's own format registry

    return get_minari_storage("hdf5")(data, deserialize_space(raw["observation_space"]),
                                      deserialize_space(raw["action_space"]),
                                      jpeg_encoding=bool(raw.get("jpeg_encoding", True)))


def _episodes(ds: minari.MinariDataset) -> list[dict[str, Any]]:
    """Every episode of ``ds``; a file damaged past its first episode is a one-line error, and
    one whose episodes would not fit in memory (or hold other steps than its metadata records)
    is refused before they are read."""
    _check_sizes(ds)
    try:
        episodes = list(ds.storage.get_episodes(range(ds.total_episodes)))
    except Exception as e:
        raise_if_interrupted(e)
        raise ValueError(f"dataset {ds.spec.dataset_id!r}: its data under "
                         f"{get_dataset_path(ds.spec.dataset_id) / 'data'} is truncated or corrupt "
                         f"({type(e).__name__}: {str(e)[:100]}); rebuild it with "
                         f"`persim data build ... --force`") from None
    _check_unchanged(ds)
    return episodes


def _check_sizes(ds: minari.MinariDataset) -> None:
    """The steps and bytes the HDF5 file's episode arrays declare (read from their shapes, not
    their data: a 469 KB file of unwritten compressed chunks declared 5 GB), against the steps
    the metadata records and this machine's memory."""
    import h5py

    from persim_core.files import check_memory

    dataset_id, steps, size, long = ds.spec.dataset_id, 0, 0, ""
    try:
        with h5py.File(ds.storage._file_path, "r") as f:   # the pinned file load_dataset checked
            for name, group in f.items():
                arrays = {k: v for k, v in group.items() if isinstance(v, h5py.Dataset)} \
                    if isinstance(group, h5py.Group) else {}
                rewards = arrays.get("rewards")
                n = rewards.shape[0] if rewards is not None and rewards.shape else 0
                steps += n
                for a in _arrays_below(group):   # a step's record each, the first state's too
                    if a.shape and a.shape[0] > n + 1:
                        long = (f"{name}: its array {a.name.removeprefix(f'/{name}/')} declares "
                                f"{a.shape[0]:,} rows, more than its {n:,} steps")
                        break
                    size += a.size * a.dtype.itemsize
                if long:
                    break
    except Exception as e:   # h5py raises several types for a damaged file
        raise_if_interrupted(e)
        raise ValueError(f"dataset {dataset_id!r}: its data file is truncated or corrupt "
                         f"({type(e).__name__}); rebuild it with `persim data build ... --force`") from None
    rebuild = "the file is damaged, rebuild it with `persim data build ... --force`"
    if long:
        raise ValueError(f"dataset {dataset_id!r}: {long} (+1); {rebuild}")
    if steps != ds.storage.total_steps:
        raise ValueError(f"dataset {dataset_id!r}: its episodes hold {steps:,} steps, but its metadata "
                         f"records {ds.storage.total_steps:,}; rebuild it with `persim data build ... "
                         f"--force`")
    check_memory("dataset", dataset_id, 2 * size, label=f"dataset {dataset_id!r} ({steps:,} steps)",
                 advice=f"read it on a machine with more memory, or, if {rebuild}")


def _arrays_below(group: Any) -> Iterator[Any]:
    """Every HDF5 array in ``group`` and its subgroups (an episode's ``infos`` are read whole)."""
    import h5py

    if isinstance(group, h5py.Dataset):
        yield group
    elif isinstance(group, h5py.Group):
        for item in group.values():
            yield from _arrays_below(item)


def _check_units(units: Any, fam: Family, episodes: int, source: str,
                 field: str = "its metadata field persim.units") -> None:
    """A dataset's recorded unit table: a list of one dict per episode, each giving every covariate
    of ``fam`` (and any of its fixed parameters) as a finite number in its range; else one
    ValueError naming the dataset and the field."""
    field = f"{source}: {field}"
    if not isinstance(units, list) or len(units) != episodes:
        got = f"{len(units)} entries" if isinstance(units, list) else json.dumps(units)[:60]
        raise ValueError(f"{field} must be a list of one parameter dict per episode ({episodes}), got "
                         f"{got}; rebuild it with `persim data build ... --force`")
    for i, unit in enumerate(units):
        if not (isinstance(unit, dict) and set(fam.covariates) <= set(unit)
                and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                        and abs(v) < 1e308 and (isinstance(v, int) or math.isfinite(v))
                        for v in unit.values())):
            raise ValueError(f"{field}[{i}] must map {', '.join(fam.covariates)} (and any other "
                             f"parameter of {fam.env_id}) to finite numbers, got {json.dumps(unit)[:80]}; "
                             f"rebuild it with `persim data build ... --force`")
        try:
            fam.validate(unit)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{field}[{i}]: {e}; rebuild it with `persim data build ... --force`") from None


#: a persim dataset's build facts besides its env id and units: what each must be, and its check
_BUILD_FACTS = {
    "policy": ("a non-empty string (the behaviour policy's name, e.g. 'random')",
               lambda v: isinstance(v, str) and bool(v)),
    "seed": ("an int or null", lambda v: v is None or type(v) is int),
    "package_version": ("a string or null", lambda v: v is None or isinstance(v, str)),
    "build_seconds": ("a number or null", lambda v: v is None or type(v) in (int, float)),
    "arrays_sha256": ("a SHA-256 hex string (of the episodes' arrays, written at the build)",
                      is_sha256),
    "behaviour_policies": ("an object of policy names (train-agent-N) to SHA-256 hex strings",
                           lambda v: isinstance(v, dict) and all(
                               isinstance(k, str) and re.fullmatch(r"train-agent-\d{1,6}", k)
                               and is_sha256(h)
                               for k, h in v.items())),
}


def _check_build_facts(meta: dict[str, Any], source: str) -> None:
    """A dataset's recorded policy, seed, version and build time are of the types persim writes
    (``policy`` required); else one ValueError naming the dataset, the field and the value's type."""
    for k, (allowed, ok) in _BUILD_FACTS.items():
        if (k in meta or k == "policy") and not ok(meta.get(k)):
            raise ValueError(f"{source}: its metadata field persim.{k} must be {allowed}, got "
                             f"{json.dumps(meta.get(k))[:40]} ({type(meta.get(k)).__name__}); "
                             f"rebuild it with `persim data build ... --force`")


def persim_metadata(ds: minari.MinariDataset) -> dict[str, Any]:
    """The unit table and build facts of a persim dataset. A ``minari.combine_datasets`` of
    persim datasets has none of its own: its unit table is read from the episodes' infos, one
    unit per episode, so units of different source datasets keep different ids."""
    meta = ds.storage.metadata
    source = f"dataset {ds.spec.dataset_id!r}"
    if "persim" in meta:  # its env id goes to gym.make: only an exact persim id
        checked_env_id(meta["persim"].get("env_id") if isinstance(meta["persim"], dict) else None, source)
        _check_units(meta["persim"]["units"] if "units" in meta["persim"] else None,
                     family(meta["persim"]["env_id"]), ds.total_episodes, source)
        _check_build_facts(meta["persim"], source)
        return meta["persim"]
    spec = json.loads(meta["env_spec"]) if meta.get("env_spec") else {}
    try:
        fam = family(checked_env_id(spec.get("id"), source))
    except ValueError:
        fam = None
    if fam is None or not meta.get("combined_datasets"):
        raise ValueError(f"dataset {ds.spec.dataset_id!r} was not built by persim (no unit table)")
    combined = meta["combined_datasets"]
    if not isinstance(combined, list) or not all(isinstance(c, str) for c in combined):
        raise ValueError(f"dataset {ds.spec.dataset_id!r}: its metadata's combined_datasets must be a "
                         f"list of dataset ids, got {str(combined)[:60]!r}; rebuild it with "
                         f"`persim data build ... --force`")
    units = [{p.name: _first_info(ep["infos"][p.name]) for p in fam.params if p.name in ep["infos"]}
             for ep in _episodes(ds)]
    _check_units(units, fam, ds.total_episodes, source, "the unit of its episodes' infos")
    return {"env_id": fam.env_id, "policy": "+".join(meta["combined_datasets"]), "seed": None,
            "units": units, "package_version": None, "combined_from": list(meta["combined_datasets"])}


def _first_info(value: Any) -> Any:
    """An episode's parameter as its infos record it (the first step's; None where it has none,
    for :func:`_check_units` to refuse)."""
    a = np.asarray(value)
    return a.flat[0].item() if a.size and a.dtype.kind in "biuf" else None


#: the largest magnitude a dataset's observation, action or reward may have (HalfCheetah's reach ~70)
VALUE_LIMIT = 1e6


def _check_episodes(episodes: list[dict[str, Any]], env_id: str, source: str) -> None:
    """Each episode's arrays against ``env_id``'s spaces: one more observation than actions, of the
    observation shape, finite numbers; actions of the action shape (Discrete: integers in range);
    rewards, terminations and truncations one per action; else one ValueError naming the episode."""
    env = gym.make(env_id)
    obs_shape, space = env.observation_space.shape, env.action_space
    env.close()
    discrete = isinstance(space, gym.spaces.Discrete)
    reward = family(env_id).reward
    for i, ep in enumerate(episodes):
        where = f"{source}: episode {i}"
        keys = ("observations", "actions", "rewards", "terminations", "truncations")
        arrays = {k: np.asarray(ep[k]) for k in keys}
        n = len(arrays["rewards"])
        want = {"observations": (n + 1, *obs_shape), "actions": (n, *space.shape), "rewards": (n,),
                "terminations": (n,), "truncations": (n,)}
        for key, a in arrays.items():
            kinds = "iu" if key == "actions" and discrete else "biuf"
            if a.shape != want[key] or a.dtype.kind not in kinds:
                raise ValueError(f"{where}: {key} must be {'integers' if kinds == 'iu' else 'numbers'} "
                                 f"of shape {want[key]}, got {a.dtype} of shape {a.shape}; rebuild it "
                                 f"with `persim data build ... --force`")
            if a.dtype.kind == "f" and not np.isfinite(a).all():
                raise ValueError(f"{where}: {key} hold non-finite values; rebuild it with "
                                 f"`persim data build ... --force`")
            if key in ("observations", "actions", "rewards") and a.size and np.abs(a).max() > VALUE_LIMIT:
                # finite, but squares overflow float32: training would end in an inf loss
                raise ValueError(f"{where}: {key} reach {float(np.abs(a).max()):.3g}, beyond {VALUE_LIMIT:g} "
                                 f"(no persim environment comes near); rebuild it with `persim data "
                                 f"build ... --force`")
        if discrete and not ((arrays["actions"] >= 0) & (arrays["actions"] < space.n)).all():
            bad = arrays["actions"][(arrays["actions"] < 0) | (arrays["actions"] >= space.n)][0]
            raise ValueError(f"{where}: actions must be in 0..{space.n - 1}, got {bad}; rebuild it "
                             f"with `persim data build ... --force`")
        _check_episode_end(arrays, family(env_id), discrete, where)
        # every family's reward is a function of the step (the real envs compute it so): a reward
        # it cannot give is damage (float32 observations round Pendulum's by ~1e-7)
        obs, rewards = arrays["observations"].astype(np.float64), arrays["rewards"].astype(np.float64)
        acts = arrays["actions"] if discrete else arrays["actions"].astype(np.float64)
        expected = np.broadcast_to(np.asarray(reward(obs[:-1], acts, obs[1:]), dtype=np.float64), (n,))
        off = np.abs(rewards - expected) > 1e-4 * (1 + np.abs(expected))
        if off.any():
            k = int(np.argmax(off))
            raise ValueError(f"{where}: step {k}'s reward is {rewards[k]:g}, which {env_id} gives as "
                             f"{expected[k]:g} for that step; the file is damaged, rebuild it with "
                             f"`persim data build ... --force`")


def _check_episode_end(arrays: dict[str, np.ndarray], fam: Family, discrete: bool, where: str) -> None:
    """An episode ends at its last step and only there: no termination or truncation flag before
    it, nor a step the family's rule ends; its last step terminated exactly where that rule says,
    and truncated exactly at the time limit (a flag moved or flipped would cut training's
    rollouts where the agent never stopped)."""
    term, trunc = arrays["terminations"].astype(bool), arrays["truncations"].astype(bool)
    n, limit = len(term), fam.max_episode_steps
    rebuild = "the file is damaged, rebuild it with `persim data build ... --force`"
    early = np.flatnonzero(term[:-1] | trunc[:-1])
    if len(early):
        raise ValueError(f"{where}: step {early[0]} of {n} is flagged terminated or truncated, but the "
                         f"episode goes on; {rebuild}")
    if n > limit:
        raise ValueError(f"{where}: {n} steps, beyond {fam.env_id}'s time limit of {limit}; {rebuild}")
    obs = arrays["observations"].astype(np.float64)
    act = arrays["actions"] if discrete else arrays["actions"].astype(np.float64)
    ends = np.broadcast_to(np.asarray(fam.terminated(obs[:-1], act, obs[1:]), dtype=bool), (n,))
    if ends[:-1].any():   # the family's rule ends the episode at a step it goes on after
        k = int(np.argmax(ends[:-1]))
        raise ValueError(f"{where}: step {k} of {n} ends the episode by {fam.env_id}'s rule, but the "
                         f"episode goes on; {rebuild}")
    want_term, want_trunc = bool(ends[-1]), n == limit
    if not (want_term or want_trunc):
        raise ValueError(f"{where}: it ends after {n} steps, where neither {fam.env_id}'s rule ends an "
                         f"episode nor its time limit ({limit}) is reached; {rebuild}")
    if (bool(term[-1]), bool(trunc[-1])) != (want_term, want_trunc):
        raise ValueError(f"{where}: its last step (of {n}) is flagged terminated={bool(term[-1])}, "
                         f"truncated={bool(trunc[-1])}; {fam.env_id} ends such an episode with "
                         f"terminated={want_term}, truncated={want_trunc}; {rebuild}")


def _check_episode_units(episodes: list[dict[str, Any]], units: list[dict[str, float]], source: str,
                         numbered: bool = True) -> None:
    """Episode ``i`` is unit ``i``'s trajectory: its infos record its unit number (``numbered``: a
    persim build's; a combined dataset's record their source's) and the unit table's parameters
    (one unit's data under another's physics would train silently; a build writes both, so an
    episode without them is refused too). Minari numbers the episodes by their HDF5 group names,
    so an ``id`` attribute edited in the file is never read."""
    rebuild = "rebuild it with `persim data build ... --force`"
    for i, ep in enumerate(episodes):
        infos = ep.get("infos") or {}
        uid = int(ep["id"])
        for name, value in (({"unit": uid} if numbered else {}) | units[uid]).items():
            if name not in infos:
                raise ValueError(f"{source}: episode {i} records no {name} in its infos (a build writes "
                                 f"it at every step); {rebuild}")
            a = np.asarray(infos[name])   # every step's record (the first alone was checked once)
            off = (~np.isclose(a, value, rtol=1e-6, atol=0.0) if a.size and a.dtype.kind in "biuf"
                   else np.ones(1, bool))
            if off.any():
                k = int(np.argmax(off))
                shown = (f"{a.flat[k].item():g} at step {k}" if a.size and a.dtype.kind in "biuf"
                         else "nothing")
                raise ValueError(f"{source}: episode {i} records {name}={shown} in its infos, but the "
                                 f"unit table gives {value:g}; {rebuild}")


def _checked_episodes(ds: minari.MinariDataset, meta: dict[str, Any]) -> tuple[list[dict[str, Any]], str]:
    """Every episode of ``ds``, checked against the env's spaces, the unit table and the arrays'
    recorded SHA-256, and that SHA-256 (computed where the dataset records none)."""
    source = f"dataset {ds.spec.dataset_id!r}"
    episodes = _episodes(ds)
    _check_episodes(episodes, meta["env_id"], source)
    _check_episode_units(episodes, meta["units"], source, "combined_from" not in meta)
    if "combined_from" not in meta:
        _check_episode_starts(ds, meta, source)
    # last: the checks above name what is wrong; this one finds a change they cannot see (a value
    # moved within its bounds). A dataset built before persim recorded the hash has none to check
    got = arrays_sha256(episodes)
    if "arrays_sha256" in meta and got != meta["arrays_sha256"]:
        raise ValueError(f"{source}: its arrays hash to {got[:12]}…, not the arrays_sha256 "
                         f"{meta['arrays_sha256'][:12]}… its metadata records from the build; the "
                         f"file is damaged, rebuild it with `persim data build ... --force`")
    return episodes, got


def arrays_sha256(episodes: list[dict[str, Any]]) -> str:
    """SHA-256 over every episode's observations, actions, rewards, terminations and truncations,
    in episode order, as the file gives them: a dataset's ``sha256`` (its card's)."""
    h = hashlib.sha256()
    for ep in episodes:
        for key in ("observations", "actions", "rewards", "terminations", "truncations"):
            h.update(np.ascontiguousarray(ep[key]).tobytes())
    return h.hexdigest()


def _check_episode_starts(ds: minari.MinariDataset, meta: dict[str, Any], source: str) -> None:
    """Each episode of a build records how it was reset: its unit's physics (``options``) and the
    seed drawn from the build's seed and its unit (``SeedSequence([seed, unit])``); minari's
    metadata names the build's policy. An edited seed or policy in persim's metadata, or an
    episode's reset edited in the file, is refused."""
    import h5py

    rebuild = "rebuild it with `persim data build ... --force`"
    algorithm = ds.storage.metadata.get("algorithm_name")   # minari's record of the build's policy
    if isinstance(algorithm, str) and algorithm.startswith(_ALGORITHM) \
            and algorithm != f"{_ALGORITHM}{meta['policy']!r}":
        raise ValueError(f"{source}: its metadata records behaviour policy {meta['policy']!r}, but it was "
                         f"built by {algorithm.removeprefix(_ALGORITHM)}; {rebuild}")
    seed = meta["seed"]
    seeded = isinstance(seed, int) and not isinstance(seed, bool) and seed >= 0
    try:
        with h5py.File(ds.storage._file_path, "r") as f:   # the pinned file load_dataset checked
            for i, unit in enumerate(meta["units"]):
                attrs = f[f"episode_{i}"].attrs
                params = {k.removeprefix("options/params/"): float(attrs[k]) for k in attrs
                          if k.startswith("options/params/")}
                if params != unit:
                    raise ValueError(f"{source}: episode {i} was reset with {params or 'no physics'}, but "
                                     f"the unit table gives {unit}; {rebuild}")
                want = int(np.random.SeedSequence([seed, i]).generate_state(1)[0]) if seeded else None
                got = attrs.get("seed")
                if want is None or got is None or int(got) != want:
                    raise ValueError(f"{source}: episode {i} was reset with seed {got}, not the one the "
                                     f"build's seed {seed!r} gives ({want}); {rebuild}")
    except (KeyError, TypeError, OSError) as e:   # a group or attribute h5py cannot give
        raise ValueError(f"{source}: its episodes do not record how they were reset ({type(e).__name__}); "
                         f"{rebuild}") from None


def load_transitions(dataset_id: str) -> Transitions:
    """Read a persim dataset into flat arrays: per-episode reads, no per-step Python loop; every
    episode checked against the env's spaces first."""
    ds = load_dataset(dataset_id)
    meta = persim_metadata(ds)
    episodes, sha = _checked_episodes(ds, meta)
    lengths = np.array([len(ep["rewards"]) for ep in episodes])

    def cat(key: str, sl: slice = slice(None)) -> np.ndarray:
        return np.concatenate([np.asarray(ep[key])[sl] for ep in episodes])
    return Transitions(
        env_id=meta["env_id"],
        obs=cat("observations", slice(None, -1)),
        action=cat("actions"),
        next_obs=cat("observations", slice(1, None)),
        reward=cat("rewards"),
        terminated=cat("terminations"),
        truncated=cat("truncations"),
        unit=np.repeat(np.array([int(ep["id"]) for ep in episodes]), lengths),
        units=meta["units"],
        episode_start=np.concatenate([[0], np.cumsum(lengths)[:-1]]),
        recipe_sha256=None if "combined_from" in meta else recipe_sha256(
            meta["env_id"], meta["policy"], meta["seed"], meta["units"]),
        sha256=sha,
    )


def recipe_sha256(env_id: str, policy: str, seed: Any, units: list[dict[str, float]]) -> str:
    """SHA-256 of what a build was asked for (env id, behaviour policy, seed and the unit table:
    every unit's physics) as canonical JSON: keys sorted, no spaces, floats as Python writes them
    (exact). Rebuilt on any CPU, a dataset has the same one."""
    text = json.dumps({"env_id": env_id, "policy": policy, "seed": seed,
                       "units": [{k: float(v) for k, v in u.items()} for u in units]},
                      sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def statistics(dataset_id: str) -> dict[str, Any]:
    """Units, episodes, transitions, return and length statistics, the test agents' returns, and
    two content hashes: ``sha256`` over all arrays in episode order, ``recipe_sha256`` over what
    the build was asked for (:func:`recipe_sha256`; the episodes' infos, options and seeds are
    checked against it)."""
    ds = load_dataset(dataset_id)
    meta = persim_metadata(ds)
    episodes, sha = _checked_episodes(ds, meta)   # as training reads them
    returns = [float(np.sum(ep["rewards"])) for ep in episodes]
    lengths = [len(ep["rewards"]) for ep in episodes]
    r, n = np.array(returns), np.array(lengths)
    return {
        "dataset_id": dataset_id, "env_id": meta["env_id"], "policy": meta["policy"],
        "seed": meta["seed"], "package_version": meta["package_version"],
        "units": len(meta["units"]), "episodes": int(ds.total_episodes),
        "transitions": int(n.sum()), "return_mean": float(r.mean()), "return_std": float(r.std()),
        "return_min": float(r.min()), "return_max": float(r.max()),
        "length_mean": float(n.mean()), "length_min": int(n.min()), "length_max": int(n.max()),
        "test_agent_returns": [float(x) for x in r[:5]],
        "build_seconds": meta.get("build_seconds"), "sha256": sha,
        "recipe_sha256": recipe_sha256(meta["env_id"], meta["policy"], meta["seed"], meta["units"]),
    }


def delete(dataset_id: str) -> None:
    """Remove a local dataset (used by ``--force`` rebuilds and tests)."""
    shutil.rmtree(dataset_path(dataset_id), ignore_errors=True)
