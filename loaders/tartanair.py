"""TartanAir v1 reader: trajectories, pose files and depth maps.

On disk (see docs/datasets.md)::

    ROOT/ENV/{Easy,Hard}/Pxxx/            (some mirrors: ROOT/ENV/ENV/{Easy,Hard}/Pxxx/)
        image_left/000000_left.png        image_right/000000_right.png
        depth_left/000000_left_depth.npy  depth_right/000000_right_depth.npy
        pose_left.txt                     pose_right.txt

Pose lines are ``tx ty tz qx qy qz qw``, camera-to-world in NED axes; they are
converted to OpenCV camera axes with forestbench.conventions.ned_to_cv. Depth is
planar z in metres, float32 (480, 640); sky is ~1e4 m and treated as invalid.
Trajectory ids are not contiguous (P000-P002, P004, ...) and that is normal.
"""

from __future__ import annotations

import logging
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np

from forestbench.conventions import DEPTH_DTYPE, ned_to_cv, pose7_to_T, tartanair_K
from forestbench.errors import InputError
from forestbench.textio import QUAT_NORM_TOL, read_pose7_file

logger = logging.getLogger(__name__)

#: Depth above this (metres) is sky or "infinitely far" and is treated as invalid.
SKY_DEPTH_M = 1000.0
LEVELS = ("Easy", "Hard")
CAMERAS = ("left", "right")


@dataclass
class Trajectory:
    """One camera's frames of a trajectory or sequence (TartanAir, FinnForest, synthetic).

    T_c2w_ned: (N, 4, 4) float64 camera-to-world as in the pose file (NED axes for TartanAir;
    for FinnForest the optical-axis pose re-expressed with cv_to_ned so both fields always exist).
    T_c2w: (N, 4, 4) float64 camera-to-world, OpenCV camera axes. K: (3, 3) float64.
    size_wh: (width, height) of every image. frame_ids: zero-padded index per frame ("000123").
    image_right_paths: the rectified right image of each left frame ("" when absent) or None.
    timestamps: (N,) seconds or None (TartanAir v1 has none).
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

    def __len__(self) -> int:
        return len(self.image_paths)

    def frame_name(self, i: int) -> str:
        """Name of frame i, e.g. "seasonsforest/Easy/P011/000123"."""
        return f"{self.name}/{self.frame_ids[i]}"


# --------------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------------
def read_pose_file(path: str | Path) -> np.ndarray:
    """Read a TartanAir pose file: (N, 7) float64 rows ``tx ty tz qx qy qz qw`` (camera-to-world, NED).

    Raises InputError naming the line on a wrong column count, a non-number, NaN/inf, or a
    non-unit quaternion (forestbench.textio.read_pose7_file).
    """
    return read_pose7_file(path, QUAT_NORM_TOL)


def read_depth(path: str | Path, expected_shape: tuple[int, int] | None = None,
               sky_m: float = SKY_DEPTH_M) -> np.ndarray:
    """Read a TartanAir depth .npy: (H, W) float32 metres with NaN where <= 0, non-finite or > sky_m."""
    path = Path(path)
    try:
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
        raise InputError(f"depth has shape {d.shape}, expected {tuple(expected_shape)} (H, W of the image)", path)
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


# --------------------------------------------------------------------------------------------
# Trajectories
# --------------------------------------------------------------------------------------------
def is_trajectory_dir(path: Path) -> bool:
    return path.is_dir() and any((path / f"pose_{c}.txt").is_file() or (path / f"image_{c}").is_dir()
                                 for c in CAMERAS)


def trajectory_name(path: Path) -> str:
    """"ENV/Level/Pxxx" for a folder inside a TartanAir tree, else the folder's own name."""
    path = Path(path)
    level = path.parent.name
    if level.lower() in {lv.lower() for lv in LEVELS}:
        env = path.parent.parent.name
        return f"{env}/{level}/{path.name}"
    return path.name


def find_trajectories(root: str | Path, scenes: Iterable[str] | None = None) -> list[Path]:
    """Trajectory folders under ``root``, sorted by name.

    Accepts ROOT/ENV/Level/Pxxx, ROOT/ENV/ENV/Level/Pxxx, ``root`` being an environment
    (ROOT/Level/Pxxx) and ``root`` being a trajectory itself. ``scenes`` filters by "ENV", "ENV/Level" or "ENV/Level/Pxxx" (case-sensitive
    env, case-insensitive level); a filter that matches nothing is an error.
    """
    root = Path(root)
    if not root.is_dir():
        raise InputError("dataset root is not a folder", root)
    if is_trajectory_dir(root):
        found = [root]
    else:
        found = []
        envs = sorted(p for p in root.iterdir() if p.is_dir())
        if any(p.name.lower() in {lv.lower() for lv in LEVELS} for p in envs):
            envs = [root]  # ROOT is itself an environment folder (ROOT/Easy/Pxxx)
        for env in envs:
            # The doubly nested mirror layout: ROOT/ENV/ENV/Level.
            bases = [env] + ([env / env.name] if (env / env.name).is_dir() else [])
            for base in bases:
                for level in sorted(p for p in base.iterdir() if p.is_dir()):
                    if level.name.lower() not in {lv.lower() for lv in LEVELS}:
                        continue
                    found += sorted(p for p in level.iterdir() if is_trajectory_dir(p))
    if scenes:
        scenes = [s.strip("/") for s in scenes]
        keep = [p for p in found if any(_scene_matches(trajectory_name(p), s) for s in scenes)]
        for s in scenes:
            if not any(_scene_matches(trajectory_name(p), s) for p in found):
                names = sorted({trajectory_name(p).split("/")[0] for p in found})
                raise InputError(f"--scene {s!r} matches no trajectory (environments found: {names})", root)
        found = keep
    if not found:
        raise InputError("no TartanAir trajectory found (expected ENV/Easy|Hard/Pxxx with pose_left.txt "
                         "and image_left/, or a trajectory folder)", root)
    return found


def _scene_matches(name: str, scene: str) -> bool:
    a, b = name.split("/"), scene.split("/")
    if len(b) > len(a):
        return False
    return all(x == y if k != 1 else x.lower() == y.lower() for k, (x, y) in enumerate(zip(a, b)))


def trajectory_K(root: Path, size_wh: tuple[int, int]) -> np.ndarray:
    """Intrinsics of a trajectory folder: the "K" of its ``synth.json`` (synthetic forests) when
    present, else TartanAir's fx=fy=320, cx=320, cy=240 scaled to the image size (exact at 640x480).
    """
    meta = Path(root) / "synth.json"
    if meta.is_file():
        import json

        try:
            K = np.asarray(json.loads(meta.read_text())["K"], dtype=np.float64)
        except (ValueError, KeyError, TypeError) as exc:
            raise InputError(f"expected a 3x3 'K' in the generator metadata ({exc})", meta, key="K") from None
        if K.shape != (3, 3) or not np.isfinite(K).all():
            raise InputError(f"expected a 3x3 'K', found shape {K.shape}", meta, key="K")
        return K
    w, h = size_wh
    sx, sy = w / 640.0, h / 480.0
    return tartanair_K(320.0 * sx, 320.0 * sy, 320.0 * sx, 240.0 * sy)


_IMG_RE = re.compile(r"^(\d+)_(left|right)\.png$")


def _indexed_files(folder: Path, pattern: re.Pattern) -> dict[int, Path]:
    out = {}
    for p in folder.iterdir():
        m = pattern.match(p.name)
        if m:
            out[int(m.group(1))] = p
    return out


def _per_pose_line(folder: Path, pattern: str, n: int, what: str, pose_path: Path) -> list[Path]:
    """The files ``pattern.format(i=i)`` for i < n; a missing one is an error naming its pose line."""
    paths = []
    for i in range(n):
        p = folder / pattern.format(i=i)
        if not p.is_file():
            raise InputError(f"{what} {p.name} missing for pose line {i + 1}", pose_path, i + 1)
        paths.append(p)
    return paths


def read_trajectory(traj_dir: str | Path, camera: str = "left", *, K: np.ndarray | None = None) -> Trajectory:
    """Read one TartanAir trajectory folder for ``camera`` ("left" or "right").

    Every pose line i needs ``image_<camera>/{i:06d}_<camera>.png`` and, when the
    ``depth_<camera>`` folder exists, ``{i:06d}_<camera>_depth.npy``; pose lines and images
    must match one to one. Image size comes from the first PNG header (no decoding).
    K defaults to :func:`trajectory_K`.
    """
    if camera not in CAMERAS:
        raise InputError(f"camera must be one of {CAMERAS}, got {camera!r}")
    root = Path(traj_dir)
    pose_path = root / f"pose_{camera}.txt"
    img_dir = root / f"image_{camera}"
    if not pose_path.is_file():
        raise InputError(f"pose file missing (expected pose_{camera}.txt in the trajectory folder)", pose_path)
    if not img_dir.is_dir():
        raise InputError(f"image folder missing (expected image_{camera}/)", img_dir)
    pose7 = read_pose_file(pose_path)
    n = len(pose7)
    images = _indexed_files(img_dir, _IMG_RE)
    image_paths = _per_pose_line(img_dir, "{i:06d}_" + camera + ".png", n, "image", pose_path)
    extra = sorted(k for k in images if k >= n)
    if extra:
        raise InputError(f"{len(images)} images in {img_dir.name}/ but {n} pose lines; "
                         f"expected one pose line per image (first image without a pose: "
                         f"{images[extra[0]].name})", pose_path)
    depth_dir = root / f"depth_{camera}"
    depth_paths = None
    if depth_dir.is_dir():
        depth_paths = _per_pose_line(depth_dir, "{i:06d}_" + camera + "_depth.npy", n, "depth", pose_path)
    right = None
    if camera == "left" and (root / "image_right").is_dir():
        right = [root / "image_right" / f"{i:06d}_right.png" for i in range(n)]
        right = [p if p.is_file() else Path("") for p in right]
    T_ned = pose7_to_T(pose7)
    size_wh = png_size_wh(image_paths[0])
    return Trajectory(
        root=root, name=trajectory_name(root), image_paths=image_paths, depth_paths=depth_paths,
        T_c2w_ned=T_ned, T_c2w=ned_to_cv(T_ned),
        K=trajectory_K(root, size_wh) if K is None else np.asarray(K, dtype=np.float64),
        size_wh=size_wh, camera=camera,
        frame_ids=[f"{i:06d}" for i in range(n)], image_right_paths=right,
    )


def build_tartanair_pairset(root: str | Path, out: str | Path, scenes: Iterable[str] | None = None,
                            camera: str = "left", stride: int = 1, max_gap: int | None = None,
                            min_overlap: float | None = None, depth_dtype: str = "float16",
                            overwrite: bool = False, progress: bool = True) -> Path:
    """Build a TartanAir pair set (``forestbench data build tartanair``); returns ``out``.

    Reads every trajectory under ``root`` (filtered by ``scenes``), then writes frames,
    depth and pairs (i, i+g) with overlap; see loaders.pairset.build_pairset.
    """
    from .pairset import build_pairset

    root = Path(root)
    # Refuse an existing output before reading a whole dataset.
    if Path(out).exists() and not overwrite:
        from forestbench.errors import CacheExistsError

        raise CacheExistsError(f"{out} exists; pass --overwrite to replace it")
    dirs = find_trajectories(root, scenes)
    trajs = [read_trajectory(d, camera=camera) for d in dirs]
    config = {"root_name": root.resolve().name, "scenes": sorted(scenes) if scenes else None, "camera": camera,
              "stride": stride, "max_gap": max_gap, "trajectories": [t.name for t in trajs]}
    return build_pairset(trajs, out, dataset="tartanair", source_root=root, config=config, stride=stride,
                         max_gap=max_gap, min_overlap=min_overlap, depth_dtype=depth_dtype, overwrite=overwrite,
                         progress=progress)
