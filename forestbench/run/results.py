"""The Parquet result tables of a results directory (schema: docs/results.md).

``runs.parquet`` (one row per run), ``per_pair.parquet`` (run x pair) and
``summary.parquet`` (long: run_id, dataset, group, metric, value, ci_low, ci_high, n,
ci_method; tables written before the interval columns lack the three). Writing a
run replaces the rows of the same run_id and keeps every other run, so one
results directory collects a whole matrix and reruns are idempotent. Writes are
atomic (temporary file + rename) and serialised by a lock file, so two runs
sharing a directory never lose each other's rows.
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
from pathlib import Path
from typing import Iterator

import numpy as np

from forestbench.core.cache import atomic_path
from forestbench.metrics.matching import (
    EPI_THRESHOLDS,
    REPROJ_THRESHOLDS_PX,
    epi_metric_name,
    reproj_metric_name,
)
from forestbench.metrics.pose import AUC_THRESHOLDS_PLOT_DEG, auc_metric_name, pose_auc

log = logging.getLogger(__name__)

TABLES = ("runs", "per_pair", "summary")
SUMMARY_COLUMNS = ("run_id", "dataset", "group", "metric", "value", "ci_low", "ci_high", "n", "ci_method")


def table_path(results_dir: str | Path, table: str) -> Path:
    if table not in TABLES:
        raise ValueError(f"unknown table {table!r}; valid: {', '.join(TABLES)}")
    return Path(results_dir) / f"{table}.parquet"


@contextlib.contextmanager
def _locked(results_dir: Path) -> Iterator[None]:
    results_dir.mkdir(parents=True, exist_ok=True)
    with open(results_dir / ".tables.lock", "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def read_table(results_dir: str | Path, table: str):
    """One table as a pandas DataFrame (empty when the file does not exist yet)."""
    import pandas as pd

    path = table_path(results_dir, table)
    if not path.exists():
        return pd.DataFrame()
    return pd.read_parquet(path)


def read_results(results_dir: str | Path) -> dict:
    """``{"runs": df, "per_pair": df, "summary": df}`` of a results directory."""
    return {t: read_table(results_dir, t) for t in TABLES}


def write_run(results_dir: str | Path, run_row: dict, per_pair, summary) -> None:
    """Store one run: replace its rows (same run_id) in all three tables, keep the others."""
    import pandas as pd

    results_dir = Path(results_dir)
    run_id = run_row["run_id"]
    new = {"runs": pd.DataFrame([run_row]), "per_pair": per_pair, "summary": summary}
    with _locked(results_dir):
        for table in TABLES:
            _replace_rows(table_path(results_dir, table), new[table], {run_id})


def stored_run(results_dir: str | Path, run_id: str, pair_indices, version: str):
    """(per_pair, summary) of ``run_id`` as stored in ``results_dir``, or None unless runs.parquet
    records the run with forestbench ``version`` and per_pair.parquet holds exactly its pairs, in order."""
    import pandas as pd

    paths = {t: table_path(results_dir, t) for t in TABLES}
    if not all(p.exists() for p in paths.values()):
        return None
    # Writes replace a table by a rename, so a read sees a whole table without the lock.
    tables = {t: pd.read_parquet(p, filters=[("run_id", "==", run_id)]) for t, p in paths.items()}
    runs, per_pair, summary = tables["runs"], tables["per_pair"], tables["summary"]
    if len(runs) != 1 or str(runs["forestbench_version"].iloc[0]) != version or not len(summary):
        return None
    if per_pair["pair_idx"].tolist() != [int(p) for p in pair_indices]:
        return None
    return per_pair.reset_index(drop=True), summary.reset_index(drop=True)


def upsert_rows(results_dir: str | Path, table: str, df, run_ids) -> Path:
    """Replace the rows of ``run_ids`` in RESULTS_DIR/<table>.parquet with ``df``, keep every other row.

    For tables beside the three of :data:`TABLES` too (``per_sequence`` of VO runs); atomic
    and serialised by the same lock as :func:`write_run`. Returns the table's path.
    """
    if not table.replace("_", "").isalnum():
        raise ValueError(f"table name {table!r} is not a plain name")
    results_dir = Path(results_dir)
    path = results_dir / f"{table}.parquet"
    with _locked(results_dir):
        _replace_rows(path, df, set(run_ids))
    return path


def _replace_rows(path: Path, df, run_ids: set) -> None:
    import pandas as pd

    old = pd.read_parquet(path) if path.exists() else pd.DataFrame()
    if len(old) and "run_id" in old.columns:
        kept = old[~old["run_id"].isin(run_ids)]
        if len(old) > len(kept):
            log.debug("%s: replacing %d rows of runs %s", path.name, len(old) - len(kept), sorted(run_ids))
    else:
        kept = old
    frames = [f for f in (kept, df) if len(f)]
    merged = pd.concat(frames, ignore_index=True) if frames else df
    with atomic_path(path, overwrite=True) as tmp:
        merged.to_parquet(tmp, index=False)


def remove_run(results_dir: str | Path, run_id: str) -> int:
    """Delete one run's rows from every table; returns the number of rows removed."""
    results_dir = Path(results_dir)
    removed = 0
    with _locked(results_dir):
        for table in TABLES:
            old = read_table(results_dir, table)
            if not len(old):
                continue
            kept = old[old["run_id"] != run_id]
            removed += len(old) - len(kept)
            with atomic_path(table_path(results_dir, table), overwrite=True) as tmp:
                kept.to_parquet(tmp, index=False)
    return removed


def as_float(x) -> float:
    """A Python float for a Parquet cell (None -> NaN)."""
    return float("nan") if x is None else float(np.float64(x))


# ---------------------------------------------------------------------------------------------
# Summary: per-pair rows -> long table
# ---------------------------------------------------------------------------------------------
#: Per-pair columns averaged (NaN-aware) into summary rows of the same name.
MEAN_COLUMNS = ("label_precision", "label_recall")
#: Difficulty levels recognised as the second component of a group name ("ENV/Easy/P011").
LEVELS = ("Easy", "Hard")


def group_level(group: str) -> str | None:
    """The difficulty level of a TartanAir-style group name, or None."""
    parts = str(group).split("/")
    return parts[1] if len(parts) >= 2 and parts[1] in LEVELS else None


def _summary_columns() -> list[str]:
    return (
        ["pose_err_deg"]
        + [epi_metric_name(t) for t in EPI_THRESHOLDS]
        + [reproj_metric_name(t) for t in REPROJ_THRESHOLDS_PX]
        + list(MEAN_COLUMNS)
        + ["n_kpts0", "n_kpts1", "n_matches", "inlier_ratio", "extract_ms", "match_ms", "estimate_ms"]
    )


def _interval_metrics(cols: dict) -> tuple[list[str], list[float], list[str], np.ndarray]:
    """Metrics with a bootstrap interval: (AUC names, their thresholds, mean names, (n, k) values)."""
    means = {epi_metric_name(t): cols[epi_metric_name(t)] for t in EPI_THRESHOLDS}
    means.update({reproj_metric_name(t): cols[reproj_metric_name(t)] for t in REPROJ_THRESHOLDS_PX})
    means.update({name: cols[name] for name in MEAN_COLUMNS})
    means["inlier_pct"] = cols["inlier_ratio"] * 100.0
    means["failure_pct"] = 100.0 * (~np.isfinite(cols["pose_err_deg"])).astype(np.float64)
    n = len(cols["pose_err_deg"])
    values = np.column_stack(list(means.values())) if n else np.zeros((0, len(means)))
    return (
        [auc_metric_name(t) for t in AUC_THRESHOLDS_PLOT_DEG],
        list(AUC_THRESHOLDS_PLOT_DEG),
        list(means),
        values,
    )


def summary_intervals(cols: dict, groups: np.ndarray, key: str, config=None) -> dict:
    """{metric: bootstrap.Interval} of the metrics that average over pairs (docs/statistics.md).

    cols: {per-pair column: (n,) float64} of one summary group; groups: (n,) pair group of
    each pair, pairs in pair order; key seeds the resampling (the summary group's name).
    """
    # deferred: bootstrap loads scipy, which only a summary needs (importing results stays free of it)
    from forestbench.metrics import bootstrap

    config = bootstrap.BootstrapConfig() if config is None else config
    auc_names, auc_th, mean_names, values = _interval_metrics(cols)
    errors = cols["pose_err_deg"]

    def statistic(w):
        return np.column_stack(
            [
                bootstrap.weighted_pose_auc(errors, w, auc_th),
                bootstrap.weighted_mean(values, w).reshape(len(w), -1),
            ]
        )

    # fractions lie in [0, 1], the *_pct metrics in [0, 100]
    high = np.array([1.0] * len(auc_names) + [100.0 if m.endswith("_pct") else 1.0 for m in mean_names])
    # block lengths follow the autocorrelation of the per-pair contributions to each metric
    series = np.column_stack([bootstrap.auc_scores(errors, auc_th), values])
    ivs = bootstrap.intervals(statistic, groups, key, config, limits=(0.0, high), series=series)
    return dict(zip(auc_names + mean_names, ivs))


def _summary_rows(
    cols: dict, run_id: str, dataset: str, group: str, groups: np.ndarray, config=None
) -> list[dict]:
    """Summary rows of one group; cols: {per-pair column: float64 array of the group's pairs}.

    groups: the pair group of each of those pairs (for the resampling of the intervals).
    """
    from forestbench.metrics.bootstrap import NO_INTERVAL  # deferred: scipy, as in summary_intervals

    rows = []
    cis = summary_intervals(cols, groups, group, config)

    def add(metric: str, value, n: int) -> None:
        ci = cis.get(metric, NO_INTERVAL)
        rows.append(
            {
                "run_id": run_id,
                "dataset": dataset,
                "group": group,
                "metric": metric,
                "value": as_float(value),
                "ci_low": ci.low,
                "ci_high": ci.high,
                "n": int(n),
                "ci_method": ci.scheme,
            }
        )

    def add_mean(metric: str, values) -> None:
        v = np.asarray(values, dtype=np.float64)
        ok = np.isfinite(v)
        add(metric, v[ok].mean() if ok.any() else np.nan, ok.sum())

    def add_median(metric: str, values) -> None:
        v = np.asarray(values, dtype=np.float64)
        ok = np.isfinite(v)
        add(metric, np.median(v[ok]) if ok.any() else np.nan, ok.sum())

    n = len(cols["pose_err_deg"])
    add("n_pairs", n, n)
    for metric, value in pose_auc(cols["pose_err_deg"], AUC_THRESHOLDS_PLOT_DEG).items():
        add(metric, value, n)
    for name in [epi_metric_name(t) for t in EPI_THRESHOLDS] + [
        reproj_metric_name(t) for t in REPROJ_THRESHOLDS_PX
    ]:
        add_mean(name, cols[name])
    for name in MEAN_COLUMNS:
        add_mean(name, cols[name])
    add_mean("mean_n_kpts", (cols["n_kpts0"] + cols["n_kpts1"]) / 2.0)
    add_mean("mean_n_matches", cols["n_matches"])
    add_mean("inlier_pct", cols["inlier_ratio"] * 100.0)
    add("failure_pct", 100.0 * float(np.mean(~np.isfinite(cols["pose_err_deg"]))) if n else np.nan, n)
    add_median("median_extract_ms", cols["extract_ms"])
    add_median("median_match_ms", cols["match_ms"])
    add_median("median_estimate_ms", cols["estimate_ms"])
    add_median("median_time_per_pair_ms", cols["extract_ms"] + cols["match_ms"])
    return rows


def summarise(per_pair, run_id: str, dataset: str, bootstrap=None):
    """Long summary table of one run: group "all", each difficulty level present, each group.

    Metric definitions: docs/results.md. ``n`` is the number of pairs that entered the
    value (pairs with a NaN metric, e.g. no match or no depth, are left out of means).
    ``ci_low``/``ci_high``: 95 % bootstrap interval of the metrics that average over pairs
    (docs/statistics.md), NaN for the others; bootstrap: a metrics.bootstrap.BootstrapConfig
    (None: its defaults).
    """
    import pandas as pd

    # Pair order (pair_idx) is temporal within a group: the block bootstrap relies on it.
    order = (
        np.argsort(per_pair["pair_idx"].to_numpy(), kind="stable")
        if "pair_idx" in per_pair.columns
        else np.arange(len(per_pair))
    )
    # Columns as float64 arrays once; each group then selects its rows from them.
    cols = {c: per_pair[c].to_numpy(np.float64)[order] for c in _summary_columns()}
    groups = np.asarray(per_pair["group"].astype(str).to_numpy(), dtype=object)[order]
    rows = _summary_rows(cols, run_id, dataset, "all", groups, bootstrap)
    levels = np.asarray([group_level(g) for g in groups], dtype=object)
    for level in LEVELS:
        sel = levels == level
        if sel.any():
            rows += _summary_rows(
                {c: v[sel] for c, v in cols.items()}, run_id, dataset, level, groups[sel], bootstrap
            )
    for g in sorted(set(groups.tolist())):
        sel = groups == g
        rows += _summary_rows(
            {c: v[sel] for c, v in cols.items()}, run_id, dataset, g, groups[sel], bootstrap
        )
    return pd.DataFrame(rows, columns=list(SUMMARY_COLUMNS))
