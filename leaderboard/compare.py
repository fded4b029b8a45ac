"""Paired comparisons of measured runs with the best run evaluated on the same pairs.

Two runs evaluated on the same set of pairs (the same pair set, the same ``pair_idx``) are
compared by a paired bootstrap of their pose AUC difference
(forestbench.metrics.bootstrap.compare_with_best, resampled like the summary's intervals:
docs/statistics.md). The per-pair pose errors come from per_pair.parquet; nothing else is
recomputed. The best run is chosen among the runs on exactly the same pairs, so a smoke run
on the first 50 pairs (``--max-pairs``) or on every 4th pair (``--pair-stride``) is never the
"best" that full runs are measured against. A run whose difference from the best has a 95 %
interval containing 0 is "tied with the best"; the intervals hold for all runs compared with
the best at once (a max-type critical value), since the best is picked from the same data.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from forestbench.metrics import bootstrap

from .results import Results

COMPARE_METRIC = "pose_auc@10deg"
COMPARE_THRESHOLD_DEG = 10.0

BEST, TIED, WORSE, BETTER = "best", "tied", "worse", "better"
ALONE, NO_PER_PAIR, TOO_FEW = "only run on its pairs", "no per-pair table", "too few pairs"


@dataclass(frozen=True)
class Comparison:
    """One run against the best: ``status`` and (for compared runs) run minus best with its interval."""

    status: str
    diff: float = float("nan")
    low: float = float("nan")
    high: float = float("nan")


@dataclass
class CompareGroup:
    """Runs evaluated on one set of pairs: ``pairset_hash``, the number of pairs, the runs (best first)."""

    pairset_hash: str
    n_pairs: int
    runs: list[str] = field(default_factory=list)


def _auc(values: np.ndarray, weights: np.ndarray) -> np.ndarray:
    return bootstrap.weighted_pose_auc(values, weights, COMPARE_THRESHOLD_DEG)


def per_pair_errors(results: Results) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """run_id -> (pair_idx, pose_err_deg, group), sorted by pair_idx (the summary's pair order);
    computed once per build (kept in ``results.cache``)."""
    if "per_pair_errors" in results.cache:
        return results.cache["per_pair_errors"]
    df = results.per_pair
    out = {}
    for run_id, rows in df.groupby("run_id", sort=False) if not df.empty else ():
        rows = rows.sort_values("pair_idx", kind="stable")
        out[str(run_id)] = (
            rows["pair_idx"].to_numpy(np.int64),
            rows["pose_err_deg"].to_numpy(np.float64),
            rows["group"].astype(str).to_numpy(),
        )
    results.cache["per_pair_errors"] = out
    return out


def compare_groups(results: Results, run_ids, errors: dict | None = None) -> list[CompareGroup]:
    """The runs of ``run_ids`` that have per-pair rows, grouped by (pair set, exact pair_idx set)."""
    errors = per_pair_errors(results) if errors is None else errors
    groups: dict[tuple, CompareGroup] = {}
    for run_id in run_ids:
        if run_id not in errors:
            continue
        h = results.run_info(run_id).get("pairset_hash")
        h = h if isinstance(h, str) and h else f"unknown:{run_id}"
        idx = errors[run_id][0]
        key = (h, len(idx), idx.tobytes())
        groups.setdefault(key, CompareGroup(h, len(idx))).runs.append(run_id)
    return list(groups.values())


def compare_to_best(
    results: Results,
    values: dict[str, float],
    errors: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None,
    config: bootstrap.BootstrapConfig | None = None,
) -> tuple[dict[str, Comparison], list[CompareGroup]]:
    """Compare every run of ``values`` ({run_id: its COMPARE_METRIC}) with the best run on the same pairs.

    Returns ({run_id: Comparison}, the compared groups with their runs, best first). Runs are
    compared only with runs of the same pair set evaluated on exactly the same ``pair_idx``; a
    run alone on its pairs is ``ALONE``, one without per-pair rows ``NO_PER_PAIR``.
    """
    finite = {r: v for r, v in values.items() if v is not None and np.isfinite(v)}
    errors = per_pair_errors(results) if errors is None else errors
    config = bootstrap.BootstrapConfig() if config is None else config
    out = {r: Comparison(NO_PER_PAIR) for r in finite if r not in errors}
    groups = compare_groups(results, list(finite), errors)
    for g in groups:
        g.runs.sort(key=lambda r: -finite[r])  # stable: the first of equal values is the best
        if len(g.runs) == 1:
            out[g.runs[0]] = Comparison(ALONE)
        else:
            out.update(_compare_group(g.runs, errors, config))
    return out, groups


def _compare_group(runs: list[str], errors: dict, config) -> dict[str, Comparison]:
    """Runs on the same pairs, best first, against the first.

    They are compared together (bootstrap.compare_with_best): the intervals account for the best
    being the maximum of them (docs/statistics.md).
    """
    best = runs[0]
    out = {best: Comparison(BEST, 0.0, 0.0, 0.0)}
    series = np.column_stack([bootstrap.auc_scores(errors[r][1], COMPARE_THRESHOLD_DEG) for r in runs])
    res = bootstrap.compare_with_best(
        [errors[r][1] for r in runs],
        errors[best][2],
        _auc,
        "all",
        config,
        limits=(-1.0, 1.0),
        names=[f"run {r}" for r in runs],
        series=series,
        best=0,
    )
    for run_id, d in zip(runs[1:], res.differences[1:]):
        status = (
            TOO_FEW if np.isnan(d.low) else TIED if not d.significant else WORSE if d.high < 0 else BETTER
        )
        out[run_id] = Comparison(status, d.diff, d.low, d.high)
    return out
