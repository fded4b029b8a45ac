"""The one config loader of the trainers: defaults <- TOML file <- ``--set`` overrides.

Unknown keys are ConfigErrors naming the key (:func:`forestbench.core.registry.merge_config`); keys
that moved or were removed in a redesign are refused with one line naming the new place, so an
old config file never trains something else silently. ``free`` names tables whose keys another
component checks (a model's own conf).
"""

from __future__ import annotations

import copy
from pathlib import Path

from forestbench.core.config import read_toml
from forestbench.core.errors import ConfigError
from forestbench.core.registry import merge_config


def _get(conf: dict, dotted: str):
    node = conf
    for k in dotted.split("."):
        if not isinstance(node, dict) or k not in node:
            return None, False
        node = node[k]
    return node, True


def _pop(conf: dict, dotted: str):
    *parents, last = dotted.split(".")
    node = conf
    for k in parents:
        node = node.get(k) if isinstance(node, dict) else None
    return node.pop(last, None) if isinstance(node, dict) else None


def check_moved(conf: dict, moved: dict, what: str) -> None:
    """ConfigError for the first key of ``moved`` ({old dotted key: where it went}) present in ``conf``."""
    for old, new in moved.items():
        if _get(conf, old)[1]:
            raise ConfigError(f"{what}: key {old!r} {new}")


def merge(base: dict, over: dict, what: str, free: tuple = ()) -> dict:
    """``over`` onto ``base``: unknown keys refused except inside the ``free`` dotted tables."""
    over = copy.deepcopy(over)
    loose = {key: _pop(over, key) for key in free}
    out = merge_config(base, over, what)
    for key, value in loose.items():
        if value is None:
            continue
        if not isinstance(value, dict):
            raise ConfigError(f"{what}: {key} must be a table, got {value!r}")
        node = out
        for k in key.split("."):
            node = node[k]
        node.update(value)
    return out


def load(
    default_conf: dict,
    path: str | Path | None = None,
    overrides: dict | None = None,
    *,
    moved: dict | None = None,
    free: tuple = (),
) -> dict:
    """``default_conf`` <- the TOML file at ``path`` <- ``overrides`` (the parsed ``--set`` values)."""
    conf = copy.deepcopy(default_conf)
    for src, what in ((read_toml(path) if path else {}, f"config {path}"), (overrides or {}, "--set")):
        check_moved(src, moved or {}, what)
        conf = merge(conf, src, what, free)
    return conf


def one_of(conf: dict, dotted: str, valid) -> None:
    """ConfigError unless the value at ``dotted`` is one of ``valid``."""
    value = _get(conf, dotted)[0]
    if value not in valid:
        raise ConfigError(f"{dotted} must be one of {tuple(valid)}, got {value!r}")
