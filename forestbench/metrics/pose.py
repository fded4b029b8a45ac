"""Relative-pose errors and the pose AUC (pure numpy).

The pose error of a pair is ``max(rotation angle error, translation direction
angle error)`` in degrees; the translation angle is folded ``min(a, 180 - a)``
because an essential matrix fixes the translation only up to sign. A failed
estimate has error ``inf``, so it counts in the AUC denominator and never in
its numerator.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

#: Thresholds of the paper's tables (degrees).
AUC_THRESHOLDS_DEG: tuple[float, ...] = (5.0, 10.0, 20.0)
#: Extra thresholds for the leaderboard plots.
AUC_THRESHOLDS_PLOT_DEG: tuple[float, ...] = (1.0, 2.5, 5.0, 7.5, 10.0, 15.0, 20.0)


def auc_metric_name(th_deg: float) -> str:
    return f"pose_auc@{th_deg:g}deg"


def angle_error_R(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """Angle (degrees) of the rotation ``R_est^T R_gt`` between two (3, 3) rotations."""
    R_est = np.asarray(R_est, dtype=np.float64)
    R_gt = np.asarray(R_gt, dtype=np.float64)
    cos = (np.trace(R_est.T @ R_gt) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def angle_error_t(t_est: np.ndarray, t_gt: np.ndarray, min_gt_norm: float = 0.0) -> float:
    """Folded angle (degrees) between translation directions, ``min(a, 180 - a)`` in [0, 90].

    A GT translation with norm <= ``min_gt_norm`` (pure rotation) has no direction
    and gives 0; an estimated zero translation gives 90 (no information).
    """
    t_est = np.asarray(t_est, dtype=np.float64).reshape(3)
    t_gt = np.asarray(t_gt, dtype=np.float64).reshape(3)
    n_gt = np.linalg.norm(t_gt)
    if n_gt <= min_gt_norm:
        return 0.0
    n_est = np.linalg.norm(t_est)
    if n_est == 0.0:
        return 90.0
    cos = float(np.dot(t_est, t_gt) / (n_est * n_gt))
    a = float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    return min(a, 180.0 - a)


def pose_error(
    R_est: np.ndarray | None,
    t_est: np.ndarray | None,
    T_0to1: np.ndarray,
    success: bool = True,
    min_gt_norm: float = 0.0,
) -> tuple[float, float, float]:
    """``(R_err_deg, t_err_deg, pose_err_deg)`` of an estimate against the GT T_0to1 (4, 4).

    pose_err_deg = max of the two; all three are inf when the estimate failed.
    """
    if not success or R_est is None or t_est is None:
        return float("inf"), float("inf"), float("inf")
    T = np.asarray(T_0to1, dtype=np.float64)
    R_err = angle_error_R(R_est, T[:3, :3])
    t_err = angle_error_t(t_est, T[:3, 3], min_gt_norm)
    return R_err, t_err, max(R_err, t_err)


def pose_auc(errors: Iterable[float], thresholds: Iterable[float] = AUC_THRESHOLDS_DEG) -> dict[str, float]:
    """Area under the recall-vs-error curve up to each threshold, divided by it, in [0, 1].

    errors: per-pair pose errors in degrees (inf for failures). The curve is the
    sorted errors against recall (i+1)/n with a (0, 0) prefix, integrated with the
    trapezoid rule up to the threshold, where it is continued flat. NaN for no pairs.
    """
    err = np.sort(np.asarray(list(errors), dtype=np.float64).reshape(-1))
    thresholds = list(thresholds)
    if len(err) == 0:
        return {auc_metric_name(t): float("nan") for t in thresholds}
    if np.isnan(err).any():
        raise ValueError("pose_auc: NaN pose error (use inf for a failed estimate)")
    recall = np.arange(1, len(err) + 1, dtype=np.float64) / len(err)
    err = np.concatenate([[0.0], err])
    recall = np.concatenate([[0.0], recall])
    out = {}
    for t in thresholds:
        last = int(np.searchsorted(err, t))  # points with error < t (the prefix always counts)
        x = np.concatenate([err[:last], [t]])
        y = np.concatenate([recall[:last], [recall[last - 1]]])
        out[auc_metric_name(t)] = float(np.sum((x[1:] - x[:-1]) * (y[1:] + y[:-1]) / 2.0) / t)
    return out
