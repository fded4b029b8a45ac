"""Readers every loader shares: the Trajectory record and the files of one frame.

A loader (TartanAir, FinnForest, synthetic forests) returns a :class:`Trajectory`; images,
depth maps and 7-column pose files are read with the functions here, whatever the data set.
Depth is planar z in metres, float32; above ``SKY_DEPTH_M`` it is sky and treated as invalid.
"""

from __future__ import annotations

import dataclasses
import struct
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from forestbench.core.conventions import DEPTH_DTYPE
from forestbench.core.errors import InputError
from forestbench.core.textio import QUAT_NORM_TOL, read_pose7_file

#: Depth above this (metres) is sky or "infinitely far" and is treated as invalid.
SKY_DEPTH_M = 1000.0


@dataclass
class Trajectory:
    """One camera's frames of a trajectory or sequence (TartanAir, FinnForest, synthetic).

    T_c2w_ned: (N, 4, 4) float64 camera-to-world as in the pose file (NED axes for TartanAir;
    for FinnForest the optical-axis pose re-expressed with cv_to_ned so both fields always exist).
    T_c2w: (N, 4, 4) float64 camera-to-world, OpenCV camera axes. K: (3, 3) float64.
    size_wh: (width, height) of every image. frame_ids: zero-padded index per frame ("000123").
    image_right_paths: the rectified right image of each left frame ("" when absent) or None.
    timestamps: (N,) seconds or None (TartanAir v1 has none). dataset: the reader's layout
    ("tartanair", "synthetic", "finnforest"; "" where the reader does not say).
    """

    root: Path
    name: str
    image_paths: list[Path]
    depth_paths: list[Path] | None
    T_c2w_ned: np.ndarray
    T_c2w: np.ndarray
    K: np.ndarray
    size_wh: tuple[int, int]
    camera: str = "left"
    frame_ids: list[str] = field(default_factory=list)
    image_right_paths: list[Path] | None = None
    timestamps: np.ndarray | None = None
    dataset: str = ""

    def __len__(self) -> int:
        return len(self.image_paths)

    def first(self, n: int | None) -> "Trajectory":
        """The first ``n`` frames (all of them for None or 0) as a new Trajectory."""
        if not n or n >= len(self):
            return self

        def head(x):
            return None if x is None else x[:n]

        return dataclasses.replace(
            self,
            image_paths=self.image_paths[:n],
            depth_paths=head(self.depth_paths),
            T_c2w_ned=self.T_c2w_ned[:n],
            T_c2w=self.T_c2w[:n],
            frame_ids=self.frame_ids[:n],
            image_right_paths=head(self.image_right_paths),
            timestamps=head(self.timestamps),
        )

    def frame_name(self, i: int) -> str:
        """Name of frame i, e.g. "seasonsforest/Easy/P011/000123"."""
        return f"{self.name}/{self.frame_ids[i]}"


def read_pose_file(path: str | Path) -> np.ndarray:
    """Read a TartanAir pose file: (N, 7) float64 rows ``tx ty tz qx qy qz qw`` (camera-to-world, NED).

    Raises InputError naming the line on a wrong column count, a non-number, NaN/inf, or a
    non-unit quaternion (forestbench.core.textio.read_pose7_file).
    """
    return read_pose7_file(path, QUAT_NORM_TOL)


#: np.load parses each .npy header with ast.literal_eval, and CPython 3.11 (seen with 3.11.7) can
#: raise "SystemError: AST constructor recursion depth mismatch" when two threads build ASTs at once
#: (CPython gh-106905). The pair-set builder reads depth in worker threads, so reads take turns here.
_NPY_HEADER_LOCK = threading.Lock()


def read_depth(
    path: str | Path, expected_shape: tuple[int, int] | None = None, sky_m: float = SKY_DEPTH_M
) -> np.ndarray:
    """Read a TartanAir depth .npy: (H, W) float32 metres with NaN where <= 0, non-finite or > sky_m."""
    path = Path(path)
    try:
        with _NPY_HEADER_LOCK:
            d = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise InputError("depth file missing", path) from None
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot read depth .npy ({exc})", path) from None
    if d.ndim == 3 and d.shape[2] == 1:
        d = d[..., 0]
    if d.ndim != 2 or not np.issubdtype(d.dtype, np.number):
        raise InputError(f"expected a 2-D numeric depth array, found shape {d.shape} dtype {d.dtype}", path)
    if expected_shape is not None and tuple(d.shape) != tuple(expected_shape):
        raise InputError(
            f"depth has shape {d.shape}, expected {tuple(expected_shape)} (H, W of the image)", path
        )
    d = d.astype(DEPTH_DTYPE, copy=True)
    with np.errstate(invalid="ignore"):
        bad = ~np.isfinite(d) | (d <= 0) | (d > sky_m)
    d[bad] = np.nan
    return d


def png_size_wh(path: str | Path) -> tuple[int, int]:
    """(width, height) of a PNG from its IHDR chunk, without decoding; InputError if not a PNG."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(24)
    except OSError as exc:
        raise InputError(f"cannot read image ({exc.strerror or exc})", path) from None
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        return _decoded_size_wh(path)
    w, h = struct.unpack(">II", head[16:24])
    return int(w), int(h)


def _decoded_size_wh(path: Path) -> tuple[int, int]:
    img = read_image(path)
    return img.shape[1], img.shape[0]


def read_image(path: str | Path) -> np.ndarray:
    """Decode an image to (H, W, 3) uint8 RGB; InputError for a missing, truncated or corrupt file."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise InputError("image file missing", path)
    buf = np.fromfile(path, dtype=np.uint8)
    # Decoding straight to RGB (OpenCV >= 4.10) spares a BGR -> RGB pass; numpy's reversed-axis copy
    # took 2.5 ms of the ~12 ms of a 640x480 PNG, cv2.cvtColor ~0.05 ms (the fallback).
    rgb_flag = getattr(cv2, "IMREAD_COLOR_RGB", None)
    img = cv2.imdecode(buf, cv2.IMREAD_COLOR if rgb_flag is None else rgb_flag) if buf.size else None
    if img is None or (buf.size > 8 and buf[:4].tobytes() == b"\x89PNG" and not _png_complete(buf)):
        raise InputError("cannot decode image (truncated or corrupt file?)", path)
    return img if rgb_flag is not None else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _png_complete(buf: np.ndarray) -> bool:
    # OpenCV decodes some truncated PNGs silently (rows filled with zeros); a complete PNG ends
    # with the 12-byte IEND chunk.
    return buf.size >= 12 and buf[-8:-4].tobytes() == b"IEND"
