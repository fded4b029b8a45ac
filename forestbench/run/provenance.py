"""Provenance of a run: the runs.parquet row (code version, git commit, threads, config)."""

from __future__ import annotations

import functools
import json
import math
import subprocess
import sys
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

from forestbench.core.cache import canonical_json
from forestbench.core.errors import ConfigError
from forestbench.core.memory import tune_allocator
from forestbench.protocols import RUN_COLUMNS

from .. import __version__

#: torch's and OpenCV's threads when a command names none (``--threads``). Fixed, not every core:
#: a model's sums are split across threads, so its numbers depend on the count (docs/running.md,
#: Reproducibility). 1 is a Ray task's default ``--cpus-per-task``, so both engines agree by default.
DEFAULT_THREADS = 1


def set_threads(n: int | None = None) -> int:
    """Limit torch and OpenCV to n CPU threads (DEFAULT_THREADS when None); returns n. The count
    is part of a run: runs.parquet records it (``threads``)."""
    n = DEFAULT_THREADS if n is None else int(n)
    if n < 1:
        raise ConfigError(f"--threads must be >= 1, got {n}")
    import cv2
    import torch

    cv2.setNumThreads(n)
    torch.set_num_threads(n)
    return n


@functools.lru_cache(maxsize=1)
def git_sha() -> str:
    """``git rev-parse HEAD`` of the checkout holding forestbench, asked once per process ("" outside one)."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=10,
        )
        return out.stdout.strip() if out.returncode == 0 else ""
    except (OSError, subprocess.SubprocessError):
        return ""


def package_version(name: str) -> str:
    """The installed version of a distribution ("" when it is not installed)."""
    try:
        return version(name)
    except PackageNotFoundError:
        return ""


def threads_used() -> int:
    """CPU threads of the model's libraries: torch's where it is loaded, else OpenCV's."""
    torch = sys.modules.get("torch")
    if torch is not None:
        return int(torch.get_num_threads())
    import cv2

    return int(cv2.getNumThreads())


def baseline_columns(source) -> dict:
    """runs.parquet's columns of where a baseline's class comes from (``BaselineSource``): the name its
    rows carry, ``baseline_source``, ``baseline_version`` and ``baseline_sha256``."""
    return {
        "baseline": source.label,
        "baseline_source": source.column,
        "baseline_version": source.version,
        "baseline_sha256": source.sha256_json,
    }


def run_row(plan, started_at: str, peak_rss_mb: float = math.nan) -> dict:
    """The runs.parquet row of a run; peak_rss_mb: the peak RSS of the process(es) that computed it
    (``forestbench.core.memory.PeakRss``), NaN when not measured."""
    cache = (
        plan.cache_path.relative_to(plan.out_dir)
        if plan.cache_path.is_relative_to(plan.out_dir)
        else plan.cache_path
    )
    return {
        "run_id": plan.run_id,
        **baseline_columns(plan.source),
        "kind": plan.kind,
        "config_json": canonical_json(plan.cache_config["conf"]),  # the hashed config (no weights_dir)
        "config_hash": plan.run_hash,
        "pairset": str(plan.pairset_path),
        "pairset_name": plan.pairset_path.stem,
        "pairset_hash": str(plan.pairset.config_hash),
        "dataset": plan.dataset,
        "pairset_dataset": str(plan.pairset.dataset),
        "n_pairs": int(len(plan.pair_indices)),
        "weights_sha256": json.dumps(plan.weights_sha256, sort_keys=True),
        "licences": str(getattr(plan.baseline_cls, "licence", "")),
        "estimator": plan.estimator,
        "ransac_th_px": float(plan.ransac_th_px),
        "seed": int(plan.seed),
        "max_keypoints": int(plan.conf.get("max_keypoints", -1) or -1),
        "cache": str(cache),
        "forestbench_version": __version__,
        "git_sha": git_sha(),
        "device": str(plan.conf.get("device", "cpu")),
        "threads": threads_used(),
        "engine": "serial",  # the Ray engine writes "ray" and the export hosts (forestbench/distributed)
        "harness_overlap": False,  # nothing of the harness runs beside a timed call (kept for old readers)
        "torch_version": package_version("torch"),
        "started_at": started_at,
        "allocator": tune_allocator(),  # this process's (the Ray engine writes its tasks')
        "peak_rss_mb": float(peak_rss_mb),
        "resize_long_side": int(plan.resize_long_side or 0),  # 0: native resolution
        **{k: plan.pairset.protocol[k] for k in RUN_COLUMNS},
    }
