"""Robust relative pose on synthetic scenes with a known pose and outliers."""

import numpy as np
import pytest

from forestbench.core.errors import ConfigError
from forestbench.metrics import pose_error
from forestbench.metrics.estimation import default_ransac_th, estimate_relative_pose

K0 = np.array([[320.0, 0, 320], [0, 320, 240], [0, 0, 1]])
K1 = np.array([[300.0, 0, 310], [0, 305, 235], [0, 0, 1]])


def scene(n=150, outliers=40, seed=0, noise_px=0.0):
    rng = np.random.default_rng(seed)
    a, b = np.radians(4), np.radians(-6)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]) @ np.array(
        [[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]]
    )
    t = np.array([0.2, -0.05, 0.6])
    X0 = rng.uniform([-5, -4, 4], [5, 4, 20], (n, 3))
    X1 = X0 @ R.T + t
    k0 = (X0 @ K0.T)[:, :2] / X0[:, 2:]
    k1 = (X1 @ K1.T)[:, :2] / X1[:, 2:]
    k1 = k1 + rng.normal(0, noise_px, k1.shape) if noise_px else k1
    k1[:outliers] = rng.uniform([0, 0], [640, 480], (outliers, 2))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return k0, k1, T, outliers


@pytest.mark.parametrize("method", ["poselib", "opencv"])
def test_recovers_known_pose_and_inliers(method):
    k0, k1, T, n_out = scene(noise_px=0.1)
    est = estimate_relative_pose(k0, k1, K0, K1, method=method, th_px=1.0)
    assert est.success and est.R.shape == (3, 3) and est.t.shape == (3,)
    assert np.linalg.norm(est.t) == pytest.approx(1.0)
    R_err, t_err, err = pose_error(est.R, est.t, T)
    # OpenCV keeps the best minimal-sample model (no local optimisation), so it is looser with noise.
    assert err < (0.5 if method == "poselib" else 2.0), (R_err, t_err)
    # Random outliers are (almost all) rejected; true matches kept.
    assert est.inliers[:n_out].sum() <= 3
    assert est.inliers[n_out:].mean() > 0.95
    assert est.inlier_ratio == pytest.approx(est.n_inliers / len(k0))


@pytest.mark.parametrize("method", ["poselib", "opencv"])
def test_deterministic_and_fails_below_five(method):
    k0, k1, _, _ = scene(outliers=60, noise_px=0.5)
    a = estimate_relative_pose(k0, k1, K0, K1, method=method, th_px=1.0, seed=3)
    b = estimate_relative_pose(k0, k1, K0, K1, method=method, th_px=1.0, seed=3)
    np.testing.assert_array_equal(a.R, b.R)
    np.testing.assert_array_equal(a.inliers, b.inliers)
    fail = estimate_relative_pose(k0[:4], k1[:4], K0, K1, method=method)
    assert not fail.success and fail.R is None and fail.inliers.shape == (4,) and not fail.inliers.any()
    assert pose_error(fail.R, fail.t, np.eye(4), fail.success)[2] == np.inf


def test_bad_arguments_and_protocol_thresholds():
    with pytest.raises(ConfigError):
        estimate_relative_pose(np.zeros((5, 2)), np.zeros((5, 2)), K0, K1, method="magsac")
    with pytest.raises(ConfigError):
        estimate_relative_pose(np.zeros((5, 2)), np.zeros((5, 2)), K0, K1, th_px=0)
    assert default_ransac_th("tartanair") == 0.5 and default_ransac_th("finnforest") == 1.0
