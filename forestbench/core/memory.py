"""The process's memory: glibc's allocator set for the models' large buffers, and the peak RSS of a run.

glibc's malloc serves every request above its mmap threshold (at most 32 MiB after its dynamic
adjustment) with a fresh ``mmap`` and returns it to the kernel on ``free``; it also trims the top of
the heap back to the kernel once more than 128 KiB lie free there. A CNN's activations are tens to
hundreds of MiB, allocated and freed on every call, so each call faults every page in again and
spends a large part of its time in the kernel.
:func:`tune_allocator` keeps freed memory in the process (``M_MMAP_MAX`` 0: no request is served
by mmap; ``M_TRIM_THRESHOLD`` -1: the heap is never trimmed; both documented in ``mallopt(3)``),
so a buffer freed by one call is reused by the next. The cost: a process holds its peak heap until
it exits. Numbers and the opt-out are in docs/running.md ("Memory").

The peak RSS of a run is the kernel's high-water mark of the process (``VmHWM``), reset at the
run's start (:func:`reset_peak_rss`) after the heap's free memory is handed back, so the second run
of a process measures its own peak, not the first one's.
"""

from __future__ import annotations

import ctypes
import functools
import math
import os
import re
import sys
from pathlib import Path

from .errors import ConfigError

#: ``FORESTBENCH_ALLOCATOR=default`` leaves glibc's allocator as it is (to measure the difference, or
#: to give memory back between calls on a machine short of it); unset or ``tuned`` tunes it.
ALLOCATOR_ENV = "FORESTBENCH_ALLOCATOR"
ALLOCATOR_CHOICES = ("tuned", "default")

#: mallopt(3) parameters of glibc's <malloc.h> and the values set: no mmap'd chunks, no trimming.
_MALLOPT = (("M_MMAP_MAX", -4, 0), ("M_TRIM_THRESHOLD", -1, -1))
#: Environment variables through which glibc's allocator may have been set before the process started.
_GLIBC_ENV = (
    "GLIBC_TUNABLES",
    "MALLOC_ARENA_MAX",
    "MALLOC_MMAP_MAX_",
    "MALLOC_MMAP_THRESHOLD_",
    "MALLOC_TOP_PAD_",
    "MALLOC_TRIM_THRESHOLD_",
)
_PROC_STATUS = Path("/proc/self/status")
_CLEAR_REFS = Path("/proc/self/clear_refs")


def _glibc():
    """The C library as a ctypes handle when it is glibc (None elsewhere: musl, macOS, Windows)."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(None)
        libc.gnu_get_libc_version.restype = ctypes.c_char_p
        libc.gnu_get_libc_version()
    except (OSError, AttributeError):
        return None
    return libc


@functools.lru_cache(maxsize=1)
def tune_allocator() -> str:
    """Set glibc's allocator once per process (module docstring) unless ``$FORESTBENCH_ALLOCATOR`` is
    ``default``; returns what this process runs with, as runs.parquet's ``allocator`` records it:

    - ``"glibc:M_MMAP_MAX=0,M_TRIM_THRESHOLD=-1"``: tuned here;
    - ``"glibc:default"``: glibc's own behaviour (``$FORESTBENCH_ALLOCATOR=default``), followed by
      ``;env NAME=value`` for each glibc allocator variable set in the environment;
    - ``"system"``: not glibc; left as it is.

    An unknown ``$FORESTBENCH_ALLOCATOR`` value raises ConfigError naming the variable.
    """
    choice = os.environ.get(ALLOCATOR_ENV, "tuned").strip() or "tuned"
    if choice not in ALLOCATOR_CHOICES:
        raise ConfigError(f"${ALLOCATOR_ENV}={choice!r}: expected one of {', '.join(ALLOCATOR_CHOICES)}")
    libc = _glibc()
    if libc is None:
        return "system"
    if choice == "default":
        env = "".join(f";env {k}={os.environ[k]}" for k in _GLIBC_ENV if k in os.environ)
        return f"glibc:default{env}"
    for name, param, value in _MALLOPT:
        if libc.mallopt(ctypes.c_int(param), ctypes.c_int(value)) != 1:
            raise OSError(f"glibc refused mallopt({name}, {value})")
    return "glibc:" + ",".join(f"{name}={value}" for name, _, value in _MALLOPT)


def reset_peak_rss() -> bool:
    """Hand the heap's free memory back to the kernel (``malloc_trim``), then reset the process's peak
    RSS to its current RSS (Linux >= 4.0: ``5`` into ``/proc/self/clear_refs``). Returns False where
    the peak cannot be reset (then :func:`peak_rss_mb` of a later run would be an earlier one's)."""
    libc = _glibc()
    if libc is not None:
        libc.malloc_trim(ctypes.c_size_t(0))
    try:
        _CLEAR_REFS.write_text("5")
    except OSError:
        return False
    return True


def peak_rss_mb() -> float:
    """The process's peak resident set size since its start or the last :func:`reset_peak_rss`, in
    MiB (2**20 bytes), from ``VmHWM`` of ``/proc/self/status``; NaN without it."""
    try:
        status = _PROC_STATUS.read_text()
    except OSError:
        return math.nan
    found = re.search(r"^VmHWM:\s+(\d+)\s+kB", status, re.MULTILINE)
    return int(found.group(1)) / 1024.0 if found else math.nan


class PeakRss:
    """``with PeakRss() as peak: ...``; then ``peak.mb`` is the peak RSS in MiB over the block (NaN
    where it cannot be reset). A reset inside the block (a nested one) ends the outer measurement."""

    def __enter__(self) -> "PeakRss":
        self.mb = math.nan
        self._reset = reset_peak_rss()
        return self

    def __exit__(self, *exc) -> None:
        self.mb = peak_rss_mb() if self._reset else math.nan
