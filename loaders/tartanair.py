"""TartanAir v1 reader: trajectories, pose files and depth maps.

On disk (see docs/datasets.md)::

    ROOT/ENV/{Easy,Hard}/Pxxx/            (some mirrors: ROOT/ENV/ENV/{Easy,Hard}/Pxxx/)
        image_left/000000_left.png        image_right/000000_right.png
        depth_left/000000_left_depth.npy  depth_right/000000_right_depth.npy
        pose_left.txt                     pose_right.txt

Pose lines are ``tx ty tz qx qy qz qw``, camera-to-world in NED axes; they are
converted to OpenCV camera axes with forestbench.core.conventions.ned_to_cv. Depth is
planar z in metres, float32 (480, 640); sky is ~1e4 m and treated as invalid.
Trajectory ids are not contiguous (P000-P002, P004, ...) and that is normal.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path
from typing import Iterable

import numpy as np

from forestbench.core.conventions import ned_to_cv, pose7_to_T, tartanair_K
from forestbench.core.errors import CacheExistsError, InputError

from .frames import Trajectory, png_size_wh, read_pose_file
from .pairset_build import build_pairset

logger = logging.getLogger(__name__)

LEVELS = ("Easy", "Hard")
CAMERAS = ("left", "right")


# --------------------------------------------------------------------------------------------
# Trajectories
# --------------------------------------------------------------------------------------------
def is_trajectory_dir(path: Path) -> bool:
    return path.is_dir() and any(
        (path / f"pose_{c}.txt").is_file() or (path / f"image_{c}").is_dir() for c in CAMERAS
    )


def trajectory_name(path: Path) -> str:
    """ "ENV/Level/Pxxx" for a folder inside a TartanAir tree, else the folder's own name."""
    path = Path(path)
    level = path.parent.name
    if level.lower() in {lv.lower() for lv in LEVELS}:
        env = path.parent.parent.name
        return f"{env}/{level}/{path.name}"
    return path.name


def _candidate_dirs(root: Path) -> list[Path]:
    """Trajectory folders of a tree: ROOT/ENV/Level/Pxxx, ROOT/ENV/ENV/Level/Pxxx, ROOT = ENV or Pxxx."""
    if is_trajectory_dir(root):
        return [root]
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
    return found


def trajectory_dirs(root: str | Path) -> dict[str, Path]:
    """{"ENV/Level/Pxxx": folder} of every trajectory of a tree, the level spelt as in LEVELS ("easy/"
    is "Easy"), whatever the layout; empty when there is none (the first of two equal names is kept)."""
    root = Path(root)
    if not root.is_dir():
        raise InputError("dataset root is not a folder", root)
    out: dict[str, Path] = {}
    for d in _candidate_dirs(root):
        parts = trajectory_name(d).split("/")
        if len(parts) == 3:
            parts[1] = next(lv for lv in LEVELS if lv.lower() == parts[1].lower())
        out.setdefault("/".join(parts), d)
    return out


def find_trajectories(root: str | Path, scenes: Iterable[str] | None = None) -> list[Path]:
    """Trajectory folders under ``root``, sorted by name.

    Accepts ROOT/ENV/Level/Pxxx, ROOT/ENV/ENV/Level/Pxxx, ``root`` being an environment
    (ROOT/Level/Pxxx) and ``root`` being a trajectory itself. ``scenes`` filters by "ENV", "ENV/Level" or
    "ENV/Level/Pxxx" (case-sensitive env, case-insensitive level); a filter that matches nothing is an error.
    """
    root = Path(root)
    if not root.is_dir():
        raise InputError("dataset root is not a folder", root)
    found = _candidate_dirs(root)
    if scenes:
        scenes = [s.strip("/") for s in scenes]
        keep = [p for p in found if any(scene_matches(trajectory_name(p), s) for s in scenes)]
        for s in scenes:
            if not any(scene_matches(trajectory_name(p), s) for p in found):
                names = sorted({trajectory_name(p).split("/")[0] for p in found})
                raise InputError(f"--scene {s!r} matches no trajectory (environments found: {names})", root)
        found = keep
    if not found:
        raise InputError(
            "no TartanAir trajectory found (expected ENV/Easy|Hard/Pxxx with pose_left.txt "
            "and image_left/, or a trajectory folder)",
            root,
        )
    return found


def scene_matches(name: str, scene: str) -> bool:
    """Whether trajectory ``name`` ("ENV/Level/Pxxx") lies in ``scene`` ("ENV", "ENV/Level" or the whole name;
    the level's case ignored)."""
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


def _per_pose_line(folder: Path, pattern: str, frames, what: str, pose_path: Path) -> list[Path]:
    """The files ``pattern.format(i=i)`` of the frames i; a missing one is an error naming its pose line."""
    paths = []
    for i in frames:
        p = folder / pattern.format(i=i)
        if not p.is_file():
            raise InputError(f"{what} {p.name} missing for pose line {i + 1}", pose_path, i + 1)
        paths.append(p)
    return paths


def read_trajectory(
    traj_dir: str | Path,
    camera: str = "left",
    *,
    K: np.ndarray | None = None,
    depth: bool = True,
    frames: range | None = None,
) -> Trajectory:
    """Read one TartanAir trajectory folder for ``camera`` ("left" or "right").

    Every pose line i needs ``image_<camera>/{i:06d}_<camera>.png`` and, when the
    ``depth_<camera>`` folder exists, ``{i:06d}_<camera>_depth.npy``; pose lines and images
    must match one to one. Image size comes from the first PNG header (no decoding).
    K defaults to :func:`trajectory_K`. ``depth=False`` leaves depth out (depth_paths None)
    for readers that need none, e.g. monocular VO. ``frames`` (a range of pose lines, 0-based) reads
    only those frames: each needs its files, and images outside the range are ignored.
    """
    if camera not in CAMERAS:
        raise InputError(f"camera must be one of {CAMERAS}, got {camera!r}")
    root = Path(traj_dir)
    pose_path = root / f"pose_{camera}.txt"
    img_dir = root / f"image_{camera}"
    if not pose_path.is_file():
        raise InputError(
            f"pose file missing (expected pose_{camera}.txt in the trajectory folder)", pose_path
        )
    if not img_dir.is_dir():
        raise InputError(f"image folder missing (expected image_{camera}/)", img_dir)
    pose7 = read_pose_file(pose_path)
    n = len(pose7)
    if frames is None:
        frames = range(n)
        _check_no_image_without_pose(img_dir, n, pose_path)
    elif not len(frames) or frames.start < 0 or frames.stop > n or frames.step != 1:
        raise InputError(f"frames {frames} are not within the {n} pose lines", pose_path)
    image_paths = _per_pose_line(img_dir, "{i:06d}_" + camera + ".png", frames, "image", pose_path)
    depth_dir = root / f"depth_{camera}"
    depth_paths = None
    if depth and depth_dir.is_dir():
        pattern = "{i:06d}_" + camera + "_depth.npy"
        depth_paths = _per_pose_line(depth_dir, pattern, frames, "depth", pose_path)
    right = None
    if camera == "left" and (root / "image_right").is_dir():
        right = [root / "image_right" / f"{i:06d}_right.png" for i in frames]
        right = [p if p.is_file() else Path("") for p in right]
    T_ned = pose7_to_T(pose7[frames.start : frames.stop])
    size_wh = png_size_wh(image_paths[0])
    return Trajectory(
        root=root,
        name=trajectory_name(root),
        image_paths=image_paths,
        depth_paths=depth_paths,
        T_c2w_ned=T_ned,
        T_c2w=ned_to_cv(T_ned),
        K=trajectory_K(root, size_wh) if K is None else np.asarray(K, dtype=np.float64),
        size_wh=size_wh,
        camera=camera,
        frame_ids=[f"{i:06d}" for i in frames],
        image_right_paths=right,
    )


def _check_no_image_without_pose(img_dir: Path, n: int, pose_path: Path) -> None:
    images = _indexed_files(img_dir, _IMG_RE)
    extra = sorted(k for k in images if k >= n)
    if extra:
        raise InputError(
            f"{len(images)} images in {img_dir.name}/ but {n} pose lines; "
            f"expected one pose line per image (first image without a pose: "
            f"{images[extra[0]].name})",
            pose_path,
            n + 1,
        )


def build_tartanair_pairset(
    root: str | Path,
    out: str | Path,
    scenes: Iterable[str] | None = None,
    camera: str = "left",
    stride: int = 1,
    max_gap: int | None = None,
    min_overlap: float | None = None,
    depth_dtype: str = "float16",
    overwrite: bool = False,
    progress: bool = True,
    threads: int | None = None,
) -> Path:
    """Build a TartanAir pair set (``forestbench data build tartanair``); returns ``out``.

    Reads every trajectory under ``root`` (filtered by ``scenes``), then writes frames,
    depth and pairs (i, i+g) with overlap; see loaders.pairset_build.build_pairset (threads too).
    """
    root = Path(root)
    # Refuse an existing output before reading a whole dataset.
    if Path(out).exists() and not overwrite:
        raise CacheExistsError(f"{out} exists; pass --overwrite to replace it")
    dirs = find_trajectories(root, scenes)
    trajs = [read_trajectory(d, camera=camera) for d in dirs]
    config = {
        "root_name": root.resolve().name,
        "scenes": sorted(scenes) if scenes else None,
        "camera": camera,
        "stride": stride,
        "max_gap": max_gap,
        "trajectories": [t.name for t in trajs],
    }
    return build_pairset(
        trajs,
        out,
        dataset="tartanair",
        source_root=root,
        config=config,
        stride=stride,
        max_gap=max_gap,
        min_overlap=min_overlap,
        depth_dtype=depth_dtype,
        overwrite=overwrite,
        progress=progress,
        threads=threads,
    )
