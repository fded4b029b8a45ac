"""`forestbench run --matrix M.toml --engine ray`: a matrix's stages as Ray tasks (docs/distributed.md).

The driver (this process) plans every cell as the serial runner does, groups the plans that share
a features cache and those that share a matches cache, merges shard files an interrupted run
left, and submits what is not done: feature shards (:mod:`.shards`), the match shards of a
matches cache once its features cache is complete, then one stage-2 task per run (a run whose
tables are stored is not computed again). Only the
driver writes the caches (merging finished shards) and the Parquet tables, so serial and Ray
runs share caches and resume each other's work; engine options never enter a hash.
"""

from __future__ import annotations

import logging
import math
import signal
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from forestbench.core.cache import canonical_json
from forestbench.core.errors import ConfigError, WeightsError
from forestbench.run.results import stored_run, summarise, write_run

from .. import __version__
from ..run import load_matrix, run_row
from ..run.matrix import plan_cells, plan_options, skip_for_weights
from ..run.predictions import (
    CACHE_KIND,
    CACHE_SCHEMA_VERSION,
    FEATURES_KIND,
    done_items,
    open_cache,
    read_cache,
)
from . import shards as sh
from .connect import check_address, join
from .tasks import evaluate_run, export_shard

log = logging.getLogger(__name__)


@dataclass
class EngineOptions:
    address: str = "local"  # "local": start Ray here and stop it at the end; "auto": $RAY_ADDRESS; HOST:PORT
    shard_pairs: int = 256  # a pair-set group with more pairs is cut into frame blocks of about this many
    gpus_per_task: float = 0.0  # GPUs reserved per export task (Ray sets CUDA_VISIBLE_DEVICES)
    cpus_per_task: int = 1  # CPUs reserved per task; its torch/OpenCV threads
    max_retries: int = 3  # retries of a task whose worker died (errors raised by the task are not retried)
    num_cpus: int | None = None  # with address "local": CPUs of the local instance (default: every core)
    connect_timeout_s: float = 60.0  # HOST:PORT / auto: longest wait for the head (and --wait-nodes nodes)
    wait_nodes: int = 0  # HOST:PORT / auto: start once this many Ray nodes are alive (0: at once)
    # memory Ray reserves per export task, MiB: None from the measured peak (MEMORY_HEADROOM x the
    # peak RSS of the cache's earlier tasks, else of its first task, run alone first); 0 reserves none
    memory_per_task_mb: float | None = None


#: A task's memory request is this times the measured peak RSS (frames and pairs differ a little).
MEMORY_HEADROOM = 1.2


@dataclass
class EngineReport:
    """What the engine did (benchmarks and tests read it; the tables hold the results)."""

    run_ids: list = field(default_factory=list)
    exports: list = field(default_factory=list)  # one dict per finished export task (tasks.export_shard)
    merged: list = field(default_factory=list)  # shards.Merged per shard of this run's tasks
    leftovers: list = field(default_factory=list)  # shards.Merged per shard an earlier run left
    kept: list = field(default_factory=list)  # run ids whose stored tables were complete and kept as they are
    weights_errors: list = field(
        default_factory=list
    )  # {"what", "cache", "error"}: tasks a missing weight failed
    memory_mb: dict = field(default_factory=dict)  # cache file name -> MiB reserved per export task
    startup_s: float = 0.0
    merge_s: float = 0.0
    wall_s: float = 0.0


def _validate(opts: EngineOptions) -> None:
    for name, value, low in (
        ("--shard-pairs", opts.shard_pairs, 1),
        ("--cpus-per-task", opts.cpus_per_task, 1),
        ("--gpus-per-task", opts.gpus_per_task, 0),
        ("--max-retries", opts.max_retries, 0),
        ("--wait-nodes", opts.wait_nodes, 0),
        ("--memory-per-task", opts.memory_per_task_mb or 0, 0),
    ):
        if value < low:
            raise ConfigError(f"{name} must be >= {low}, got {value}")
    if not opts.connect_timeout_s > 0:
        raise ConfigError(f"--connect-timeout must be > 0 seconds, got {opts.connect_timeout_s}")
    check_address(opts.address)


@contextmanager
def connected(opts: EngineOptions):
    """Ray connected to ``opts.address`` for the block; a local instance is stopped at the end."""
    try:
        import ray
    except ImportError:
        raise ConfigError("--engine ray needs Ray: pip install 'forestbench[ray]'") from None
    if ray.is_initialized():  # a caller (a test, a notebook) connected already
        yield ray
        return
    handler = signal.getsignal(signal.SIGTERM)  # ray.init installs its own (sys.exit): keep the CLI's
    try:
        if opts.address == "local":
            ray.init(
                address="local", configure_logging=False, num_cpus=opts.num_cpus, include_dashboard=False
            )
        else:
            join(ray, opts.address, opts.connect_timeout_s, opts.wait_nodes)
    finally:
        if handler is not None and threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, handler)
    try:
        yield ray
    finally:
        ray.shutdown()


# ---------------------------------------------------------------------------------------------
# Planning: the serial runner's cells, grouped by cache
# ---------------------------------------------------------------------------------------------
def plan_specs(m: dict, out_dir, weights_dir, pairset_root, skipped: list) -> list:
    """(plan, RunSpec) of every cell :func:`forestbench.run.matrix.plan_cells` plans, in its order."""
    plans = plan_cells(m, out_dir, pairset_root=pairset_root, weights_dir=weights_dir, skipped=skipped)
    return [(plan, run_spec(plan, **plan_options(m))) for plan in plans]


def run_spec(plan, *, max_pairs, pair_stride, seed, dataset_label, resize_long_side=None) -> sh.RunSpec:
    return sh.RunSpec(
        str(plan.pairset_path),
        plan.baseline,
        dict(plan.conf),
        plan.estimator,
        plan.ransac_th_px,
        str(plan.out_dir),
        max_pairs,
        pair_stride,
        seed,
        dataset_label,
        plan.run_hash,
        plan.run_id,
        dict(plan.weights_sha256),
        __version__,
        resize_long_side,
    )


@dataclass
class CacheJob:
    """The export work of one cache: a features cache (shared by the matches caches of one
    extractor config) or a matches cache (shared by the runs, cells, that read it)."""

    path: Path
    cells: list  # [(plan, RunSpec)] of the runs that read this cache
    kind: str  # FEATURES_KIND or CACHE_KIND (matches)
    items: np.ndarray  # frames (features) or pairs (matches) the runs need, sorted
    features: Path | None = None  # a matches cache's features cache (None: dense)
    pending: int = 0  # export tasks in flight
    skipped: bool = False
    peak_mb: float | None = None  # the largest peak RSS of the export tasks that filled it (MiB)
    waiting: list = field(default_factory=list)  # blocks submitted once the first task's peak is known

    @property
    def plan(self):
        return self.cells[0][0]

    @property
    def spec(self) -> sh.RunSpec:
        return self.cells[0][1]

    @property
    def config(self) -> dict:
        return self.plan.features_config if self.kind == FEATURES_KIND else self.plan.cache_config


def cache_jobs(cells: list) -> tuple[dict, dict]:
    """({features cache: CacheJob}, {matches cache: CacheJob}) of the cells, in first-use order."""
    features, matches = {}, {}
    for plan, spec in cells:
        matches.setdefault(plan.cache_path, []).append((plan, spec))
        if plan.kind == "sparse":
            features.setdefault(plan.features_path, []).append((plan, spec))

    def union(group, what):
        return np.unique(np.concatenate([what(p) for p, _ in group])).astype(np.int64)

    return (
        {
            path: CacheJob(path, g, FEATURES_KIND, union(g, lambda p: p.frame_indices))
            for path, g in features.items()
        },
        {
            path: CacheJob(path, g, CACHE_KIND, union(g, lambda p: p.pair_indices), g[0][0].features_path)
            for path, g in matches.items()
        },
    )


def prepare_cache(job: CacheJob, overwrite: bool, report: EngineReport) -> set:
    """Create or check the cache, merge leftover shards (or delete them with ``overwrite``);
    returns the indices of the items done in it."""
    leftovers = sh.leftover_shards(job.path)
    if overwrite:
        for shard in leftovers:
            shard.unlink()
    open_cache(job.path, job.config, overwrite=overwrite, kind=job.kind).close()
    t0 = time.perf_counter()
    for shard in [] if overwrite else leftovers:
        report.leftovers.append(sh.merge_shard(job.path, shard, job.config, job.kind, CACHE_SCHEMA_VERSION))
    report.merge_s += time.perf_counter() - t0
    with read_cache(job.path, job.kind) as store:
        job.peak_mb = sh.read_peak_mb(store.h5)
        return done_items(store.items)


# ---------------------------------------------------------------------------------------------
# Driving the tasks: submit, wait, merge, match once the features are in, evaluate, write
# ---------------------------------------------------------------------------------------------
def _cause(exc: BaseException) -> BaseException:
    """The exception a task raised, out of Ray's wrapper (RayTaskError.cause)."""
    return getattr(exc, "cause", None) or exc


class _Driver:
    """The loop of one engine run; the only writer of the caches and the tables."""

    def __init__(
        self,
        ray,
        opts: EngineOptions,
        features: dict,
        matches: dict,
        report: EngineReport,
        skipped: list,
        started: str,
    ):
        self.ray, self.opts, self.report, self.skipped = ray, opts, report, skipped
        self.features, self.matches = features, matches
        self.started = started  # runs.parquet's started_at of every run
        self.export_task = ray.remote(export_shard)
        self.evaluate_task = ray.remote(evaluate_run)
        self.inflight: dict = {}  # ObjectRef -> (what, CacheJob, payload)
        self.done: dict = {}  # cache path -> indices done in it
        self.node_memory_mb = max(
            (n["Resources"].get("memory", 0) / 2**20 for n in ray.nodes() if n.get("Alive")), default=0.0
        )

    def start(self, job: CacheJob) -> None:
        """Submit the export tasks of a cache: blocks of frames, or (once its features are in) of pairs.
        Without a memory request to make yet (no measured peak), the first block runs alone first."""
        todo = [int(i) for i in job.items if int(i) not in self.done[job.path]]
        blocks = sh.chunks(todo, self.opts.shard_pairs) if todo else []
        if self.opts.memory_per_task_mb is None and job.peak_mb is None and len(blocks) > 1:
            blocks, job.waiting = blocks[:1], blocks[1:]
        self.submit(job, blocks)
        self.advance(job)

    def memory_request_mb(self, job: CacheJob) -> float:
        """MiB to reserve for each export task of ``job`` (0: none), at most the largest node's memory
        (none where no node declares memory: such a request could never be scheduled)."""
        if not self.node_memory_mb:
            return 0.0
        want = self.opts.memory_per_task_mb
        if want is None:
            want = math.ceil(MEMORY_HEADROOM * job.peak_mb) if job.peak_mb else 0.0
        if self.node_memory_mb and want > self.node_memory_mb:
            log.warning(
                "%s: tasks need %.0f MiB, the largest node has %.0f MiB for tasks; requesting that",
                job.path.name,
                want,
                self.node_memory_mb,
            )
            want = self.node_memory_mb
        return float(want)

    def submit(self, job: CacheJob, blocks: list) -> None:
        memory_mb = self.memory_request_mb(job) if blocks else 0.0
        if memory_mb:
            log.info("%s: %d tasks of %.0f MiB each", job.path.name, len(blocks), memory_mb)
            self.report.memory_mb[job.path.name] = memory_mb
        for block in blocks:
            frames, pairs = (block, ()) if job.kind == FEATURES_KIND else ((), block)
            shard = sh.shard_path(job.path, frames, pairs)
            spec = sh.ShardSpec(job.spec, str(shard), tuple(frames), tuple(pairs), self.opts.cpus_per_task)
            ref = self.export_task.options(
                num_cpus=self.opts.cpus_per_task,
                num_gpus=self.opts.gpus_per_task,
                memory=int(memory_mb * 2**20),
                max_retries=self.opts.max_retries,
                retry_exceptions=False,
            ).remote(spec)
            self.inflight[ref] = ("export", job, spec)
            job.pending += 1

    def advance(self, job: CacheJob) -> None:
        """After a cache's export tasks: start the matches caches that wait for these features, or
        the stage-2 tasks of a matches cache."""
        if job.pending or job.skipped:
            return
        if job.kind == FEATURES_KIND:
            for m in self.matches.values():
                if m.features == job.path:
                    self.start(m)
            return
        for plan, spec in job.cells:
            ref = self.evaluate_task.options(
                num_cpus=self.opts.cpus_per_task, max_retries=self.opts.max_retries, retry_exceptions=False
            ).remote(spec, self.opts.cpus_per_task)
            self.inflight[ref] = ("evaluate", job, (plan, spec))

    def drain(self) -> None:
        """Wait for every task, handling each as it finishes; on an error, cancel the rest."""
        try:
            while self.inflight:
                ready, _ = self.ray.wait(list(self.inflight), num_returns=1)
                self.finish(ready[0])
        except BaseException:
            for ref in self.inflight:
                self.ray.cancel(ref, force=True)
            raise

    def finish(self, ref) -> None:
        what, job, payload = self.inflight.pop(ref)
        try:
            result = self.ray.get(ref)
        except Exception as exc:  # noqa: BLE001 - re-raised unless it is a missing weight file
            cause = _cause(exc)
            if cause is exc:  # Ray's own error (e.g. a worker that died more than --max-retries times)
                raise
            if not isinstance(cause, WeightsError):
                # the task's error, without Ray's wrapper (the CLI prints it in one line)
                raise cause from None
            self.report.weights_errors.append({"what": what, "cache": str(job.path), "error": str(cause)})
            self.skip(job, cause)
            return
        if what == "export":
            self.merged(job, result)
            self.advance(job)
        else:
            self.write_tables(*payload, result)

    def skip(self, job: CacheJob, cause: WeightsError) -> None:
        """As the serial runner does: skip the baseline of every run that reads this cache, run the rest."""
        readers = (
            [m for m in self.matches.values() if m.features == job.path] if job.kind == FEATURES_KIND else []
        )
        for m in [job, *readers]:
            if m.kind == CACHE_KIND and not m.skipped:
                for plan, _ in m.cells:  # one entry per cell, as a serial run records them
                    skip_for_weights(self.skipped, plan.baseline, cause, plan.conf.get("max_keypoints"))
            m.skipped = True

    def merged(self, job: CacheJob, result: dict) -> None:
        """Merge a finished task's shard, record its peak RSS in the cache, submit the waiting blocks."""
        import h5py

        self.report.exports.append(result)
        job.pending -= 1
        t0 = time.perf_counter()
        self.report.merged.append(
            sh.merge_shard(job.path, Path(result["shard"]), job.config, job.kind, CACHE_SCHEMA_VERSION)
        )
        with h5py.File(job.path, "a") as h5:
            job.peak_mb = sh.record_peak_mb(h5, float(result.get("peak_rss_mb", math.nan)))
        self.report.merge_s += time.perf_counter() - t0
        waiting, job.waiting = job.waiting, []
        self.submit(job, waiting)

    def write_tables(self, plan, spec, result) -> None:
        """runs.parquet's row from the caches' records of their tasks (hosts, threads, allocator, peak
        RSS)."""
        import h5py

        per_pair, peaks, hosts = result[0], [result[1]], []
        for path in (plan.cache_path, plan.features_path):
            if path is not None:
                with h5py.File(path, "r") as h5:
                    hosts += [h for h in sh.read_hosts(h5) if h not in hosts]
                    peaks.append(sh.read_peak_mb(h5))
        threads = sh.export_threads(hosts, self.opts.cpus_per_task, plan.cache_path)
        measured = [p for p in peaks if p is not None and np.isfinite(p)]
        row = run_row(plan, self.started, max(measured, default=math.nan))
        allocators = sorted({h["allocator"] for h in hosts if "allocator" in h})
        row.update(
            engine="ray",
            export_hosts=canonical_json(hosts),
            threads=threads,
            allocator=" | ".join(allocators) or row["allocator"],
        )  # the tasks', not the driver's
        write_run(plan.out_dir, row, per_pair, summarise(per_pair, plan.run_id, plan.dataset))
        self.report.run_ids.append(plan.run_id)
        log.info("run %s written to %s", plan.run_id, plan.out_dir)


def stored_cells(cells: list, report: EngineReport) -> list:
    """The cells whose tables are not stored yet; the run ids of the others go to the report."""
    todo = []
    for plan, spec in cells:
        if stored_run(plan.out_dir, plan.run_id, plan.pair_indices, __version__) is None:
            todo.append((plan, spec))
        else:
            log.info(
                "run %s: %s: its tables are stored in %s; kept as they are (--overwrite recomputes)",
                plan.run_id,
                plan.baseline,
                plan.out_dir,
            )
            report.run_ids.append(plan.run_id)
            report.kept.append(plan.run_id)
    return todo


def run_matrix_ray(
    matrix,
    out_dir,
    *,
    overwrite: bool = False,
    pairset_root=None,
    weights_dir=None,
    progress: bool = True,
    skipped: list | None = None,
    options: EngineOptions | None = None,
) -> EngineReport:
    """:func:`forestbench.run.run_matrix` on a Ray cluster: the same tables, the same caches."""
    from datetime import datetime, timezone

    t0 = time.perf_counter()
    opts = options or EngineOptions()
    _validate(opts)
    m = load_matrix(matrix) if not isinstance(matrix, dict) else matrix
    skipped = skipped if skipped is not None else []
    cells, report = plan_specs(m, out_dir, weights_dir, pairset_root, skipped), EngineReport()
    features, matches = cache_jobs(cells if overwrite else stored_cells(cells, report))
    with connected(opts) as ray:
        report.startup_s = time.perf_counter() - t0
        started = datetime.now(timezone.utc).isoformat(timespec="seconds")
        driver = _Driver(ray, opts, features, matches, report, skipped, started)
        for job in [*features.values(), *matches.values()]:
            driver.done[job.path] = prepare_cache(job, overwrite, report)
        for job in [*features.values(), *[m for m in matches.values() if m.features is None]]:
            driver.start(job)
        driver.drain()
    order = {spec.run_id: k for k, (_, spec) in enumerate(cells)}
    report.run_ids.sort(key=order.get)
    if skipped:
        log.warning("skipped for missing weights: %s", ", ".join(sorted(set(skipped))))
    report.wall_s = time.perf_counter() - t0
    return report
