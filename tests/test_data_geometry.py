"""forestbench.core.geometry: projection, depth sampling, homography warps."""

from __future__ import annotations

import numpy as np
import pytest

from forestbench.core import geometry as G

K = np.array([[100.0, 0, 32], [0, 110.0, 24], [0, 0, 1]])


def test_unproject_project_roundtrip_and_hand_value():
    kpts = np.array([[32.0, 24.0], [132.0, 24.0], [10.5, 40.25]], np.float32)
    z = np.array([2.0, 3.0, 4.0])
    X = G.unproject(kpts, z, K)
    np.testing.assert_allclose(X[0], [0, 0, 2])
    np.testing.assert_allclose(X[1], [3, 0, 3])  # (132-32)/100 * 3
    kp, zz = G.project(X, K)
    np.testing.assert_allclose(kp, kpts, atol=1e-9)
    np.testing.assert_allclose(zz, z)
    assert X.dtype == np.float64


def test_project_behind_camera_is_nan():
    kp, z = G.project(np.array([[0.0, 0, -1], [0, 0, 0], [1, 1, 1]]), K)
    assert np.isnan(kp[:2]).all() and np.isfinite(kp[2]).all()
    np.testing.assert_allclose(z, [-1, 0, 1])


def test_transform():
    T = np.eye(4)
    T[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    T[:3, 3] = [1, 2, 3]
    np.testing.assert_allclose(G.transform(T, np.array([[1.0, 0, 0]])), [[1, 3, 3]])


def test_sample_depth_bilinear_hand_values():
    d = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]], np.float32)
    k = np.array([[0, 0], [0.5, 0], [0.5, 0.5], [2, 1], [1.25, 0.75], [2.0, 0.5]])
    # (1.25, 0.75): row0 -> 2.25, row1 -> 5.25, mixed 0.25/0.75 -> 4.5
    np.testing.assert_allclose(G.sample_depth(d, k), [1, 1.5, 3.0, 6, 4.5, 4.5])


@pytest.mark.parametrize("dtype", [np.float16, np.float32])
def test_sample_depth_equals_the_bilinear_formula(dtype):
    rng = np.random.default_rng(5)
    d = rng.uniform(1, 20, (37, 53)).astype(dtype)
    d[rng.random(d.shape) < 0.05] = np.nan
    k = np.concatenate(
        [rng.uniform(-1, [54, 38], (500, 2)), [[0, 0], [52, 36], [52, 0], [0, 36], [51.5, 35.25]]]
    )
    out = G.sample_depth(d, k)
    for (x, y), v in zip(k, out):
        if not (0 <= x <= 52 and 0 <= y <= 36):
            assert np.isnan(v)
            continue
        x0, y0 = min(int(np.floor(x)), 51), min(int(np.floor(y)), 35)
        ax, ay = x - x0, y - y0
        c = d[y0 : y0 + 2, x0 : x0 + 2].astype(np.float64)
        ref = (c[0, 0] * (1 - ax) + c[0, 1] * ax) * (1 - ay) + (c[1, 0] * (1 - ax) + c[1, 1] * ax) * ay
        assert (np.isnan(ref) and np.isnan(v)) or ref == v


def test_sample_depth_invalid_neighbour_and_bounds():
    d = np.ones((4, 4), np.float32)
    d[1, 1] = np.nan
    k = np.array([[0.5, 0.5], [2.5, 2.5], [-0.1, 1], [3.01, 1], [3, 3], [1, np.nan]])
    out = G.sample_depth(d, k)
    assert np.isnan(out[0])  # touches the NaN pixel
    assert out[1] == 1.0
    assert np.isnan(out[2]) and np.isnan(out[3]) and np.isnan(out[5])
    assert out[4] == 1.0  # last pixel centre is inside


def test_warp_homography():
    H = np.array([[2.0, 0, 1], [0, 2, -1], [0, 0, 1]])
    np.testing.assert_allclose(G.warp_homography(H, np.array([[1.0, 1]])), [[3, 1]])
    Hp = np.array([[1.0, 0, 0], [0, 1, 0], [0.5, 0, 1]])
    np.testing.assert_allclose(G.warp_homography(Hp, np.array([[2.0, 4]])), [[1, 2]])
    assert np.isnan(G.warp_homography(Hp, np.array([[-2.0, 0]]))).all()  # maps to infinity
