"""Values on the command line: numbers with their ranges, output paths, the flags long commands share.

Every flag that takes a number uses :class:`IntRange` or :class:`FloatRange` as its argparse
``type``, so a wrong type, zero, a negative, an empty or a huge value is a usage error that names
the flag and the accepted range (exit code 2), not a traceback from deep inside a run; an output
path is :func:`output_file` or :func:`output_dir`, so a folder given for a file (or a file for a
folder) is refused before any work. ``tests/test_cli_fuzz.py`` walks the parser tree and checks
that every numeric flag states its range.
"""

from __future__ import annotations

import argparse
import math
import os

#: The largest count a flag takes: a C int, what OpenCV, PoseLib and torch accept for sizes and counts.
INT_MAX = 2**31 - 1
#: The most CPU threads --threads takes (more would only thrash a machine; no machine here has more).
MAX_THREADS = 1024


class IntRange:
    """argparse type: an integer in ``lo..hi`` (both included)."""

    def __init__(self, lo: int, hi: int = INT_MAX):
        self.lo, self.hi = lo, hi
        self.__name__ = "integer"  # argparse names the type with it

    def __call__(self, text: str) -> int:
        try:
            value = int(text.strip())
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer {self.describe()}, got {text!r}") from None
        if not self.lo <= value <= self.hi:
            raise argparse.ArgumentTypeError(f"expected an integer {self.describe()}, got {value}")
        return value

    def describe(self) -> str:
        return f">= {self.lo}" if self.hi == INT_MAX else f"in {self.lo}..{self.hi}"


class FloatRange:
    """argparse type: a finite number above ``lo`` (or equal to it with ``lo_open=False``), at most ``hi``."""

    def __init__(self, lo: float, hi: float = math.inf, lo_open: bool = False):
        self.lo, self.hi, self.lo_open = lo, hi, lo_open
        self.__name__ = "number"

    def __call__(self, text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number {self.describe()}, got {text!r}") from None
        above = value > self.lo if self.lo_open else value >= self.lo
        if not (math.isfinite(value) and above and value <= self.hi):
            raise argparse.ArgumentTypeError(f"expected a number {self.describe()}, got {text!r}")
        return value

    def describe(self) -> str:
        low = f"> {self.lo:g}" if self.lo_open else f">= {self.lo:g}"
        return low if self.hi == math.inf else f"{low} and <= {self.hi:g}"


def output_file(text: str) -> str:
    """argparse type: a file to write (an existing folder is refused, an existing file is the
    command's --overwrite to decide)."""
    if os.path.isdir(text):
        raise argparse.ArgumentTypeError(f"expected a file to write, got the folder {text!r}")
    return text


def output_dir(text: str) -> str:
    """argparse type: a folder to write into (an existing file is refused)."""
    if os.path.exists(text) and not os.path.isdir(text):
        raise argparse.ArgumentTypeError(f"expected a folder to write into, got the file {text!r}")
    return text


POSITIVE = IntRange(1)  # counts, budgets, strides
NON_NEGATIVE = IntRange(0)  # seeds, retries, "0 means off" counts
THREADS = IntRange(1, MAX_THREADS)
#: a rendered image's width or height in pixels (the renderer's smallest; a larger one is gigabytes)
IMAGE_SIDE = IntRange(8, 8192)

THREADS_HELP = (
    "CPU threads for torch and OpenCV (default 1, not every core: the numbers depend on the count; "
    "docs/running.md, Reproducibility)"
)


def add_long_command_flags(p: argparse.ArgumentParser, threads_help: str = THREADS_HELP) -> None:
    """--threads N and --no-progress: every command that runs long takes both."""
    p.add_argument("--threads", type=THREADS, metavar="N", default=None, help=threads_help)
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
