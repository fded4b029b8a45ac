"""Synthetic correspondences of a camera moving through a forest-like point cloud (ForestVO's fast data).

Random 3D points in front of camera 0, a smooth random motion to camera 1 (mostly forward, small
yaw/pitch/roll), both projected with TartanAir's intrinsics, pixel noise and a few outliers. A
sample is ``(coords (M, 4) float32 pixels (x0, y0, x1, y1), T_rel (4, 4) NED)`` (camera 1 in
camera 0), drawn from one generator, so a seeded generator reproduces it.
"""

from __future__ import annotations

import numpy as np

from forestbench.core.conventions import C_NED2CV, inv_T

default_conf = {
    "min_points": 64,  # 3D points per pair before visibility filtering
    "max_points": 256,  # 3D points per pair at most
    "depth_range_m": [2.0, 40.0],  # depth of the points in camera 0 (log-uniform)
    "speed_range_m": [0.2, 1.2],  # forward step length per frame
    "lateral_std": 0.2,  # sideways/vertical step, as a fraction of the forward step
    "rot_std_deg": [1.0, 1.5, 3.0],  # roll, pitch, yaw std per frame (NED x, y, z)
    "pixel_noise_px": 0.5,  # Gaussian noise on matched pixels
    "outlier_ratio": 0.05,  # share of matches replaced by random pixels
    "K": [320.0, 320.0, 320.0, 240.0],  # fx fy cx cy (TartanAir)
    "image_size_wh": [640, 480],  # image size of the projections
}


def _rot_xyz(angles_rad: np.ndarray) -> np.ndarray:
    """Rotation from roll, pitch, yaw about x, y, z (applied z-y-x: R = Rz @ Ry @ Rx)."""
    r, p, y = angles_rad
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def synthetic_pair(rng: np.random.Generator, conf: dict) -> tuple[np.ndarray, np.ndarray]:
    """One synthetic sample: coords (M, 4) float32 pixels and T_rel (4, 4) NED (camera 1 in camera 0)."""
    fx, fy, cx, cy = conf["K"]
    w, h = conf["image_size_wh"]
    speed = rng.uniform(*conf["speed_range_m"])
    t_ned = np.array([speed, *(rng.normal(0.0, conf["lateral_std"] * speed, 2))])
    R_ned = _rot_xyz(np.radians(rng.normal(0.0, 1.0, 3) * np.asarray(conf["rot_std_deg"])))
    T_rel = np.eye(4)
    T_rel[:3, :3], T_rel[:3, 3] = R_ned, t_ned
    # Points live in camera 0's OpenCV frame; camera 1 is reached with inv(T_rel) in OpenCV axes.
    C = np.eye(4)
    C[:3, :3] = C_NED2CV
    T_0to1_cv = inv_T(C @ T_rel @ C.T)
    n = int(rng.integers(conf["min_points"], conf["max_points"] + 1))
    lo, hi = np.log(conf["depth_range_m"])
    z = np.exp(rng.uniform(lo, hi, n))
    uv0 = rng.uniform([0, 0], [w, h], (n, 2))
    X0 = np.stack([(uv0[:, 0] - cx) / fx * z, (uv0[:, 1] - cy) / fy * z, z], axis=1)
    X1 = X0 @ T_0to1_cv[:3, :3].T + T_0to1_cv[:3, 3]
    z1 = X1[:, 2]
    ok = z1 > 0.1
    uv1 = np.stack(
        [fx * X1[:, 0] / np.where(ok, z1, 1) + cx, fy * X1[:, 1] / np.where(ok, z1, 1) + cy], axis=1
    )
    ok &= (uv1[:, 0] >= 0) & (uv1[:, 0] < w) & (uv1[:, 1] >= 0) & (uv1[:, 1] < h)
    uv0, uv1 = uv0[ok], uv1[ok]
    noise = conf["pixel_noise_px"]
    uv0 = uv0 + rng.normal(0, noise, uv0.shape)
    uv1 = uv1 + rng.normal(0, noise, uv1.shape)
    out = rng.random(len(uv1)) < conf["outlier_ratio"]
    uv1[out] = rng.uniform([0, 0], [w, h], (int(out.sum()), 2))
    return np.concatenate([uv0, uv1], axis=1).astype(np.float32), T_rel


def synthetic_samples(n: int, seed: int, conf: dict) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` synthetic samples; sample k depends only on (seed, k)."""
    return [synthetic_pair(np.random.default_rng([seed, k]), conf) for k in range(n)]
