"""Pinhole projection, unprojection, depth sampling and homography warps (pure numpy).

Conventions (forestbench.core.conventions): pixel coordinates (x, y) with the origin at
the centre of the top-left pixel, so pixel (u, v) of an (H, W) image covers
[u - 0.5, u + 0.5) x [v - 0.5, v + 0.5) and ``depth[v, u]`` is the depth at (u, v).
Camera axes are OpenCV's (x right, y down, z forward). All maths is float64; the
inputs may be float32 and the outputs are float64 (callers cast keypoints back to
float32 when they store them).
"""

from __future__ import annotations

import numpy as np

#: Points with a camera z at or below this (metres) are behind the camera or on its plane.
MIN_Z = 1e-4


def _pts(a: np.ndarray, d: int, what: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != d:
        raise ValueError(f"{what}: expected shape (N, {d}), got {a.shape}")
    return a


def unproject(kpts: np.ndarray, depth_values: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Back-project pixels with planar z-depth into camera coordinates.

    kpts: (N, 2) pixels; depth_values: (N,) z in metres (NaN propagates); K: (3, 3).
    Returns X: (N, 3) float64 with ``X[:, 2] == depth_values``.
    """
    kpts = _pts(kpts, 2, "unproject kpts")
    z = np.asarray(depth_values, dtype=np.float64).reshape(-1)
    if len(z) != len(kpts):
        raise ValueError(f"unproject: {len(kpts)} keypoints but {len(z)} depth values")
    K = np.asarray(K, dtype=np.float64)
    fx, fy, cx, cy, s = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    y = (kpts[:, 1] - cy) / fy
    x = (kpts[:, 0] - cx - s * y) / fx
    return np.stack([x * z, y * z, z], axis=1)


def project(X: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project camera-frame points.

    X: (N, 3); K: (3, 3). Returns (kpts (N, 2) float64, z (N,) float64). Points with
    z <= MIN_Z get NaN pixel coordinates (their projection is meaningless); z is returned
    unchanged so callers can tell "behind the camera" apart.
    """
    X = _pts(X, 3, "project X")
    K = np.asarray(K, dtype=np.float64)
    z = X[:, 2].copy()
    with np.errstate(divide="ignore", invalid="ignore"):
        uvw = X @ K.T
        kpts = uvw[:, :2] / uvw[:, 2:3]
    kpts[~(z > MIN_Z)] = np.nan
    return kpts, z


def transform(T: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Apply a 4x4 rigid (or any affine) transform to points: (N, 3) -> (N, 3)."""
    X = _pts(X, 3, "transform X")
    T = np.asarray(T, dtype=np.float64)
    return X @ T[:3, :3].T + T[:3, 3]


def warp_homography(H: np.ndarray, kpts: np.ndarray) -> np.ndarray:
    """Map pixels through a homography: (N, 2) -> (N, 2); NaN where the point maps to infinity."""
    kpts = _pts(kpts, 2, "warp_homography kpts")
    H = np.asarray(H, dtype=np.float64)
    uvw = kpts @ H[:2, :2].T + H[:2, 2]
    w = kpts @ H[2, :2] + H[2, 2]
    out = np.full_like(uvw, np.nan)
    ok = np.abs(w) > 1e-12
    out[ok] = uvw[ok] / w[ok, None]
    return out


def inside_image(kpts: np.ndarray, size_wh: tuple[int, int]) -> np.ndarray:
    """(N,) bool: the point lies within the pixel-centre hull [0, W-1] x [0, H-1] (NaN -> False).

    The hull (not the pixel area) is used so that everything inside can be sampled
    bilinearly without extrapolation.
    """
    kpts = np.asarray(kpts, dtype=np.float64)
    w, h = size_wh
    with np.errstate(invalid="ignore"):
        return (kpts[:, 0] >= 0) & (kpts[:, 0] <= w - 1) & (kpts[:, 1] >= 0) & (kpts[:, 1] <= h - 1)


def sample_depth(depth: np.ndarray, kpts: np.ndarray) -> np.ndarray:
    """Bilinear depth at sub-pixel keypoints.

    depth: (H, W) metres, NaN where invalid; kpts: (N, 2). Returns (N,) float64, NaN where
    any of the four neighbours is invalid or the point lies outside [0, W-1] x [0, H-1].
    Mixing depths across an invalid neighbour (sky, a hole) would invent geometry, hence
    "any neighbour" rather than renormalised weights.
    """
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"sample_depth: depth must be (H, W), got {depth.shape}")
    kpts = _pts(kpts, 2, "sample_depth kpts")
    h, w = depth.shape
    out = np.full(len(kpts), np.nan)
    ok = inside_image(kpts, (w, h))
    n_ok = int(np.count_nonzero(ok))
    if w < 2 or h < 2 or not n_ok:
        return out
    sel = kpts if n_ok == len(kpts) else kpts[ok]
    x, y = sel[:, 0], sel[:, 1]
    # Clip the base index so that the last row/column (x == W-1) uses weight 1 on its right neighbour.
    x0 = np.minimum(np.floor(x).astype(np.int64), w - 2)
    y0 = np.minimum(np.floor(y).astype(np.int64), h - 2)
    ax, ay = x - x0, y - y0
    # The four neighbours in one gather from the flat map (cheaper than four 2-D fancy indexings).
    base = y0 * w + x0
    d00, d01, d10, d11 = depth.reshape(-1)[np.stack((base, base + 1, base + w, base + (w + 1)))].astype(
        np.float64
    )
    bx = 1 - ax
    val = (d00 * bx + d01 * ax) * (1 - ay) + (d10 * bx + d11 * ax) * ay
    # NaN in any neighbour already poisons val (NaN * 0 is NaN), which is the rule we want.
    if n_ok == len(kpts):
        return val
    out[ok] = val
    return out


def sample_image(image: np.ndarray, kpts: np.ndarray) -> np.ndarray:
    """Nearest-pixel colours at keypoints: image (H, W, C) or (H, W), kpts (N, 2) -> (N, C) float64.

    Points are clipped to the image, so callers must mask out-of-image points themselves.
    """
    return nearest_pixels(image, kpts).astype(np.float64)


def nearest_pixels(image: np.ndarray, kpts: np.ndarray) -> np.ndarray:
    """:func:`sample_image` in the image's own dtype: (N, C), the pixels themselves (what a cache stores)."""
    image = np.asarray(image)
    kpts = _pts(kpts, 2, "sample_image kpts")
    h, w = image.shape[:2]
    u = np.clip(np.rint(np.nan_to_num(kpts[:, 0])).astype(np.int64), 0, w - 1)
    v = np.clip(np.rint(np.nan_to_num(kpts[:, 1])).astype(np.int64), 0, h - 1)
    return image[v, u].reshape(len(kpts), image.shape[2] if image.ndim == 3 else 1)  # (0, C): no keypoint


def resized_size_wh(size_wh: tuple[int, int], long_side: int | None) -> tuple[int, int]:
    """(w, h) of an image of ``size_wh`` whose long side is brought down to ``long_side`` pixels, the
    aspect ratio kept (the short side rounded to whole pixels, at least 1); ``size_wh`` itself when
    ``long_side`` is None or not smaller than the image's long side (never enlarged)."""
    w, h = int(size_wh[0]), int(size_wh[1])
    if long_side is None or int(long_side) >= max(w, h):
        return w, h
    s = int(long_side) / max(w, h)
    return (int(long_side), max(1, round(h * s))) if w >= h else (max(1, round(w * s)), int(long_side))


def resize_matrix(size_wh: tuple[int, int], resized_wh: tuple[int, int]) -> np.ndarray:
    """(3, 3) affine map of pixel coordinates of an image of ``size_wh`` to those of its resize to
    ``resized_wh`` (as ``cv2.resize`` samples it: pixel edges onto pixel edges, so with centre-origin
    pixels ``x' = (x + 0.5) * w' / w - 0.5``). ``A @ K`` is the resized image's intrinsics;
    ``inv(A)`` maps keypoints found in the resized image back to the original's pixels."""
    sx, sy = resized_wh[0] / size_wh[0], resized_wh[1] / size_wh[1]
    return np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])


def apply_affine(A: np.ndarray, kpts: np.ndarray) -> np.ndarray:
    """(N, 2) pixels mapped by the (3, 3) affine matrix A (last row 0, 0, 1)."""
    kpts = _pts(kpts, 2, "apply_affine kpts")
    A = np.asarray(A, dtype=np.float64)
    return kpts @ A[:2, :2].T + A[:2, 2]
