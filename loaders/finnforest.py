"""FinnForest reader (rectified stereo of a boreal forest; no depth).

Per sequence folder, e.g. ``S01_13Hz/``::

    GT_S01.txt                      one line per left image: 12 numbers, row-major 3x4 [R|t],
                                    camera-to-world, optical axes (z forward), metres
    images_cam2_sr22555667/*.png    left camera (cam2)
    images_cam3_sr22555660/*.png    right camera (cam3)
    stereoParam_cam23.YAML          rectified intrinsics (see read_stereo_yaml for the keys)
    times_S01.txt                   optional timestamps, first number of each line in seconds
    timestampSecNanoSec_S01.txt     the same as two integers (sec nsec), read when times_*.txt is absent

The public FinnForest YAML layout could not be checked here, so :func:`read_stereo_yaml`
is deliberately tolerant: it accepts OpenCV FileStorage YAML (``%YAML:1.0`` with
``!!opencv-matrix``) and plain YAML, and searches the keys listed in ``LEFT_K_KEYS`` /
``RIGHT_K_KEYS`` / ``BASELINE_KEYS`` case-insensitively, at any nesting level. A MATLAB
style (transposed) intrinsic matrix is recognised by its last column being (0, 0, 1).
"""

from __future__ import annotations

import logging
import re
from pathlib import Path
from typing import Iterable

import numpy as np

from forestbench.core.conventions import cv_to_ned
from forestbench.core.errors import CacheExistsError, InputError
from forestbench.core.textio import read_number_rows

from .frames import Trajectory, png_size_wh
from .pairset_build import build_pairset

logger = logging.getLogger(__name__)

#: Keys tried, in order, for the rectified left (cam2) intrinsics.
LEFT_K_KEYS = (
    "K1",
    "K_1",
    "M1",
    "cameraMatrix1",
    "camera_matrix_1",
    "camera_matrix_left",
    "K_left",
    "left_K",
    "K_cam2",
    "cam2_K",
    "IntrinsicMatrix1",
    "P1",
    "K",
    "camera_matrix",
    "cameraMatrix",
)
#: Keys tried for the right (cam3) intrinsics.
RIGHT_K_KEYS = (
    "K2",
    "K_2",
    "M2",
    "cameraMatrix2",
    "camera_matrix_2",
    "camera_matrix_right",
    "K_right",
    "right_K",
    "K_cam3",
    "cam3_K",
    "IntrinsicMatrix2",
    "P2",
)
#: Keys tried for the stereo translation (a 3-vector, metres or millimetres) or the baseline (scalar).
BASELINE_KEYS = ("T", "TranslationOfCamera2", "translation", "t", "baseline", "Baseline")
CAMERA_FOLDERS = {"left": "images_cam2_", "right": "images_cam3_"}
_IMG_EXT = (".png", ".jpg", ".jpeg")


# --------------------------------------------------------------------------------------------
# Calibration
# --------------------------------------------------------------------------------------------
def _load_yaml_any(path: Path) -> dict:
    """Parse an OpenCV FileStorage or plain YAML file into nested dicts of numbers / arrays."""
    text = None
    try:
        text = path.read_text(errors="replace")
    except OSError as exc:
        raise InputError(f"cannot read calibration YAML ({exc.strerror or exc})", path) from None
    # OpenCV's own reader only for its dialect (it raises odd errors on plain YAML).
    data = _load_with_opencv(path) if text.lstrip().startswith("%YAML") else None
    if data:
        return data
    import yaml

    # PyYAML rejects the OpenCV directive and tags; drop them and read the rest as plain YAML.
    cleaned = re.sub(r"^%YAML[:\s]\S*\s*$", "", text, flags=re.M)
    cleaned = re.sub(r"!!opencv-matrix", "", cleaned)
    cleaned = re.sub(r"!![\w-]+", "", cleaned)
    try:
        data = yaml.safe_load(cleaned)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        raise InputError(
            f"unreadable YAML ({getattr(exc, 'problem', exc)})", path, None if mark is None else mark.line + 1
        ) from None
    if not isinstance(data, dict):
        raise InputError("calibration YAML holds no mapping of keys", path)
    return data


def _load_with_opencv(path: Path) -> dict | None:
    import cv2

    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_FORMAT_YAML)
    except Exception:  # cv2.error or SystemError, depending on where the parser fails
        return None
    try:
        if not fs.isOpened():
            return None
        return _fs_node(fs.root())
    except Exception:
        return None
    finally:
        fs.release()


def _fs_node(node):
    if node.isMap():
        out = {}
        for k in node.keys():
            out[k] = _fs_node(node.getNode(k))
        return out
    if node.isSeq():
        return [_fs_node(node.at(i)) for i in range(node.size())]
    if node.isReal() or node.isInt():
        return node.real()
    if node.isString():
        return node.string()
    m = node.mat()
    return None if m is None else np.asarray(m, dtype=np.float64)


def _flatten(d, prefix="") -> dict[str, object]:
    out = {}
    if isinstance(d, dict):
        for k, v in d.items():
            key = f"{prefix}/{k}" if prefix else str(k)
            if isinstance(v, dict) and not {"data", "rows"} & set(v):
                out.update(_flatten(v, key))
            else:
                out[key] = v
    return out


def _as_array(v) -> np.ndarray | None:
    if isinstance(v, dict) and "data" in v:  # opencv-matrix read as plain YAML
        arr = np.asarray(v["data"], dtype=np.float64)
        if "rows" in v and "cols" in v:
            arr = arr.reshape(int(v["rows"]), int(v["cols"]))
        return arr
    try:
        return np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        return None


def _find(flat: dict, keys: Iterable[str]):
    low = {k.lower(): k for k in flat}
    last = {}
    for k in flat:
        last.setdefault(k.split("/")[-1].lower(), k)
    for key in keys:
        for table in (low, last):
            if key.lower() in table:
                return table[key.lower()], flat[table[key.lower()]]
    return None, None


def _to_K(arr: np.ndarray, path: Path, key: str) -> np.ndarray:
    a = np.asarray(arr, dtype=np.float64)
    if a.size == 9:
        a = a.reshape(3, 3)
    elif a.size == 12:
        a = a.reshape(3, 4)[:, :3]  # a projection matrix P = K [R|t]: its left block is K for rectified P1
    else:
        raise InputError(f"expected a 3x3 intrinsic matrix, found {a.size} numbers", path, key=key)
    if np.allclose(a[2], [0, 0, 1]):
        K = a
    elif np.allclose(a[:, 2], [0, 0, 1]):
        K = a.T  # MATLAB stores the transpose (IntrinsicMatrix = K')
    else:
        raise InputError("not an intrinsic matrix (no (0, 0, 1) row or column)", path, key=key)
    if not (K[0, 0] > 0 and K[1, 1] > 0) or not np.isfinite(K).all():
        raise InputError(
            f"intrinsics with non-positive or non-finite focal length: {K.tolist()}", path, key=key
        )
    return K


def read_stereo_yaml(path: str | Path) -> dict:
    """Read ``stereoParam_cam23.YAML``: {"K_left": (3,3), "K_right": (3,3) or None, "baseline_m": float
    or None}.

    InputError when the file cannot be parsed or holds no recognisable left intrinsics.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("stereo calibration YAML missing", path)
    flat = _flatten(_load_yaml_any(path))
    key, val = _find(flat, LEFT_K_KEYS)
    arr = None if val is None else _as_array(val)
    if arr is None:
        raise InputError(
            f"no left-camera intrinsics found; expected one of the keys {list(LEFT_K_KEYS)} "
            f"(found keys {sorted(flat)[:20]})",
            path,
        )
    K_left = _to_K(arr, path, key)
    rkey, rval = _find(flat, RIGHT_K_KEYS)
    K_right = _to_K(_as_array(rval), path, rkey) if rval is not None and _as_array(rval) is not None else None
    baseline = None
    bkey, bval = _find(flat, BASELINE_KEYS)
    if bval is not None:
        b = _as_array(bval)
        if b is not None and b.size in (1, 3):
            baseline = float(np.linalg.norm(b))
            # Calibration toolboxes often report millimetres; a stereo rig wider than 5 m is implausible.
            if baseline > 5.0:
                baseline /= 1000.0
    if baseline is None and rkey is not None and rkey.split("/")[-1].upper() == "P2":
        P2 = _as_array(rval).reshape(3, 4)
        baseline = abs(P2[0, 3] / P2[0, 0])
    return {"K_left": K_left, "K_right": K_right, "baseline_m": baseline}


# --------------------------------------------------------------------------------------------
# Poses and sequences
# --------------------------------------------------------------------------------------------
def read_gt_file(path: str | Path) -> np.ndarray:
    """Read ``GT_XX.txt``: (N, 4, 4) float64 camera-to-world (optical axes).

    Lines hold 12 numbers (row-major 3x4 [R|t]) or 16 (4x4), tab or space separated.
    """
    path = Path(path)
    rows, linenos = read_number_rows(path, (12, 16), "row-major 3x4 [R|t]", "ground-truth file")
    out = []
    for v, lineno in zip(rows, linenos):
        T = np.eye(4)
        T[:3, :] = v[:12].reshape(3, 4)
        R = T[:3, :3]
        if abs(np.linalg.det(R) - 1) > 1e-2 or not np.allclose(R.T @ R, np.eye(3), atol=1e-2):
            raise InputError("the 3x3 block is not a rotation matrix", path, lineno)
        out.append(T)
    return np.asarray(out)


def _one(folder: Path, pattern: str, what: str) -> Path:
    hits = sorted(folder.glob(pattern))
    if not hits:
        raise InputError(f"{what} missing (expected {pattern} in the sequence folder)", folder)
    if len(hits) > 1:
        logger.warning("%s: several %s (%s); using %s", folder, what, [h.name for h in hits], hits[0].name)
    return hits[0]


def _images(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in _IMG_EXT)


def _check_one_image_per_line(images: list[Path], n_lines: int, img_dir: Path, gt_path: Path) -> None:
    """Images numbered 000000, 000001, ... must match the ground-truth lines one to one."""
    if images and all(p.stem.isdigit() for p in images):
        gap = next((k for k, p in enumerate(images) if int(p.stem) != k), None)
        if gap is not None and gap < n_lines:
            raise InputError(
                f"image {gap:06d}{images[0].suffix} missing in {img_dir.name}/ for ground-truth "
                f"line {gap + 1} (images are numbered in frame order from 000000)",
                gt_path,
                gap + 1,
            )
    if len(images) != n_lines:
        raise InputError(
            f"{n_lines} ground-truth lines but {len(images)} images in {img_dir.name}/; "
            f"expected one line per left image",
            gt_path,
            n_lines + 1 if n_lines < len(images) else None,
        )


def read_times(seq: Path, n: int) -> np.ndarray | None:
    """(n,) seconds per frame of a sequence folder, or None when it has no timestamp file.

    ``timestampSecNanoSec_XX.txt`` (sec nsec: the frame clock the dataset defines) is preferred,
    else ``times_XX.txt`` (first number of each line, seconds). InputError naming the file and line for a
    non-number, a line count other than ``n`` (one per image) or a time not after the one before.
    """
    for pattern, columns in (("timestampSecNanoSec_*.txt", (2,)), ("times_*.txt", tuple(range(1, 17)))):  # noqa: B007
        hits = sorted(seq.glob(pattern))
        if hits:
            break
    else:
        return None
    path = hits[0]
    rows, linenos = read_number_rows(
        path, columns, "time in seconds first" if len(columns) > 1 else "sec nsec", "timestamp file"
    )
    t = rows[:, 0] + (rows[:, 1] * 1e-9 if len(columns) == 1 else 0.0)
    if len(t) < n:
        raise InputError(
            f"{len(t)} timestamps for {n} images; expected one line per image", path, linenos[-1] + 1
        )
    if len(t) > n:
        raise InputError(
            f"{len(t)} timestamps for {n} images; expected one line per image (first extra line)",
            path,
            linenos[n],
        )
    back = np.flatnonzero(np.diff(t) <= 0)
    if len(back):
        k = int(back[0]) + 1
        raise InputError(
            f"timestamp {t[k]:.9f} s is not after the previous line's {t[k - 1]:.9f} s; "
            f"expected increasing times",
            path,
            linenos[k],
        )
    return t


def read_sequence(seq_dir: str | Path, camera: str = "left", *, frames: range | None = None) -> Trajectory:
    """Read one FinnForest sequence for ``camera`` ("left" = cam2, "right" = cam3).

    T_c2w is the GT pose (left camera); for the right camera it is shifted by the stereo
    baseline along the left camera's x axis (rectified rig), which needs the baseline
    in the YAML. depth_paths is None (FinnForest has no depth). ``frames`` (a range of
    ground-truth lines, 0-based) reads only those frames: each needs its image ``NNNNNN.<ext>``,
    and images outside the range are ignored.
    """
    if camera not in CAMERA_FOLDERS:
        raise InputError(f"camera must be 'left' or 'right', got {camera!r}")
    seq = Path(seq_dir)
    if not seq.is_dir():
        raise InputError("sequence folder not found", seq)
    gt_path = _one(seq, "GT_*.txt", "ground-truth file")
    calib = read_stereo_yaml(_one(seq, "stereoParam_cam23*.[yY][aA][mM][lL]", "stereo calibration YAML"))
    img_dir = _one(seq, CAMERA_FOLDERS[camera] + "*", f"{camera} image folder")
    T_c2w = read_gt_file(gt_path)
    n_lines = len(T_c2w)
    if frames is None:
        images = _images(img_dir)
        _check_one_image_per_line(images, n_lines, img_dir, gt_path)
        frames = range(n_lines)
    else:
        if not len(frames) or frames.start < 0 or frames.stop > n_lines or frames.step != 1:
            raise InputError(f"frames {frames} are not within the {n_lines} ground-truth lines", gt_path)
        images = _frame_images(img_dir, frames, gt_path)
    T_c2w = T_c2w[frames.start : frames.stop]
    K = calib["K_left"]
    if camera == "right":
        if calib["baseline_m"] is None:
            raise InputError(
                "the right camera needs the stereo baseline (key T or P2) in the calibration YAML", seq
            )
        T_l2r = np.eye(4)
        T_l2r[0, 3] = calib["baseline_m"]  # right camera centre at +baseline along the left x axis
        T_c2w = T_c2w @ T_l2r
        K = calib["K_right"] if calib["K_right"] is not None else K
    times = read_times(seq, n_lines)
    return Trajectory(
        root=seq,
        name=seq.name,
        image_paths=images,
        depth_paths=None,
        T_c2w_ned=cv_to_ned(T_c2w),
        T_c2w=T_c2w,
        K=K,
        size_wh=png_size_wh(images[0]),
        camera=camera,
        frame_ids=[p.stem for p in images],
        image_right_paths=_right_images(seq, images) if camera == "left" else None,
        timestamps=None if times is None else times[frames.start : frames.stop],
        dataset="finnforest",
    )


def _frame_images(img_dir: Path, frames: range, gt_path: Path) -> list[Path]:
    """The images ``NNNNNN.<ext>`` of the frames; a missing one is an error naming its ground-truth line."""
    by_index = {int(p.stem): p for p in _images(img_dir) if p.stem.isdigit()}
    missing = next((i for i in frames if i not in by_index), None)
    if missing is not None:
        raise InputError(
            f"image {missing:06d} missing in {img_dir.name}/ for ground-truth line {missing + 1}",
            gt_path,
            missing + 1,
        )
    return [by_index[i] for i in frames]


def _right_images(seq: Path, left: list[Path]) -> list[Path] | None:
    """The right image of each left image (same file name), or None (with a warning) when some lack one."""
    rdirs = sorted(seq.glob(CAMERA_FOLDERS["right"] + "*"))
    if not rdirs:
        return None
    by_name = {p.name: p for p in _images(rdirs[0])}
    right = [by_name.get(p.name) for p in left]
    if None in right:
        logger.warning(
            "%s: %d right images for %d left images; stereo disabled",
            rdirs[0],
            sum(r is not None for r in right),
            len(left),
        )
        return None
    return right


def sequence_dirs(root: str | Path) -> dict[str, Path]:
    """{name: folder} of the sequence folders under ``root`` (or ``root`` itself when it holds a
    GT_*.txt), sorted by name; empty when there is none."""
    root = Path(root)
    if not root.is_dir():
        raise InputError("dataset root is not a folder", root)
    if list(root.glob("GT_*.txt")):
        return {root.name: root}
    return {p.name: p for p in sorted(root.iterdir()) if p.is_dir() and list(p.glob("GT_*.txt"))}


def find_sequences(root: str | Path, sequences: Iterable[str] | None = None) -> list[Path]:
    """Sequence folders under root (or root itself when it holds a GT_*.txt), filtered by name."""
    root = Path(root)
    found = list(sequence_dirs(root).values())
    if sequences:
        names = {p.name: p for p in found}
        missing = [s for s in sequences if s not in names]
        if missing:
            raise InputError(f"sequence(s) {missing} not found (available: {sorted(names)})", root)
        found = [names[s] for s in sequences]
    if not found:
        raise InputError("no FinnForest sequence found (expected folders holding GT_XX.txt)", root)
    return found


def build_finnforest_pairset(
    root: str | Path,
    out: str | Path,
    sequences: Iterable[str] | None = None,
    camera: str = "left",
    stride: int = 1,
    max_gap: int | None = None,
    overwrite: bool = False,
    progress: bool = True,
    threads: int | None = None,
) -> Path:
    """Build a FinnForest pair set (no depth, overlap NaN); returns ``out``; threads as in
    loaders.pairset_build.build_pairset."""
    if Path(out).exists() and not overwrite:
        raise CacheExistsError(f"{out} exists; pass --overwrite to replace it")
    root = Path(root)
    seqs = [read_sequence(d, camera=camera) for d in find_sequences(root, sequences)]
    config = {
        "root_name": root.resolve().name,
        "sequences": [s.name for s in seqs],
        "camera": camera,
        "stride": stride,
        "max_gap": max_gap,
    }
    return build_pairset(
        seqs,
        out,
        dataset="finnforest",
        source_root=root,
        config=config,
        stride=stride,
        max_gap=max_gap,
        overwrite=overwrite,
        progress=progress,
        threads=threads,
    )
