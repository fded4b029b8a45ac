"""Coordinate, pose and dtype conventions: the one place they are defined.

Poses carry their direction in their name:

* ``T_c2w`` maps camera coordinates to world coordinates (``X_w = T_c2w @ X_c``).
* ``T_w2c = inv(T_c2w)``.
* ``T_0to1`` maps points of camera 0 into camera 1: ``X_1 = T_0to1 @ X_0``, so
  ``T_0to1 = inv(T_c2w_1) @ T_c2w_0``.

Camera axes are OpenCV's (x right, y down, z forward) everywhere inside
forestbench. TartanAir stores NED poses (x forward, y right, z down); they are
converted on load with :func:`ned_to_cv`. Trajectory files written for the
TartanAir evaluator stay in NED (the evaluator applies no axis change).

Dtypes: intrinsics and poses float64, keypoints float32 (never float16),
match indices int64 (never int16), depth float32 metres with NaN where invalid.
See docs/conventions.md.
"""

from __future__ import annotations

import numpy as np

KPTS_DTYPE = np.float32
INDEX_DTYPE = np.int64
POSE_DTYPE = np.float64
DEPTH_DTYPE = np.float32

#: Label values of :meth:`PairSet.label`.
UNMATCHED = -1
IGNORED = -2

#: Permutation taking NED axes to OpenCV camera axes: v_cv = C_NED2CV @ v_ned.
C_NED2CV = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
_C4 = np.eye(4)
_C4[:3, :3] = C_NED2CV


def quat_xyzw_to_R(q: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) in (qx, qy, qz, qw) order to rotation matrices (..., 3, 3).

    The quaternion is normalised first; callers that must reject non-unit input
    check the norm themselves.
    """
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def R_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) to unit quaternions (..., 4), (qx, qy, qz, qw), qw >= 0."""
    R = np.asarray(R, dtype=np.float64)
    flat = R.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4))
    for n, m in enumerate(flat):
        # Shepperd's method: pick the largest diagonal term for numerical stability.
        tr = np.trace(m)
        if tr > 0:
            s = 2.0 * np.sqrt(tr + 1.0)
            w, x, y, z = 0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
        elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
            s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
            w, x, y, z = (m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
        elif m[1, 1] > m[2, 2]:
            s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
            w, x, y, z = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s
        else:
            s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
            w, x, y, z = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s
        q = np.array([x, y, z, w])
        q /= np.linalg.norm(q)
        out[n] = -q if q[3] < 0 else q
    return out.reshape(R.shape[:-2] + (4,))


def pose7_to_T(pose7: np.ndarray) -> np.ndarray:
    """TartanAir/TUM rows ``tx ty tz qx qy qz qw`` (..., 7) to 4x4 matrices (..., 4, 4)."""
    pose7 = np.asarray(pose7, dtype=np.float64)
    T = np.zeros(pose7.shape[:-1] + (4, 4))
    T[..., :3, :3] = quat_xyzw_to_R(pose7[..., 3:7])
    T[..., :3, 3] = pose7[..., :3]
    T[..., 3, 3] = 1.0
    return T


def T_to_pose7(T: np.ndarray) -> np.ndarray:
    """4x4 matrices (..., 4, 4) to rows ``tx ty tz qx qy qz qw`` (..., 7)."""
    T = np.asarray(T, dtype=np.float64)
    return np.concatenate([T[..., :3, 3], R_to_quat_xyzw(T[..., :3, :3])], axis=-1)


def ned_to_cv(T_c2w_ned: np.ndarray) -> np.ndarray:
    """Camera-to-world poses (..., 4, 4) in NED axes to OpenCV camera axes: ``C @ T @ C.T``."""
    return _C4 @ np.asarray(T_c2w_ned, dtype=np.float64) @ _C4.T


def cv_to_ned(T_c2w_cv: np.ndarray) -> np.ndarray:
    """Inverse of :func:`ned_to_cv`."""
    return _C4.T @ np.asarray(T_c2w_cv, dtype=np.float64) @ _C4


def inv_T(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (..., 4, 4), using R^T (exact for rotations)."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ t[..., None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def relative_pose_0to1(T_c2w_0: np.ndarray, T_c2w_1: np.ndarray) -> np.ndarray:
    """``T_0to1 = inv(T_c2w_1) @ T_c2w_0``: maps camera-0 points into camera 1."""
    return inv_T(T_c2w_1) @ np.asarray(T_c2w_0, dtype=np.float64)


def tartanair_K(fx: float = 320.0, fy: float = 320.0, cx: float = 320.0, cy: float = 240.0) -> np.ndarray:
    """The pinhole intrinsics of TartanAir v1 (both cameras) as a 3x3 float64 matrix."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
