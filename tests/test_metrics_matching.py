"""Matching metrics against hand-computed values and analytic two-view geometry."""

import numpy as np
import pytest

from forestbench.metrics import (
    epipolar_precision,
    essential_from_T,
    label_precision_recall,
    precision_at,
    reprojection_precision,
    sym_epipolar_error,
)
from forestbench.metrics.matching import format_threshold, skew

K = np.array([[320.0, 0, 320], [0, 320, 240], [0, 0, 1]])


def T_of(R=np.eye(3), t=(0, 0, 0)):
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def Rz(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def test_threshold_names():
    assert [format_threshold(t) for t in (1e-4, 5e-4, 1e-3, 5e-3, 1e-2)] == [
        "1e-4",
        "5e-4",
        "1e-3",
        "5e-3",
        "1e-2",
    ]


def test_essential_is_cross_times_R():
    t = np.array([0.3, -1.0, 2.0])
    R = Rz(20)
    E = essential_from_T(T_of(R, t))
    v = np.array([0.7, 0.1, -0.4])
    np.testing.assert_allclose(E @ v, np.cross(t, R @ v), atol=1e-15)
    np.testing.assert_allclose(skew(t) @ v, np.cross(t, v), atol=1e-15)


def test_stereo_pair_error_is_vertical_disparity():
    # Rectified horizontal baseline: epipolar lines are image rows, so the symmetric distance in normalised
    # coordinates is the row offset divided by the focal length (independent of the baseline length).
    kpts0 = np.array([[100.0, 200.0], [400.0, 50.0], [320.0, 240.0]])
    dy_px = np.array([3.2, 0.0, -0.32])
    kpts1 = kpts0 + np.c_[[-40.0, 7.0, 13.0], dy_px]
    for baseline in (0.25, 2.0):
        err = sym_epipolar_error(kpts0, kpts1, K, K, T_of(t=(-baseline, 0, 0)))
        np.testing.assert_allclose(err, np.abs(dy_px) / 320.0, rtol=1e-12, atol=1e-15)


def test_true_correspondences_have_zero_error_and_offset_is_measured():
    rng = np.random.default_rng(3)
    X0 = rng.uniform([-4, -3, 4], [4, 3, 12], (50, 3))
    R, t = (
        Rz(7) @ np.array([[1, 0, 0], [0, np.cos(0.1), -np.sin(0.1)], [0, np.sin(0.1), np.cos(0.1)]]),
        [0.4, 0.1, 1.0],
    )
    X1 = X0 @ R.T + np.asarray(t)
    k0 = X0[:, :2] / X0[:, 2:] * 320 + [320, 240]
    k1 = X1[:, :2] / X1[:, 2:] * 320 + [320, 240]
    assert np.max(sym_epipolar_error(k0, k1, K, K, T_of(R, t))) < 1e-12
    # Moving a point of image 1 perpendicular to its epipolar line by d (normalised units) changes the
    # line distance in image 1 by d; the image-0 term scales by the ratio of the line normals.
    E = essential_from_T(T_of(R, t))
    x0 = np.c_[(k0 - [320, 240]) / 320, np.ones(50)]
    line = x0 @ E.T
    n = line[:, :2] / np.linalg.norm(line[:, :2], axis=1, keepdims=True)
    d = 1e-3
    k1_off = k1 + d * 320 * n
    x1 = np.c_[(k1_off - [320, 240]) / 320, np.ones(50)]
    l0 = x1 @ E
    expected = d * (1 + np.linalg.norm(line[:, :2], axis=1) / np.linalg.norm(l0[:, :2], axis=1)) / 2
    np.testing.assert_allclose(sym_epipolar_error(k0, k1_off, K, K, T_of(R, t)), expected, rtol=1e-9)


def test_precision_at_hand_values():
    errors = np.array([1e-5, 2e-4, 7e-4, 2e-3, 0.02])
    p = precision_at(errors)
    assert p == {
        "epi_prec@1e-4": 0.2,
        "epi_prec@5e-4": 0.4,
        "epi_prec@1e-3": 0.6,
        "epi_prec@5e-3": 0.8,
        "epi_prec@1e-2": 0.8,
    }
    # NaN errors (undefined geometry) count as wrong; no match at all is undefined.
    assert precision_at([np.nan, 0.0], [1e-4])["epi_prec@1e-4"] == 0.5
    assert np.isnan(precision_at([], [1e-4])["epi_prec@1e-4"])


def test_epipolar_precision_on_stereo():
    kpts0 = np.array([[10.0, 10], [20, 20], [30, 30], [40, 40]])
    kpts1 = kpts0 + [[0, 0.0], [0, 0.1], [0, 1.0], [0, 10.0]]  # row offsets in px
    p = epipolar_precision(kpts0, kpts1, K, K, T_of(t=(-0.25, 0, 0)))
    # errors = 0, 0.1/320=3.1e-4, 1/320=3.1e-3, 10/320=3.1e-2
    assert p["epi_prec@1e-4"] == 0.25 and p["epi_prec@5e-4"] == 0.5 and p["epi_prec@1e-3"] == 0.5
    assert p["epi_prec@5e-3"] == 0.75 and p["epi_prec@1e-2"] == 0.75


def test_reprojection_precision_skips_invalid_projections():
    kpts1 = np.array([[0.0, 0], [10, 10], [20, 20], [30, 30], [40, 40]])
    proj = np.array([[0.5, 0], [10, 12], [24, 20], [np.nan, np.nan], [40, 46]])
    p = reprojection_precision(kpts1, proj)
    # valid errors 0.5, 2, 4, 6 -> @1px 1/4, @3px 2/4, @5px 3/4
    assert p == {"reproj_prec@1px": 0.25, "reproj_prec@3px": 0.5, "reproj_prec@5px": 0.75}
    assert np.isnan(reprojection_precision(kpts1[:1], proj[3:4])["reproj_prec@3px"])


def test_label_precision_recall_hand_case():
    gt0 = np.array([2, -1, -2, 0, 1])  # positives: 0->2, 3->0, 4->1
    idx0 = np.array([0, 1, 2, 3])
    idx1 = np.array([2, 3, 4, 1])  # correct, wrong (gt unmatched), ignored, wrong (gt says 0)
    prec, rec = label_precision_recall(idx0, idx1, gt0)
    assert prec == pytest.approx(1 / 3) and rec == pytest.approx(1 / 3)
    prec, rec = label_precision_recall(np.array([0, 3, 4]), np.array([2, 0, 1]), gt0)
    assert prec == 1.0 and rec == 1.0
    prec, rec = label_precision_recall(np.zeros(0, int), np.zeros(0, int), gt0)
    assert np.isnan(prec) and rec == 0.0
    prec, rec = label_precision_recall(np.array([2]), np.array([0]), np.array([-1, -1, -2]))
    assert np.isnan(prec) and np.isnan(rec)
