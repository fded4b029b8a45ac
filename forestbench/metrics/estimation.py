"""Robust relative pose from matches: PoseLib LO-RANSAC (default) or OpenCV RANSAC.

Both return the pose that maps camera-0 points into camera 1 (``X_1 = R X_0 + t``,
the direction of ``T_0to1``) with a unit-norm t, and the inlier mask over the
input matches. The threshold is in pixels for both estimators (the paper's
protocol: 0.5 px on TartanAir, 1.0 px on FinnForest; see
:func:`default_ransac_th`). Both are seeded, so a rerun gives the same pose.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from forestbench.core.errors import ConfigError, EstimationError, did_you_mean

ESTIMATORS = ("poselib", "opencv")


#: Fewest matches either minimal solver needs; fewer is a failed estimate.
MIN_MATCHES = 5
#: RANSAC threshold (px) of the paper's protocol per pair-set dataset.
RANSAC_TH_PX = {"tartanair": 0.5, "finnforest": 1.0}
DEFAULT_RANSAC_TH_PX = 1.0


@dataclass
class PoseEstimate:
    """Result of a robust estimate.

    R: (3, 3) float64, t: (3,) float64 unit vector (both None on failure);
    inliers: (M,) bool over the input matches (all False on failure).
    """

    R: np.ndarray | None
    t: np.ndarray | None
    inliers: np.ndarray
    success: bool
    method: str = ""

    @property
    def n_inliers(self) -> int:
        return int(self.inliers.sum())

    @property
    def inlier_ratio(self) -> float:
        """Inliers / matches; NaN when there was no match."""
        return float(self.inliers.mean()) if len(self.inliers) else float("nan")


def default_ransac_th(dataset: str) -> float:
    """The paper's RANSAC threshold (px) for a pair-set dataset; 1 px for other datasets."""
    return RANSAC_TH_PX.get(str(dataset).lower(), DEFAULT_RANSAC_TH_PX)


def _failed(m: int, method: str) -> PoseEstimate:
    return PoseEstimate(None, None, np.zeros(m, dtype=bool), False, method)


def estimate_relative_pose(
    kpts0: np.ndarray,
    kpts1: np.ndarray,
    K0: np.ndarray,
    K1: np.ndarray,
    *,
    method: str = "poselib",
    th_px: float = 1.0,
    seed: int = 0,
    image_size0_wh: tuple[int, int] | None = None,
    image_size1_wh: tuple[int, int] | None = None,
    max_iterations: int = 100000,
    min_iterations: int = 1000,
    confidence: float = 0.9999,
) -> PoseEstimate:
    """Relative pose 0->1 from matched pixels kpts0, kpts1 (M, 2) with intrinsics K0, K1 (3, 3).

    method: "poselib" (LO-RANSAC with non-linear refinement, Sampson-error threshold
    th_px in pixels) or "opencv" (findEssentialMat on normalised points with
    threshold th_px / mean focal, then recoverPose). Fewer than 5 matches, or an
    estimator that finds no model, gives ``success=False``.
    """
    if method not in ESTIMATORS:
        raise ConfigError(
            f"unknown estimator {method!r}{did_you_mean(method, ESTIMATORS)}; valid: {', '.join(ESTIMATORS)}"
        )
    if not th_px > 0:
        raise ConfigError(f"RANSAC threshold must be > 0 px, got {th_px}")
    kpts0 = np.asarray(kpts0, dtype=np.float64).reshape(-1, 2)
    kpts1 = np.asarray(kpts1, dtype=np.float64).reshape(-1, 2)
    if len(kpts0) != len(kpts1):
        raise EstimationError(f"{len(kpts0)} points in image 0 but {len(kpts1)} in image 1")
    m = len(kpts0)
    if m < MIN_MATCHES:
        return _failed(m, method)
    if method == "poselib":
        return _poselib(
            kpts0,
            kpts1,
            K0,
            K1,
            th_px,
            seed,
            image_size0_wh,
            image_size1_wh,
            max_iterations,
            min_iterations,
            confidence,
        )
    return _opencv(kpts0, kpts1, K0, K1, th_px, seed, confidence, max_iterations)


def _pinhole(K: np.ndarray, size_wh: tuple[int, int] | None) -> dict:
    K = np.asarray(K, dtype=np.float64)
    if K[0, 1] != 0.0:
        raise EstimationError("PoseLib PINHOLE cameras have no skew; K[0,1] must be 0")
    # PoseLib does not use the image size for relative pose; a size only documents the camera.
    w, h = size_wh if size_wh else (int(round(2 * K[0, 2])), int(round(2 * K[1, 2])))
    return {
        "model": "PINHOLE",
        "width": int(w),
        "height": int(h),
        "params": [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])],
    }


def _poselib(kpts0, kpts1, K0, K1, th_px, seed, size0, size1, max_it, min_it, conf) -> PoseEstimate:
    import poselib

    ransac_opt = {
        "max_epipolar_error": float(th_px),
        "seed": int(seed),
        "max_iterations": int(max_it),
        "min_iterations": int(min_it),
        "success_prob": float(conf),
    }
    pose, info = poselib.estimate_relative_pose(
        kpts0, kpts1, _pinhole(K0, size0), _pinhole(K1, size1), ransac_opt, {}
    )
    inliers = np.asarray(info.get("inliers", []), dtype=bool).reshape(-1)
    if len(inliers) != len(kpts0) or info.get("num_inliers", 0) < MIN_MATCHES:
        return _failed(len(kpts0), "poselib")
    R = np.asarray(pose.R, dtype=np.float64)
    t = np.asarray(pose.t, dtype=np.float64).reshape(3)
    if not (np.isfinite(R).all() and np.isfinite(t).all()) or np.linalg.norm(t) == 0:
        return _failed(len(kpts0), "poselib")
    return PoseEstimate(R, t / np.linalg.norm(t), inliers, True, "poselib")


def _opencv(kpts0, kpts1, K0, K1, th_px, seed, conf, max_it) -> PoseEstimate:
    import cv2

    K0 = np.asarray(K0, dtype=np.float64)
    K1 = np.asarray(K1, dtype=np.float64)
    n0 = cv2.undistortPoints(kpts0.reshape(-1, 1, 2), K0, None).reshape(-1, 2)
    n1 = cv2.undistortPoints(kpts1.reshape(-1, 1, 2), K1, None).reshape(-1, 2)
    # The threshold applies in normalised units, so convert pixels with the mean focal of both cameras.
    th_norm = th_px / np.mean([K0[0, 0], K0[1, 1], K1[0, 0], K1[1, 1]])
    cv2.setRNGSeed(int(seed))
    E, mask = cv2.findEssentialMat(
        n0, n1, np.eye(3), method=cv2.RANSAC, prob=conf, threshold=th_norm, maxIters=int(max_it)
    )
    if E is None or mask is None:
        return _failed(len(kpts0), "opencv")
    mask = mask.reshape(-1).astype(bool)
    best = None
    # findEssentialMat may stack several 3x3 solutions; keep the one with the most cheirality inliers.
    for k in range(len(E) // 3):
        n, R, t, m = cv2.recoverPose(
            E[3 * k : 3 * k + 3], n0, n1, np.eye(3), mask=mask.astype(np.uint8).copy()
        )
        if best is None or n > best[0]:
            best = (n, R, t.reshape(3), m.reshape(-1).astype(bool) if m is not None else mask)
    if best is None or best[0] < MIN_MATCHES:
        return _failed(len(kpts0), "opencv")
    _, R, t, inl = best
    return PoseEstimate(np.asarray(R, np.float64), t / np.linalg.norm(t), inl & mask, True, "opencv")
