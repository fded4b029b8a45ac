"""``forestglue``: a ForestGlue checkpoint (or the paper's starting point, ``from_official``) run as a
baseline; the models (``baselines/forestglue.py``) and the checkpoint format
(``baselines/forestglue_checkpoint.py``) are loaded when the baseline is built, so listing baselines
imports no torch.
"""

from __future__ import annotations

import logging
from pathlib import Path

from forestbench.core.errors import ConfigError
from forestbench.core.types import Features, Matches, View

from . import catalog
from .aliked import aliked_features
from .base import Baseline
from .lightglue import lightglue_match
from .weights import WeightSpec

logger = logging.getLogger(__name__)

SUPERPOINT_WEIGHTS = catalog.spec("superpoint_v1.pth")
SUPERPOINT_LIGHTGLUE_WEIGHTS = catalog.spec("superpoint_lightglue.pth")
_LIGHTGLUE_OPTIONS = ("depth_confidence", "width_confidence", "filter_threshold", "flash")
_SUPERGLUE_OPTIONS = ("sinkhorn_iterations", "match_threshold")
_SUPERPOINT_OPTIONS = ("nms_radius", "detection_threshold", "remove_borders")


class ForestGlue(Baseline):
    name = "forestglue"
    summary = "multi-modal SuperPoint + retrained LightGlue/SuperGlue"
    kind = "sparse"
    licence = "Magic Leap non-commercial (SuperPoint init) + GPL-3.0-or-later"
    # Every published file it can start from; required_weights() says which a config really reads
    # (a trained checkpoint is the user's file), and an instance's ``weights`` are those it loaded.
    weights = (SUPERPOINT_WEIGHTS, SUPERPOINT_LIGHTGLUE_WEIGHTS, catalog.SUPERGLUE_WEIGHTS["outdoor"])
    default_conf = {
        "checkpoint": None,  # ForestGlue checkpoint (.pth); required unless from_official
        # build from superpoint_v1.pth + superpoint_lightglue.pth (or superglue_outdoor.pth)
        "from_official": False,
        "input_mode": None,  # gray|rgb|rgbd|stereo; None: the checkpoint's (gray with from_official)
        "matcher": None,  # lightglue|superglue; None: the checkpoint's (lightglue with from_official)
        "max_keypoints": 512,  # the paper evaluates ForestGlue with the top 512 SuperPoint keypoints
        # Inference options; None keeps the value stored in the checkpoint.
        "nms_radius": None,  # SuperPoint NMS radius (pixels)
        "detection_threshold": None,  # SuperPoint keypoint probability threshold
        "remove_borders": None,  # SuperPoint border margin (pixels)
        "depth_confidence": None,  # LightGlue early-stopping confidence; -1 disables
        "width_confidence": None,  # LightGlue point-pruning confidence; -1 disables
        "filter_threshold": None,  # LightGlue minimum match probability
        "flash": None,  # LightGlue FlashAttention; None: on for CUDA, off on CPU
        "sinkhorn_iterations": None,  # SuperGlue Sinkhorn iterations
        "match_threshold": None,  # SuperGlue minimum assignment probability
    }

    @classmethod
    def missing_inputs(cls, conf: dict) -> str:
        if conf.get("checkpoint") is None and not conf.get("from_official"):
            return "checkpoint=PATH (forestbench train forestglue) or from_official=true"
        return ""

    @classmethod
    def required_weights(cls, conf: dict) -> tuple[WeightSpec, ...]:
        """The files a (merged) config reads, for the runner's weight digests.

        A checkpoint is given by path: its spec's filename is the absolute path, which
        ``find_weight`` resolves directly (``root / absolute`` is the absolute path), so its sha256
        enters the run hash and a retrained file at the same path is never mistaken for the old one.
        """
        if conf.get("checkpoint"):
            path = Path(conf["checkpoint"]).expanduser().resolve()
            return (WeightSpec(str(path), None, cls.licence, str(path), "ForestGlue checkpoint"),)
        if (conf.get("matcher") or "lightglue") == "superglue":
            return (SUPERPOINT_WEIGHTS, catalog.SUPERGLUE_WEIGHTS["outdoor"])
        return (SUPERPOINT_WEIGHTS, SUPERPOINT_LIGHTGLUE_WEIGHTS)

    def _setup(self) -> None:
        # deferred: torch; this class's module is what `forestbench baselines` imports
        from .forestglue import build_forestglue_models, official_checkpoint
        from .forestglue_checkpoint import load_forestglue_checkpoint

        c = self.conf
        if c["checkpoint"] is None and not c["from_official"]:
            raise ConfigError(
                "baseline 'forestglue': set checkpoint=PATH (a ForestGlue checkpoint) or "
                "from_official=true (official SuperPoint + LightGlue/SuperGlue files)"
            )
        if c["checkpoint"] is not None and c["from_official"]:
            raise ConfigError("baseline 'forestglue': checkpoint and from_official exclude each other")
        if c["checkpoint"] is not None:
            path = Path(c["checkpoint"]).expanduser()
            ckpt = load_forestglue_checkpoint(path)
            self.weights = self.required_weights(c)
            for key, stored in (
                ("input_mode", ckpt["extractor"]["input_mode"]),
                ("matcher", ckpt["matcher"]["type"]),
            ):
                if c[key] is not None and c[key] != stored:
                    raise ConfigError(
                        f"baseline 'forestglue': {key}={c[key]!r} but checkpoint {path} is "
                        f"{stored!r}; leave {key} unset or use a matching checkpoint"
                    )
        else:
            ckpt = official_checkpoint(
                c["weights_dir"], c["input_mode"] or "gray", c["matcher"] or "lightglue"
            )
            self.weights = self.required_weights(c)
        self.input_mode = ckpt["extractor"]["input_mode"]
        self.extractor_name = ckpt["extractor"]["name"]
        self.matcher_type = ckpt["matcher"]["type"]
        self.requires = frozenset({"rgbd": {"depth"}, "stereo": {"image_right"}}.get(self.input_mode, set()))

        own = _SUPERGLUE_OPTIONS if self.matcher_type == "superglue" else _LIGHTGLUE_OPTIONS
        other = _LIGHTGLUE_OPTIONS if self.matcher_type == "superglue" else _SUPERGLUE_OPTIONS
        wrong = [k for k in other if c[k] is not None]
        if wrong:
            raise ConfigError(
                f"baseline 'forestglue': {', '.join(wrong)} do not apply to the {self.matcher_type} "
                f"matcher; its options are {', '.join(own)}"
            )
        m_over = {k: c[k] for k in own if c[k] is not None}
        if self.matcher_type == "lightglue" and c["flash"] is None:
            m_over["flash"] = (
                True  # an inference option: on where it can run (the builder keeps it off on CPU)
            )
        e_over = {k: c[k] for k in _SUPERPOINT_OPTIONS if c[k] is not None}
        if self.extractor_name == "aliked" and "remove_borders" in e_over:
            raise ConfigError(
                "baseline 'forestglue': remove_borders is a SuperPoint option; this checkpoint's "
                "extractor is ALIKED"
            )
        e_over["max_num_keypoints"] = c["max_keypoints"]
        self.extractor, self.matcher = build_forestglue_models(
            ckpt, extractor_overrides=e_over, matcher_overrides=m_over, device=self.device
        )
        self.train_info = ckpt["train"]
        logger.info(
            "forestglue: %s %s + %s from %s",
            self.input_mode,
            self.extractor_name,
            self.matcher_type,
            c["checkpoint"] or "the official weights",
        )

    def extract(self, view: View) -> Features:
        from .superpoint import superpoint_features  # deferred: torch, as in _setup

        if self.extractor_name == "aliked":
            return aliked_features(self.extractor, view, self.device)
        return superpoint_features(self.extractor, view, self.input_mode, self.device)

    def match(self, f0: Features, f1: Features) -> Matches:
        from .superglue import superglue_match  # deferred: torch, as in _setup

        if self.matcher_type == "superglue":
            return superglue_match(self.matcher, f0, f1, self.device)
        return lightglue_match(self.matcher, f0, f1, self.device)
