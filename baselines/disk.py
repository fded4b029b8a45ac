"""``disk-nn``: kornia's DISK ("depth" model) with mutual nearest-neighbour matching.

The network is built with random weights (``DISK()`` downloads nothing) and the official
``depth-save.pth``, whose state dict sits under the key ``"extractor"``, is loaded strictly.
:func:`build_disk` and :func:`disk_features` are shared with ``disk-lightglue``.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from forestbench.core.errors import WeightsError
from forestbench.core.types import Features, View

from . import catalog
from .base import Baseline, image_size_wh, image_to_tensor
from .nn import NearestNeighbourMatching
from .weights import load_state_dict_strict, safe_torch_load

logger = logging.getLogger(__name__)

DISK_WEIGHTS = catalog.spec("depth-save.pth")


def build_disk(path: str | Path, device: str = "cpu"):
    """kornia DISK with ``checkpoint["extractor"]`` of ``path`` loaded strictly, in eval mode."""
    from kornia.feature import DISK

    ckpt = safe_torch_load(path)
    if not isinstance(ckpt, dict) or "extractor" not in ckpt:
        keys = sorted(ckpt) if isinstance(ckpt, dict) else type(ckpt).__name__
        raise WeightsError(f"{path}: expected the DISK release format with key 'extractor', found {keys}")
    model = DISK()
    load_state_dict_strict(model, ckpt["extractor"], path)
    logger.info("loaded DISK weights from %s", path)
    return model.eval().to(device)


def disk_features(
    model,
    view: View,
    max_keypoints: int,
    nms_window: int = 5,
    score_threshold: float = 0.0,
    device: str = "cpu",
) -> Features:
    """Run DISK on one RGB view: integer-pixel keypoints (N, 2) sorted by score, descriptors (N, 128)."""
    import torch

    x = image_to_tensor(view.image, device)
    with torch.inference_mode():
        # Padding to a multiple of 16 is cropped back before NMS, so keypoints never fall in it.
        f = model(
            x,
            n=int(max_keypoints),
            window_size=int(nms_window),
            score_threshold=float(score_threshold),
            pad_if_not_divisible=True,
        )[0]
    kpts = f.keypoints.float().cpu().numpy()
    scores = f.detection_scores.float().cpu().numpy()
    desc = f.descriptors.float().cpu().numpy()
    # kornia lists DISK keypoints in raster order; the rest of forestbench expects strongest first.
    order = np.argsort(-scores, kind="stable")
    return Features(kpts[order], scores[order], desc[order], image_size_wh(view.image))


def save_random_weights(path: str | Path, seed: int = 0) -> Path:
    """Write random weights in the official release format ``{"extractor": state_dict}``."""
    import torch
    from kornia.feature import DISK

    torch.manual_seed(seed)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"extractor": dict(DISK().state_dict())}, path)
    return path


class DiskNN(NearestNeighbourMatching, Baseline):
    name = "disk-nn"
    summary = "kornia DISK + mutual nearest neighbour"
    kind = "sparse"
    default_conf = {
        "nms_window": 5,  # non-maximum suppression window (px) on the DISK heatmap
        "score_threshold": 0.0,  # keep heatmap maxima strictly above this logit
        "mutual": True,  # keep only mutual nearest neighbours
        "ratio_th": None,  # Lowe's ratio test on L2 descriptor distances; null disables it
        "max_distance": None,  # drop matches at or beyond this L2 distance (descriptors are unit norm)
    }
    weights = (DISK_WEIGHTS,)
    licence = "Apache-2.0"
    needs_gpu = False
    extractor, extractor_input = "disk", "rgb"
    extractor_keys = ("nms_window", "score_threshold")

    @classmethod
    def extractor_weights(cls, conf: dict):
        return (DISK_WEIGHTS,)

    def _setup(self) -> None:
        self.model = build_disk(self.weight_path(DISK_WEIGHTS), self.device)

    def extract(self, view: View) -> Features:
        c = self.conf
        return disk_features(
            self.model, view, c["max_keypoints"], c["nms_window"], c["score_threshold"], self.device
        )
