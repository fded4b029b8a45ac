"""``superpoint-lightglue``, ``disk-lightglue``, ``aliked-lightglue``: kornia's LightGlue on local features.

The matcher is built with ``LightGlue(features=None, ...)`` (kornia then downloads nothing) and the
official v0.1 file (``<features>_lightglue.pth`` from cvg/LightGlue's v0.1_arxiv release) is loaded
strictly after renaming its ``self_attn.{i}`` / ``cross_attn.{i}`` keys to kornia's
``transformers.{i}.self_attn`` / ``.cross_attn``. The only key an official file may lack is
``confidence_thresholds``, a buffer derived from the number of layers; the only keys it may carry
beyond the model's are the vestigial ones of :data:`VESTIGIAL`, each checked against its value.

Features come from the extractors of ``disk-nn`` / ``aliked-nn`` and from our SuperPoint
(``baselines/superpoint.py``); all a match needs (keypoints, descriptors, image size) is in
:class:`~forestbench.core.types.Features`, so cached features can be matched again.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path
from typing import ClassVar

import numpy as np

from forestbench.core.errors import ConfigError, WeightsError
from forestbench.core.types import Features, Matches, View

from . import aliked, catalog, disk
from .base import Baseline
from .weights import load_state_dict_strict, safe_torch_load

logger = logging.getLogger(__name__)

#: The one LightGlue config: kornia ``LightGlue`` keywords, defaulting to the official v0.1 architecture
#: for SuperPoint. The baselines, the forestglue baseline and ForestGlue training all start from it.
default_conf = {
    "input_dim": 256,  # descriptor size of the local feature (SuperPoint 256, DISK/ALIKED-n16 128)
    "descriptor_dim": 256,  # width of the transformer
    "n_layers": 9,  # transformer layers
    "num_heads": 4,  # attention heads
    # adaptive depth: stop early when this share of points is confident; -1 disables
    "depth_confidence": 0.95,
    "width_confidence": 0.99,  # adaptive width: prune points confidently unmatchable; -1 disables
    "filter_threshold": 0.1,  # minimum match score
    "flash": True,  # float16 FlashAttention where it can run (CUDA); always off on CPU
}
#: Keys kornia's constructor accepts beyond default_conf (passed through when given).
_EXTRA_KEYS = ("add_scale_ori", "add_laf", "scale_coef", "mp")
#: LightGlue settings that depend on the local feature of an official file (input descriptor size).
FEATURES = {
    "superpoint": {"input_dim": 256},
    "disk": {"input_dim": 128},
    "aliked": {"input_dim": 128},
}
#: Architecture keys an official v0.1 file fixes (besides input_dim, which FEATURES gives).
OFFICIAL_ARCH = {"descriptor_dim": 256, "n_layers": 9, "num_heads": 4}
#: Buffers computed from the config, absent from (or redundant in) the official files.
_DERIVED = ("confidence_thresholds",)
#: Keys an official file may carry that the model has no parameter for, with the value each must hold.
#: disk_lightglue.pth has ``log_assignment.{i}.r`` (a 1-element tensor equal to 1.0) for each of its 9
#: layers: a leftover of an earlier MatchAssignment. The official LightGlue code loads that file with
#: strict=False and its MatchAssignment has no ``r``, so the value never enters a computation. We check
#: that it is the inert 1.0 and drop it; any other unexpected key is still refused.
VESTIGIAL = {f"log_assignment.{i}.r": 1.0 for i in range(OFFICIAL_ARCH["n_layers"])}
_V01_KEY = re.compile(r"^(self_attn|cross_attn)\.(\d+)\.")
_KORNIA_KEY = re.compile(r"^transformers\.(\d+)\.(self_attn|cross_attn)\.")


def v01_to_kornia(state: dict) -> dict:
    """Rename official v0.1 keys ``self_attn.3.Wqkv.weight`` -> ``transformers.3.self_attn.Wqkv.weight``.

    Keys already in kornia's layout are unchanged (the pattern is anchored at the start of the key).
    """
    return {_V01_KEY.sub(r"transformers.\2.\1.", k): v for k, v in state.items()}


def kornia_to_v01(state: dict) -> dict:
    """Inverse of :func:`v01_to_kornia` (used to write files in the official layout)."""
    return {_KORNIA_KEY.sub(r"\2.\1.", k): v for k, v in state.items()}


def drop_vestigial(state: dict, path) -> dict:
    """``state`` without the keys of :data:`VESTIGIAL`; WeightsError naming the file and key if one
    of them is not a 1-element tensor holding its expected value."""
    for key in VESTIGIAL.keys() & state.keys():
        value, expected = state[key], VESTIGIAL[key]
        ok = hasattr(value, "numel") and value.numel() == 1 and float(value.reshape(-1)[0]) == expected
        if not ok:
            got = value.reshape(-1)[:3].tolist() if hasattr(value, "reshape") else type(value).__name__
            raise WeightsError(
                f"{path}: key {key!r} is a vestigial LightGlue key expected to be a 1-element "
                f"tensor equal to {expected}, got {got}; this is not a file the official code "
                f"would run unchanged"
            )
    return {k: v for k, v in state.items() if k not in VESTIGIAL}


def lightglue_weight_spec(features: str):
    """The official v0.1 file for ``features`` (``<features>_lightglue.pth``), from the catalog."""
    if features not in FEATURES:
        raise ConfigError(
            f"no official LightGlue file for features {features!r}; known: {', '.join(FEATURES)}"
        )
    return catalog.spec(f"{features}_lightglue.pth")


def official_conf(features: str, **options) -> dict:
    """:data:`default_conf` with the architecture of the official file for ``features``, plus ``options``."""
    lightglue_weight_spec(features)
    return lightglue_conf({**OFFICIAL_ARCH, **FEATURES[features], **options}, where=f"{features}_lightglue")


def lightglue_conf(conf: dict | None = None, *, where: str = "lightglue") -> dict:
    """:data:`default_conf` <- ``conf``; keys kornia does not know are logged and ignored.

    ("name" is a label and "weights" would make kornia read a file of its own, so both are dropped.)
    """
    conf = dict(conf or {})
    valid = set(default_conf) | set(_EXTRA_KEYS)
    extra = sorted(k for k in conf if k not in valid)
    if extra:
        logger.warning("%s: ignoring config keys LightGlue does not use: %s", where, ", ".join(extra))
    return {**default_conf, **{k: v for k, v in conf.items() if k in valid}}


def build_lightglue(
    conf: dict | None = None, state_dict: dict | None = None, *, where: str = "lightglue", device: str = "cpu"
):
    """kornia LightGlue on ``device`` from :func:`lightglue_conf` (``features=None``: downloads nothing).

    ``flash`` is honoured on CUDA only. ``state_dict`` (kornia or v0.1 names) is loaded strictly;
    only derived buffers (``confidence_thresholds``) may be absent and only the :data:`VESTIGIAL`
    keys, holding their expected values, may be extra. The mode is left to the caller.
    """
    from kornia.feature import LightGlue

    arch = lightglue_conf(conf, where=where)
    arch["flash"] = bool(arch["flash"]) and str(device).startswith("cuda")
    model = LightGlue(features=None, **arch)
    if state_dict is not None:
        state = drop_vestigial(v01_to_kornia(state_dict), where)
        load_state_dict_strict(model, state, where, allow_missing=_DERIVED)
    return model.to(device)


def load_official_lightglue(path: str | Path, features: str, *, device: str = "cpu", **options):
    """kornia LightGlue for ``features`` with the official v0.1 file ``path`` loaded strictly, in eval mode.

    ``options``: inference keys of :data:`default_conf` (depth/width confidence, filter_threshold, flash).
    """
    model = build_lightglue(
        official_conf(features, **options), safe_torch_load(path), where=str(path), device=device
    )
    logger.info("loaded LightGlue (%s) weights from %s", features, path)
    return model.eval()


def save_random_weights(path: str | Path, features: str, seed: int = 0) -> Path:
    """Write random LightGlue weights for ``features`` in the official v0.1 naming and file format."""
    import torch

    torch.manual_seed(seed)
    state = build_lightglue(official_conf(features)).state_dict()
    state = kornia_to_v01({k: v for k, v in state.items() if k not in _DERIVED})
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(state, path)
    return path


def _as_input(f: Features, device: str) -> dict:
    import torch

    w, h = f.image_size_wh
    return {
        "keypoints": torch.from_numpy(f.keypoints)[None].to(device),
        "descriptors": torch.from_numpy(np.ascontiguousarray(f.descriptors, np.float32))[None].to(device),
        "image_size": torch.tensor([[float(w), float(h)]], device=device),
    }


def lightglue_match(model, f0: Features, f1: Features, device: str = "cpu") -> Matches:
    """Run a kornia LightGlue on two Features; mutual matches above its filter_threshold, with scores."""
    import torch

    empty = np.empty(0, np.int64)
    if len(f0) == 0 or len(f1) == 0:
        return Matches.from_indices(f0, f1, empty, empty, np.empty(0, np.float32))
    with torch.inference_mode():
        out = model({"image0": _as_input(f0, device), "image1": _as_input(f1, device)})
    pairs = out["matches"][0].cpu().numpy().reshape(-1, 2)
    scores = out["scores"][0].float().cpu().numpy().reshape(-1)
    return Matches.from_indices(f0, f1, pairs[:, 0], pairs[:, 1], scores)


#: The inference keys of :data:`default_conf`, as options of the ``*-lightglue`` baselines.
_LG_CONF = {k: default_conf[k] for k in ("depth_confidence", "width_confidence", "filter_threshold", "flash")}


class _LightGlueBaseline(Baseline):
    """Shared matching; subclasses set ``features`` and implement ``_setup_extractor`` and ``extract``."""

    kind = "sparse"
    features: ClassVar[str] = ""
    needs_gpu = False

    def _setup(self) -> None:
        c = self.conf
        self.matcher = load_official_lightglue(
            self.weight_path(lightglue_weight_spec(self.features)),
            self.features,
            device=self.device,
            **{k: c[k] for k in _LG_CONF},
        )
        self._setup_extractor()

    def _setup_extractor(self) -> None:
        raise NotImplementedError

    def match(self, f0: Features, f1: Features) -> Matches:
        return lightglue_match(self.matcher, f0, f1, self.device)


class DiskLightGlue(_LightGlueBaseline):
    name = "disk-lightglue"
    summary = "DISK + LightGlue"
    features = "disk"
    default_conf = {
        "nms_window": 5,  # non-maximum suppression window (px) on the DISK heatmap
        "score_threshold": 0.0,  # keep heatmap maxima strictly above this logit
        **_LG_CONF,
    }
    weights = (disk.DISK_WEIGHTS, lightglue_weight_spec("disk"))
    licence = "Apache-2.0"
    extractor, extractor_input, extractor_keys = "disk", "rgb", ("nms_window", "score_threshold")  # disk-nn's

    @classmethod
    def extractor_weights(cls, conf: dict):
        return (disk.DISK_WEIGHTS,)

    def _setup_extractor(self) -> None:
        self.extractor = disk.build_disk(self.weight_path(disk.DISK_WEIGHTS), self.device)

    def extract(self, view: View) -> Features:
        c = self.conf
        return disk.disk_features(
            self.extractor, view, c["max_keypoints"], c["nms_window"], c["score_threshold"], self.device
        )


class AlikedLightGlue(_LightGlueBaseline):
    name = "aliked-lightglue"
    summary = "ALIKED + LightGlue"
    features = "aliked"
    default_conf = {
        # <= 0: top-k mode (exactly max_keypoints maxima); > 0: maxima above this score, at most max_keypoints
        "detection_threshold": -1.0,
        "nms_radius": 2,  # non-maximum suppression radius in pixels
        **_LG_CONF,
    }
    weights = (aliked.aliked_weight_spec("aliked-n16"), lightglue_weight_spec("aliked"))
    licence = "BSD-3-Clause (ALIKED) + Apache-2.0 (LightGlue)"
    #: aliked_lightglue.pth was trained on aliked-n16 descriptors (128-D); other variants do not fit it.
    model_name = "aliked-n16"
    extractor, extractor_input, extractor_keys = "aliked", "rgb", ("detection_threshold", "nms_radius")

    @classmethod
    def extractor_config(cls, conf: dict) -> dict:
        return {**super().extractor_config(conf), "model_name": cls.model_name}  # as aliked-nn's

    @classmethod
    def extractor_weights(cls, conf: dict):
        return (aliked.aliked_weight_spec(cls.model_name),)

    def _setup_extractor(self) -> None:
        path = self.weight_path(aliked.aliked_weight_spec(self.model_name))
        self.extractor = aliked.load_aliked(path, aliked.aliked_conf(self.model_name, self.conf), self.device)

    def extract(self, view: View) -> Features:
        return aliked.aliked_features(self.extractor, view, self.device)


class SuperPointLightGlue(_LightGlueBaseline):
    name = "superpoint-lightglue"
    summary = "SuperPoint + LightGlue"
    features = "superpoint"
    default_conf = {
        "nms_radius": 4,  # SuperPoint non-maximum suppression radius in pixels
        "detection_threshold": 0.0005,  # minimum keypoint probability (LightGlue's SuperPoint setting)
        "remove_borders": 4,  # drop keypoints this close (px) to the border
        **_LG_CONF,
    }
    weights = (catalog.spec("superpoint_v1.pth"), lightglue_weight_spec("superpoint"))
    licence = "Magic Leap non-commercial (SuperPoint) + Apache-2.0 (LightGlue)"
    extractor, extractor_input = "superpoint", "gray"
    extractor_keys = ("nms_radius", "detection_threshold", "remove_borders")

    @classmethod
    def extractor_weights(cls, conf: dict):
        # deferred: superpoint.py imports torch; this module does not (planning a disk-/aliked-lightglue run)
        from .superpoint import SUPERPOINT_WEIGHTS

        return (SUPERPOINT_WEIGHTS,)

    def _setup_extractor(self) -> None:
        # deferred: torch, as in extractor_weights
        from .superpoint import SUPERPOINT_WEIGHTS, load_superpoint

        c = self.conf
        self.extractor = load_superpoint(
            self.weight_path(SUPERPOINT_WEIGHTS),
            max_num_keypoints=int(c["max_keypoints"]),
            nms_radius=int(c["nms_radius"]),
            detection_threshold=float(c["detection_threshold"]),
            remove_borders=int(c["remove_borders"]),
        ).to(self.device)

    def extract(self, view: View) -> Features:
        from .superpoint import superpoint_features  # deferred: torch, as in extractor_weights

        return superpoint_features(self.extractor, view, "gray", self.device)
