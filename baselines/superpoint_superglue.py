"""``superpoint-superglue``: our SuperPoint and our SuperGlue (``baselines/superpoint.py``,
``baselines/superglue.py``) with the official Magic Leap files; the models load when the baseline
is built, so listing baselines imports no torch.
"""

from __future__ import annotations

import logging

from forestbench.core.errors import ConfigError
from forestbench.core.types import Features, Matches, View

from . import catalog
from .base import Baseline
from .weights import WeightSpec, load_state_dict_strict, safe_torch_load

logger = logging.getLogger(__name__)

SUPERPOINT_WEIGHTS = catalog.spec("superpoint_v1.pth")


def superglue_weight_spec(release: str) -> WeightSpec:
    """The official file of SuperGlue release ``release`` ("outdoor" or "indoor")."""
    if release not in catalog.SUPERGLUE_WEIGHTS:
        raise ConfigError(
            f"baseline 'superpoint-superglue': weights must be one of "
            f"{', '.join(catalog.SUPERGLUE_WEIGHTS)}, got {release!r}"
        )
    return catalog.SUPERGLUE_WEIGHTS[release]


class SuperPointSuperGlue(Baseline):
    name = "superpoint-superglue"
    summary = "SuperPoint + SuperGlue (outdoor)"
    kind = "sparse"
    licence = "Magic Leap non-commercial"
    default_conf = {
        "weights": "outdoor",  # superglue_outdoor.pth (MegaDepth) or "indoor" (ScanNet)
        # The official SuperGlue default is 100 iterations; its match_pairs.py/evaluation scripts use 20,
        # which is what published SuperPoint+SuperGlue numbers (and the paper's timing) are based on.
        "sinkhorn_iterations": 20,
        "match_threshold": 0.2,  # minimum assignment probability of a mutual match (official value)
        "nms_radius": 4,  # SuperPoint NMS radius in pixels (official match_pairs.py uses 4)
        "detection_threshold": 0.005,  # SuperPoint keypoint probability threshold
        "remove_borders": 4,  # SuperPoint: drop keypoints this close to the border (pixels)
    }
    # Every file it can load; required_weights() says which a config reads, and an instance's
    # ``weights`` are those it loaded.
    weights = (SUPERPOINT_WEIGHTS, *catalog.SUPERGLUE_WEIGHTS.values())
    extractor, extractor_input = "superpoint", "gray"  # as superpoint-lightglue's
    extractor_keys = ("nms_radius", "detection_threshold", "remove_borders")

    @classmethod
    def extractor_weights(cls, conf: dict) -> tuple[WeightSpec, ...]:
        return (SUPERPOINT_WEIGHTS,)

    @classmethod
    def required_weights(cls, conf: dict) -> tuple[WeightSpec, ...]:
        """The two files a (merged) config reads: SuperPoint and the chosen SuperGlue release."""
        return (SUPERPOINT_WEIGHTS, superglue_weight_spec(conf.get("weights", "outdoor")))

    def _setup(self) -> None:
        # deferred: torch; this class's module is what `forestbench baselines` imports
        from .superglue import build_superglue
        from .superpoint import SuperPoint

        variant = self.conf["weights"]
        self.weights = self.required_weights(self.conf)
        sp_path = self.weight_path(SUPERPOINT_WEIGHTS)
        sg_path = self.weight_path(superglue_weight_spec(variant))
        self.superpoint = SuperPoint(
            max_num_keypoints=self.conf["max_keypoints"],
            nms_radius=self.conf["nms_radius"],
            detection_threshold=self.conf["detection_threshold"],
            remove_borders=self.conf["remove_borders"],
        )
        load_state_dict_strict(self.superpoint, safe_torch_load(sp_path), sp_path)
        self.superglue = build_superglue(
            {
                "weights": variant,
                "sinkhorn_iterations": self.conf["sinkhorn_iterations"],
                "match_threshold": self.conf["match_threshold"],
            },
            safe_torch_load(sg_path),
            where=str(sg_path),
        )
        self.superpoint.eval().to(self.device)
        self.superglue.eval().to(self.device)
        logger.debug("superpoint-superglue: loaded %s and %s", sp_path, sg_path)

    def extract(self, view: View) -> Features:
        from .superpoint import superpoint_features  # deferred: torch, as in _setup

        return superpoint_features(self.superpoint, view, "gray", self.device)

    def match(self, f0: Features, f1: Features) -> Matches:
        from .superglue import superglue_match  # deferred: torch, as in _setup

        return superglue_match(self.superglue, f0, f1, self.device)
