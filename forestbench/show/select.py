"""Which pairs to draw, from per_pair.parquet alone: worst/median/best of a run, most different of two.

Pairs are ranked by pose error (a failure, inf, is the worst), ties broken by match precision (the
reprojection precision at 3 px where the pair has depth, else the epipolar precision at 1e-3).
"""

from __future__ import annotations

import numpy as np

#: Pose errors are compared capped here: a failed pair (inf) counts as the largest possible error.
FAILED_ERR_DEG = 180.0
PRECISION_COLUMNS = ("reproj_prec@3px", "epi_prec@1e-3")


def _precision(pp) -> np.ndarray:
    """Each pair's match precision (the first of PRECISION_COLUMNS with a value), NaN as 0."""
    out = np.full(len(pp), np.nan)
    for c in PRECISION_COLUMNS:
        if c in pp.columns:
            v = pp[c].to_numpy(np.float64)
            out = np.where(np.isnan(out), v, out)
    return np.nan_to_num(out, nan=0.0)


def capped_errors(pp) -> np.ndarray:
    """pose_err_deg of each row with inf (failure) and NaN as FAILED_ERR_DEG."""
    err = pp["pose_err_deg"].to_numpy(np.float64)
    return np.where(np.isfinite(err), err, FAILED_ERR_DEG)


def ranked_pairs(pp) -> list[int]:
    """pair_idx of one run's per_pair rows, best first: lowest pose error, then highest precision."""
    order = np.lexsort((-_precision(pp), capped_errors(pp)))
    return [int(p) for p in pp["pair_idx"].to_numpy()[order]]


def gallery_pairs(pp, n: int) -> dict[str, list[int]]:
    """{"worst", "median", "best"}: ``n`` pair_idx each (worst first, median around the middle rank,
    best first); a run of fewer than 3n pairs is split in three runs of ranks, so no pair shows twice."""
    ranked = ranked_pairs(pp)
    k = len(ranked)
    if k < 3 * n:
        best, median, worst = (list(part) for part in np.array_split(np.asarray(ranked, np.int64), 3))
        return {
            "worst": [int(p) for p in worst[::-1]],
            "median": [int(p) for p in median],
            "best": [int(p) for p in best],
        }
    lo = k // 2 - n // 2
    return {"worst": ranked[::-1][:n], "median": ranked[lo : lo + n], "best": ranked[:n]}


def most_different(pp_a, pp_b, n: int) -> list[tuple[int, float, float]]:
    """(pair_idx, err_a, err_b) of the ``n`` pairs both runs evaluated whose capped pose errors differ
    most, largest difference first (ties by pair index)."""
    a = pp_a[["pair_idx"]].assign(err_a=capped_errors(pp_a))
    b = pp_b[["pair_idx"]].assign(err_b=capped_errors(pp_b))
    both = a.merge(b, on="pair_idx")
    diff = np.abs(both["err_a"].to_numpy() - both["err_b"].to_numpy())
    order = np.lexsort((both["pair_idx"].to_numpy(), -diff))[:n]
    return [
        (int(both["pair_idx"].iloc[i]), float(both["err_a"].iloc[i]), float(both["err_b"].iloc[i]))
        for i in order
    ]
