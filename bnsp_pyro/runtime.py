"""Process-level settings for long CPU runs (called by the CLIs and benchmarks, never on import).

:func:`tune_allocator` keeps freed memory in glibc's heap instead of returning it to the kernel. A
forecast allocates and frees the same few-MiB activations thousands of times; with glibc's defaults a
large share of them are fresh ``mmap`` pages (or trimmed heap) that page-fault on first touch, which on
zara1 cost ~20% of the predictive pass (``benchmarks/speed.py`` measures with and without).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os

_M_TRIM_THRESHOLD = -1
_M_TOP_PAD = -2
_M_MMAP_THRESHOLD = -3
_done: dict = {}


def tune_allocator(trim_mib: int = 1024, mmap_mib: int = 32, top_pad_mib: int = 64) -> bool:
    """Raise glibc's trim and mmap thresholds (idempotent; a no-op off glibc or with
    ``BNSP_NO_MALLOC_TUNING=1``). Returns True when the settings were applied."""
    if "ok" in _done:
        return _done["ok"]
    ok = False
    if os.environ.get("BNSP_NO_MALLOC_TUNING") != "1":
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            mallopt = libc.mallopt
            mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
            ok = bool(mallopt(_M_MMAP_THRESHOLD, mmap_mib << 20)) & bool(mallopt(_M_TRIM_THRESHOLD, trim_mib << 20)) \
                & bool(mallopt(_M_TOP_PAD, top_pad_mib << 20))
        except (OSError, AttributeError):
            ok = False
    _done["ok"] = ok
    return ok


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``, else :func:`platform.processor`), or ``unknown``.

    Recorded beside trained runs and benchmark tables: the same seeds give other weights on another CPU
    (its floating-point kernels differ, and SVI amplifies the differences), so a number is reproducible
    bit for bit only on the same kind of CPU."""
    import platform

    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip() or "unknown"
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine() -> str:
    """``x86_64 (AMD EPYC), 2 cores, Python 3.11.7, torch 2.13.0+cpu``: where a run or a benchmark ran."""
    import platform

    import torch

    return (f"{platform.machine()} ({cpu_model()}), {os.cpu_count()} cores, Python {platform.python_version()}, "
            f"torch {torch.__version__}")
