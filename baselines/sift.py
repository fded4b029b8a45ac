"""``sift-nn``: OpenCV SIFT keypoints and descriptors, nearest-neighbour matching with Lowe's ratio test.

The classical reference of the paper. Keypoints are the ``max_keypoints`` strongest by DoG response;
matches pass the ratio test in both the mutual check and (optionally) a distance cut-off. No torch.
"""

from __future__ import annotations

import numpy as np

from forestbench.core.types import Features, View

from .base import Baseline, image_size_wh
from .nn import NearestNeighbourMatching


def _gray(image: np.ndarray) -> np.ndarray:
    import cv2

    img = np.asarray(image)
    return img if img.ndim == 2 else cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)


def opencv_features(kps, desc, empty_desc: np.ndarray, max_keypoints: int, image: np.ndarray) -> Features:
    """OpenCV keypoints + descriptors -> Features, strongest first, cut to the budget.

    OpenCV can return more than nfeatures (SIFT: one keypoint per dominant orientation), hence the cut.
    extra holds "scales" (px) and "oris" (rad), which LightGlue-style matchers may use.
    """
    if desc is None or len(kps) == 0:
        desc, kps = empty_desc, ()
    response = np.array([k.response for k in kps], dtype=np.float32)
    order = np.argsort(-response, kind="stable")[:max_keypoints]
    pts = np.array([k.pt for k in kps], dtype=np.float32).reshape(-1, 2)[order]
    scales = np.array([k.size for k in kps], dtype=np.float32)[order]
    oris = np.deg2rad(np.array([k.angle for k in kps], dtype=np.float32))[order].astype(np.float32)
    return Features(
        pts,
        response[order],
        np.asarray(desc, dtype=empty_desc.dtype)[order],
        image_size_wh(image),
        extra={"scales": scales, "oris": oris},
    )


class SiftNN(NearestNeighbourMatching, Baseline):
    name = "sift-nn"
    summary = "OpenCV SIFT + ratio-test mutual nearest neighbour"
    kind = "sparse"
    nullable_keys = ("ratio_th",)
    default_conf = {
        "n_octave_layers": 3,  # DoG layers per octave (OpenCV default)
        "contrast_threshold": 0.04,  # reject weak DoG extrema; lower finds more keypoints in dim forest shade
        "edge_threshold": 10.0,  # reject edge-like extrema (principal curvature ratio)
        "sigma": 1.6,  # Gaussian blur of the first octave
        "root_sift": False,  # L1-normalise + sqrt (RootSIFT); plain SIFT as in the paper by default
        "ratio_th": 0.8,  # Lowe's ratio test threshold; null disables it
        "mutual": True,  # keep only mutual nearest neighbours
        "max_distance": None,  # drop matches at or beyond this L2 descriptor distance; null disables it
    }
    extractor, extractor_input = "sift", "gray"
    extractor_keys = ("n_octave_layers", "contrast_threshold", "edge_threshold", "sigma", "root_sift")
    weights = ()
    licence = "Apache-2.0 (OpenCV; SIFT patent expired 2020)"
    needs_gpu = False

    def _setup(self) -> None:
        import cv2

        c = self.conf
        self._sift = cv2.SIFT_create(
            nfeatures=int(c["max_keypoints"]),
            nOctaveLayers=int(c["n_octave_layers"]),
            contrastThreshold=float(c["contrast_threshold"]),
            edgeThreshold=float(c["edge_threshold"]),
            sigma=float(c["sigma"]),
        )

    def extract(self, view: View) -> Features:
        """Keypoints (N, 2) px, scores = DoG response, descriptors (N, 128) float32; extra: scales, oris."""
        kps, desc = self._sift.detectAndCompute(_gray(view.image), None)
        f = opencv_features(
            kps, desc, np.zeros((0, 128), np.float32), int(self.conf["max_keypoints"]), view.image
        )
        if self.conf["root_sift"] and len(f):
            f.descriptors = np.sqrt(f.descriptors / np.maximum(f.descriptors.sum(1, keepdims=True), 1e-12))
        return f
