"""What a worker runs: plan the run again from its spec, check it, export a shard or evaluate.

Plain functions (the engine wraps them in ``ray.remote``). A task gets a picklable spec, never an
open file or a model; it refuses a spec whose run hash, weights or forestbench version differ
from what it plans itself, and names its node and the path it cannot see (the cluster must share
one filesystem: docs/distributed.md).
"""

from __future__ import annotations

import os
import socket
import time
from pathlib import Path

from forestbench.baselines.files import FILES_PREFIX
from forestbench.core.cache import refuse_unless_half_written
from forestbench.core.errors import ConfigError, InputError
from forestbench.core.memory import PeakRss, tune_allocator

from .. import __version__
from ..run import evaluate, export_predictions, plan_run, set_threads
from ..run.provenance import threads_used
from .shards import RunSpec, ShardSpec, add_hosts


def node_id() -> str:
    """The Ray node id (hex) of this worker, "" outside Ray."""
    try:
        import ray

        return ray.get_runtime_context().get_node_id() if ray.is_initialized() else ""
    except ImportError:
        return ""


def node_label() -> str:
    """This node for messages and provenance: host name, and the Ray node id when in a Ray worker."""
    node = node_id()[:8]
    return f"{socket.gethostname()} (node {node})" if node else socket.gethostname()


def check_visible(paths: dict) -> None:
    """Raise InputError naming this node and the first path (of {what: path}) it cannot see."""
    for what, path in paths.items():
        if path and not Path(path).exists():
            raise InputError(
                f"{what} is not visible on {node_label()}: every node must see the results, pair "
                f"sets and weights at the same path (docs/distributed.md)",
                path,
            )


def replan(spec: RunSpec):
    """The worker's own plan of ``spec``; ConfigError when it differs from the driver's."""
    files = spec.baseline[len(FILES_PREFIX) :] if spec.baseline.startswith(FILES_PREFIX) else None
    check_visible(
        {
            "pair set": spec.pairset_path,
            "results folder": spec.out_dir,
            "weights folder": spec.conf.get("weights_dir"),
            "result files (files:DIR)": files,
        }
    )
    if spec.forestbench_version != __version__:
        raise ConfigError(
            f"{node_label()} runs forestbench {__version__}, the driver {spec.forestbench_version}"
        )
    plan = plan_run(
        spec.pairset_path,
        spec.baseline,
        spec.conf,
        spec.estimator,
        spec.ransac_th_px,
        spec.out_dir,
        max_pairs=spec.max_pairs,
        pair_stride=spec.pair_stride,
        seed=spec.seed,
        dataset_label=spec.dataset_label,
        resize_long_side=spec.resize_long_side,
    )
    for what, mine, theirs in (
        ("run hash", plan.run_hash, spec.run_hash),
        ("run id", plan.run_id, spec.run_id),
        ("weights", plan.weights_sha256, spec.weights_sha256),
    ):
        if mine != theirs:
            raise ConfigError(
                f"{node_label()} plans {spec.baseline} with another {what} than the driver "
                f"({mine} != {theirs}): different weights or code on this node (a baseline from "
                f"outside forestbench: another version or module file)"
            )
    return plan


def _gpu_names(device: str) -> list[str]:
    if not str(device).startswith("cuda"):
        return []
    import torch

    return [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())]


def export_shard(spec: ShardSpec) -> dict:
    """Fill one shard (resuming what an earlier attempt stored) and report what was done."""
    import h5py

    t0 = time.time()
    set_threads(spec.threads)
    plan = replan(spec.run)
    shard = Path(spec.shard_path)
    _discard_unreadable(shard)
    with PeakRss() as peak:  # of this task: the worker process may have run others before
        # A features shard (frames) or a matches shard (pairs, their features read from the features cache).
        stats = export_predictions(
            plan,
            frames=spec.frames,
            pairs=spec.pairs,
            progress=False,
            features_path=shard if spec.frames else None,
            cache_path=shard if spec.pairs else None,
        )
    host = {
        "host": socket.gethostname(),
        "node_id": node_id(),
        "gpus": _gpu_names(plan.conf.get("device", "cpu")),
        "threads": threads_used(),
        "allocator": tune_allocator(),
    }  # as set for this task: runs.parquet's threads and allocator of a Ray run
    with h5py.File(shard, "a") as h5:
        add_hosts(h5, [host])
    return {
        "shard": str(shard),
        "node": node_label(),
        "pid": os.getpid(),
        **host,
        "cuda_visible_devices": os.environ.get("CUDA_VISIBLE_DEVICES"),
        "t_start": t0,
        "t_end": time.time(),
        "frames_computed": stats.frames_computed,
        "frames_cached": stats.frames_cached,
        "pairs_computed": stats.pairs_computed,
        "pairs_cached": stats.pairs_cached,
        "extract_calls": stats.extract_calls,
        "match_calls": stats.match_calls,
        "peak_rss_mb": peak.mb,
    }


def _discard_unreadable(shard: Path) -> None:
    """Delete a shard an earlier attempt left half-written (killed mid-write): its items are computed
    again, rather than moved aside as a broken cache would be. Any other unreadable shard
    (permission, full disk, not HDF5) raises StorageError naming it."""
    import h5py

    if not shard.exists():
        return
    try:
        h5py.File(shard, "r").close()
    except BlockingIOError:
        raise
    except OSError as exc:
        refuse_unless_half_written(shard, exc)
        shard.unlink()


def evaluate_run(spec: RunSpec, threads: int = 1):
    """Stage 2 of one run from its merged cache: (the per-pair table, which the driver writes, and
    the task's peak RSS in MiB)."""
    set_threads(threads)
    plan = replan(spec)
    check_visible({"prediction cache": plan.cache_path})
    with PeakRss() as peak:
        per_pair = evaluate(plan, progress=False)
    return per_pair, peak.mb
