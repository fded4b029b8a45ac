"""Match ranking and homography metrics of labelled pairs (pure numpy + OpenCV).

The numerical core of ForestGlue's held-out evaluation (``forestbench/run/heldout.py``):
the mutual-nearest-neighbour controls, match judging against labels, and the metrics.

Ranking metrics pool all matches of all pairs and rank them by score (one global threshold
sweep). A match (i, j) is *judged* when keypoint i is not labelled ignored and *correct* when
its label is j; precision counts judged matches, recall divides by the GT positives of image 0.
At every distinct score (tied matches enter together) precision P_k and recall R_k give

* ``ap``: sum_k (R_k - R_{k-1}) P_k with R_0 = 0 (non-interpolated; at most the maximum recall);
* ``precision@recall<r>``: precision of the shortest prefix whose recall reaches r (NaN if never);
* ``max_recall``: recall of all matches.

Downstream, each method's operating-point matches (LightGlue: score >= the configured threshold;
MNN: all; MNN with ratio: ratio <= ``ratio_th``) go to ``cv2.findHomography`` with MAGSAC
(``ransac_th_px``). The corner error of a pair is the mean distance of the four patch corners
warped by the estimate and by the GT homography (inf without an estimate); ``failure_rate``:
error > ``failure_px``; ``corner_error_mean_px``: mean over the pairs that did not fail;
``homography_auc@<t>px``: area under the recall-vs-error curve up to t, divided by t (the pose
AUC formula).
"""

from __future__ import annotations

import cv2
import numpy as np

from forestbench.core.conventions import IGNORED
from forestbench.core.geometry import warp_homography
from forestbench.metrics.pose import pose_auc


# -- matching -----------------------------------------------------------------------------------
def mutual_best(S: np.ndarray):
    """(idx0, idx1, S[idx0, idx1]) of the mutual row/column maxima of a score matrix (N0, N1)."""
    S = np.asarray(S)
    if S.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
    nn01, nn10 = S.argmax(1), S.argmax(0)
    idx0 = np.flatnonzero(nn10[nn01] == np.arange(S.shape[0]))
    idx1 = nn01[idx0]
    return idx0, idx1, S[idx0, idx1]


def mnn_similarity(desc0, desc1):
    """Mutual nearest neighbours of the descriptor dot product, scored by it."""
    return mutual_best(np.asarray(desc0, np.float64) @ np.asarray(desc1, np.float64).T)


def mnn_ratio(desc0, desc1):
    """Mutual nearest neighbours scored by -ratio: the larger over both directions of
    (nearest / second-nearest Euclidean descriptor distance). Returns (idx0, idx1, -ratio)."""
    d0, d1 = np.asarray(desc0, np.float64), np.asarray(desc1, np.float64)
    idx0, idx1, _ = mnn_similarity(d0, d1)
    if len(idx0) == 0:
        return idx0, idx1, np.zeros(0)
    sq = (d0**2).sum(1)[:, None] + (d1**2).sum(1)[None] - 2.0 * d0 @ d1.T
    dist = np.sqrt(np.clip(sq, 0.0, None))

    def ratio(D, rows):  # nearest / second nearest of each row (1 where there is no second)
        if D.shape[1] < 2:
            return np.ones(len(rows))
        part = np.partition(D[rows], 1, axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            r = part[:, 0] / part[:, 1]
        return np.where(part[:, 1] > 0, r, 1.0)

    r = np.maximum(ratio(dist, idx0), ratio(dist.T, idx1))
    return idx0, idx1, -r


def judge(gt_matches0, idx0, idx1):
    """(correct, judged) boolean arrays of matches (idx0[k], idx1[k]) against labels of image 0."""
    gt = np.asarray(gt_matches0)[np.asarray(idx0, np.int64)]
    return gt == np.asarray(idx1), gt != IGNORED


# -- ranking metrics ------------------------------------------------------------------------------
def ranking_metrics(
    scores, correct, judged, n_pos, recalls=(0.6, 0.7, 0.75), weights=None, weight_pos=None
) -> dict:
    """AP, precision@recall<r> and max_recall of matches pooled and ranked by ``scores``.

    weights (B, M) / weight_pos (B,): bootstrap multiplicities of each match and the resampled
    positive count; every value is then an array (B,). Without them, plain floats.
    """
    s = np.asarray(scores, np.float64).reshape(-1)
    order = np.argsort(-s, kind="stable")
    s = s[order]
    c = np.asarray(correct, np.float64).reshape(-1)[order]
    j = np.asarray(judged, np.float64).reshape(-1)[order]
    single = weights is None
    w = np.ones((1, len(s))) if single else np.asarray(weights, np.float64)[:, order]
    npos = np.atleast_1d(np.asarray(n_pos if single else weight_pos, np.float64))
    ends = np.flatnonzero(np.r_[s[1:] != s[:-1], True]) if len(s) else np.zeros(0, np.int64)
    tp, jd = np.cumsum(w * c, 1)[:, ends], np.cumsum(w * j, 1)[:, ends]
    with np.errstate(divide="ignore", invalid="ignore"):
        rec = tp / npos[:, None]
        prec = np.where(jd > 0, tp / np.where(jd > 0, jd, 1.0), 1.0)
    out = {}
    if len(ends) == 0:
        zero = np.where(npos > 0, 0.0, np.nan)
        out = {
            "ap": zero,
            "max_recall": zero,
            **{f"precision@recall{r:g}": np.full(len(npos), np.nan) for r in recalls},
        }
    else:
        d_rec = np.diff(np.concatenate([np.zeros((len(rec), 1)), rec], 1), axis=1)
        out["ap"] = np.sum(d_rec * prec, 1)
        out["max_recall"] = rec[:, -1]
        for r in recalls:
            hit = rec >= r - 1e-12
            first = hit.argmax(1)
            out[f"precision@recall{r:g}"] = np.where(hit.any(1), prec[np.arange(len(rec)), first], np.nan)
        bad = ~(npos > 0)
        for k in out:
            out[k] = np.where(bad, np.nan, out[k])
    return {k: float(v[0]) for k, v in out.items()} if single else out


# -- homography -----------------------------------------------------------------------------------
def corner_error(H_est, H_gt, size_wh) -> float:
    """Mean distance (px) of the four corners of a (w, h) image warped by H_est and by H_gt."""
    if H_est is None:
        return float("inf")
    w, h = float(size_wh[0]), float(size_wh[1])
    corners = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float64)
    e = np.linalg.norm(warp_homography(H_est, corners) - warp_homography(H_gt, corners), axis=1).mean()
    return float(e) if np.isfinite(e) else float("inf")


def estimate_homography(kpts0, kpts1, conf: dict):
    """MAGSAC homography (3, 3) from matched points (N, 2), or None (fewer than 4 or no estimate)."""
    if len(kpts0) < 4:
        return None
    H, _ = cv2.findHomography(
        np.asarray(kpts0, np.float64),
        np.asarray(kpts1, np.float64),
        cv2.USAC_MAGSAC,
        float(conf["ransac_th_px"]),
        maxIters=int(conf["ransac_max_iters"]),
        confidence=float(conf["ransac_confidence"]),
    )
    return None if H is None or not np.all(np.isfinite(H)) else H


def homography_metrics(errors, failure_px: float = 10.0, auc_thresholds_px=(3.0, 5.0)) -> dict:
    """failure_rate, corner_error_mean_px (pairs that did not fail) and homography_auc@<t>px."""
    e = np.asarray(errors, np.float64).reshape(-1)
    if len(e) == 0:
        return {
            "failure_rate": float("nan"),
            "corner_error_mean_px": float("nan"),
            **{f"homography_auc@{t:g}px": float("nan") for t in auc_thresholds_px},
        }
    ok = e <= float(failure_px)
    auc = pose_auc(e, auc_thresholds_px)
    return {
        "failure_rate": float(1.0 - ok.mean()),
        "corner_error_mean_px": float(e[ok].mean()) if ok.any() else float("nan"),
        **{f"homography_auc@{t:g}px": auc[k] for t, k in zip(auc_thresholds_px, auc)},
    }
