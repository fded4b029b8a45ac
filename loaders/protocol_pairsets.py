"""A protocol's pair set: find its camera-trajectories in a download, check they are complete, build.

``forestbench data build tartanair|finnforest ROOT --protocol NAME --out X.h5`` runs
:func:`build_protocol_pairset`. It builds exactly the protocol (forestbench.protocols): every camera of
every trajectory as its own camera-trajectory, named ``<trajectory>/<camera>`` in each frame's name and
group (``seasonsforest/Easy/P007/left/000123``), so left and right are never paired and intervals resample
camera-trajectories; frames are those the protocol lists, whatever else the download holds.

A frame is *present* when its image, its pose line and (when the download has depth) its depth map are
there. :func:`scan_download` finds what is present without reading any image; a download missing a
trajectory, a camera or a frame range is refused in one line naming every gap, unless ``allow_partial``:
then the pair set holds the consecutive pairs whose two frames are present and records the coverage
(pairs present / pairs of the protocol). The pair set's root attrs (``protocol``, ``protocol_version``,
``protocol_hash``, ``protocol_coverage``, ``protocol_pairs_total``) and its build config say which
protocol it is; the hash is that of the protocol's canonical pair list, not of the pairs present.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from forestbench.core.errors import CacheExistsError, ConfigError, InputError
from forestbench.protocols import Protocol, get_protocol

from .finnforest import CAMERA_FOLDERS, read_gt_file, read_sequence, sequence_dirs
from .frames import Trajectory, read_pose_file
from .pairset_build import build_pairset
from .tartanair import read_trajectory, trajectory_dirs

logger = logging.getLogger(__name__)

_FINN_IMAGE_EXT = (".png", ".jpg", ".jpeg")


@dataclass
class CameraTrajectory:
    """What a download holds of one camera-trajectory of a protocol.

    present: (frames,) bool, frame i (0-based) is there; ``frames`` is the protocol's count, or the
    download's pose lines for a full-length ("all") trajectory (0 when such a one is absent).
    """

    trajectory: str  # "seasonsforest/Easy/P007" or "S01_13Hz"
    camera: str  # "left" | "right"
    folder: Path | None  # the trajectory or sequence folder; None when the download lacks it
    present: np.ndarray
    problem: str = ""  # why none of it is readable ("no pose_right.txt", ...), "" otherwise
    length_known: bool = True  # False for a full-length trajectory the download lacks

    @property
    def name(self) -> str:
        """``<trajectory>/<camera>``: its group in the pair set."""
        return f"{self.trajectory}/{self.camera}"

    @property
    def frames(self) -> int:
        return len(self.present)

    @property
    def pairs_total(self) -> int:
        return max(self.frames - 1, 0)

    @property
    def pairs_present(self) -> int:
        return int(np.count_nonzero(self.present[:-1] & self.present[1:]))

    def segments(self) -> list[range]:
        """Runs of consecutive present frames that hold at least one pair."""
        edges = np.flatnonzero(np.diff(np.concatenate([[0], self.present.astype(np.int8), [0]])))
        return [range(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2]) if b - a >= 2]

    def missing_ranges(self) -> list[tuple[int, int]]:
        """(first, last) frame of every run of absent frames, inclusive."""
        edges = np.flatnonzero(np.diff(np.concatenate([[0], (~self.present).astype(np.int8), [0]])))
        return [(int(a), int(b) - 1) for a, b in zip(edges[::2], edges[1::2])]


@dataclass
class Download:
    """What a dataset root holds of a protocol (:func:`scan_download`)."""

    protocol: Protocol
    root: Path
    items: list[CameraTrajectory]  # in the protocol's canonical order
    with_depth: bool  # the download has depth; a frame then needs its depth map too

    @property
    def pairs_total(self) -> int:
        return sum(it.pairs_total for it in self.items)

    @property
    def pairs_present(self) -> int:
        return sum(it.pairs_present for it in self.items)

    @property
    def coverage(self) -> float:
        """Pairs present / pairs of the protocol (1.0 = complete)."""
        return self.pairs_present / self.pairs_total if self.pairs_total else 0.0

    @property
    def complete(self) -> bool:
        return all(it.length_known and it.present.all() for it in self.items)

    def frame_counts(self) -> dict[str, int]:
        """{camera-trajectory: frames} of the full-length trajectories, from the download's pose files."""
        return {it.name: it.frames for it in self.items if self.protocol.trajectories[it.trajectory] is None}

    def gaps(self) -> list[str]:
        """What the download lacks: a trajectory, a camera (with why) or frame ranges, one item each."""
        out, seen = [], set()
        for it in self.items:
            if it.folder is None:
                if it.trajectory not in seen:
                    out.append(f"{it.trajectory} (the whole trajectory)")
                    seen.add(it.trajectory)
            elif it.problem:
                out.append(f"{it.name} ({it.problem})")
            elif not it.present.all():
                ranges = [f"{a:06d}" if a == b else f"{a:06d}-{b:06d}" for a, b in it.missing_ranges()]
                out.append(f"{it.name} frames {', '.join(ranges)}")
        return out


# --------------------------------------------------------------------------------------------
# Finding what is there (no image is read)
# --------------------------------------------------------------------------------------------
def _absent(trajectory: str, camera: str, n: int | None, folder=None, problem: str = "") -> CameraTrajectory:
    return CameraTrajectory(trajectory, camera, folder, np.zeros(n or 0, bool), problem, n is not None)


def _listing(folder: Path) -> set[str]:
    return set(os.listdir(folder))


def _scan_tartanair_camera(traj: str, cam: str, folder: Path | None, n: int | None, with_depth: bool):
    if folder is None:
        return _absent(traj, cam, n)
    pose, images, depth = folder / f"pose_{cam}.txt", folder / f"image_{cam}", folder / f"depth_{cam}"
    for path, what in (
        (pose, f"camera missing: no pose_{cam}.txt"),
        (images, f"camera missing: no image_{cam}/"),
    ):
        if not path.exists():
            return _absent(traj, cam, n, folder, what)
    if with_depth and not depth.is_dir():
        return _absent(traj, cam, n, folder, f"no depth_{cam}/ while other trajectories have depth")
    n_pose = len(read_pose_file(pose))
    frames = n_pose if n is None else n
    names = _listing(images)
    present = np.array([i < n_pose and f"{i:06d}_{cam}.png" in names for i in range(frames)], bool)
    if with_depth:
        depths = _listing(depth)
        present &= np.array([f"{i:06d}_{cam}_depth.npy" in depths for i in range(frames)], bool)
    return CameraTrajectory(traj, cam, folder, present)


def _scan_tartanair(protocol: Protocol, root: Path) -> tuple[list[CameraTrajectory], bool]:
    dirs = trajectory_dirs(root)
    found = [dirs[t] for t in protocol.trajectories if t in dirs]
    with_depth = any((d / f"depth_{c}").is_dir() for d in found for c in protocol.cameras)
    items = [
        _scan_tartanair_camera(t, c, dirs.get(t), n, with_depth)
        for t, n in protocol.trajectories.items()
        for c in protocol.cameras
    ]
    return items, with_depth


def _scan_finnforest_camera(seq: str, cam: str, folder: Path | None, n: int | None) -> CameraTrajectory:
    if folder is None:
        return _absent(seq, cam, n)
    image_dirs = sorted(p for p in folder.glob(CAMERA_FOLDERS[cam] + "*") if p.is_dir())
    gt = sorted(folder.glob("GT_*.txt"))
    yaml = sorted(folder.glob("stereoParam_cam23*.[yY][aA][mM][lL]"))
    for hits, what in (
        (image_dirs, f"camera missing: no {CAMERA_FOLDERS[cam]}*/ folder"),
        (yaml, "no stereoParam_cam23.YAML"),
    ):
        if not hits:
            return _absent(seq, cam, n, folder, what)
    n_gt = len(read_gt_file(gt[0]))
    frames = n_gt if n is None else n
    stems = {p.stem for p in image_dirs[0].iterdir() if p.suffix.lower() in _FINN_IMAGE_EXT}
    present = np.array([i < n_gt and f"{i:06d}" in stems for i in range(frames)], bool)
    return CameraTrajectory(seq, cam, folder, present)


def scan_download(protocol: Protocol | str, root: str | Path) -> Download:
    """What ``root`` holds of ``protocol``'s frames (file names and pose/GT line counts only)."""
    p = get_protocol(protocol) if isinstance(protocol, str) else protocol
    root = Path(root)
    if p.dataset == "tartanair":
        items, with_depth = _scan_tartanair(p, root)
    else:
        seqs = sequence_dirs(root)
        items = [
            _scan_finnforest_camera(s, c, seqs.get(s), n)
            for s, n in p.trajectories.items()
            for c in p.cameras
        ]
        with_depth = False
    return Download(p, root, items, with_depth)


# --------------------------------------------------------------------------------------------
# Building
# --------------------------------------------------------------------------------------------
def _check_download(dl: Download, allow_partial: bool) -> None:
    p, gaps = dl.protocol, dl.gaps()
    unknown = sorted({it.trajectory for it in dl.items if not it.length_known})
    where = f"{dl.root}: the download lacks part of protocol {p.name} v{p.version}: {'; '.join(gaps)}"
    if unknown:
        raise InputError(
            f"{where}; {', '.join(unknown)} has no length in the protocol (every frame of the download), so "
            f"no coverage can be computed without it, even with --allow-partial"
        )
    if not dl.complete and not allow_partial:
        raise InputError(
            f"{where}; {dl.pairs_present:,} of {dl.pairs_total:,} pairs present ({dl.coverage:.1%}); "
            f"pass --allow-partial to build what is there (the pair set records its coverage)"
        )
    if dl.pairs_present == 0:
        raise InputError(f"{where}; no pair of it is present (expected {p.dataset} folders under the root)")
    if not dl.complete:
        logger.warning(
            "%s: building %s from a partial download, %d of %d pairs (coverage %.4f); missing: %s",
            dl.root,
            p.name,
            dl.pairs_present,
            dl.pairs_total,
            dl.coverage,
            "; ".join(gaps),
        )


def _read(dl: Download) -> list[Trajectory]:
    """One Trajectory per run of present frames, named by its camera-trajectory (frame ids unchanged)."""
    trajs = []
    for it in dl.items:
        for frames in it.segments():
            if dl.protocol.dataset == "tartanair":
                t = read_trajectory(it.folder, it.camera, frames=frames)
            else:
                t = read_sequence(it.folder, it.camera, frames=frames)
            trajs.append(dataclasses.replace(t, name=it.name))
    return trajs


def _check_intrinsics(p: Protocol, trajs: list[Trajectory]) -> None:
    """One warning line per sequence whose K is farther than the protocol's tolerance from its intrinsics."""
    if p.intrinsics is None:
        return
    k = p.intrinsics
    want = np.array([k["fx"], k["fy"], k["cx"], k["cy"]])
    warned = set()
    for t in trajs:
        got = np.array([t.K[0, 0], t.K[1, 1], t.K[0, 2], t.K[1, 2]])
        off = float(np.abs(got - want).max())
        if off > p.intrinsics_tol_px and t.name not in warned:
            warned.add(t.name)
            logger.warning(
                "%s: the calibration's %s K (fx %.4f fy %.4f cx %.4f cy %.4f) differs from protocol %s's "
                "(fx %.4f fy %.4f cx %.4f cy %.4f) by up to %.3f px (> %.1f px); the pair set keeps the "
                "calibration's",
                t.root,
                t.camera,
                *got,
                p.name,
                *want,
                off,
                p.intrinsics_tol_px,
            )


def build_protocol_pairset(
    root: str | Path,
    out: str | Path,
    protocol: Protocol | str,
    *,
    allow_partial: bool = False,
    depth_dtype: str = "float16",
    overwrite: bool = False,
    progress: bool = True,
    threads: int | None = None,
) -> Path:
    """Build the pair set of ``protocol`` from the download under ``root``; returns ``out``.

    InputError (one line naming every missing trajectory, camera or frame range) for an incomplete
    download unless ``allow_partial``; CacheExistsError for an existing ``out`` without ``overwrite``.
    """
    p = get_protocol(protocol) if isinstance(protocol, str) else protocol
    if p.pairing != "consecutive":
        raise ConfigError(f"protocol {p.name}: pairing {p.pairing!r} is not one this builder knows")
    root = Path(root)
    if Path(out).exists() and not overwrite:
        raise CacheExistsError(f"{out} exists; pass --overwrite to replace it")
    dl = scan_download(p, root)
    _check_download(dl, allow_partial)
    trajs = _read(dl)
    _check_intrinsics(p, trajs)
    counts = dl.frame_counts()
    attrs = p.pairset_attrs(dl.coverage, counts)
    config = {
        "protocol": {
            **attrs,
            "test_frames": p.test_frames,
            "cameras": list(p.cameras),
            "pairing": p.pairing,
            "ransac_th_px": p.ransac_th_px,
            "max_keypoints": p.max_keypoints,
            "max_keypoints_by_baseline": p.max_keypoints_by_baseline,
            "frame_counts": counts,
        },
        "allow_partial": bool(allow_partial),
        "missing": dl.gaps(),
        "camera_trajectories": [it.name for it in dl.items if it.pairs_present],
        "stride": 1,
        "max_gap": None,
    }
    built = build_pairset(
        trajs,
        out,
        dataset=p.dataset,
        source_root=root,
        config=config,
        depth_dtype=depth_dtype,
        overwrite=overwrite,
        progress=progress,
        threads=threads,
        attrs=attrs,
    )
    logger.info(
        "%s: protocol %s v%s, %d of %d pairs (coverage %.4f), hash %s",
        out,
        p.name,
        p.version,
        dl.pairs_present,
        dl.pairs_total,
        dl.coverage,
        attrs["protocol_hash"],
    )
    return built


def check_pairset_protocol(ps, name: str, key: str) -> None:
    """That the open PairSet ``ps`` was built with protocol ``name`` (its current version): ConfigError
    naming ``key``, the file and the command that builds it otherwise; a partial one is warned about."""
    p = get_protocol(name)
    got = ps.protocol
    build = f"`forestbench data build {p.dataset} ROOT --protocol {p.name} --out"
    if got["protocol"] != p.name:
        built = f"protocol {got['protocol']}" if got["protocol"] else "no protocol"
        raise ConfigError(
            f"{key}: {ps.path} was built with {built}, not {p.name}; build one with {build} NEW.h5` "
            f"and set {key} to it"
        )
    if not p.has_all_frames and got["protocol_hash"] != p.protocol_hash():
        raise ConfigError(
            f"{key}: {ps.path} holds version {got['protocol_version']} of protocol {p.name}, whose pair "
            f"list differs from this forestbench's version {p.version}; rebuild it with "
            f"{build} {ps.path} --overwrite`"
        )
    if got["protocol_coverage"] < 1.0:
        logger.warning(
            "%s: %s holds %.1f %% of protocol %s's pairs (built with --allow-partial)",
            key,
            ps.path,
            100.0 * got["protocol_coverage"],
            p.name,
        )


__all__ = [
    "CameraTrajectory",
    "Download",
    "build_protocol_pairset",
    "check_pairset_protocol",
    "scan_download",
]
