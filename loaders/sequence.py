"""One reader for every sequence the loaders know, whatever its layout.

* a TartanAir-layout trajectory folder (``image_left/``, ``pose_left.txt``, ``depth_left/``
  optional): real TartanAir, or a synthetic forest (the same layout plus ``synth.json``);
* a FinnForest sequence folder (``GT_XX.txt``, ``images_cam2_*/``, ``stereoParam_cam23.YAML``).

:func:`read_any_sequence` picks the loader from the folder's files and returns its
:class:`~loaders.frames.Trajectory` with ``dataset`` set; visual odometry and the VO matrix
read sequences through it, so there is one parser per layout.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from forestbench.core.errors import InputError

from .finnforest import read_sequence as read_finnforest_sequence
from .frames import Trajectory
from .tartanair import is_trajectory_dir, read_trajectory, trajectory_K

#: Layouts read_any_sequence recognises (Trajectory.dataset).
FORMATS = ("tartanair", "synthetic", "finnforest")
#: FinnForest's camera numbers: cam2 is the left camera, cam3 the right one.
FINNFOREST_CAMERAS = {
    "2": "left",
    "cam2": "left",
    "left": "left",
    "3": "right",
    "cam3": "right",
    "right": "right",
}


def sequence_format(seq_dir: str | Path) -> str:
    """ "finnforest" (a GT_*.txt), "synthetic" (TartanAir layout with synth.json) or "tartanair"."""
    seq = Path(seq_dir)
    if not seq.is_dir():
        raise InputError("sequence folder not found", seq)
    if any(seq.glob("GT_*.txt")):
        return "finnforest"
    if is_trajectory_dir(seq):
        return "synthetic" if (seq / "synth.json").is_file() else "tartanair"
    raise InputError(
        "not a sequence folder; expected image_left/ and pose_left.txt (TartanAir layout) or "
        "GT_XX.txt and images_cam2_*/ (FinnForest)",
        seq,
    )


def synthetic_K(seq_dir: str | Path) -> np.ndarray | None:
    """K of a synthetic-forest trajectory (the "K" of its synth.json), None for other folders."""
    seq = Path(seq_dir)
    if not (seq / "synth.json").is_file():
        return None
    return trajectory_K(seq, (0, 0))  # the size only scales TartanAir's default K, unused here


def read_any_sequence(
    seq_dir: str | Path, camera: str = "left", *, depth: bool = False, max_frames: int | None = None
) -> Trajectory:
    """Read one sequence folder of any layout in :data:`FORMATS` for ``camera``.

    ``camera``: "left" or "right" (TartanAir layout); FinnForest also takes "2"/"cam2" (left,
    the default) and "3"/"cam3". ``depth=False`` (the default) leaves depth out, so a
    TartanAir-layout folder needs no ``depth_left/``; ``depth=True`` lists the depth files
    (TartanAir layout) and is refused for FinnForest, which has none. ``max_frames`` keeps the
    first frames only (0 or None: all).
    """
    fmt = sequence_format(seq_dir)
    cam = str(camera).lower()
    if fmt == "finnforest":
        if cam not in FINNFOREST_CAMERAS:
            raise InputError(
                f"camera must be one of {sorted(FINNFOREST_CAMERAS)} for a FinnForest sequence, "
                f"got {camera!r}",
                seq_dir,
            )
        if depth:
            raise InputError("FinnForest has no depth; this step needs a sequence with depth", seq_dir)
        traj = read_finnforest_sequence(seq_dir, camera=FINNFOREST_CAMERAS[cam])
    else:
        if cam not in ("left", "right"):
            raise InputError(
                f"camera must be 'left' or 'right' for a TartanAir-layout folder, got {camera!r}", seq_dir
            )
        traj = read_trajectory(seq_dir, camera=cam, depth=depth)
    return dataclasses.replace(traj, dataset=fmt).first(max_frames)
