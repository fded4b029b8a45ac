"""The exception hierarchy of forestbench.

Every error a user can cause (bad input file, wrong config key, missing weights,
stale cache) is a :class:`ForestbenchError`. The CLI prints such errors as one
line and exits with code 1; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

from pathlib import Path


class ForestbenchError(Exception):
    """Base class of every error forestbench raises on purpose."""


class InputError(ForestbenchError):
    """A dataset file is missing, unreadable or malformed.

    The message always names the file and, where it applies, the line or key and
    what was expected.
    """

    def __init__(
        self, message: str, path: str | Path | None = None, line: int | None = None, key: str | None = None
    ):
        where = ""
        if path is not None:
            where = str(path)
            if line is not None:
                where += f", line {line}"
            if key is not None:
                where += f", key {key!r}"
            where += ": "
        super().__init__(where + message)
        self.path = None if path is None else Path(path)
        self.line = line
        self.key = key


class SchemaError(ForestbenchError):
    """A cache file has another schema version or lacks a required dataset."""


class ConfigError(ForestbenchError):
    """An unknown name or config key, or a value of the wrong type."""


class CacheExistsError(ForestbenchError):
    """The output exists (or was made by another config) and --overwrite was not given."""


class WeightsError(ForestbenchError):
    """A weight file is missing, has the wrong checksum or cannot be loaded safely."""


class BaselineError(ForestbenchError):
    """A baseline named outside forestbench does not import, is not a usable Baseline class, or raised
    while it ran (the message names it; ``-v`` shows the traceback of its own exception)."""


class EstimationError(ForestbenchError):
    """A robust estimator could not be run on the given input."""


class StorageError(ForestbenchError):
    """A file the system will not let us read or write (permission, full disk, unsupported locking)."""


def did_you_mean(names, choices) -> str:
    """``" (did you mean 'x'?)"`` for an unknown name (or each of several) close to one of ``choices``
    (the standard library's difflib), else ``""``; appended to unknown-name and unknown-key errors."""
    import difflib

    names = [names] if isinstance(names, str) else [str(n) for n in names]
    pool = [str(c) for c in choices]
    hints = []
    for name in names:
        close = difflib.get_close_matches(name, pool, n=1, cutoff=0.6)
        if close:
            hints.append(repr(close[0]) if len(names) == 1 else f"{close[0]!r} for {name!r}")
    return f" (did you mean {', '.join(hints)}?)" if hints else ""
