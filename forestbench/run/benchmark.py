"""One run end to end: plan, export (resuming), evaluate, store the tables."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

from forestbench.core.memory import PeakRss
from forestbench.run.results import stored_run, summarise, write_run

from .. import __version__
from .evaluate import evaluate
from .export import ExportStats, export_predictions
from .plan import RunPlan, plan_run
from .provenance import run_row, set_threads

log = logging.getLogger(__name__)


@dataclass
class RunResult:
    """A finished run: its plan, what stage 1 did, stage 2's time and the two tables it stored."""

    run_id: str
    plan: RunPlan
    export: ExportStats
    evaluate_s: float
    per_pair: object  # pandas DataFrame (PER_PAIR_COLUMNS)
    summary: object  # pandas DataFrame (results.summarise)
    reused: bool = False  # the tables were stored already (nothing computed)


def execute_plan(
    plan: RunPlan,
    *,
    overwrite: bool = False,
    overwrite_features: bool | None = None,
    recompute: bool | None = None,
    progress: bool = True,
    baseline_obj=None,
    workers: int = 1,
    threads: int | None = None,
) -> RunResult:
    """Export (resuming), evaluate and store one planned run in ``plan.out_dir``; a run whose tables
    are stored there (same run id and forestbench version) is reused unless ``recompute`` (default:
    ``overwrite``). overwrite, overwrite_features: as in :func:`export_predictions`. threads: torch's
    and OpenCV's CPU threads, set for this process as the CLI sets them (None: ``DEFAULT_THREADS``,
    the CLI's default), so a run made from Python times what a CLI run times; runs.parquet records
    the count the run ended with."""
    set_threads(threads)
    if not (overwrite if recompute is None else recompute):
        stored = stored_run(plan.out_dir, plan.run_id, plan.pair_indices, __version__)
        if stored is not None:
            log.info(
                "run %s: %s on %s: its tables are stored in %s (forestbench %s); reused (--overwrite "
                "recomputes)",
                plan.run_id,
                plan.baseline,
                plan.pairset_path.name,
                plan.out_dir,
                __version__,
            )
            return RunResult(plan.run_id, plan, ExportStats(), 0.0, *stored, reused=True)
    started = datetime.now(timezone.utc).isoformat(timespec="seconds")
    log.info(
        "run %s: %s on %s (%d pairs, %s %.2g px), cache %s",
        plan.run_id,
        plan.baseline,
        plan.pairset_path,
        len(plan.pair_indices),
        plan.estimator,
        plan.ransac_th_px,
        plan.cache_path,
    )
    with PeakRss() as peak:  # this process's, both stages (worker processes of stage 2 not counted)
        stats = export_predictions(
            plan,
            overwrite=overwrite,
            overwrite_features=overwrite_features,
            progress=progress,
            baseline_obj=baseline_obj,
        )
        t0 = time.perf_counter()
        per_pair = evaluate(plan, progress=progress, workers=workers)
        summary = summarise(per_pair, plan.run_id, plan.dataset)
        evaluate_s = time.perf_counter() - t0
    log.info("run %s: peak RSS %.0f MiB", plan.run_id, peak.mb)
    write_run(plan.out_dir, run_row(plan, started, peak.mb), per_pair, summary)
    log.info("run %s written to %s", plan.run_id, plan.out_dir)
    return RunResult(plan.run_id, plan, stats, evaluate_s, per_pair, summary)


def run_benchmark_detailed(
    pairset_path,
    baseline: str,
    conf: dict | None = None,
    estimator: str = "poselib",
    ransac_th: float | None = None,
    out_dir="results",
    overwrite: bool = False,
    *,
    max_pairs: int | None = None,
    pair_stride: int = 1,
    seed: int = 0,
    progress: bool = True,
    baseline_obj=None,
    source_root: str | Path | None = None,
    dataset_label: str | None = None,
    workers: int = 1,
    threads: int | None = None,
    resize_long_side: int | None = None,
) -> RunResult:
    """:func:`run_benchmark` returning the plan, stage statistics and tables as well."""
    plan = plan_run(
        pairset_path,
        baseline,
        conf,
        estimator,
        ransac_th,
        out_dir,
        max_pairs=max_pairs,
        pair_stride=pair_stride,
        seed=seed,
        source_root=source_root,
        dataset_label=dataset_label,
        resize_long_side=resize_long_side,
    )
    return execute_plan(
        plan,
        overwrite=overwrite,
        progress=progress,
        baseline_obj=baseline_obj,
        workers=workers,
        threads=threads,
    )


def run_benchmark(
    pairset_path,
    baseline: str,
    conf: dict | None = None,
    estimator: str = "poselib",
    ransac_th: float | None = None,
    out_dir="results",
    overwrite: bool = False,
    **kw,
) -> str:
    """Run one baseline on one pair set, store its tables in ``out_dir``; returns the run id.

    conf overrides the baseline's default_conf (unknown keys raise ConfigError); ransac_th None
    uses the paper's threshold of the pair set's dataset. Keyword options: max_pairs,
    pair_stride, seed, progress, baseline_obj, source_root, dataset_label, workers, threads
    (None: the CLI's default, 1; set for this process), resize_long_side (the model sees images whose
    long side is longer resized to it; keypoints stay in native pixels).
    """
    return run_benchmark_detailed(
        pairset_path, baseline, conf, estimator, ransac_th, out_dir, overwrite, **kw
    ).run_id
