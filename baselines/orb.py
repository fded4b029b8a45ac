"""``orb-nn``: OpenCV ORB with Hamming mutual nearest-neighbour matching: the cheap classical reference."""

from __future__ import annotations

import numpy as np

from forestbench.core.types import Features, View

from .base import Baseline
from .nn import NearestNeighbourMatching
from .sift import _gray, opencv_features


class OrbNN(NearestNeighbourMatching, Baseline):
    nn_distance = "hamming"
    name = "orb-nn"
    summary = "OpenCV ORB + Hamming mutual nearest neighbour"
    kind = "sparse"
    default_conf = {
        "scale_factor": 1.2,  # pyramid decimation ratio between levels
        "n_levels": 8,  # pyramid levels
        "edge_threshold": 31,  # border (px) without keypoints; should match patch_size
        "patch_size": 31,  # size of the patch the BRIEF descriptor samples
        "fast_threshold": 20,  # FAST corner threshold; lower finds more corners in low contrast
        "mutual": True,  # keep only mutual nearest neighbours
        "ratio_th": None,  # Lowe's ratio test on Hamming distances; null disables it
        "max_distance": None,  # drop matches at or beyond this many differing bits (of 256); null disables
    }
    extractor, extractor_input = "orb", "gray"
    extractor_keys = ("scale_factor", "n_levels", "edge_threshold", "patch_size", "fast_threshold")
    weights = ()
    licence = "Apache-2.0 (OpenCV)"
    needs_gpu = False

    def _setup(self) -> None:
        import cv2

        c = self.conf
        self._orb = cv2.ORB_create(
            nfeatures=int(c["max_keypoints"]),
            scaleFactor=float(c["scale_factor"]),
            nlevels=int(c["n_levels"]),
            edgeThreshold=int(c["edge_threshold"]),
            patchSize=int(c["patch_size"]),
            fastThreshold=int(c["fast_threshold"]),
        )

    def extract(self, view: View) -> Features:
        """Keypoints (N, 2) px, scores = Harris response, descriptors (N, 32) uint8 packed bits."""
        kps, desc = self._orb.detectAndCompute(_gray(view.image), None)
        return opencv_features(
            kps, desc, np.zeros((0, 32), np.uint8), int(self.conf["max_keypoints"]), view.image
        )
