"""Data passed between loaders, baselines and the runner.

Arrays follow forestbench.core.conventions: keypoints float32 pixels (x, y) with the
origin at the centre of the top-left pixel, indices int64, K float64.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from forestbench.core.conventions import INDEX_DTYPE, KPTS_DTYPE


@dataclass
class View:
    """One camera frame as a baseline sees it.

    image: (H, W, 3) uint8 RGB. depth: (H, W) float32 metres, NaN invalid, or None.
    image_right: (H, W, 3) uint8 RGB of the rectified right camera, or None.
    K: (3, 3) float64. name: frame name, e.g. "seasonsforest/Easy/P011/000123".
    """

    image: np.ndarray
    K: np.ndarray | None = None
    depth: np.ndarray | None = None
    image_right: np.ndarray | None = None
    name: str = ""


@dataclass
class Features:
    """Sparse local features of one image.

    keypoints: (N, 2) float32 pixels; scores: (N,) float32;
    descriptors: (N, D) float32 (or uint8 for binary descriptors).
    extra: model-specific arrays a matcher needs (e.g. ALIKED/LightGlue scales).
    """

    keypoints: np.ndarray
    scores: np.ndarray
    descriptors: np.ndarray
    image_size_wh: tuple[int, int] = (0, 0)
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        self.keypoints = np.ascontiguousarray(self.keypoints, dtype=KPTS_DTYPE).reshape(-1, 2)
        self.scores = np.ascontiguousarray(self.scores, dtype=np.float32).reshape(-1)
        if len(self.scores) != len(self.keypoints):
            raise ValueError(f"{len(self.keypoints)} keypoints but {len(self.scores)} scores")
        if len(self.descriptors) != len(self.keypoints):
            raise ValueError(f"{len(self.keypoints)} keypoints but {len(self.descriptors)} descriptors")

    def __len__(self) -> int:
        return len(self.keypoints)


@dataclass
class Matches:
    """Correspondences between two images; one metric code path scores sparse and dense methods.

    kpts0, kpts1: (M, 2) float32 matched pixel coordinates; scores: (M,) float32 confidences.
    idx0, idx1: (M,) int64 keypoint indices into the two Features, or None for dense matchers.
    """

    kpts0: np.ndarray
    kpts1: np.ndarray
    scores: np.ndarray
    idx0: np.ndarray | None = None
    idx1: np.ndarray | None = None

    def __post_init__(self):
        self.kpts0 = np.ascontiguousarray(self.kpts0, dtype=KPTS_DTYPE).reshape(-1, 2)
        self.kpts1 = np.ascontiguousarray(self.kpts1, dtype=KPTS_DTYPE).reshape(-1, 2)
        self.scores = np.ascontiguousarray(self.scores, dtype=np.float32).reshape(-1)
        m = len(self.kpts0)
        if len(self.kpts1) != m or len(self.scores) != m:
            raise ValueError(
                f"Matches: kpts0 {len(self.kpts0)}, kpts1 {len(self.kpts1)}, "
                f"scores {len(self.scores)} must have equal length"
            )
        if (self.idx0 is None) != (self.idx1 is None):
            raise ValueError("Matches: give both idx0 and idx1 or neither")
        if self.idx0 is not None:
            self.idx0 = np.ascontiguousarray(self.idx0, dtype=INDEX_DTYPE).reshape(-1)
            self.idx1 = np.ascontiguousarray(self.idx1, dtype=INDEX_DTYPE).reshape(-1)
            if len(self.idx0) != m or len(self.idx1) != m:
                raise ValueError("Matches: idx0/idx1 must have one entry per match")

    def __len__(self) -> int:
        return len(self.kpts0)

    @classmethod
    def from_indices(cls, f0: Features, f1: Features, idx0, idx1, scores) -> "Matches":
        idx0 = np.asarray(idx0, dtype=INDEX_DTYPE)
        idx1 = np.asarray(idx1, dtype=INDEX_DTYPE)
        return cls(f0.keypoints[idx0], f1.keypoints[idx1], scores, idx0, idx1)
