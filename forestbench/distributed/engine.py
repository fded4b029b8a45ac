"""`forestbench run --matrix M.toml --engine ray`: a matrix's stages as Ray tasks (docs/distributed.md).

The driver (this process) plans every cell as the serial runner does, groups the plans that share
a prediction cache, merges shard files an interrupted run left, and submits what is not done:
export shards (:mod:`.shards`), follow-up match shards, then one stage-2 task per run. Only the
driver writes the caches (merging finished shards) and the Parquet tables, so serial and Ray
runs share caches and resume each other's work; engine options never enter a hash.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import __version__
from ..errors import ConfigError, WeightsError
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


@dataclass
class EngineReport:
    """What the engine did (benchmarks and tests read it; the tables hold the results)."""

    run_ids: list = field(default_factory=list)
    exports: list = field(default_factory=list)  # one dict per finished export task (tasks.export_shard)
    merged: list = field(default_factory=list)  # shards.Merged per shard of this run's tasks
    leftovers: list = field(default_factory=list)  # shards.Merged per shard an earlier run left
    kept: list = field(default_factory=list)  # run ids whose stored tables were complete and kept as they are
    weights_errors: list = field(default_factory=list)  # {"what", "cache", "error"}: tasks a missing weight failed
    startup_s: float = 0.0
    merge_s: float = 0.0
    wall_s: float = 0.0


def _validate(opts: EngineOptions) -> None:
    for name, value, low in (("--shard-pairs", opts.shard_pairs, 1), ("--cpus-per-task", opts.cpus_per_task, 1),
                             ("--gpus-per-task", opts.gpus_per_task, 0), ("--max-retries", opts.max_retries, 0),
                             ("--wait-nodes", opts.wait_nodes, 0)):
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
            ray.init(address="local", configure_logging=False, num_cpus=opts.num_cpus, include_dashboard=False)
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
    from ..run.matrix import plan_cells, plan_options

    plans = plan_cells(m, out_dir, pairset_root=pairset_root, weights_dir=weights_dir, skipped=skipped)
    return [(plan, run_spec(plan, **plan_options(m))) for plan in plans]


def run_spec(plan, *, max_pairs, pair_stride, seed, dataset_label) -> sh.RunSpec:
    return sh.RunSpec(str(plan.pairset_path), plan.baseline, dict(plan.conf), plan.estimator, plan.ransac_th_px,
                      str(plan.out_dir), max_pairs, pair_stride, seed, dataset_label, plan.run_hash, plan.run_id,
                      dict(plan.weights_sha256), __version__)


@dataclass
class CacheJob:
    """The export work of one prediction cache, shared by the runs (cells) that read it."""

    cells: list  # [(plan, RunSpec)]
    frames: np.ndarray  # every frame the runs need (sparse baselines), sorted
    pairs: np.ndarray  # every pair the runs evaluate, sorted
    pending: int = 0  # export tasks in flight
    follow: list = field(default_factory=list)  # pairs for follow-up tasks, after the block tasks
    skipped: bool = False
    computed: bool = False  # this run exported or merged items into the cache

    @property
    def plan(self):
        return self.cells[0][0]

    @property
    def spec(self) -> sh.RunSpec:
        return self.cells[0][1]


def cache_jobs(cells: list) -> dict:
    jobs: dict = {}
    for plan, spec in cells:
        jobs.setdefault(plan.cache_path, []).append((plan, spec))
    out = {}
    for path, group in jobs.items():
        pairs = np.unique(np.concatenate([p.pair_indices for p, _ in group])).astype(np.int64)
        sparse = group[0][0].kind == "sparse"
        frames = np.unique(group[0][0].pairset.pair_frames[pairs].reshape(-1)) if sparse else np.zeros(0, np.int64)
        out[path] = CacheJob(group, frames.astype(np.int64), pairs)
    return out


def prepare_cache(job: CacheJob, overwrite: bool, report: EngineReport) -> tuple[set, set]:
    """Create or check the cache, merge leftover shards (or delete them with ``overwrite``);
    returns the (frames, pairs) indices done in it."""
    import h5py

    from ..run import CACHE_KIND, CACHE_SCHEMA_VERSION, done_items, open_cache

    leftovers = sh.leftover_shards(job.plan.cache_path)
    if overwrite:
        for shard in leftovers:
            shard.unlink()
    open_cache(job.plan.cache_path, job.plan.cache_config, overwrite=overwrite).close()
    t0 = time.perf_counter()
    for shard in [] if overwrite else leftovers:
        report.leftovers.append(sh.merge_shard(job.plan.cache_path, shard, job.plan.cache_config, CACHE_KIND,
                                            CACHE_SCHEMA_VERSION))
        job.computed = job.computed or bool(report.leftovers[-1].frames or report.leftovers[-1].pairs)
    report.merge_s += time.perf_counter() - t0
    with h5py.File(job.plan.cache_path, "r") as h5:
        return done_items(h5["features"]), done_items(h5["matches"])


# ---------------------------------------------------------------------------------------------
# Driving the tasks: submit, wait, merge, follow up, evaluate, write
# ---------------------------------------------------------------------------------------------
def stored_runs(out_dirs) -> dict:
    """{run_id: forestbench_version} of the runs whose rows are in runs.parquet and per_pair.parquet."""
    import pandas as pd

    from ..results import table_path

    found: dict = {}
    for out in out_dirs:
        runs, per_pair = table_path(out, "runs"), table_path(out, "per_pair")
        if runs.exists() and per_pair.exists():
            ids = set(pd.read_parquet(per_pair, columns=["run_id"])["run_id"])
            rows = pd.read_parquet(runs, columns=["run_id", "forestbench_version"])
            found.update({r: v for r, v in zip(rows["run_id"], rows["forestbench_version"]) if r in ids})
    return found


def _cause(exc: BaseException) -> BaseException:
    """The exception a task raised, out of Ray's wrapper (RayTaskError.cause)."""
    return getattr(exc, "cause", None) or exc


class _Driver:
    """The loop of one engine run; the only writer of the caches and the tables."""

    def __init__(self, ray, opts: EngineOptions, jobs: dict, report: EngineReport, skipped: list, started: str):
        self.ray, self.opts, self.jobs, self.report, self.skipped = ray, opts, jobs, report, skipped
        self.started = started  # runs.parquet's started_at of every run
        self.export_task = ray.remote(export_shard)
        self.evaluate_task = ray.remote(evaluate_run)
        self.inflight: dict = {}  # ObjectRef -> (what, cache path, payload)
        self.stored = stored_runs({plan.out_dir for job in jobs.values() for plan, _ in job.cells})

    def start(self, path: Path, done_frames: set, done_pairs: set) -> None:
        """Submit the block tasks of one cache (follow-ups and stage 2 come when they finish)."""
        job = self.jobs[path]
        todo = np.array([p for p in job.pairs.tolist() if p not in done_pairs], np.int64)
        if job.plan.kind != "sparse":
            job.follow = todo.tolist()
        else:
            ps = job.plan.pairset
            todo_frames = set(job.frames.tolist()) - done_frames
            groups = np.asarray(ps.pair_groups, dtype=object)[todo] if len(todo) else np.zeros(0, object)
            for g in dict.fromkeys(groups.tolist()):
                blocks, follow = sh.split_group(ps.pair_frames, todo[groups == g], todo_frames, done_frames,
                                                self.opts.shard_pairs)
                for frames, pairs in blocks:
                    self.submit_export(path, frames, pairs)
                job.follow += follow
            # Frames whose pairs are all done (a cache a run left so) still need features for stage 2.
            rest = sorted(todo_frames - set(ps.pair_frames[todo].reshape(-1).tolist()))
            for frames in sh.chunks(rest, self.opts.shard_pairs) if rest else []:
                self.submit_export(path, frames, [])
        self.advance(path)

    def submit_export(self, path: Path, frames, pairs, seed=()) -> None:
        job = self.jobs[path]
        shard = sh.shard_path(path, frames, pairs)
        if seed:
            self.seed_shard(job, shard, seed)
        spec = sh.ShardSpec(job.spec, str(shard), tuple(int(f) for f in frames), tuple(int(p) for p in pairs),
                            tuple(int(f) for f in seed), self.opts.cpus_per_task)
        ref = self.export_task.options(num_cpus=self.opts.cpus_per_task, num_gpus=self.opts.gpus_per_task,
                                       max_retries=self.opts.max_retries, retry_exceptions=False).remote(spec)
        self.inflight[ref] = ("export", path, spec)
        job.pending += 1
        job.computed = True

    def seed_shard(self, job: CacheJob, shard: Path, frames) -> None:
        """Create ``shard`` holding the cached features of ``frames`` (copied from the cache)."""
        import h5py

        from ..run import open_cache

        with open_cache(shard, job.plan.cache_config) as dst, \
                h5py.File(job.plan.cache_path, "r") as src:
            for f in frames:
                sh.copy_item(src["features"][str(f)], dst["features"], str(f))

    def advance(self, path: Path) -> None:
        """After a cache's export tasks: submit its follow-up tasks, else its stage-2 tasks."""
        job = self.jobs[path]
        if job.pending or job.skipped:
            return
        if job.follow:
            follow, job.follow = job.follow, []
            sparse = job.plan.kind == "sparse"
            for chunk in sh.chunks(follow, self.opts.shard_pairs):
                seed = sorted(set(job.plan.pairset.pair_frames[chunk].reshape(-1).tolist())) if sparse else ()
                self.submit_export(path, (), chunk, seed)
            return
        for plan, spec in job.cells:
            if not job.computed and self.stored.get(plan.run_id) == __version__:
                # Nothing new in the cache: the stored tables and the provenance of the run that made
                # them stay as they are (a rewrite would name this engine, time and threads instead).
                log.info("run %s: nothing to compute, its stored tables are kept", plan.run_id)
                self.report.run_ids.append(plan.run_id)
                self.report.kept.append(plan.run_id)
                continue
            ref = self.evaluate_task.options(num_cpus=self.opts.cpus_per_task, max_retries=self.opts.max_retries,
                                             retry_exceptions=False).remote(spec, self.opts.cpus_per_task)
            self.inflight[ref] = ("evaluate", path, (plan, spec))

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
        what, path, payload = self.inflight.pop(ref)
        job = self.jobs[path]
        try:
            result = self.ray.get(ref)
        except Exception as exc:  # noqa: BLE001 - re-raised unless it is a missing weight file
            cause = _cause(exc)
            if cause is exc:  # Ray's own error (e.g. a worker that died more than --max-retries times)
                raise
            if not isinstance(cause, WeightsError):
                raise cause from None  # the task's error, without Ray's wrapper (the CLI prints it in one line)
            self.report.weights_errors.append({"what": what, "cache": str(path), "error": str(cause)})
            if not job.skipped:  # as the serial runner does: skip the baseline, run the rest
                from ..run.matrix import skip_for_weights

                for plan, _ in job.cells:  # one entry per cell, as a serial run records them
                    skip_for_weights(self.skipped, plan.baseline, cause, plan.conf.get("max_keypoints"))
            job.skipped = True
            return
        if what == "export":
            self.merged(job, result)
            self.advance(path)
        else:
            self.write_tables(job, *payload, result)

    def merged(self, job: CacheJob, result: dict) -> None:
        from ..run import CACHE_KIND, CACHE_SCHEMA_VERSION

        self.report.exports.append(result)
        job.pending -= 1
        t0 = time.perf_counter()
        self.report.merged.append(sh.merge_shard(job.plan.cache_path, Path(result["shard"]), job.plan.cache_config,
                                                 CACHE_KIND, CACHE_SCHEMA_VERSION))
        self.report.merge_s += time.perf_counter() - t0

    def write_tables(self, job: CacheJob, plan, spec, per_pair) -> None:
        import h5py

        from ..results import summarise, write_run
        from ..run import run_row

        with h5py.File(plan.cache_path, "r") as h5:
            hosts = h5.attrs.get(sh.HOSTS_ATTR, "[]")
        row = run_row(plan, self.started)
        row.update(engine="ray", export_hosts=str(hosts))
        write_run(plan.out_dir, row, per_pair, summarise(per_pair, plan.run_id, plan.dataset))
        self.report.run_ids.append(plan.run_id)
        log.info("run %s written to %s", plan.run_id, plan.out_dir)


def run_matrix_ray(matrix, out_dir, *, overwrite: bool = False, pairset_root=None, weights_dir=None,
                   progress: bool = True, skipped: list | None = None,
                   options: EngineOptions | None = None) -> EngineReport:
    """:func:`forestbench.run.run_matrix` on a Ray cluster: the same tables, the same caches."""
    from datetime import datetime, timezone

    from ..run import load_matrix

    t0 = time.perf_counter()
    opts = options or EngineOptions()
    _validate(opts)
    m = load_matrix(matrix) if not isinstance(matrix, dict) else matrix
    skipped = skipped if skipped is not None else []
    cells = plan_specs(m, out_dir, weights_dir, pairset_root, skipped)
    jobs, report = cache_jobs(cells), EngineReport()
    with connected(opts) as ray:
        report.startup_s = time.perf_counter() - t0
        started = datetime.now(timezone.utc).isoformat(timespec="seconds")
        driver = _Driver(ray, opts, jobs, report, skipped, started)
        for path, job in jobs.items():
            driver.start(path, *prepare_cache(job, overwrite, report))
        driver.drain()
    order = {spec.run_id: k for k, (_, spec) in enumerate(cells)}
    report.run_ids.sort(key=order.get)
    if skipped:
        log.warning("skipped for missing weights: %s", ", ".join(sorted(set(skipped))))
    report.wall_s = time.perf_counter() - t0
    return report
