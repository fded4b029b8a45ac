"""Reading TOML configs (matrices, training configs) with errors that name the file."""

from __future__ import annotations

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
