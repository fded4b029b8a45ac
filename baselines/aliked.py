"""``aliked-nn``: kornia's ALIKED (t16/n16/n16rot/n32) with mutual nearest-neighbour matching.

The network is built without kornia's download path (``ALIKED(model_name=...)`` has random weights)
and the official ``aliked-<variant>.pth`` is loaded strictly from the local weights directory.
:func:`build_aliked` (the one ALIKED builder: this baseline, ``aliked-lightglue`` and ForestGlue's
ALIKED extractor) and :func:`aliked_features` are shared.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from forestbench.core.errors import ConfigError
from forestbench.core.types import Features, View

from . import catalog
from .base import Baseline, image_size_wh, image_to_tensor
from .nn import NearestNeighbourMatching
from .weights import WeightSpec, load_state_dict_strict, safe_torch_load

logger = logging.getLogger(__name__)

VARIANTS = ("aliked-t16", "aliked-n16", "aliked-n16rot", "aliked-n32")
#: kornia ALIKED constructor keywords (what :func:`build_aliked` takes; a ForestGlue checkpoint stores them).
ALIKED_CONF_KEYS = ("model_name", "max_num_keypoints", "detection_threshold", "nms_radius")


def aliked_weight_spec(model_name: str) -> WeightSpec:
    if model_name not in VARIANTS:
        raise ConfigError(f"ALIKED: unknown model_name {model_name!r}; valid: {', '.join(VARIANTS)}")
    return catalog.spec(f"{model_name}.pth")


def build_aliked(conf: dict, state_dict: dict | None = None, *, where: str = "aliked", device: str = "cpu"):
    """kornia ALIKED from its keywords ``conf`` (:data:`ALIKED_CONF_KEYS`) on ``device``, with
    ``state_dict`` loaded strictly (None: random weights); the mode is left to the caller."""
    from kornia.feature import ALIKED

    model = ALIKED(**conf)  # random weights, no download
    if state_dict is not None:
        load_state_dict_strict(model, state_dict, where)
    return model.to(device)


def load_aliked(path: str | Path, conf: dict, device: str = "cpu"):
    """:func:`build_aliked` with the official file ``path`` loaded strictly, in eval mode."""
    model = build_aliked(conf, safe_torch_load(path), where=str(path), device=device)
    logger.info("loaded %s weights from %s", conf.get("model_name"), path)
    return model.eval()


def aliked_conf(model_name: str, conf: dict) -> dict:
    """The kornia keywords of a baseline's merged config (``max_keypoints``, detection threshold, NMS)."""
    return dict(
        model_name=model_name,
        max_num_keypoints=int(conf["max_keypoints"]),
        detection_threshold=float(conf["detection_threshold"]),
        nms_radius=int(conf["nms_radius"]),
    )


def aliked_features(model, view: View, device: str = "cpu") -> Features:
    """Run ALIKED on one RGB view: keypoints (N, 2) px sorted by score, descriptors (N, D) L2-normalised."""
    import torch

    x = image_to_tensor(view.image, device)
    with torch.inference_mode():
        f = model(x)[0]
    kpts = f.keypoints.float().cpu().numpy()
    scores = f.keypoint_scores.float().cpu().numpy()
    desc = f.descriptors.float().cpu().numpy()
    order = np.argsort(-scores, kind="stable")
    return Features(kpts[order], scores[order], desc[order], image_size_wh(view.image))


def save_random_weights(path: str | Path, model_name: str = "aliked-n16", seed: int = 0) -> Path:
    """Write random weights in the official layout and file format (a plain state dict), for tests and
    benchmarks."""
    import torch

    torch.manual_seed(seed)
    state = build_aliked({"model_name": model_name}).state_dict()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(dict(state), path)
    return path


class AlikedNN(NearestNeighbourMatching, Baseline):
    name = "aliked-nn"
    summary = "kornia ALIKED + mutual nearest neighbour"
    kind = "sparse"
    default_conf = {
        "model_name": "aliked-n16",  # backbone variant: aliked-t16 | aliked-n16 | aliked-n16rot | aliked-n32
        # <= 0: top-k mode, exactly max_keypoints strongest maxima (a fixed budget comparable across
        # methods); > 0: keep maxima above this score, at most max_keypoints
        "detection_threshold": -1.0,
        "nms_radius": 2,  # non-maximum suppression radius in pixels
        "mutual": True,  # keep only mutual nearest neighbours
        "ratio_th": None,  # Lowe's ratio test on L2 descriptor distances; null disables it
        "max_distance": None,  # drop matches at or beyond this L2 distance (descriptors are unit norm)
    }
    weights = tuple(aliked_weight_spec(v) for v in VARIANTS)  # one per variant; a config loads one
    licence = "BSD-3-Clause"
    needs_gpu = False
    extractor, extractor_input = "aliked", "rgb"
    extractor_keys = ("model_name", "detection_threshold", "nms_radius")

    @classmethod
    def required_weights(cls, conf: dict) -> tuple[WeightSpec, ...]:
        """The one variant file a (merged) config loads."""
        return (aliked_weight_spec(conf["model_name"]),)

    extractor_weights = required_weights

    def _setup(self) -> None:
        c = self.conf
        spec = aliked_weight_spec(c["model_name"])
        self.model = load_aliked(self.weight_path(spec), aliked_conf(c["model_name"], c), self.device)

    def extract(self, view: View) -> Features:
        return aliked_features(self.model, view, self.device)
