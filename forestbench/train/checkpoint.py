"""Checkpoints of a training run: the exports, resume.pt, the run identity and the RNG state.

Every file is written through :func:`forestbench.core.cache.atomic_path` and holds plain containers and
tensors only (``weights_only=True``-loadable), with a ``format`` tag:

* exports (``last.pt`` / ``best.pt``): ``format`` = the trainer (``"forestglue"``, ``"forestvo"``),
  the model's weights and conf and a ``train`` dict (run name, config, run identity, step,
  metrics, processes), as the task writes them (:meth:`forestbench.train.loop.Task.export`);
* ``resume.pt``: ``format`` = ``"forestbench_resume"``, ``version``, the run identity, the loop's
  progress, the model, optimiser, learning-rate schedule and grad-scaler state, and the RNG state
  (torch's, and the task's own batch generator if it has one).

The run identity is the hash of the config without the keys that may change on ``--resume``
(:data:`forestbench.train.loop.RESUMABLE` and the task's own); a resume with another config is
refused with the keys that differ.
"""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import torch

from forestbench.baselines.weights import safe_torch_load
from forestbench.core.cache import atomic_path, canonical_json, config_hash
from forestbench.core.errors import ConfigError, InputError

RESUME_FORMAT = "forestbench_resume"
#: Version 2: runs counted in optimiser steps, with the learning-rate schedule's state.
RESUME_VERSION = 2


def save(path: str | Path, payload: dict) -> None:
    """torch.save ``payload`` atomically (an interrupted write leaves the old file)."""
    with atomic_path(path, overwrite=True) as tmp:
        torch.save(payload, tmp)


def load(path: str | Path, fmt: str, device: str = "cpu") -> dict:
    """A checkpoint whose ``format`` tag is ``fmt``; InputError naming the file otherwise."""
    path = Path(path)
    if not path.is_file():
        raise InputError("checkpoint not found", path=path)
    ck = safe_torch_load(path, map_location=device)
    if not isinstance(ck, dict) or ck.get("format") != fmt:
        got = ck.get("format") if isinstance(ck, dict) else type(ck).__name__
        raise InputError(f"not a {fmt} checkpoint (format {got!r}, expected {fmt!r})", path=path)
    return ck


def _drop(conf: dict, dotted: str) -> None:
    node = conf
    *parents, last = dotted.split(".")
    for k in parents:
        node = node.get(k, {})
        if not isinstance(node, dict):
            return
    node.pop(last, None)


def run_identity(conf: dict, resumable) -> dict:
    """{"hash", "config"}: the config without the ``resumable`` dotted keys, and its hash."""
    c = json_safe(copy.deepcopy(conf))
    for key in resumable:
        _drop(c, key)
    return {"hash": config_hash(c), "config": c}


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, dict) and v else {f"{prefix}{k}": v})
    return out


def differing_keys(a: dict, b: dict) -> list[str]:
    """Dotted keys whose values differ between two configs."""
    fa, fb = _flat(a), _flat(b)
    return sorted(k for k in set(fa) | set(fb) if canonical_json(fa.get(k)) != canonical_json(fb.get(k)))


def save_resume(path: Path, identity: dict, progress: dict, *, model, opt, lr_schedule, scaler, rng) -> None:
    """resume.pt: everything --resume needs to continue exactly where the run stopped.

    ``rng``: the task's own batch generator (a ``torch.Generator``) or None."""
    rngs = {"torch": torch.get_rng_state(), "task": None if rng is None else rng.get_state()}
    if torch.cuda.is_available():
        rngs["cuda"] = torch.cuda.get_rng_state_all()
    save(
        path,
        {
            "format": RESUME_FORMAT,
            "version": RESUME_VERSION,
            "identity": identity,
            "progress": copy.deepcopy(progress),
            "model": model.state_dict(),
            "optimizer": opt.state_dict(),
            "lr_schedule": lr_schedule.state_dict(),
            "scaler": scaler.state_dict(),
            "rng": rngs,
        },
    )


def read_resume(path: Path, identity: dict, device: str) -> dict:
    """resume.pt, checked against this run's identity (ConfigError naming the changed keys)."""
    st = load(path, RESUME_FORMAT, device)
    if st.get("version") != RESUME_VERSION:
        raise ConfigError(
            f"{path}: resume.pt version {st.get('version')!r}, this forestbench reads version "
            f"{RESUME_VERSION} (runs counted in steps); pass --overwrite to start the run afresh"
        )
    if st["identity"]["hash"] != identity["hash"]:
        keys = differing_keys(st["identity"]["config"], identity["config"])
        raise ConfigError(
            f"{path}: made by another config (changed: {', '.join(keys[:8])}); resume with the "
            f"same config, pass --overwrite to replace the run, or choose another --out"
        )
    return st


def restore(st: dict, *, model, opt, lr_schedule, scaler, rng) -> dict:
    """Load a :func:`read_resume` dict into the run's objects; returns the loop's progress."""
    model.load_state_dict(st["model"])
    opt.load_state_dict(st["optimizer"])
    lr_schedule.load_state_dict(st["lr_schedule"])
    scaler.load_state_dict(st["scaler"])
    if rng is not None:
        rng.set_state(st["rng"]["task"])
    torch.set_rng_state(st["rng"]["torch"])
    if "cuda" in st["rng"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(st["rng"]["cuda"])
    return st["progress"]


def json_safe(obj):
    """Plain JSON types, non-finite floats as None (checkpoints carry JSON, which has no NaN)."""

    def fix(v):
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, list):
            return [fix(x) for x in v]
        if isinstance(v, dict):
            return {k: fix(x) for k, x in v.items()}
        return v

    return fix(json.loads(canonical_json(obj)))
