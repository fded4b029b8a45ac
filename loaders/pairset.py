"""The pair set: one HDF5 file per benchmark split, with frames, poses, depth and pairs.

Schema (kind "pairset", schema_version 1; docs/architecture.md, docs/datasets.md)::

    / attrs: kind, schema_version, dataset, source_root, config (json), config_hash, forestbench_version
    /frames/name, path, path_right, sha1, group (F,) str;  K (F,3,3) f8;  T_c2w (F,4,4) f8 (OpenCV axes)
    /frames/size_wh (F,2) i4;  depth (F,H,W) f2|f4, chunks (1,H,W), gzip, NaN invalid (absent without depth)
    /pairs/idx (P,2) i4;  T_0to1 (P,4,4) f8;  overlap (P,) f4;  gap (P,) i4;  group (P,) str

The pair set itself is written once (atomically) and never modified afterwards. Labels
for an extractor's keypoints are cached in a *sidecar* file ``<pairset>.labels.h5``
(or a path given), keyed by a hash of the extractor config, so a crashed label write can
never corrupt the pair set. Images stay in the dataset folder and are read lazily
relative to ``source_root`` (overridable on open, since datasets move).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from forestbench.core.cache import atomic_path, canonical_json, check_header, write_header
from forestbench.core.conventions import DEPTH_DTYPE, inv_T, relative_pose_0to1
from forestbench.core.errors import ConfigError, ForestbenchError, InputError, SchemaError
from forestbench.core.types import View
from forestbench.protocols import PAIRSET_ATTRS, no_protocol

from .frames import Trajectory, read_depth, read_image
from .labels import _reproject_depth, clean_depth, label_depth

logger = logging.getLogger(__name__)

KIND = "pairset"
SCHEMA_VERSION = 1
LABELS_KIND = "pairset_labels"
LABELS_SCHEMA_VERSION = 1
#: Overlap is evaluated on every OVERLAP_STEP_PX-th pixel of frame 0 (both axes).
OVERLAP_STEP_PX = 8
#: Relative depth tolerance of the occlusion check used for overlap.
OVERLAP_OCCLUSION_TOL = 0.1
DEPTH_DTYPES = ("float16", "float32")
#: Worker threads reading, hashing and compressing frames during a build.
BUILD_THREADS = 2

#: Label parameters of PairSet.label (see loaders/labels.py for their meaning).
default_conf = {
    "pos_th_px": 3.0,  # positive: mutual nearest with reprojection distance below this
    "neg_th_px": 5.0,  # unmatched (-1): nearest reprojection farther than this (and valid depth)
    "occlusion": True,  # reject reprojections whose depth disagrees with the other depth map
    "occlusion_rel_tol": 0.1,  # relative depth disagreement tolerated by the occlusion check
    "colour_th": 10.0,  # RGB (0-255) difference above which a positive is ignored; None disables
}


# --------------------------------------------------------------------------------------------
# Building
# --------------------------------------------------------------------------------------------
def pair_gaps(stride: int = 1, max_gap: int | None = None) -> list[int]:
    """Frame gaps of the pairs: [stride], or stride, 2*stride, ... up to max_gap."""
    if stride < 1:
        raise ConfigError(f"stride must be >= 1, got {stride}")
    if max_gap is None:
        return [stride]
    if max_gap < stride:
        raise ConfigError(f"max_gap ({max_gap}) must be >= stride ({stride})")
    return list(range(stride, max_gap + 1, stride))


def _check_png(data: bytes, path: Path, size_wh: tuple[int, int] | None) -> tuple[int, int]:
    """Structural PNG check without decoding: signature, IHDR size, complete IEND trailer."""
    if data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
        if data[:2] == b"\xff\xd8":  # JPEG: check the end-of-image marker instead
            if data[-2:] != b"\xff\xd9":
                raise InputError("truncated JPEG (no end-of-image marker)", path)
            img = read_image(path)
            return img.shape[1], img.shape[0]
        raise InputError("not a PNG or JPEG image", path)
    w = int.from_bytes(data[16:20], "big")
    h = int.from_bytes(data[20:24], "big")
    if len(data) < 12 or data[-8:-4] != b"IEND":
        raise InputError("truncated PNG (no IEND chunk at the end of the file)", path)
    if size_wh is not None and (w, h) != tuple(size_wh):
        raise InputError(
            f"image is {w}x{h}, expected {size_wh[0]}x{size_wh[1]} like the rest of its trajectory", path
        )
    return w, h


def _encode_depth_chunk(d: np.ndarray) -> bytes:
    """One (1, H, W) chunk as HDF5's shuffle + deflate(1) pipeline would store it.

    Compressing here (zlib releases the GIL) lets worker threads do it in parallel with the
    rest of the build; h5py's own filter runs under the GIL in the writing thread.
    """
    b = np.ascontiguousarray(d).view(np.uint8).reshape(-1, d.itemsize)
    return zlib.compress(np.ascontiguousarray(b.T).tobytes(), 1)


def _prepare_frame(traj: Trajectory, i: int, depth_dtype: str | None):
    """Worker: read + hash + check one image, read + mask + encode its depth."""
    p = traj.image_paths[i]
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise InputError(f"image missing (frame {i} of {traj.name})", p) from None
    size = _check_png(data, p, tuple(traj.size_wh))
    digest = hashlib.sha1(data).hexdigest()
    d = chunk = None
    if depth_dtype is not None:
        d = read_depth(traj.depth_paths[i], expected_shape=(size[1], size[0]))
        chunk = _encode_depth_chunk(d.astype(depth_dtype, copy=False))
    return traj, i, digest, size, d, chunk


def _prefetch(jobs, depth_dtype, workers: int | None = None, ahead: int = 8):
    """Yield _prepare_frame results in order, computed by a few threads a few frames ahead."""
    from collections import deque
    from concurrent.futures import ThreadPoolExecutor

    workers = workers or max(1, min(BUILD_THREADS, os.cpu_count() or 1))
    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="pairset") as pool:
        pending: deque = deque()
        it = iter(jobs)
        try:
            for job in it:
                pending.append(pool.submit(_prepare_frame, *job, depth_dtype))
                if len(pending) >= ahead:
                    yield pending.popleft().result()
            while pending:
                yield pending.popleft().result()
        finally:
            for f in pending:
                f.cancel()


def _rel(path: Path, root: Path) -> str:
    """``path`` relative to ``root`` as the user laid the dataset out: symlinks are not resolved,
    so a trajectory folder linked in from another disk stays inside the root; ``..`` is
    collapsed first, so a path that climbs out of the root is refused."""
    try:
        return Path(os.path.abspath(path)).relative_to(os.path.abspath(root)).as_posix()
    except ValueError:
        raise InputError(f"file is outside the dataset root {root}", path) from None


def _check_stored_path(rel: str, where: str) -> None:
    """A stored frame path must stay inside source_root: relative, without ``..``."""
    parts = Path(rel).parts
    if Path(rel).is_absolute() or ".." in parts:
        raise SchemaError(
            f"{where}: frame path {rel!r} escapes the dataset root (absolute or with '..'); "
            f"rebuild the pair set"
        )


def overlap_fraction(
    depth0,
    depth1,
    K0,
    K1,
    T_0to1,
    step: int = OVERLAP_STEP_PX,
    occlusion_rel_tol: float = OVERLAP_OCCLUSION_TOL,
    *,
    clean: bool = False,
) -> float:
    """Fraction of frame-0 grid pixels (every ``step``-th, both axes) whose depth is valid and that
    reproject inside frame 1 in front of it and pass the occlusion check against depth1.

    The denominator is all grid pixels (sky included), so a frame that is mostly sky has a
    small overlap even when the little it shares is perfectly covisible. ``clean=True`` says
    the depth maps are already NaN-masked (as read_depth returns them) and skips re-masking.
    """
    if not clean:
        depth0, depth1 = clean_depth(depth0), clean_depth(depth1)
    h, w = depth0.shape
    ys, xs = np.mgrid[0:h:step, 0:w:step]
    grid = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float64)
    _, _, visible = _reproject_depth(
        grid,
        depth0,
        K0,
        K1,
        T_0to1,
        depth1,
        (depth1.shape[1], depth1.shape[0]),
        True,
        occlusion_rel_tol,
        clean=False,
    )
    return float(visible.mean())


def rebuild_command(h5, path: str | Path) -> str | None:
    """The ``forestbench data build`` command that builds the pair set open in ``h5`` again, from
    the build config stored in it (None when the file lacks what the command needs)."""
    import shlex

    try:
        conf = json.loads(str(h5.attrs["config"]))
        dataset, root = conf["dataset"], str(h5.attrs["source_root"])
    except (KeyError, TypeError, ValueError):
        return None
    if dataset not in ("tartanair", "finnforest"):
        return None
    args = ["forestbench", "data", "build", dataset, root, "--out", str(path), "--overwrite"]
    protocol = conf.get("protocol")
    if isinstance(protocol, dict):  # built with --protocol NAME: the protocol chose the frames
        args += ["--protocol", str(protocol.get("protocol"))]
        if conf.get("allow_partial"):
            args.append("--allow-partial")
        if conf.get("depth_dtype") not in (None, "float16"):
            args += ["--depth-dtype", str(conf["depth_dtype"])]
        return shlex.join(args)
    select = (
        ("--scene", conf.get("scenes")) if dataset == "tartanair" else ("--sequence", conf.get("sequences"))
    )
    for name in select[1] or []:
        args += [select[0], str(name)]
    defaults = {"camera": "left", "stride": 1, "max_gap": None, "min_overlap": None, "depth_dtype": "float16"}
    for key, default in defaults.items():
        value = conf.get(key, default)
        if value is not None and value != default and not (dataset == "finnforest" and key == "depth_dtype"):
            args += ["--" + key.replace("_", "-"), str(value)]
    return shlex.join(args)


def build_pairset(
    trajectories: Sequence[Trajectory],
    out: str | Path,
    *,
    dataset: str,
    source_root: str | Path,
    config: dict,
    stride: int = 1,
    max_gap: int | None = None,
    min_overlap: float | None = None,
    depth_dtype: str = "float16",
    overwrite: bool = False,
    progress: bool = True,
    attrs: dict | None = None,
) -> Path:
    """Write a pair set from trajectories (all frames of each; pairs within a trajectory only).

    Pairs are (i, i+g) for every frame i and every gap g of :func:`pair_gaps`; with depth,
    pairs whose overlap is below ``min_overlap`` are dropped. ``config`` (the caller's
    build arguments) is stored with the file and hashed. The file appears only when
    complete; an existing ``out`` is refused unless ``overwrite``. Frame paths are stored
    relative to ``source_root`` as given (symlinks inside it are kept, see :func:`_rel`). ``attrs``:
    more root attrs (a protocol's, forestbench.protocols.PAIRSET_ATTRS).
    """
    import h5py

    has_depth, size_wh = _check_build_inputs(trajectories, depth_dtype, min_overlap)
    gaps = pair_gaps(stride, max_gap)
    source_root = Path(os.path.abspath(source_root))
    full_config = {
        **config,
        "dataset": dataset,
        "gaps": gaps,
        "min_overlap": min_overlap,
        "depth_dtype": depth_dtype if has_depth else None,
        "overlap_step_px": OVERLAP_STEP_PX,
        "overlap_occlusion_tol": OVERLAP_OCCLUSION_TOL,
        "schema_version": SCHEMA_VERSION,
    }
    n_frames = sum(len(t) for t in trajectories)
    with atomic_path(out, overwrite=overwrite) as tmp, h5py.File(tmp, "w") as h5:
        fr = h5.create_group("frames")
        depth_ds = _create_depth_dataset(fr, n_frames, size_wh, depth_dtype) if has_depth else None
        frames, pairs = _read_frames_and_pairs(
            trajectories, gaps, source_root, depth_ds, min_overlap, f"pair set {Path(out).name}", progress
        )
        _write_frames(fr, frames)
        if not pairs["idx"]:
            logger.warning("%s: no pair passed the filters (min_overlap=%s)", out, min_overlap)
        _write_pairs(h5.create_group("pairs"), pairs)
        full_config["content_sha1"] = _content_sha1(frames)
        write_header(h5, KIND, SCHEMA_VERSION, full_config, dataset=dataset, source_root=str(source_root))
        h5.attrs["num_frames"] = len(frames["name"])
        h5.attrs["num_pairs"] = len(pairs["idx"])
        for key, value in (attrs or {}).items():
            h5.attrs[key] = value
        h5.attrs["complete"] = True
    logger.info("wrote %s: %d frames, %d pairs", out, len(frames["name"]), len(pairs["idx"]))
    return Path(out)


def _check_build_inputs(trajectories, depth_dtype: str, min_overlap) -> tuple[bool, tuple[int, int] | None]:
    """(has_depth, the one image size (w, h) when there is depth) or an error for unbuildable input."""
    if depth_dtype not in DEPTH_DTYPES:
        raise ConfigError(f"depth_dtype must be one of {DEPTH_DTYPES}, got {depth_dtype!r}")
    if not trajectories:
        raise InputError("no trajectories to build a pair set from")
    has_depth = all(t.depth_paths is not None for t in trajectories)
    if not has_depth and any(t.depth_paths is not None for t in trajectories):
        raise InputError("some trajectories have depth and others do not; build them separately")
    if min_overlap is not None and not has_depth:
        raise ConfigError("--min-overlap needs depth, and this dataset has none (overlap is NaN)")
    sizes = {tuple(t.size_wh) for t in trajectories}
    if has_depth and len(sizes) > 1:
        raise InputError(
            f"trajectories have different image sizes {sorted(sizes)}; the depth array needs one"
        )
    return has_depth, (next(iter(sizes)) if has_depth else None)


def _create_depth_dataset(fr, n_frames: int, size_wh: tuple[int, int], depth_dtype: str):
    """/frames/depth (F, H, W), filled chunk by chunk as frames are read."""
    w, h = size_wh
    # Chunk per frame so a lazy read decompresses exactly one depth map; level 1 gzip with
    # shuffle compresses float16 depth nearly as well as level 9 at a fraction of the time.
    return fr.create_dataset(
        "depth",
        (n_frames, h, w),
        dtype=np.dtype(depth_dtype),
        chunks=(1, h, w),
        compression="gzip",
        compression_opts=1,
        shuffle=True,
    )


_FRAME_COLUMNS = ("name", "path", "path_right", "sha1", "group", "K", "T_c2w", "size_wh")
_PAIR_COLUMNS = ("idx", "T_0to1", "overlap", "gap", "group")


def _read_frames_and_pairs(
    trajectories, gaps, source_root: Path, depth_ds, min_overlap, desc: str, progress: bool
) -> tuple[dict, dict]:
    """Every frame's row (and depth chunk into ``depth_ds``, None without depth) and every pair's row,
    as column lists."""
    from tqdm import tqdm

    frames = {k: [] for k in _FRAME_COLUMNS}
    pairs = {k: [] for k in _PAIR_COLUMNS}
    jobs = [(t, i) for t in trajectories for i in range(len(t))]
    offset = 0
    with tqdm(total=len(jobs), desc=desc, unit="frame", disable=not progress) as bar:
        for frame_k, (traj, i, data_sha1, size, d, chunk) in enumerate(
            _prefetch(jobs, str(depth_ds.dtype) if depth_ds is not None else None)
        ):
            if i == 0:
                recent: dict[int, np.ndarray] = {}  # local frame index -> depth, for the next pairs' overlap
                offset = frame_k
            _append_frame(frames, traj, i, data_sha1, size, source_root)
            if depth_ds is not None:
                depth_ds.id.write_direct_chunk((frame_k, 0, 0), chunk, filter_mask=0)
                # Overlap uses the full-precision depth (float16 rounding moves points < 0.05 %).
                recent[i] = d
            _append_pairs_ending_at(
                pairs, traj, i, offset, gaps, recent if depth_ds is not None else None, min_overlap
            )
            for k in [k for k in recent if k <= i - max(gaps)]:
                del recent[k]
            bar.update(1)
    return frames, _sorted_pairs(pairs)


def _append_frame(frames: dict, traj: Trajectory, i: int, data_sha1: str, size, source_root: Path) -> None:
    rp = traj.image_right_paths[i] if traj.image_right_paths else None
    frames["name"].append(traj.frame_name(i))
    frames["path"].append(_rel(traj.image_paths[i], source_root))
    frames["path_right"].append(_rel(rp, source_root) if rp and str(rp) not in ("", ".") else "")
    frames["sha1"].append(data_sha1)
    frames["group"].append(traj.name)
    frames["K"].append(traj.K)
    frames["T_c2w"].append(traj.T_c2w[i])
    frames["size_wh"].append(size)


def _append_pairs_ending_at(
    pairs: dict, traj: Trajectory, i: int, offset: int, gaps, depth: dict | None, min_overlap
) -> None:
    """The pairs (i - g, i) of one trajectory; ``depth`` (local index -> map) gives their overlap."""
    for g in gaps:
        j0 = i - g
        if j0 < 0:
            continue
        T = relative_pose_0to1(traj.T_c2w[j0], traj.T_c2w[i])
        ov = np.nan
        if depth is not None:
            ov = overlap_fraction(depth[j0], depth[i], traj.K, traj.K, T, clean=True)
            if min_overlap is not None and ov < min_overlap:
                continue
        for key, value in zip(_PAIR_COLUMNS, ((offset + j0, offset + i), T, ov, g, traj.name)):
            pairs[key].append(value)


def _sorted_pairs(pairs: dict) -> dict:
    """Pairs were collected by their second frame; store them sorted by (idx0, idx1)."""
    order = sorted(range(len(pairs["idx"])), key=lambda k: pairs["idx"][k])
    return {key: [col[k] for k in order] for key, col in pairs.items()}


def _write_frames(fr, frames: dict) -> None:
    import h5py

    str_dt = h5py.string_dtype()
    for key in ("name", "path", "path_right", "sha1", "group"):
        fr.create_dataset(key, data=np.array(frames[key], dtype=object), dtype=str_dt)
    fr.create_dataset("K", data=np.asarray(frames["K"], dtype=np.float64).reshape(-1, 3, 3))
    fr.create_dataset("T_c2w", data=np.asarray(frames["T_c2w"], dtype=np.float64).reshape(-1, 4, 4))
    fr.create_dataset("size_wh", data=np.asarray(frames["size_wh"], dtype=np.int32).reshape(-1, 2))


def _write_pairs(pr, pairs: dict) -> None:
    import h5py

    pr.create_dataset("idx", data=np.asarray(pairs["idx"], dtype=np.int32).reshape(-1, 2))
    pr.create_dataset("T_0to1", data=np.asarray(pairs["T_0to1"], dtype=np.float64).reshape(-1, 4, 4))
    pr.create_dataset("overlap", data=np.asarray(pairs["overlap"], dtype=np.float32).reshape(-1))
    pr.create_dataset("gap", data=np.asarray(pairs["gap"], dtype=np.int32).reshape(-1))
    pr.create_dataset("group", data=np.array(pairs["group"], dtype=object), dtype=h5py.string_dtype())


def _content_sha1(frames: dict) -> str:
    """The hash must tell apart two datasets built with the same arguments (two "P000" folders),
    since later caches are named by it: fold in the image digests and the poses."""
    content = hashlib.sha1("\n".join(f"{n} {h}" for n, h in zip(frames["name"], frames["sha1"])).encode())
    content.update(np.ascontiguousarray(frames["T_c2w"], dtype=np.float64).tobytes())
    return content.hexdigest()


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------
@dataclass
class Pair:
    """One pair of a PairSet; images and depth are read on first access.

    K0, K1 (3, 3) f8; T_0to1 (4, 4) f8 with X_cam1 = T_0to1 @ X_cam0 (OpenCV axes);
    image0/1 (H, W, 3) uint8 RGB; depth0/1 (H, W) float32 metres NaN invalid, or None.
    """

    pairset: "PairSet"
    index: int
    idx0: int
    idx1: int
    name0: str
    name1: str
    K0: np.ndarray
    K1: np.ndarray
    T_0to1: np.ndarray
    overlap: float
    gap: int
    group: str

    @property
    def image0(self) -> np.ndarray:
        return self.pairset.image(self.idx0)

    @property
    def image1(self) -> np.ndarray:
        return self.pairset.image(self.idx1)

    @property
    def depth0(self) -> np.ndarray | None:
        return self.pairset.depth(self.idx0)

    @property
    def depth1(self) -> np.ndarray | None:
        return self.pairset.depth(self.idx1)

    @property
    def T_1to0(self) -> np.ndarray:
        return inv_T(self.T_0to1)


def _protocol_attrs(attrs) -> dict:
    """The pair set's PAIRSET_ATTRS (forestbench.protocols), those of no protocol where it has none."""
    out = no_protocol()
    if "protocol" in attrs:
        out.update({k: attrs[k] for k in PAIRSET_ATTRS if k in attrs})
        for key in ("protocol", "protocol_version", "protocol_hash"):
            out[key] = str(out[key])
        out["protocol_coverage"] = float(out["protocol_coverage"])
        out["protocol_pairs_total"] = int(out["protocol_pairs_total"])
    return out


def _read_str(ds) -> list[str]:
    return [s for s in ds.asstr()[()]]


class PairSet:
    """Read-only access to a pair-set file (``PairSet.open(path)``).

    Small arrays (names, poses, pairs) are loaded on open; depth maps are read per frame
    from the file and images from ``source_root``. Use as a context manager or call
    :meth:`close` to release the HDF5 handle.
    """

    def __init__(self, path: str | Path, source_root: str | Path | None = None):
        import h5py

        self.path = Path(path)
        if not self.path.is_file():
            raise InputError("pair set file not found (build one with `forestbench data build`)", self.path)
        try:
            self._h5 = h5py.File(self.path, "r")
        except OSError as exc:
            raise InputError(f"not a readable HDF5 file ({exc})", self.path) from None
        try:
            self._load(source_root)
        except BaseException:
            self._h5.close()
            raise

    @classmethod
    def open(cls, path: str | Path, source_root: str | Path | None = None) -> "PairSet":
        """Open a pair set read-only; validates kind and schema_version (SchemaError otherwise)."""
        return cls(path, source_root)

    def _load(self, source_root) -> None:
        h5 = self._h5
        try:
            self.config = check_header(h5, self.path, KIND, SCHEMA_VERSION)
        except SchemaError:
            same_kind = str(h5.attrs.get("kind", "")) == KIND  # then the version differs
            command = rebuild_command(h5, self.path) if same_kind else None
            if command is None:
                raise
            raise SchemaError(
                f"{self.path}: {KIND} schema_version {h5.attrs.get('schema_version')} but this "
                f"forestbench reads version {SCHEMA_VERSION}; rebuild it (the file was not modified) "
                f"with: {command}"
            ) from None
        for key in ("frames/name", "frames/path", "frames/K", "frames/T_c2w", "pairs/idx", "pairs/T_0to1"):
            if key not in h5:
                raise SchemaError(
                    f"{self.path}: dataset /{key} missing; the file is incomplete or not a pair set"
                )
        self.config_hash = str(h5.attrs["config_hash"])
        self.dataset = str(h5.attrs.get("dataset", ""))
        self.protocol = _protocol_attrs(h5.attrs)
        stored_root = Path(str(h5.attrs.get("source_root", "")))
        self.source_root = Path(source_root).resolve() if source_root is not None else stored_root
        fr, pr = h5["frames"], h5["pairs"]
        self.frame_names = _read_str(fr["name"])
        self.frame_paths = _read_str(fr["path"])
        self.frame_paths_right = (
            _read_str(fr["path_right"]) if "path_right" in fr else [""] * len(self.frame_names)
        )
        for rel in (*self.frame_paths, *self.frame_paths_right):
            _check_stored_path(rel, str(self.path))
        self.frame_sha1 = _read_str(fr["sha1"])
        self.frame_groups = _read_str(fr["group"])
        self.K = fr["K"][()]
        self.T_c2w = fr["T_c2w"][()]
        self.size_wh = fr["size_wh"][()]
        self._depth_info = (fr["depth"].dtype, fr["depth"].shape) if "depth" in fr else None
        self._pid = os.getpid()
        self.pair_frames = pr["idx"][()].astype(np.int64)
        self.T_0to1 = pr["T_0to1"][()]
        self.overlap = pr["overlap"][()]
        self.gap = pr["gap"][()]
        self.pair_groups = _read_str(pr["group"])

    # -- container -----------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.pair_frames)

    def __getitem__(self, i: int) -> Pair:
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"pair {i} out of range for {n} pairs")
        i = int(i) % n
        a, b = (int(x) for x in self.pair_frames[i])
        return Pair(
            self,
            i,
            a,
            b,
            self.frame_names[a],
            self.frame_names[b],
            self.K[a],
            self.K[b],
            self.T_0to1[i],
            float(self.overlap[i]),
            int(self.gap[i]),
            self.pair_groups[i],
        )

    def __iter__(self):
        return (self[i] for i in range(len(self)))

    def __enter__(self) -> "PairSet":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if getattr(self, "_h5", None) is not None:
            self._h5.close()
            self._h5 = None

    def _file(self):
        """The open HDF5 handle, reopened after a fork or unpickling (DataLoader workers)."""
        import h5py

        if self._h5 is None or self._pid != os.getpid():
            self._h5 = h5py.File(self.path, "r")
            self._pid = os.getpid()
        return self._h5

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_h5"] = None
        state.pop("_label_caches", None)
        return state

    def __repr__(self) -> str:
        return (
            f"PairSet({str(self.path)!r}, dataset={self.dataset!r}, frames={self.num_frames}, "
            f"pairs={len(self)}, depth={self.has_depth})"
        )

    # -- frames --------------------------------------------------------------------------------
    @property
    def num_frames(self) -> int:
        return len(self.frame_names)

    @property
    def has_depth(self) -> bool:
        return self._depth_info is not None

    @property
    def groups(self) -> list[str]:
        """Distinct pair groups in file order."""
        return list(dict.fromkeys(self.pair_groups))

    def image_path(self, frame_idx: int) -> Path:
        return self.source_root / self.frame_paths[frame_idx]

    def image(self, frame_idx: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB of a frame, read from source_root."""
        p = self.image_path(frame_idx)
        if not p.is_file():
            raise InputError(
                f"image of frame {self.frame_names[frame_idx]!r} missing; if the dataset moved, "
                f"open the pair set with source_root=NEW_ROOT",
                p,
            )
        return read_image(p)

    def image_right(self, frame_idx: int) -> np.ndarray | None:
        rel = self.frame_paths_right[frame_idx]
        return read_image(self.source_root / rel) if rel else None

    def depth(self, frame_idx: int) -> np.ndarray | None:
        """(H, W) float32 metres with NaN invalid, or None when the pair set has no depth."""
        if self._depth_info is None:
            return None
        return self._file()["frames/depth"][int(frame_idx)].astype(DEPTH_DTYPE)

    def depth_stored(self, frame_idx: int) -> np.ndarray | None:
        """A frame's depth in its stored dtype (float16 or float32): :meth:`depth` before the cast.

        For readers that only sample it in float64 (the labels and metrics): the same numbers
        without converting the whole map. Read-only helper; None without depth.
        """
        if self._depth_info is None:
            return None
        return self._file()["frames/depth"][int(frame_idx)]

    def view(self, frame_idx: int, *, with_right: bool = True) -> View:
        """What a baseline consumes for one frame (image, K, depth, image_right, name)."""
        frame_idx = int(frame_idx)
        return View(
            image=self.image(frame_idx),
            K=self.K[frame_idx].copy(),
            depth=self.depth(frame_idx),
            image_right=self.image_right(frame_idx) if with_right else None,
            name=self.frame_names[frame_idx],
        )

    def verify(self, progress: bool = False) -> None:
        """Check every image's sha1 against the stored one; InputError on the first mismatch."""
        from tqdm import tqdm

        for k in tqdm(range(self.num_frames), desc="verify", disable=not progress):
            p = self.image_path(k)
            try:
                digest = hashlib.sha1(p.read_bytes()).hexdigest()
            except FileNotFoundError:
                raise InputError(f"image of frame {self.frame_names[k]!r} missing", p) from None
            if digest != self.frame_sha1[k]:
                raise InputError(
                    f"sha1 {digest} differs from the pair set's {self.frame_sha1[k]} "
                    f"(the file changed since the build)",
                    p,
                )

    def info(self) -> dict[str, Any]:
        """Summary for `forestbench data info`."""
        ov = self.overlap[np.isfinite(self.overlap)]
        return {
            "path": str(self.path),
            "dataset": self.dataset,
            "frames": self.num_frames,
            "pairs": len(self),
            "schema_version": SCHEMA_VERSION,
            "config_hash": self.config_hash,
            "source_root": str(self.source_root),
            "depth": self.has_depth,
            "depth_dtype": str(self._depth_info[0]) if self._depth_info is not None else None,
            "groups": {g: int(sum(1 for x in self.pair_groups if x == g)) for g in self.groups},
            "gaps": sorted({int(g) for g in self.gap}),
            "overlap_mean": float(ov.mean()) if len(ov) else None,
            "stereo": any(self.frame_paths_right),
            **self.protocol,
            "config": self.config,
        }

    # -- labels --------------------------------------------------------------------------------
    def label(
        self,
        i: int,
        kpts0,
        kpts1,
        *,
        cache_key: str | None = None,
        cache_path: str | Path | None = None,
        **label_conf,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Depth-projected, colour-filtered labels of pair i (see loaders/labels.py).

        kpts0 (N0, 2), kpts1 (N1, 2) pixels. Returns (matches0 (N0,), matches1 (N1,)) int64 with
        -1 unmatched and -2 ignored. ``label_conf`` overrides default_conf. With
        ``cache_key`` (the extractor config hash) the result is cached in the sidecar
        ``<pairset>.labels.h5`` (or ``cache_path``); an entry is reused only when the
        keypoints and label parameters are byte-identical.
        """
        unknown = set(label_conf) - set(default_conf)
        if unknown:
            raise ConfigError(f"unknown label parameter(s) {sorted(unknown)}; valid: {sorted(default_conf)}")
        conf = {**default_conf, **label_conf}
        if self._depth_info is None:
            raise ForestbenchError(
                f"{self.path}: pair set has no depth ({self.dataset}); depth labels are "
                f"unavailable, use pose-only (epipolar) metrics"
            )
        kpts0 = np.ascontiguousarray(kpts0, dtype=np.float32).reshape(-1, 2)
        kpts1 = np.ascontiguousarray(kpts1, dtype=np.float32).reshape(-1, 2)
        entry_key = None
        if cache_key is not None:
            entry_key = hashlib.sha1(
                kpts0.tobytes() + b"|" + kpts1.tobytes() + b"|" + canonical_json(conf).encode()
            ).hexdigest()
            hit = self._labels_cache(cache_path).get(cache_key, i, entry_key)
            if hit is not None:
                return hit
        p = self[i]
        need_rgb = conf["colour_th"] is not None
        m0, m1 = label_depth(
            kpts0,
            kpts1,
            p.depth0,
            p.depth1,
            p.K0,
            p.K1,
            p.T_0to1,
            image0=p.image0 if need_rgb else None,
            image1=p.image1 if need_rgb else None,
            pos_th_px=conf["pos_th_px"],
            neg_th_px=conf["neg_th_px"],
            occlusion=conf["occlusion"],
            occlusion_rel_tol=conf["occlusion_rel_tol"],
            colour_th=conf["colour_th"],
        )
        if cache_key is not None:
            self._labels_cache(cache_path).put(cache_key, i, entry_key, m0, m1)
        return m0, m1

    def _labels_cache(self, cache_path) -> "LabelCache":
        path = (
            Path(cache_path) if cache_path is not None else self.path.with_name(self.path.name + ".labels.h5")
        )
        caches = self.__dict__.setdefault("_label_caches", {})
        if path not in caches:
            caches[path] = LabelCache(path, self.config_hash)
        return caches[path]


class LabelCache:
    """Sidecar HDF5 of labels: ``/<cache_key>/<pair_idx>/{matches0, matches1}`` attrs entry_key, done.

    Bound to one pair set by its config hash; a sidecar of another pair set is refused.
    Each entry is opened, written and closed per call, so a crash loses at most that entry.
    """

    def __init__(self, path: Path, pairset_hash: str):
        self.path = Path(path)
        self.pairset_hash = pairset_hash

    def _open(self, mode: str):
        import h5py

        h5 = h5py.File(self.path, mode)
        if "kind" not in h5.attrs:
            if mode == "r":
                h5.close()
                return None
            write_header(h5, LABELS_KIND, LABELS_SCHEMA_VERSION, {"pairset_config_hash": self.pairset_hash})
        else:
            conf = check_header(h5, self.path, LABELS_KIND, LABELS_SCHEMA_VERSION)
            if conf.get("pairset_config_hash") != self.pairset_hash:
                h5.close()
                raise SchemaError(
                    f"{self.path}: label cache belongs to pair set {conf.get('pairset_config_hash')}, "
                    f"not {self.pairset_hash}; delete it (it is recomputed on demand)"
                )
        return h5

    def get(self, cache_key: str, pair_idx: int, entry_key: str):
        if not self.path.is_file():
            return None
        h5 = self._open("r")
        if h5 is None:
            return None
        with h5:
            g = h5.get(f"{cache_key}/{pair_idx}")
            if g is None or not g.attrs.get("done", False) or str(g.attrs.get("entry_key")) != entry_key:
                return None
            return g["matches0"][()].astype(np.int64), g["matches1"][()].astype(np.int64)

    def put(self, cache_key: str, pair_idx: int, entry_key: str, m0: np.ndarray, m1: np.ndarray) -> None:
        with self._open("a") as h5:
            name = f"{cache_key}/{pair_idx}"
            if name in h5:
                del h5[name]
            g = h5.create_group(name)
            g.create_dataset("matches0", data=np.asarray(m0, dtype=np.int64))
            g.create_dataset("matches1", data=np.asarray(m1, dtype=np.int64))
            g.attrs["entry_key"] = entry_key
            g.attrs["done"] = True


__all__ = [
    "Pair",
    "PairSet",
    "LabelCache",
    "build_pairset",
    "overlap_fraction",
    "pair_gaps",
    "default_conf",
    "SCHEMA_VERSION",
]
