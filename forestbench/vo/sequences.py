"""The frames a VO run reads: any sequence the loaders read, as lazily decoded Views."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from forestbench.core.types import View
from forestbench.loaders.frames import read_image
from forestbench.loaders.sequence import read_any_sequence


def read_sequence(seq_dir: str | Path, camera: str = "left", max_frames: int | None = None):
    """A sequence folder of any layout the loaders read, without depth (monocular VO needs none).

    TartanAir layout (with or without ``depth_left/``, synthetic forests included) or a
    FinnForest sequence (``camera`` "left"/"2" = cam2, "right"/"3" = cam3); see
    ``forestbench.loaders.sequence.read_any_sequence``. Returns a loaders Trajectory.
    """
    return read_any_sequence(seq_dir, camera, depth=False, max_frames=max_frames)


class LazyViews:
    """Views of a Trajectory, each image read from disk when indexed (RGB uint8)."""

    def __init__(self, seq):
        self.seq = seq

    def __len__(self) -> int:
        return len(self.seq)

    def __getitem__(self, i: int) -> View:
        return View(image=read_image(self.seq.image_paths[i]), K=self.seq.K, name=self.seq.frame_name(i))


def views_and_start(sequence, T0_c2w_ned: np.ndarray | None = None):
    """(views, T0): a folder gives lazy views and its first GT pose; a list of Views gives itself."""
    if isinstance(sequence, (str, Path)):
        seq = read_sequence(sequence)
        views = LazyViews(seq)
        if T0_c2w_ned is None:
            T0_c2w_ned = seq.T_c2w_ned[0]
    else:
        views = sequence
    return views, (np.eye(4) if T0_c2w_ned is None else np.asarray(T0_c2w_ned, dtype=np.float64))
