"""Stopping on SIGTERM and Ctrl-C after the item in flight (how Slurm, `timeout` and CI stop a job).

The CLI installs :func:`install` for SIGINT and SIGTERM. Outside an export a signal raises
:class:`Stopped` at once (as Ctrl-C raises KeyboardInterrupt). Inside :func:`finishing_items` (the
export loop of stage 1) it is held until the item being computed is stored: the loop calls
:func:`stop_if_requested` after each stored item, and the block's end raises it too. A second
signal stops at once. Signal handlers are process-wide by nature; this module's one flag is the
only state, and code that never enters :func:`finishing_items` sees plain immediate stops.
"""

from __future__ import annotations

import signal
import threading
from contextlib import contextmanager

_held = {"depth": 0, "signum": None}  # inside finishing_items: the signal being held, if any


class Stopped(KeyboardInterrupt):
    """A SIGINT or SIGTERM; ``where`` says which item was finished last (when held for one)."""

    def __init__(self, signum: int, where: str = ""):
        super().__init__(signal.Signals(signum).name)
        self.signum, self.where = int(signum), where

    @property
    def exit_code(self) -> int:
        return 128 + self.signum  # the shell's convention: 143 for SIGTERM, 130 for SIGINT


def _handler(signum, frame) -> None:
    if _held["depth"] and _held["signum"] is None:
        _held["signum"] = signum  # finish the item in flight first
        return
    _held["signum"] = None
    raise Stopped(signum)


def install() -> None:
    """Handle SIGINT and SIGTERM as described above (main thread only; a no-op elsewhere)."""
    if threading.current_thread() is threading.main_thread():
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, _handler)


def installed() -> bool:
    return signal.getsignal(signal.SIGTERM) is _handler


@contextmanager
def finishing_items():
    """A block whose signals wait for the item in flight (see :func:`stop_if_requested`)."""
    _held["depth"] += 1
    try:
        yield
    except BaseException:
        if _held["depth"] == 1:  # the block ends with an error: a held signal is not raised later
            _held["signum"] = None
        raise
    finally:
        _held["depth"] -= 1
    if not _held["depth"]:
        stop_if_requested("")


def stop_if_requested(where: str) -> None:
    """Raise the held signal as :class:`Stopped` (``where``: the item just stored, for the message)."""
    signum, _held["signum"] = _held["signum"], None
    if signum is not None:
        raise Stopped(signum, where)
