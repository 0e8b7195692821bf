"""Files written whole or not at all: a temporary name beside the target, then a rename."""

from __future__ import annotations

import contextlib
import errno
import hashlib
import itertools
import json
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any


class WriteFailed(OSError):
    """A write the operating system refused (a file-size limit, an I/O error); what was there
    before is kept."""


class DiskFull(WriteFailed):
    """No space was left on the device while writing; what was there before is kept."""


#: torch's words for a write the operating system refused (its errors carry no errno)
_TORCH_WRITE_ERRORS = ("unexpected pos", "PytorchStreamWriter failed", "file write failed")


def is_disk_full(error: BaseException, directory: str | Path) -> bool:
    """Whether ``error`` came from a full device: ENOSPC, or a library's own error (torch, HDF5
    name no errno) raised while ``directory``'s device has less than 1 MiB free."""
    if isinstance(error, OSError) and error.errno == errno.ENOSPC:
        return True
    try:
        return "No space left on device" in str(error) or shutil.disk_usage(directory).free < 2**20
    except OSError:
        return False


def is_sha256(value: object) -> bool:
    """Whether ``value`` is a SHA-256 as persim records them: 64 lowercase hex digits."""
    return isinstance(value, str) and len(value) == 64 and all(c in "0123456789abcdef" for c in value)


def is_file_too_large(error: BaseException) -> bool:
    """Whether ``error`` came from a file-size limit (``ulimit -f``): EFBIG, or HDF5's own error
    naming it (errno 27 inside a RuntimeError or OSError text)."""
    return (isinstance(error, OSError) and error.errno == errno.EFBIG) or (
        isinstance(error, (OSError, RuntimeError)) and (
            "File too large" in str(error) or "file too large" in str(error)))


def _write_error(error: BaseException, path: Path) -> WriteFailed | None:
    """The one-line error for a failed write of ``path``, or ``None`` if ``error`` is no write error."""
    if isinstance(error, WriteFailed):
        return error
    if is_disk_full(error, path.parent):
        return DiskFull(f"No space left on device writing {path}; it was left as it was")
    if (isinstance(error, OSError) and error.errno in (errno.EFBIG, errno.EIO, errno.EDQUOT)) or (
            isinstance(error, RuntimeError) and any(w in str(error) for w in _TORCH_WRITE_ERRORS)):
        why = os.strerror(error.errno) if isinstance(error, OSError) else "the write was refused"
        return WriteFailed(f"could not write {path} ({why}: a file-size limit or an I/O error); "
                           f"it was left as it was")
    return None


def torch_bytes(obj: Any) -> bytes:
    """``torch.save(obj)`` as bytes: the same object gives the same bytes (saving to a named file
    records the file's name inside the archive)."""
    import io

    import torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def tensor_digest(obj: Any) -> str:
    """SHA-256 of nested dicts/lists of tensors and plain values, in a canonical order: stored
    inside a checkpoint and compared on load, it catches bytes damaged after the write."""
    import hashlib

    import torch

    h = hashlib.sha256()

    def walk(x: Any) -> None:
        if torch.is_tensor(x):
            t = x.detach().cpu().contiguous().reshape(-1)
            h.update(f"T{t.dtype}{tuple(x.shape)}".encode())
            h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
        elif isinstance(x, dict):
            h.update(b"{")
            for k in sorted(x, key=repr):
                h.update(repr(k).encode())
                walk(x[k])
            h.update(b"}")
        elif isinstance(x, (list, tuple)):
            h.update(b"[")
            for v in x:
                walk(v)
            h.update(b"]")
        else:
            h.update(repr(x).encode())
    walk(obj)
    return h.hexdigest()


def save_with_digest(path: str | Path, state: dict[str, Any]) -> Path:
    """``state`` saved by torch to ``path`` through :func:`atomic_target`, with its
    :func:`tensor_digest` under ``"digest"`` (read back with :func:`digest_matches`)."""
    data = torch_bytes({**state, "digest": tensor_digest(state)})
    with atomic_target(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def digest_matches(loaded: dict[str, Any]) -> bool:
    """Whether a state saved by :func:`save_with_digest` is unchanged; removes the digest from it."""
    return loaded.pop("digest", None) == tensor_digest(loaded)


def check_disk(name: str, value: object, directory: str | Path, needed_bytes: float) -> None:
    """Refuse ``name=value`` before any work when ``directory`` (or its nearest existing parent)
    has less free space than ``needed_bytes`` (the caller's estimate)."""
    where = Path(directory).absolute()
    while not where.exists() and where != where.parent:
        where = where.parent
    free = shutil.disk_usage(where).free
    if needed_bytes > free:
        raise ValueError(f"{name}={value} needs about {needed_bytes / 2**20:,.0f} MiB on disk; "
                         f"{where} has {free / 2**20:,.0f} MiB free")
    import resource   # a file-size limit (ulimit -f) makes HDF5 crash as a full disk can
    limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
    if limit != resource.RLIM_INFINITY and needed_bytes > limit:
        raise ValueError(f"{name}={value} needs about {needed_bytes / 2**20:,.1f} MiB in one file; "
                         f"this process may write files of at most {limit / 2**20:,.1f} MiB (ulimit -f)")


#: persim's own packages, siblings of this one: the shipped behaviour policies and the code live
#: there, and a reinstall would replace whatever was written into them
PACKAGES = ("persim_agent", "persim_core", "persim_gym")


def check_outside_packages(flag: str, out: str | Path) -> None:
    """Refuse an output place ``out`` (a folder, or a file's) inside one of persim's packages
    (:data:`PACKAGES`) with one ValueError naming ``flag``; a link loop is left to the write
    check, which names it."""
    try:
        here = Path(out).resolve()
    except (OSError, RuntimeError):
        return
    for name in PACKAGES:
        folder = Path(__file__).resolve().parent.parent / name
        if here == folder or folder in here.parents:
            raise ValueError(f"{flag} {out} is inside persim's package folder {folder} (the shipped "
                             f"behaviour policies and code, which persim never writes); choose a "
                             f"directory outside it")


def refuse_links_below(root: str | Path, *relative: str | Path) -> None:
    """Refuse a symbolic link at any folder or file between ``root`` (itself not checked: the
    caller named it) and each ``relative`` path below it, before anything is written there: a
    link planted inside an output folder would take its files elsewhere."""
    root = Path(root)
    for rel in map(Path, relative):
        here = root
        for part in rel.parts:
            here = here / part
            if here.is_symlink():
                raise ValueError(f"{here} is a symbolic link inside {root}; persim writes there only "
                                 f"through folders and files of its own (remove the link)")


def check_output_name(*paths: str | Path) -> None:
    """Refuse a directory (not a link to one), or a device, FIFO or socket, planted where persim
    writes a file: renaming a new file onto it would replace the node (a link is replaced, never
    followed)."""
    import stat

    for path in map(Path, paths):
        try:
            mode = os.lstat(path).st_mode
        except OSError:
            continue
        if stat.S_ISDIR(mode):
            raise FileExistsError(f"{path} is a directory, where persim writes a file; remove it")
        if not (stat.S_ISREG(mode) or stat.S_ISLNK(mode)):
            raise FileExistsError(f"{path} is a device, FIFO or socket, not a file persim may "
                                  f"replace; give another path")


#: the largest JSON file persim reads (summaries, cards, states): a bigger one is not persim's
MAX_JSON_BYTES = 64 * 2**20


def read_json_file(path: str | Path, what: str = "file") -> Any:
    """``json.loads`` of :func:`read_regular_file` capped at :data:`MAX_JSON_BYTES`, as UTF-8 (a
    binary file is a UnicodeDecodeError, not a guess at another encoding). A key given twice in
    one object is a ValueError: readers that keep the first and those that keep the last would
    see different files."""
    return parse_json(read_regular_file(path, what, MAX_JSON_BYTES), f"{what} {path}")


def parse_json(data: bytes, what: str) -> Any:
    """``json.loads`` of UTF-8 ``data``, a key given twice in one object or a nesting too deep
    to read refused (a ValueError naming ``what``)."""
    def unique(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
        keys = [k for k, _ in pairs]
        if len(set(keys)) < len(keys):
            twice = next(k for k in keys if keys.count(k) > 1)
            raise ValueError(f"the key {twice!r} appears twice in one object of {what}")
        return dict(pairs)

    text = data.decode("utf-8")
    try:
        return json.loads(text, object_pairs_hook=unique, parse_int=_bounded_int)
    except RecursionError:   # json's reader recurses: thousands of nested brackets
        raise ValueError(f"{what} is nested too deeply to read; it is not one persim wrote") from None
    except ValueError as e:
        if isinstance(e, json.JSONDecodeError) or "appears twice" in str(e):
            raise
        raise json.JSONDecodeError(str(e), text, 0) from None   # the callers name the file


def _bounded_int(digits: str) -> int:
    """A JSON integer of at most 100 digits (Python refuses 4,300 with a message naming no file;
    no persim file holds an integer beyond 2**64)."""
    if len(digits.lstrip("-")) > 100:
        raise ValueError(f"an integer of {len(digits.lstrip('-')):,} digits, beyond any persim writes")
    return int(digits)


#: the largest weights file persim reads (simulators, training states, covariate maps)
MAX_WEIGHTS_BYTES = 4 * 2**30


def read_regular_file(path: str | Path, what: str = "file", max_bytes: int = MAX_WEIGHTS_BYTES) -> bytes:
    """The bytes of a regular file (links followed) of at most ``max_bytes``, for ``torch.load``:
    a FIFO, device or directory, or a larger file, is a ValueError naming it, never a read that
    blocks or fills memory. A missing file is FileNotFoundError."""
    import stat

    path = Path(path)
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            kind = ("a directory" if stat.S_ISDIR(st.st_mode) else "a FIFO" if stat.S_ISFIFO(st.st_mode)
                    else "a socket" if stat.S_ISSOCK(st.st_mode) else "a device")
            raise ValueError(f"{what} {path} is not a regular file ({kind})")
        if st.st_size > max_bytes:
            raise ValueError(f"{what} {path} is {st.st_size} bytes, more than any persim writes "
                             f"({max_bytes})")
        with os.fdopen(fd, "rb", closefd=False) as f:
            data = f.read(min(st.st_size, max_bytes) + 1)   # read(n) allocates n bytes first
    finally:
        os.close(fd)
    if len(data) > min(st.st_size, max_bytes):
        raise ValueError(f"{what} {path} grew while it was read")
    return data


def load_weights(source: Any) -> Any:
    """``torch.load(source, weights_only=True)`` onto the CPU, torch's warnings about a foreign
    file (a raw pickle's protocol, ...) silenced: the callers turn any exception into their own
    one-line error naming the file, and nothing of a refused file is unpickled."""
    import warnings

    import torch

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        loaded = torch.load(source, map_location="cpu", weights_only=True)
    _check_views(loaded)
    return loaded


def _check_views(value: Any, depth: int = 0) -> None:
    """Refuse a tensor that declares more elements than its storage holds (a stride of 0 lets a
    136 KB file declare 10**11 elements, allocated by the first whole-tensor operation); persim
    saves only plain tensors."""
    import torch

    if torch.is_tensor(value):
        held = value.untyped_storage().nbytes() // max(1, value.element_size())
        if value.numel() > held:
            raise ValueError(f"a tensor of shape {tuple(value.shape)} declares {value.numel():,} elements "
                             f"over a storage of {held:,} (a stride trick; persim saves plain tensors)")
    elif depth < 32 and isinstance(value, dict):
        for v in value.values():
            _check_views(v, depth + 1)
    elif depth < 32 and isinstance(value, (list, tuple)):
        for v in value:
            _check_views(v, depth + 1)


#: how many bytes longer than its target's name the temporary name of :func:`atomic_target` is
#: (a dot, a dot, mkstemp's 8 random characters and ``.tmp``)
TEMPORARY_NAME_EXTRA = 14


@contextmanager
def atomic_target(path: str | Path) -> Iterator[Path]:
    """A unique temporary file beside ``path`` (parents created) for the block to write; it is
    renamed onto ``path`` when the block succeeds and removed when it fails (a full device
    raises :class:`DiskFull`, another refused write :class:`WriteFailed`, ``path`` left as it
    was). A directory at ``path`` is refused before anything is written."""
    path = Path(path)
    check_output_name(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}")
    os.close(fd)
    try:
        yield Path(tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp's 0600 would make the result private
        os.replace(tmp, path)
    except Exception as e:
        failed = _write_error(e, path)
        if failed is None or failed is e:
            raise
        raise failed from None
    finally:
        Path(tmp).unlink(missing_ok=True)


class DeferredSignals:
    """Ctrl-C and SIGTERM that arrive between :meth:`begin` and :meth:`end` take effect at
    :meth:`end`: for a group of renames that must all happen (a model's weights and its summary,
    a policy and its card), entered as the first callback of their ``ExitStack`` with ``begin()``
    as the block's last line. Outside the main thread it does nothing (no handler can be set)."""

    def __init__(self) -> None:
        self._old: dict[int, Any] = {}
        self._got: list[int] = []

    def begin(self) -> None:
        import signal
        import threading

        if threading.current_thread() is threading.main_thread():
            self._old = {s: signal.signal(s, lambda n, f: self._got.append(n))
                         for s in (signal.SIGINT, signal.SIGTERM)}

    def end(self) -> None:
        import signal

        for s, handler in self._old.items():
            signal.signal(s, handler)
        self._old = {}
        if self._got:
            handler = signal.getsignal(self._got[0])
            if callable(handler):
                handler(self._got[0], None)        # persim's: KeyboardInterrupt, exit 130
            elif handler == signal.SIG_DFL:
                signal.raise_signal(self._got[0])


def write_together(files: Mapping[str | Path, str | bytes | Callable[[Path], Any]]) -> None:
    """Write each of ``files`` (path -> text, bytes, or a function writing the temporary path it
    is given) through :func:`atomic_target`, and rename them into place only once all are
    written, the renames not parted by Ctrl-C or SIGTERM: a failure leaves every old file as it
    was (a model's weights and summary, a card's two files, a report and its picture)."""
    deferred = DeferredSignals()
    with contextlib.ExitStack() as stack:
        stack.callback(deferred.end)
        for path, content in files.items():
            tmp = stack.enter_context(atomic_target(path))
            if isinstance(content, str):
                tmp.write_text(content)
            elif isinstance(content, bytes):
                tmp.write_bytes(content)
            else:
                content(tmp)
        deferred.begin()


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` (parents created) so that no reader sees a partial file."""
    with atomic_target(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def write_json_atomic(path: str | Path, obj: Any, indent: int = 1) -> Path:
    """:func:`write_text_atomic` of :func:`json_text` of ``obj``."""
    return write_text_atomic(path, json_text(obj, indent))


def raise_if_interrupted(e: BaseException) -> None:
    """Raise ``KeyboardInterrupt`` where ``e`` was caused by one (Ctrl-C or SIGTERM, persim's
    handler raises it): one that reached Python inside C code (h5py's visitors) comes back as a
    ``SystemError`` caused by it, and an error wrapping that is an interruption, not damage."""
    seen = e
    while seen is not None:
        if isinstance(seen, KeyboardInterrupt):
            raise KeyboardInterrupt from None
        seen = seen.__cause__ or seen.__context__


def card_digest(fields: dict[str, Any]) -> str:
    """SHA-256 of a card's fields but its own ``card_sha256``, as canonical JSON (keys sorted, no
    spaces): a card whose numbers were edited after it was written no longer matches it."""
    body = {k: v for k, v in fields.items() if k != "card_sha256"}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def json_text(obj: Any, indent: int = 1) -> str:
    """``obj`` as the JSON persim writes (non-JSON values via ``str``, a final newline)."""
    return json.dumps(obj, indent=indent, default=str) + "\n"


def save_figure_atomic(fig: Any, path: str | Path, dpi: int = 110) -> Path:
    """``fig.savefig`` (a matplotlib figure, PNG) through :func:`atomic_target`."""
    write_together({path: figure_writer(fig, dpi)})
    return Path(path)


def figure_writer(fig: Any, dpi: int = 110) -> Callable[[Path], None]:
    """A :func:`write_together` writer of ``fig`` (a matplotlib figure) as PNG."""
    return lambda tmp: fig.savefig(tmp, dpi=dpi, format="png")


class LockedError(FileExistsError):
    """Another live process holds the lock."""


#: the lock every training holds on its output folder (a model's, a policy's, behaviour policies',
#: each of reproduce's models)
TRAINING_LOCK = ".persim-train.lock"


@contextmanager
def exclusive_lock(path: str | Path, what: str, wait: bool = False) -> Iterator[None]:
    """Hold an advisory lock on ``path`` (created, with the holder's pid) for the block, or raise
    :class:`LockedError` naming ``what`` when another process holds it. The operating system drops
    the lock when its holder dies, so a killed process never leaves a stale lock (POSIX only); the
    file is removed when the block ends. A symbolic link, a hard-linked or a non-regular file at
    ``path`` is refused, never opened for writing (it would be another file's content). With
    ``wait``, the block waits for the holder instead (for short critical sections)."""
    import errno
    import fcntl
    import stat

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    flags = os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
    while True:
        try:
            fd = os.open(path, flags, 0o644)
        except OSError as e:
            if e.errno == errno.ELOOP:
                raise ValueError(f"{path} is a symbolic link; a lock is never taken through one") from None
            if e.errno == errno.EISDIR:
                raise ValueError(f"{path} is a directory, where persim keeps a lock file; "
                                 f"remove it") from None
            raise
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_nlink != 1:
            os.close(fd)
            raise ValueError(f"{path} is not a plain file of its own (a hard link or a device); "
                             f"remove it, a lock is never taken on another file")
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            os.close(fd)
            raise LockedError(f"{what} is in use by another process (pid {holder}); wait for it to "
                              f"finish") from None
        try:
            current = os.stat(path, follow_symlinks=False).st_ino
        except FileNotFoundError:
            current = None
        if current == st.st_ino:
            break
        os.close(fd)   # the previous holder removed the file as we opened it: lock the new one
    try:
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, str(os.getpid()).encode(), 0)
        except OSError as e:   # a full disk or a file-size limit: the error names no file
            raise (_write_error(e, path) or e) from None
        yield
    finally:
        try:
            os.unlink(path)   # while still held: a waiting process then finds no file, or a new one
        except FileNotFoundError:
            pass
        os.close(fd)          # closing releases the lock


def env_bytes(entry_point: str, state_dim: int) -> int:
    """About how much memory one real env takes: 1 MiB for a MuJoCo one (measured: 1.06 MiB per
    HeteroHalfCheetah-v0), a row of its numpy vector env for the classic ones."""
    return 2**20 if "mujoco" in entry_point else 64 * state_dim


def check_memory(name: str, value: object, needed_bytes: float, share: float = 0.5, *,
                 label: str | None = None, advice: str = "use a smaller value") -> None:
    """Refuse ``name=value`` (or ``label``, where the size comes from several settings) before
    allocating when it would need more than ``share`` of this machine's memory, or more than this
    process may still map under its address-space limit (``ulimit -v``), ``needed_bytes`` being
    the caller's estimate; ``advice`` ends the message."""
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return  # unknown here: no check
    limit, what = share * total, f"{share:.0%} of this machine's {total / 2**30:.1f} GiB"
    left = _address_space_left()
    if left is not None and left < limit:
        limit, what = left, f"the {max(left, 0) / 2**30:.1f} GiB this process may still map (ulimit -v)"
    if needed_bytes > limit:
        raise ValueError(f"{label or f'{name}={value}'} would need about {needed_bytes / 2**30:.1f} GiB, "
                         f"more than {what}; {advice}")


def _address_space_left() -> float | None:
    """Bytes this process may still map under ``RLIMIT_AS`` (``None``: no limit, or unknown)."""
    import resource

    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if soft == resource.RLIM_INFINITY:
        return None
    try:
        with open("/proc/self/statm") as f:
            mapped = int(f.read().split()[0]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return None
    return float(soft - mapped)


def keep_as_evidence(file: Path) -> Path | None:
    """A hard link to ``file`` under a name not taken yet (``<name>.replaced-<time>[-n]``); a
    symbolic link is kept as a link to the same target (never followed); ``None`` when there is
    no ``file``."""
    if not os.path.lexists(file):
        return None
    stamp = time.strftime("%Y%m%dT%H%M%S")
    for n in itertools.count():
        kept = file.with_name(f"{file.name}.replaced-{stamp}" + (f"-{n}" if n else ""))
        try:
            if file.is_symlink():
                os.symlink(os.readlink(file), kept)
            else:
                os.link(file, kept, follow_symlinks=False)
            return kept
        except FileExistsError:
            continue
