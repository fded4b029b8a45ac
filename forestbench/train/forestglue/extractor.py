"""The frozen feature extractor of ForestGlue training: the baselines' ALIKED or SuperPoint, never trained.

The network is the one ForestGlue checkpoints store and the ``forestglue`` baseline rebuilds
(:func:`forestbench.baselines.forestglue.build_extractor`), run by the baselines' own feature
functions; ``hash`` (config and weight identity) names the feature caches it fills.
"""

from __future__ import annotations

from pathlib import Path

import torch

from forestbench.baselines import catalog
from forestbench.baselines.aliked import AlikedNN, aliked_features
from forestbench.baselines.forestglue import build_extractor
from forestbench.baselines.lightglue import SuperPointLightGlue
from forestbench.baselines.superpoint import (
    SUPERPOINT_WEIGHTS,
    input_channels,
    multimodal_from_pretrained,
    superpoint_features,
)
from forestbench.baselines.weights import find_weight, safe_torch_load
from forestbench.core.cache import config_hash, file_digest
from forestbench.core.errors import ConfigError, InputError
from forestbench.core.registry import merge_config
from forestbench.core.types import Features, View

default_conf = {
    "name": "aliked",  # "aliked" (kornia, real weights) | "superpoint" (forestbench's multi-modal SuperPoint)
    "model_name": "aliked-t16",  # ALIKED variant (aliked-t16: 64-D descriptors, aliked-n16: 128-D)
    "input_mode": "gray",  # SuperPoint input: gray | rgb | rgbd | stereo (ALIKED is always rgb)
    "weights": None,  # file path; None: the official file from the weights dir; "random": seeded random
    "random_seed": 0,  # seed of "random" weights
    # SuperPoint's "random" weights: "torch" (PyTorch's default layer init) | "kaiming" (He-normal
    # convolutions, zero biases; PyTorch's small default gains make the descriptors nearly identical)
    "random_init": "torch",
    "max_keypoints": 512,  # top-K keypoints per image (paper: 512 for depth fine-tuning)
    "detection_threshold": -1.0,  # ALIKED: <= 0 is top-K mode; SuperPoint: heatmap threshold (0.005 if <= 0)
    "nms_radius": 2,  # non-maximum suppression radius in pixels (SuperPoint's default is 4)
}

#: Values of ``extractor.random_init``.
RANDOM_INITS = ("torch", "kaiming")


class FrozenExtractor:
    """A feature extractor whose weights never train; ``hash`` names its feature caches."""

    def __init__(self, conf: dict | None = None, *, weights_dir=None, device: str = "cpu"):
        self.conf = c = merge_config(default_conf, conf, "extractor")
        self.device, name = device, c["name"]
        if c["random_init"] not in RANDOM_INITS:
            raise ConfigError(
                f"extractor.random_init must be one of {', '.join(RANDOM_INITS)}, got {c['random_init']!r}"
            )
        if c["random_init"] != "torch" and (name != "superpoint" or c["weights"] != "random"):
            raise ConfigError(
                "extractor.random_init applies to SuperPoint with weights = 'random' only "
                f"(got name {name!r}, weights {c['weights']!r})"
            )
        if name not in ("aliked", "superpoint"):
            raise ConfigError(f"extractor.name must be 'aliked' or 'superpoint', got {name!r}")
        self.input_mode = "rgb" if name == "aliked" else c["input_mode"]
        state, self.weights_id = self._initial_state(weights_dir)
        if c["weights"] == "random":
            torch.manual_seed(int(c["random_seed"]))
        self.model = build_extractor(self.input_mode, self._model_conf(), state, "extractor", name)
        if c["random_init"] == "kaiming":  # He-normal convolutions (fan-in, ReLU gain), zero biases
            for m in self.model.modules():
                if isinstance(m, torch.nn.Conv2d):
                    torch.nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
                    if m.bias is not None:
                        torch.nn.init.zeros_(m.bias)
        self.model.eval().to(device)
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.hash = config_hash({"conf": c, "weights": self.weights_id})

    def _model_conf(self) -> dict:
        """Constructor keywords: kornia ALIKED's, or forestbench SuperPoint's."""
        c = self.conf
        if c["name"] == "aliked":
            return {
                "model_name": c["model_name"],
                "max_num_keypoints": int(c["max_keypoints"]),
                "detection_threshold": float(c["detection_threshold"]),
                "nms_radius": int(c["nms_radius"]),
            }
        th = float(c["detection_threshold"]) if float(c["detection_threshold"]) > 0 else 0.005
        return {
            "input_channels": input_channels(c["input_mode"]),
            "max_num_keypoints": int(c["max_keypoints"]),
            "detection_threshold": th,
            "nms_radius": int(c["nms_radius"]),
        }

    def _initial_state(self, weights_dir) -> tuple[dict | None, str]:
        """(state dict or None for random weights, weight identity)."""
        c = self.conf
        if c["weights"] == "random":
            suffix = f":{c['random_init']}" if c["name"] == "superpoint" else ""
            return None, f"random:{c['random_seed']}{suffix}"
        if c["weights"]:
            path = Path(c["weights"]).expanduser()
            if not path.is_file():
                raise InputError("extractor weight file not found", path=path)
        else:  # the catalog's spec: its sha256, its package file
            filename = f"{c['model_name']}.pth" if c["name"] == "aliked" else "superpoint_v1.pth"
            path = find_weight(catalog.spec(filename), weights_dir)
        state = safe_torch_load(path)
        if (
            isinstance(state, dict) and state.get("format") == "forestglue"
        ):  # a ForestGlue checkpoint's extractor
            state = state["extractor"]["state_dict"]
        if c["name"] == "superpoint" and state["conv1a.weight"].shape[1] == 1 and self.input_mode != "gray":
            state = multimodal_from_pretrained(state, self.input_mode)
        return state, file_digest(path)

    def __call__(self, view: View) -> Features:
        if self.conf["name"] == "aliked":
            f = aliked_features(self.model, view, self.device)
        else:
            f = superpoint_features(self.model, view, self.input_mode, self.device)
        k = int(self.conf["max_keypoints"])
        if k > 0 and len(f) > k:  # both extractors sort best first
            f = Features(f.keypoints[:k], f.scores[:k], f.descriptors[:k], f.image_size_wh, f.extra)
        return f

    def features_key(self) -> dict:
        """What names this extractor's features in a features cache (``forestbench.core.features_cache``),
        in the runner's terms: {"extractor": <config>, "weights_sha256": {<file name>: <digest>}}.

        ALIKED, and SuperPoint on gray images, are the extractors of the ``aliked-nn`` and
        ``superpoint-lightglue`` baselines (one network, one feature function): the key is those
        baselines' ``extractor_config`` of the same settings, so a run of either on a pair set and
        training on it share the frames' features. The other SuperPoint inputs (rgb, rgbd, stereo) are
        no baseline's: their key has that ``input``, and random weights their seed as the digest."""
        c = self.conf
        if c["name"] == "aliked":
            extractor = AlikedNN.extractor_config(
                {"model_name": c["model_name"], **self._shared_keys(), "nms_radius": int(c["nms_radius"])}
            )
            filename = f"{c['model_name']}.pth"
        else:
            th = float(c["detection_threshold"]) if float(c["detection_threshold"]) > 0 else 0.005
            conf = {**self._shared_keys(), "detection_threshold": th, "nms_radius": int(c["nms_radius"])}
            conf["remove_borders"] = int(self.model.conf["remove_borders"])
            extractor = {**SuperPointLightGlue.extractor_config(conf), "input": self.input_mode}
            filename = SUPERPOINT_WEIGHTS.filename
        return {"extractor": extractor, "weights_sha256": {filename: self.weights_id}}

    def _shared_keys(self) -> dict:
        return {
            "max_keypoints": int(self.conf["max_keypoints"]),
            "device": str(self.device),
            "detection_threshold": float(self.conf["detection_threshold"]),
        }

    @property
    def descriptor_dim(self) -> int:
        if self.conf["name"] == "aliked":
            return 64 if self.conf["model_name"] == "aliked-t16" else 128
        return int(self.model.conf["descriptor_dim"])

    def checkpoint_entry(self) -> dict:
        """The "extractor" entry of a ForestGlue checkpoint."""
        model_conf = self._model_conf() if self.conf["name"] == "aliked" else dict(self.model.conf)
        return {
            "name": self.conf["name"],
            "input_mode": self.input_mode,
            "conf": model_conf,
            "state_dict": {k: v.detach().cpu() for k, v in self.model.state_dict().items()},
        }
