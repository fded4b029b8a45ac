"""The synthetic forest through the data layer: pair set, depth-projected labels, colour filter on leaves."""

from __future__ import annotations

import numpy as np
import pytest

from forestbench.core.conventions import inv_T, ned_to_cv, pose7_to_T
from forestbench.loaders import synthetic as S

# TartanAir readers assume 640x480 intrinsics, so this end-to-end test uses the full size.
W, H = 640, 480


@pytest.fixture(scope="module")
def hard_pairset(tmp_path_factory):
    loaders = pytest.importorskip("forestbench.loaders")
    if not hasattr(loaders, "build_tartanair_pairset"):
        pytest.skip("forestbench.loaders.build_tartanair_pairset not available yet")
    import cv2

    cv2.setNumThreads(1)
    out = tmp_path_factory.mktemp("synth_ps")
    d = S.generate(out, frames=2, seed=1, dynamic=True, width=W, height=H, progress=False)[0]
    ps_path = loaders.build_tartanair_pairset(out, out / "ps.h5", progress=False)
    return d, loaders.PairSet.open(ps_path)


def _grid_pixels(mask: np.ndarray, step: int) -> np.ndarray:
    v, u = np.nonzero(mask)
    keep = (v % step == 0) & (u % step == 0)
    return np.c_[u[keep], v[keep]].astype(np.float32)


def _reproject(kpts, depth, T_0to1, K):
    z = depth[kpts[:, 1].astype(int), kpts[:, 0].astype(int)].astype(np.float64)
    X = np.c_[(kpts - K[:2, 2]) / np.diag(K)[:2] * z[:, None], z] @ T_0to1[:3, :3].T + T_0to1[:3, 3]
    return (X[:, :2] / X[:, 2:] * np.diag(K)[:2] + K[:2, 2]).astype(np.float32)


def test_pairset_pose_matches_pose_file(hard_pairset):
    d, ps = hard_pairset
    assert len(ps) == 1
    p = ps[0]
    T_cv = ned_to_cv(pose7_to_T(np.loadtxt(d / "pose_left.txt")))
    np.testing.assert_allclose(p.T_0to1, inv_T(T_cv[1]) @ T_cv[0], atol=1e-9)
    np.testing.assert_allclose(p.K0, S.intrinsics(W, H))


def test_colour_filter_removes_leaves_keeps_static(hard_pairset):
    """Exact static reprojections of leaf pixels are positives by geometry but fail the colour check."""
    import cv2

    d, ps = hard_pairset
    p = ps[0]
    depth = np.load(d / "depth_left" / "000000_left_depth.npy")
    leaf = cv2.imread(str(d / "dynamic_mask" / "000000_left_mask.png"), cv2.IMREAD_UNCHANGED) > 0
    leaf1 = cv2.imread(str(d / "dynamic_mask" / "000001_left_mask.png"), cv2.IMREAD_UNCHANGED) > 0
    valid = depth < 1000
    # Leaf keypoints, and static keypoints away from any leaf (5 px margin) as a control.
    k_leaf = _grid_pixels(leaf & valid, 3)
    near_leaf = cv2.dilate(leaf.astype(np.uint8), np.ones((11, 11), np.uint8)) > 0
    k_static = _grid_pixels(valid & ~near_leaf, 24)
    for kp0, expect_kept in ((k_leaf, False), (k_static, True)):
        kp1 = _reproject(kp0, depth, p.T_0to1, p.K0)
        inside = (kp1[:, 0] >= 0) & (kp1[:, 0] <= W - 1) & (kp1[:, 1] >= 0) & (kp1[:, 1] <= H - 1)
        kp0, kp1 = kp0[inside], kp1[inside]
        if not expect_kept:
            # Drop the few leaf pixels whose reprojection lands on a leaf again.
            on1 = leaf1[np.round(kp1[:, 1]).astype(int), np.round(kp1[:, 0]).astype(int)]
            kp0, kp1 = kp0[~on1], kp1[~on1]
        assert len(kp0) > 30
        m_geo, _ = ps.label(0, kp0, kp1, colour_th=None)
        m_col, _ = ps.label(0, kp0, kp1)
        positive_geo = m_geo >= 0
        assert positive_geo.mean() > 0.8  # geometry alone accepts them (static depth)
        kept = (m_col[positive_geo] >= 0).mean()
        if expect_kept:
            assert kept > 0.8
        else:
            assert kept < 0.3


@pytest.fixture(scope="module")
def hard_preset_pairset(tmp_path_factory):
    loaders = pytest.importorskip("forestbench.loaders")
    if not hasattr(loaders, "build_tartanair_pairset"):
        pytest.skip("forestbench.loaders.build_tartanair_pairset not available yet")
    out = tmp_path_factory.mktemp("synth_hard_preset")
    d = S.generate(out, frames=2, seed=1, preset="hard", width=W, height=H, progress=False)[0]
    ps_path = loaders.build_tartanair_pairset(out, out / "ps.h5", progress=False)
    return d, loaders.PairSet.open(ps_path)


def test_hard_preset_labels_stay_exact(hard_preset_pairset):
    """Motion blur, exposure, clouds, haze and wind leave the depth-projected labels' geometry exact:
    static pixels moved with the true depth and pose are labelled as each other's matches."""
    import cv2

    d, ps = hard_preset_pairset
    p = ps[0]
    assert ps.pair_groups[0].endswith("Hard/P000")
    T_cv = ned_to_cv(pose7_to_T(np.loadtxt(d / "pose_left.txt")))
    np.testing.assert_allclose(p.T_0to1, inv_T(T_cv[1]) @ T_cv[0], atol=1e-9)
    depth = np.load(d / "depth_left" / "000000_left_depth.npy")
    leaf = cv2.imread(str(d / "dynamic_mask" / "000000_left_mask.png"), cv2.IMREAD_UNCHANGED) > 0
    near_leaf = cv2.dilate(leaf.astype(np.uint8), np.ones((11, 11), np.uint8)) > 0
    kp0 = _grid_pixels((depth < 1000) & ~near_leaf, 24)
    kp1 = _reproject(kp0, depth, p.T_0to1, p.K0)
    inside = (kp1[:, 0] >= 0) & (kp1[:, 0] <= W - 1) & (kp1[:, 1] >= 0) & (kp1[:, 1] <= H - 1)
    kp0, kp1 = kp0[inside], kp1[inside]
    assert len(kp0) > 100
    m_geo, _ = ps.label(0, kp0, kp1, colour_th=None)
    positive = m_geo >= 0
    assert positive.mean() > 0.7
    np.testing.assert_array_equal(m_geo[positive], np.nonzero(positive)[0])
    # The colour filter only ever turns positives into "ignore" (-2), never into other matches.
    m_col, _ = ps.label(0, kp0, kp1)
    kept = m_col[positive]
    assert ((kept == -2) | (kept == np.nonzero(positive)[0])).all()
