"""Reading TOML configs (matrices, training configs) with errors that name the file."""

from __future__ import annotations

import os
from pathlib import Path

from forestbench.core.errors import InputError


def read_toml(path: str | Path, what: str = "config file") -> dict:
    """Parse a TOML file; a missing file or invalid TOML is an InputError naming the file."""
    import tomllib

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{what} not found", path)
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"not valid TOML: {exc}", path) from None


def resolve_matrix_path(entry: str, base: str | Path) -> Path:
    """A path written in a matrix TOML (``run --matrix`` pair sets, ``vo bench`` sequences and
    checkpoints): ``~`` and ``$VARIABLES`` expanded, then an absolute path as it is and a relative
    one relative to ``base``, the folder of the TOML file (or the folder an option such as
    ``--pairset-root`` names). The working directory never enters: a matrix means the same files
    from wherever it is run."""
    p = Path(os.path.expandvars(os.path.expanduser(str(entry))))
    return p if p.is_absolute() else Path(base) / p
