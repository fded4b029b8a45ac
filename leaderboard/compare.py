"""Paired comparisons of measured runs with the best run of a leaderboard table.

Two runs evaluated on the same pairs of the same pair set are compared by a paired bootstrap
of their pose AUC difference (forestbench.metrics.bootstrap.paired_difference, resampled like
the summary's intervals: docs/statistics.md). The per-pair pose errors come from
per_pair.parquet; nothing else is recomputed. A run whose difference from the best has an
interval containing 0 is "tied with the best"; the intervals hold for all runs compared with
the best at once (a max-type critical value), since the best is picked from the same data.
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


def compare_to_best(results: Results, values: dict[str, float],
                    errors: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None,
                    config: bootstrap.BootstrapConfig = bootstrap.DEFAULT_CONFIG) -> dict[str, Comparison]:
    """Compare every run of ``values`` ({run_id: its COMPARE_METRIC}) with the best run it can be compared with.

    The best is chosen within each pair set, among the runs with per-pair rows, so a top run on
    another pair set (or from a folder without per_pair.parquet) never leaves the others
    uncompared. Runs without per-pair rows, or on other pairs of the same set, are not compared.
    """
    finite = {r: v for r, v in values.items() if v is not None and np.isfinite(v)}
    if not finite:
        return {}
    errors = per_pair_errors(results) if errors is None else errors
    by_set: dict = {}
    for run_id in finite:  # dict order: the first of equal values is the best
        h = results.run_info(run_id).get("pairset_hash")
        by_set.setdefault(h if isinstance(h, str) and h else ("unknown", run_id), []).append(run_id)
    out = {}
    for runs in by_set.values():
        comparable = [r for r in runs if r in errors]
        out.update({r: Comparison(NO_PER_PAIR) for r in runs if r not in errors})
        if comparable:
            out.update(_compare_group(comparable, finite, errors, config))
        else:  # nothing to compare with (no per-pair rows): still mark the top run of the set
            out[max(runs, key=lambda r: finite[r])] = Comparison(BEST, 0.0, 0.0, 0.0)
    return out


def _compare_group(runs: list[str], values: dict, errors: dict, config) -> dict[str, Comparison]:
    """Runs of one pair set, all with per-pair rows, against the highest-valued of them.

    The runs on the best run's pairs are compared together (bootstrap.compare_with_best): the
    intervals account for the best being the maximum of them (docs/statistics.md).
    """
    best = max(runs, key=lambda r: values[r])
    out = {best: Comparison(BEST, 0.0, 0.0, 0.0)}
    same = [r for r in runs if r != best and np.array_equal(errors[r][0], errors[best][0])]
    out.update({r: Comparison(OTHER_PAIRS) for r in runs if r != best and r not in same})
    if not same:
        return out
    compared = [best] + same
    series = np.column_stack([bootstrap.auc_scores(errors[r][1], COMPARE_THRESHOLD_DEG) for r in compared])
    res = bootstrap.compare_with_best([errors[r][1] for r in compared], errors[best][2], _auc, "all", config,
                                      limits=(-1.0, 1.0), names=[f"run {r}" for r in compared], series=series,
                                      best=0)
    for run_id, d in zip(compared[1:], res.differences[1:]):
        status = (TOO_FEW if np.isnan(d.low) else TIED if not d.significant
                  else WORSE if d.high < 0 else BETTER)
        out[run_id] = Comparison(status, d.diff, d.low, d.high)
    return out
