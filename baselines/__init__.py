"""Baselines: every matcher and VO method behind one interface (:class:`Baseline`).

A baseline is named everywhere the same way (``baselines/resolve.py``): a registered name
(``REGISTRY``, the built-ins: one line each), ``package.module:Class``, an entry point of the
group ``forestbench.baselines``, or ``files:DIR``. ``get_baseline(name, **conf)`` builds one;
unknown names and unknown config keys raise ConfigError listing the valid ones. Building the
registry imports no model; listing baselines imports their (light) class modules only.
"""

from __future__ import annotations

from .base import Baseline
from .resolve import (
    ENTRY_POINT_GROUP,
    REGISTRY,
    BaselineSource,
    baseline_source,
    check_baseline_class,
    list_baselines,
    resolve,
    resolve_baseline,
)
from .weights import WeightSpec

__all__ = [
    "ENTRY_POINT_GROUP",
    "REGISTRY",
    "Baseline",
    "BaselineSource",
    "WeightSpec",
    "baseline_source",
    "check_baseline_class",
    "get_baseline",
    "list_baselines",
    "resolve",
    "resolve_baseline",
]


def get_baseline(name: str, **conf) -> Baseline:
    """Build baseline ``name`` (any form :func:`resolve_baseline` takes); keyword arguments override
    its default_conf (checked)."""
    return resolve_baseline(name)(**conf)
