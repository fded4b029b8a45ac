"""forestbench.core.conventions on hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest

from forestbench.core import conventions as C


def _Rz(deg):
    a = np.deg2rad(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def test_quaternion_hand_case_and_roundtrip():
    s = np.sqrt(0.5)
    R = C.quat_xyzw_to_R([0, 0, s, s])  # 90 deg about z, scalar last
    np.testing.assert_allclose(R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    rng = np.random.default_rng(0)
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1
    np.testing.assert_allclose(C.R_to_quat_xyzw(C.quat_xyzw_to_R(q)), q, atol=1e-10)


def test_ned_identity_and_translation():
    T = np.eye(4)
    T[:3, 3] = [1, 2, 3]  # north 1, east 2, down 3
    T_cv = C.ned_to_cv(T)
    np.testing.assert_allclose(T_cv[:3, :3], np.eye(3))
    np.testing.assert_allclose(T_cv[:3, 3], [2, 3, 1])  # x=east, y=down, z=north
    np.testing.assert_allclose(C.cv_to_ned(T_cv), T)


def test_ned_camera_facing_east():
    T = np.eye(4)
    T[:3, :3] = _Rz(90)  # NED yaw +90: forward (x) points east
    T_cv = C.ned_to_cv(T)
    # OpenCV forward (z) must point east (= x of the converted world) and "down" stays down.
    np.testing.assert_allclose(T_cv[:3, :3] @ [0, 0, 1], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(T_cv[:3, :3] @ [0, 1, 0], [0, 1, 0], atol=1e-12)
    # A point 5 m ahead lands at the same world point in both conventions (up to the axis permutation).
    X_ned = T @ [5, 0, 0, 1]
    X_cv = T_cv @ [0, 0, 5, 1]
    np.testing.assert_allclose(X_cv[:3], C.C_NED2CV @ X_ned[:3], atol=1e-12)


def test_relative_pose_hand_case():
    T0 = np.eye(4)
    T1 = np.eye(4)
    T1[0, 3] = 1.0  # camera 1 one metre to the right of camera 0
    T_0to1 = C.relative_pose_0to1(T0, T1)
    np.testing.assert_allclose(T_0to1 @ [1, 0, 5, 1], [0, 0, 5, 1])


def test_inv_T_and_pose7():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(5, 4))
    pose7 = np.concatenate([rng.normal(size=(5, 3)), q / np.linalg.norm(q, axis=1, keepdims=True)], 1)
    T = C.pose7_to_T(pose7)
    np.testing.assert_allclose(C.inv_T(T) @ T, np.broadcast_to(np.eye(4), T.shape), atol=1e-12)
    back = C.T_to_pose7(T)
    np.testing.assert_allclose(C.pose7_to_T(back), T, atol=1e-12)


@pytest.mark.parametrize(
    "name,dtype",
    [
        ("KPTS_DTYPE", np.float32),
        ("INDEX_DTYPE", np.int64),
        ("POSE_DTYPE", np.float64),
        ("DEPTH_DTYPE", np.float32),
    ],
)
def test_dtypes(name, dtype):
    assert getattr(C, name) == dtype
    assert C.UNMATCHED == -1 and C.IGNORED == -2


def test_tartanair_K():
    K = C.tartanair_K()
    assert K.dtype == np.float64 and K.shape == (3, 3)
    np.testing.assert_allclose(K, [[320, 0, 320], [0, 320, 240], [0, 0, 1]])
