"""A small registry with lazy imports and loud failures.

Entries are registered as ``"module.path:Attribute"`` strings, so building the
registry imports nothing; the object is imported on first ``get``. An unknown
name raises ConfigError listing the valid ones; an entry whose module fails to
import re-raises that ImportError with the entry named (no silent fallback to
another entry). What an entry is (its summary, kind, licence) lives on the
object itself, never in the registry.
"""

from __future__ import annotations

import importlib
import numbers
import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from forestbench.core.errors import ConfigError, did_you_mean


@dataclass(frozen=True)
class Entry:
    name: str
    target: str  # "package.module:Attribute"


class Registry:
    def __init__(self, kind: str):
        self.kind = kind
        self._entries: dict[str, Entry] = {}
        self._loaded: dict[str, Any] = {}

    def register(self, name: str, target: str) -> None:
        if name in self._entries:
            raise ValueError(f"{self.kind} {name!r} is registered twice")
        if ":" in name:
            raise ValueError(f"{self.kind} {name!r}: a registered name has no ':' (that names module:Class)")
        if ":" not in target:
            raise ValueError(f"{self.kind} {name!r}: target must be 'module:Attribute', got {target!r}")
        self._entries[name] = Entry(name, target)

    def names(self) -> list[str]:
        return list(self._entries)

    def entry(self, name: str) -> Entry:
        try:
            return self._entries[name]
        except KeyError:
            raise ConfigError(
                f"unknown {self.kind} {name!r}{did_you_mean(name, self._entries)}; valid: "
                f"{', '.join(sorted(self._entries))}"
            ) from None

    def get(self, name: str) -> Any:
        e = self.entry(name)
        if name not in self._loaded:
            module, attr = e.target.split(":")
            try:
                mod = importlib.import_module(module)
            except ImportError as exc:
                raise ImportError(
                    f"{self.kind} {name!r} needs {module}, which failed to import: {exc}"
                ) from exc
            self._loaded[name] = getattr(mod, attr)
        return self._loaded[name]

    def __contains__(self, name: str) -> bool:
        return name in self._entries

    def __iter__(self):
        return iter(self._entries.values())


def merge_config(
    default_conf: dict, overrides: dict | None, what: str, nullable: tuple[str, ...] = ()
) -> dict:
    """Recursively apply ``overrides`` onto a copy of ``default_conf``.

    Unknown keys and values of another type than the default's (:func:`check_value_type`) raise
    ConfigError naming the key; this is how every baseline and trainer validates ``--set key=value``.
    ``nullable``: top-level keys that also take null although their default is not (null turns a
    step off, e.g. SIFT's ratio test).
    """
    import copy

    conf = copy.deepcopy(default_conf)
    for key, value in (overrides or {}).items():
        if key not in conf:
            raise ConfigError(
                f"{what}: unknown config key {key!r}{did_you_mean(key, conf)}; valid: "
                f"{', '.join(sorted(conf))}"
            )
        if not (value is None and key in nullable):
            check_value_type(conf[key], value, f"{what}: config key {key!r}")
        if isinstance(conf[key], dict) and value is not None:
            conf[key] = merge_config(conf[key], value, f"{what}.{key}")
        else:
            conf[key] = value
    return conf


def _type_name(value) -> str | None:
    """The kind of a config value ("boolean", "integer", "number", "string", "list", "table"), None for
    None (a key whose default is None takes any value)."""
    if value is None:
        return None
    if isinstance(value, (bool, np.bool_)):  # numpy's bool is no Python bool
        return "boolean"
    if isinstance(value, numbers.Integral):
        return "integer"
    if isinstance(value, numbers.Real):
        return "number"
    if isinstance(value, (str, os.PathLike)):
        return "string"
    if isinstance(value, (list, tuple)):
        return "list"
    if isinstance(value, dict):
        return "table"
    return type(value).__name__


def check_value_type(default, value, where: str) -> None:
    """ConfigError unless ``value`` has the kind of ``default``: an integer where the default is an
    integer, an integer or a float where it is a float, true/false for a boolean, a string (or path)
    for a string, a list for a list, a table for a table; any value where the default is None."""
    want, got = _type_name(default), _type_name(value)
    if want is None or want == got or (want == "number" and got == "integer"):
        return
    article = "an" if want[0] in "aeiou" else "a"
    shown = "" if want == "table" else f" (its default is {default!r})"
    raise ConfigError(
        f"{where} expects {article} {want}{shown}, got {value!r} ({got or 'null'}); "
        f"--set parses a value as JSON when it parses (1, 0.5, true, [1, 2], null), else keeps the string"
    )


def parse_set_args(items: list[str] | None) -> dict:
    """``["a=1", "b.c=true", "name=x"]`` -> ``{"a": 1, "b": {"c": True}, "name": "x"}``.

    Values are parsed as JSON when they parse (numbers, booleans, null, lists),
    else kept as strings. Dotted keys make nested dicts.
    """
    import json

    out: dict = {}
    for item in items or []:
        if "=" not in item:
            raise ConfigError(f"--set expects key=value, got {item!r}")
        key, raw = item.split("=", 1)
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        node = out
        parts = key.split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = value
    return out
