"""Where bfloat16 pays: this project's bf16 options (the HalfCheetah and CaDM training presets,
``bf16=True`` for planners and ``PersonalizedSim-v0``) are fast only where matmuls run natively in
bfloat16: CPUs with AMX tile units (Intel Xeon 4th generation and later: HalfCheetah planning
1.4x (iCEM) to 3x (CEM) faster than float32), some CPUs with AVX512-BF16 and no AMX (an AMD EPYC
with AVX512-BF16 and VP2INTERSECT ran batched 256-wide matmuls 3.7-4.7x and a HalfCheetah training
step 3.3x faster in bf16), and CUDA GPUs that support it. Elsewhere torch emulates them: on an
AVX2 CPU (AMD EPYC, no AVX-512) a 5 x 43 x 256 x 256 batched bf16 matmul took 25 ms against
0.4 ms in float32, and an earlier AVX-512-BF16 CPU without AMX was slower than float32 too. So a
CPU that reports AVX512-BF16 without AMX is timed once per process (:func:`fast_bf16`);
``benchmarks/bench_mpc.py`` records the machine it ran on."""

from __future__ import annotations

import functools
import os
import platform
import time
import warnings
from typing import Any

import torch


def fast_bf16(device: str | torch.device = "cpu") -> bool:
    """Whether bfloat16 matmuls run natively (faster than float32) on ``device``: a CPU with AMX
    tiles, a CPU with AVX512-BF16 on which a timed batched matmul runs faster in bf16
    (:func:`_cpu_bf16_measured`), or a CUDA GPU of compute capability 8.0 or later (pre-Ampere cards
    emulate bf16)."""
    dev = torch.device(device)
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            return False
        index = dev.index if dev.index is not None else torch.cuda.current_device()
        return torch.cuda.get_device_capability(index)[0] >= 8
    if dev.type == "cpu":
        if _cpu_has("amx_tile"):
            return True
        return _cpu_has("avx512_bf16") and _cpu_bf16_measured()
    return False


def _cpu_has(feature: str) -> bool:
    """torch's own report of a CPU feature (``amx_tile``, ``avx512_bf16``)."""
    return bool(getattr(torch.cpu, f"_is_{feature}_supported", lambda: False)())


#: how much faster than float32 a bf16 matmul must run to count as native: emulated bf16 is 30-60x
#: slower and native 2-5x faster, so the margin survives a noisy machine
NATIVE_BF16_SPEEDUP = 1.5


@functools.cache
def _cpu_bf16_measured() -> bool:
    """Time a 5 x 200 x 256 x 256 batched matmul (a planner's size, about 1 ms) in float32 and
    bfloat16 on one thread, best of five each, once per process: bf16 counts as native where it
    runs :data:`NATIVE_BF16_SPEEDUP` times faster."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        best = {}
        for dtype in (torch.float32, torch.bfloat16):
            x, w = torch.ones(5, 200, 256, dtype=dtype), torch.ones(5, 256, 256, dtype=dtype)
            torch.bmm(x, w)
            times = []
            for _ in range(5):
                t0 = time.perf_counter()
                torch.bmm(x, w)
                times.append(time.perf_counter() - t0)
            best[dtype] = min(times)
    finally:
        torch.set_num_threads(threads)
    return best[torch.float32] > NATIVE_BF16_SPEEDUP * best[torch.bfloat16]


def why_not_bf16(device: str | torch.device = "cpu") -> str | None:
    """Why bf16 is emulated on ``device`` (one line naming the hardware), or None where it is
    native."""
    if fast_bf16(device):
        return None
    dev = torch.device(device)
    if dev.type == "cpu":
        return (f"this CPU has no native bfloat16 matmuls ({cpu_name()}, "
                f"{torch.backends.cpu.get_cpu_capability()}, no AMX"
                f"{', AVX512-BF16 slower than float32' if _cpu_has('avx512_bf16') else ''}): they "
                f"run slower than float32 here (30-60x where emulated)")
    return f"device {dev} has no native bfloat16 matmuls"


def training_bf16(wanted: bool, device: str | torch.device) -> bool:
    """A preset's ``bf16`` (train under bfloat16 autocast) applied where it is fast, float32
    elsewhere: a preset is a default, not a request to run 30-60x slower. The same seed and
    settings therefore give other weights on machines of different bf16 ability (the simulator's
    summary records which precision trained it)."""
    return bool(wanted) and fast_bf16(device)


def warn_slow_bf16(device: str | torch.device = "cpu") -> None:
    """An explicit ``bf16=True`` is honoured; where it is emulated, a ``RuntimeWarning`` says so
    (how often: Python's warning filters)."""
    if (why := why_not_bf16(device)) is not None:
        warnings.warn(f"bf16 asked for, but {why}; leave bf16 off", RuntimeWarning, stacklevel=3)


#: torch CPU threads unless ``--threads`` or ``$PERSIM_THREADS`` says otherwise. One, because this
#: project's models are small: torch's default of one thread per core spins against any other load
#: (on a loaded 2-core machine the CartPole quickstart took 3,890 s with torch's default and 440 s
#: with one thread), and only HalfCheetah-sized training gains from a second core on an idle machine
#: (``benchmarks/bench_threads.py``).
DEFAULT_THREADS = 1
THREADS_VARIABLE = "PERSIM_THREADS"


#: the most torch threads asked for that are accepted: 4 per core, at least 64. Far more than any
#: speed-up here needs; above it torch tries to start that many OpenMP threads, and 50,000 of them
#: crashed the process with a segfault rather than an error
MAX_THREADS = max(64, 4 * (os.cpu_count() or 1))


def resolve_threads(flag: int | None = None) -> int:
    """The torch thread count to use: ``flag`` if given, else ``$PERSIM_THREADS``, else
    :data:`DEFAULT_THREADS`. A count that is no integer in 1..:data:`MAX_THREADS` is refused
    with one line naming ``--threads`` or the variable."""
    allowed = f"a positive integer no larger than {MAX_THREADS} (4 per CPU core here, at least 64)"
    if flag is not None:
        if not 1 <= flag <= MAX_THREADS:
            raise ValueError(f"--threads must be {allowed}, got {flag}")
        return flag
    text = os.environ.get(THREADS_VARIABLE, "").strip()
    if not text:
        return DEFAULT_THREADS
    if not (text.isascii() and text.isdigit()) or not 1 <= int(text) <= MAX_THREADS:
        raise ValueError(f"${THREADS_VARIABLE} must be {allowed} (torch CPU threads), got {text[:40]!r}")
    return int(text)


def set_threads(flag: int | None = None) -> int:
    """Apply :func:`resolve_threads` to torch (intra-op threads; call it before any worker forks:
    a forked child of a parent that ran torch ops on several threads can deadlock); returns it."""
    n = resolve_threads(flag)
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
    return n


def cpu_name() -> str:
    """The CPU's model name (``/proc/cpuinfo``), or the platform's processor string."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def describe() -> dict[str, Any]:
    """The machine a benchmark ran on, for its result file."""
    return {"cpu": cpu_name(), "cores": os.cpu_count(), "isa": torch.backends.cpu.get_cpu_capability(),
            "amx": _cpu_has("amx_tile"), "avx512_bf16": _cpu_has("avx512_bf16"),
            "native_bf16": fast_bf16("cpu"), "torch": torch.__version__,
            "torch_threads": torch.get_num_threads()}
