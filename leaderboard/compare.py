"""Paired comparisons of measured runs with the best run of a leaderboard table.

Two runs evaluated on the same pairs of the same pair set are compared by a paired bootstrap
of their pose AUC difference (forestbench.metrics.bootstrap.paired_difference, resampled like
the summary's intervals: docs/statistics.md). The per-pair pose errors come from
per_pair.parquet; nothing else is recomputed. A run whose difference from the best has a 95 %
interval containing 0 is "tied with the best".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from forestbench.metrics import bootstrap

from .results import Results

COMPARE_METRIC = "pose_auc@10deg"
COMPARE_THRESHOLD_DEG = 10.0

BEST, TIED, WORSE, BETTER = "best", "tied", "worse", "better"
OTHER_PAIRS, NO_PER_PAIR, TOO_FEW = "other pairs", "no per-pair table", "too few pairs"


@dataclass(frozen=True)
class Comparison:
    """One run against the best: ``status`` and (for compared runs) run minus best with its interval."""

    status: str
    diff: float = float("nan")
    low: float = float("nan")
    high: float = float("nan")


def _auc(values: np.ndarray, weights: np.ndarray) -> np.ndarray:
    return bootstrap.weighted_pose_auc(values, weights, COMPARE_THRESHOLD_DEG)


def per_pair_errors(results: Results) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """run_id -> (pair_idx, pose_err_deg, group), sorted by pair_idx (the summary's pair order)."""
    df = results.per_pair
    out = {}
    if df.empty:
        return out
    for run_id, rows in df.groupby("run_id", sort=False):
        rows = rows.sort_values("pair_idx", kind="stable")
        out[str(run_id)] = (rows["pair_idx"].to_numpy(np.int64), rows["pose_err_deg"].to_numpy(np.float64),
                            rows["group"].astype(str).to_numpy())
    return out


def _same_pair_set(results: Results, a: str, b: str) -> bool:
    ha, hb = results.run_info(a).get("pairset_hash"), results.run_info(b).get("pairset_hash")
    known = isinstance(ha, str) and isinstance(hb, str) and ha and hb
    return bool(known and ha == hb)


def compare_to_best(results: Results, values: dict[str, float],
                    errors: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None,
                    config: bootstrap.BootstrapConfig = bootstrap.DEFAULT_CONFIG) -> dict[str, Comparison]:
    """Compare every run of ``values`` ({run_id: its COMPARE_METRIC}) with the one of highest value.

    Runs on another pair set or other pairs, or without per-pair rows, are not compared.
    """
    finite = {r: v for r, v in values.items() if v is not None and np.isfinite(v)}
    if not finite:
        return {}
    best = max(finite, key=lambda r: finite[r])  # first of equal values (dict order)
    errors = per_pair_errors(results) if errors is None else errors
    out = {best: Comparison(BEST, 0.0, 0.0, 0.0)}
    for run_id in finite:
        if run_id == best:
            continue
        if not _same_pair_set(results, run_id, best):
            out[run_id] = Comparison(OTHER_PAIRS)
        elif run_id not in errors or best not in errors:
            out[run_id] = Comparison(NO_PER_PAIR)
        elif not np.array_equal(errors[run_id][0], errors[best][0]):
            out[run_id] = Comparison(OTHER_PAIRS)
        else:
            d = bootstrap.paired_difference(errors[run_id][1], errors[best][1], errors[best][2], _auc, "all", config,
                                            limits=(-1.0, 1.0))
            status = (TOO_FEW if np.isnan(d.low) else TIED if not d.significant
                      else WORSE if d.high < 0 else BETTER)
            out[run_id] = Comparison(status, d.diff, d.low, d.high)
    return out
