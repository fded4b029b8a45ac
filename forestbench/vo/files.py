"""VO files: estimates in the format of their sequence, timings, ground truth (figures: .plots).

An estimate keeps the format and axes of its sequence's own ground truth, so it can be
compared with that file directly:

* TartanAir layout (real or synthetic): ``EST.txt`` TartanAir rows ``tx ty tz qx qy qz qw``
  in NED, plus ``EST_tum.txt`` (TUM, ``t = i / 10 Hz``: TartanAir v1 has no timestamps);
* FinnForest: ``EST.txt`` in TUM rows ``t tx ty tz qx qy qz qw`` with the sequence's own
  times (``times_XX.txt``), in GT_XX.txt's axes (OpenCV camera axes, camera-to-world).

``EST_timing.json`` holds the per-frame times of either and the torch/OpenCV threads it ran with.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from forestbench.core.conventions import T_to_pose7, cv_to_ned, ned_to_cv, pose7_to_T
from forestbench.loaders.sequence import sequence_format

from ..metrics.trajectory import evaluate_timed, read_timed_pose_file
from ..run.provenance import threads_used
from .sequences import read_sequence

logger = logging.getLogger(__name__)

#: Frame rate assumed for TUM timestamps of sequences without their own (TartanAir v1).
DEFAULT_RATE_HZ = 10.0


def write_tartanair(path: str | Path, T_c2w: np.ndarray) -> Path:
    """Write poses (N, 4, 4) as TartanAir rows ``tx ty tz qx qy qz qw``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, T_to_pose7(T_c2w), fmt="%.9e")
    return path


def write_tum(
    path: str | Path,
    T_c2w: np.ndarray,
    rate_hz: float = DEFAULT_RATE_HZ,
    timestamps: np.ndarray | None = None,
) -> Path:
    """Write a TUM file (``t tx ty tz qx qy qz qw``) with evo; times ``timestamps`` or ``i / rate_hz``."""
    from evo.core.trajectory import PoseTrajectory3D
    from evo.tools import file_interface

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    t = np.arange(len(T_c2w)) / rate_hz if timestamps is None else np.asarray(timestamps, dtype=np.float64)
    traj = PoseTrajectory3D(poses_se3=list(np.asarray(T_c2w, dtype=np.float64)), timestamps=t)
    file_interface.write_tum_trajectory_file(str(path), traj)
    return path


def tum_path_for(est_path: str | Path) -> Path:
    p = Path(est_path)
    return p.with_name(p.stem + "_tum.txt")


def timing_path_for(est_path: str | Path) -> Path:
    p = Path(est_path)
    return p.with_name(p.stem + "_timing.json")


def has_own_times(seq) -> bool:
    """Whether estimates of ``seq`` are TUM files on the sequence's clock (FinnForest)."""
    return getattr(seq, "dataset", "") == "finnforest"


def to_native(seq, T_c2w_ned: np.ndarray) -> np.ndarray:
    """NED poses in the axes of the sequence's own ground-truth file (OpenCV axes for FinnForest)."""
    return ned_to_cv(T_c2w_ned) if has_own_times(seq) else np.asarray(T_c2w_ned, dtype=np.float64)


def sequence_times(seq) -> np.ndarray:
    """The sequence's timestamps (s), or ``i / DEFAULT_RATE_HZ`` without them (FinnForest: a warning)."""
    if seq.timestamps is not None:
        return np.asarray(seq.timestamps, dtype=np.float64)
    if has_own_times(seq):
        logger.warning("%s: no times_*.txt; TUM times are frame index / %g Hz", seq.root, DEFAULT_RATE_HZ)
    return np.arange(len(seq)) / DEFAULT_RATE_HZ


def write_run(est_path: str | Path, T_c2w_ned: np.ndarray, timings, seq=None) -> dict:
    """Write the estimate in its sequence's format (module docstring) and EST_timing.json; return their paths.

    Without ``seq`` the TartanAir-layout files are written.
    """
    files = {}
    if seq is not None and has_own_times(seq):
        files["tum"] = str(write_tum(est_path, to_native(seq, T_c2w_ned), timestamps=sequence_times(seq)))
    else:
        files["tartanair"] = str(write_tartanair(est_path, T_c2w_ned))
        files["tum"] = str(write_tum(tum_path_for(est_path), T_c2w_ned))
    with open(timing_path_for(est_path), "w") as f:  # threads: what computed it (runs.parquet's threads)
        json.dump({**timings.to_dict(), "threads": threads_used()}, f)
    files["timing"] = str(timing_path_for(est_path))
    return files


def read_estimate(est_path: str | Path, seq) -> np.ndarray:
    """An estimate written by :func:`write_run` for ``seq``, back as T_c2w_ned (N, 4, 4)."""
    pose7, _ = read_timed_pose_file(est_path)
    T = pose7_to_T(pose7)
    return cv_to_ned(T) if has_own_times(seq) else T


def read_ground_truth(gt: str | Path, camera: str = "left") -> tuple[np.ndarray, np.ndarray | None]:
    """(pose7 (N, 7), times (N,) or None) of a pose file or of a sequence folder.

    A folder is read with the loaders (any layout), its poses in the axes of its own
    ground-truth file and with its own timestamps (FinnForest), as :func:`write_run` writes
    estimates. A file: TartanAir 7 columns or TUM 8 columns.
    """
    if Path(gt).is_dir():
        seq = read_sequence(gt, camera)
        return T_to_pose7(to_native(seq, seq.T_c2w_ned)), seq.timestamps if has_own_times(seq) else None
    return read_timed_pose_file(gt)


def ground_truth_axes(gt: str | Path, times: np.ndarray | None) -> str | None:
    """The axes :func:`read_ground_truth` returned the poses of ``gt`` in (``times``: the times it
    returned): "ned" (a TartanAir-layout folder or 7-column file), "opencv" (a FinnForest folder)
    or None (a TUM file: axes unknown)."""
    if Path(gt).is_dir():
        return "opencv" if sequence_format(gt) == "finnforest" else "ned"
    return "ned" if times is None else None


def evaluate_paths(gt: str | Path, est: str | Path, camera: str = "left", **kwargs):
    """Metrics of an estimate file against a pose file or sequence folder; pairs associated by
    time when both carry timestamps (``forestbench.metrics.trajectory.evaluate_timed``)."""
    gt7, gt_t = read_ground_truth(gt, camera)
    est7, est_t = read_timed_pose_file(est)
    return evaluate_timed(gt7, gt_t, est7, est_t, gt_name=str(gt), est_name=str(est), **kwargs)
