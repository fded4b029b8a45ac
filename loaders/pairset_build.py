"""Building a pair set (:func:`build_pairset`): frames read, hashed and checked by a few threads,
depth compressed into the file, pairs within each trajectory with their overlap, written atomically.

The schema is in pairset.py, beside its reader.
"""

from __future__ import annotations

import hashlib
import logging
import os
import zlib
from pathlib import Path
from typing import Sequence

import numpy as np

from forestbench.core.cache import atomic_path, write_header
from forestbench.core.conventions import relative_pose_0to1
from forestbench.core.errors import ConfigError, InputError

from .frames import Trajectory, read_depth, read_image
from .labels import _reproject_depth, clean_depth
from .pairset import DEPTH_DTYPES, KIND, SCHEMA_VERSION

logger = logging.getLogger(__name__)

#: Overlap is evaluated on every OVERLAP_STEP_PX-th pixel of frame 0 (both axes).
OVERLAP_STEP_PX = 8
#: Relative depth tolerance of the occlusion check used for overlap.
OVERLAP_OCCLUSION_TOL = 0.1
#: Worker threads reading, hashing and compressing frames during a build.
BUILD_THREADS = 2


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
    threads: int | None = None,
    attrs: dict | None = None,
) -> Path:
    """Write a pair set from trajectories (all frames of each; pairs within a trajectory only).

    Pairs are (i, i+g) for every frame i and every gap g of :func:`pair_gaps`; with depth,
    pairs whose overlap is below ``min_overlap`` are dropped. ``config`` (the caller's
    build arguments) is stored with the file and hashed. The file appears only when
    complete; an existing ``out`` is refused unless ``overwrite``. Frame paths are stored
    relative to ``source_root`` as given (symlinks inside it are kept, see :func:`_rel`).
    threads: the threads reading, hashing and compressing frames (None: BUILD_THREADS, at most the
    cores); they change no byte of the file. ``attrs``: more root attrs (a protocol's,
    forestbench.protocols.PAIRSET_ATTRS).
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
            trajectories,
            gaps,
            source_root,
            depth_ds,
            min_overlap,
            f"pair set {Path(out).name}",
            progress,
            threads,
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
    trajectories, gaps, source_root: Path, depth_ds, min_overlap, desc: str, progress: bool, threads=None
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
            _prefetch(jobs, str(depth_ds.dtype) if depth_ds is not None else None, workers=threads)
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


__all__ = ["build_pairset", "overlap_fraction", "pair_gaps", "OVERLAP_STEP_PX", "OVERLAP_OCCLUSION_TOL"]
