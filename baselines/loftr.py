"""``loftr``: kornia's LoFTR (outdoor), a dense detector-free matcher.

Built with ``LoFTR(pretrained=None)`` (no download) and loaded strictly from the local
``loftr_outdoor.ckpt``, a PyTorch Lightning checkpoint whose ``state_dict`` keys carry the
``matcher.`` prefix of the authors' training wrapper. Images are converted to grayscale and resized
so both sides are multiples of 8 (the coarse stride); matches are mapped back to original pixels
and the ``max_keypoints`` most confident ones are kept.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from forestbench.core.errors import WeightsError
from forestbench.core.types import Matches, View

from . import catalog
from .base import Baseline, image_to_tensor
from .weights import load_state_dict_strict, safe_torch_load

logger = logging.getLogger(__name__)

LOFTR_WEIGHTS = catalog.spec("loftr_outdoor.ckpt")
_PREFIX = "matcher."


def build_loftr(path: str | Path, match_threshold: float = 0.2, device: str = "cpu"):
    """kornia LoFTR (outdoor config) with the Lightning checkpoint ``path`` loaded strictly, in eval mode."""
    import copy

    from kornia.feature import LoFTR
    from kornia.feature.loftr.loftr import default_cfg

    ckpt = safe_torch_load(path)
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt:
        keys = sorted(ckpt)[:5] if isinstance(ckpt, dict) else type(ckpt).__name__
        raise WeightsError(f"{path}: expected a Lightning checkpoint with key 'state_dict', found {keys}")
    state = {k[len(_PREFIX) :] if k.startswith(_PREFIX) else k: v for k, v in ckpt["state_dict"].items()}
    cfg = copy.deepcopy(default_cfg)
    cfg["match_coarse"]["thr"] = float(match_threshold)
    model = LoFTR(pretrained=None, config=cfg)
    load_state_dict_strict(model, state, path)
    logger.info("loaded LoFTR weights from %s", path)
    return model.eval().to(device)


def resize_to_multiple(image: np.ndarray, long_side: int | None, multiple: int = 8):
    """Resize so the long side is about ``long_side`` (None: keep), both sides multiples of ``multiple``.

    Returns the resized image and the (sx, sy) factors that take resized pixel corners back to original ones.
    """
    import cv2

    h, w = image.shape[:2]
    s = 1.0 if long_side is None else float(long_side) / max(h, w)
    # Round half up (not Python's half-to-even) so a size is easy to predict by hand.
    new_w = max(multiple, int(w * s / multiple + 0.5) * multiple)
    new_h = max(multiple, int(h * s / multiple + 0.5) * multiple)
    if (new_w, new_h) != (w, h):
        interp = cv2.INTER_AREA if new_w < w else cv2.INTER_LINEAR
        image = cv2.resize(np.ascontiguousarray(image), (new_w, new_h), interpolation=interp)
    return image, (w / new_w, h / new_h)


def save_random_weights(path: str | Path, seed: int = 0) -> Path:
    """Write random weights as a Lightning-style checkpoint ``{"state_dict": {"matcher." + k: v}}``."""
    import torch
    from kornia.feature import LoFTR

    torch.manual_seed(seed)
    state = LoFTR(pretrained=None).state_dict()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"epoch": 0, "state_dict": {_PREFIX + k: v for k, v in state.items()}}, path)
    return path


class LoFTRBaseline(Baseline):
    name = "loftr"
    summary = "kornia LoFTR (outdoor), dense"
    kind = "dense"
    default_conf = {
        "resize_long_side": None,  # resize so the long side is this many px before matching; null keeps size
        "match_threshold": 0.2,  # coarse dual-softmax confidence a match must exceed (LoFTR's thr)
    }
    weights = (LOFTR_WEIGHTS,)
    licence = "Apache-2.0"
    needs_gpu = False

    def _setup(self) -> None:
        self.model = build_loftr(self.weight_path(LOFTR_WEIGHTS), self.conf["match_threshold"], self.device)

    def match_pair(self, view0: View, view1: View) -> Matches:
        """Dense matches (M, 2) in original pixels (top-left pixel centre = (0, 0)), top-K by confidence."""
        import torch

        long_side = self.conf["resize_long_side"]
        img0, s0 = resize_to_multiple(view0.image, long_side)
        img1, s1 = resize_to_multiple(view1.image, long_side)
        data = {
            "image0": image_to_tensor(img0, self.device, gray=True),
            "image1": image_to_tensor(img1, self.device, gray=True),
        }
        with torch.inference_mode():
            out = self.model(data)
        k0 = out["keypoints0"].float().cpu().numpy().reshape(-1, 2)
        k1 = out["keypoints1"].float().cpu().numpy().reshape(-1, 2)
        conf = out["confidence"].float().cpu().numpy().reshape(-1)
        order = np.argsort(-conf, kind="stable")[: int(self.conf["max_keypoints"])]
        # LoFTR's frame puts pixel centres at +0.5 (corner-based), which scales exactly; then shift.
        k0 = k0[order] * np.asarray(s0, np.float32) - 0.5
        k1 = k1[order] * np.asarray(s1, np.float32) - 0.5
        return Matches(k0, k1, conf[order])
