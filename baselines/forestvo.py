"""``forestvo``: ForestVO, a registry matcher followed by the pose transformer
(``baselines/pose_transformer.py``), chained into a trajectory by ``forestbench.vo``.

The model loads when the baseline is built: listing baselines imports no torch.
"""

from __future__ import annotations

import logging

import numpy as np

from forestbench.baselines import get_baseline

from .base import Baseline

logger = logging.getLogger(__name__)


class ForestVO(Baseline):
    """Registry entry ``forestvo``: a registry matcher + the pose transformer, chained into a trajectory."""

    name = "forestvo"
    summary = "matcher + pose transformer (visual odometry)"
    kind = "vo"
    licence = "GPL-3.0-or-later (code); the matcher's own licence applies to its weights"
    default_conf = {
        "matcher": "superpoint-lightglue",  # the matcher, named as any baseline is (the paper's)
        "matcher_conf": None,  # dict of overrides for the matcher's default_conf (None: its defaults)
        "checkpoint": None,  # path of a trained PoseTransformer checkpoint (forestbench train forestvo)
        "max_matches": 2048,  # keep at most this many matches per pair (highest score first)
        "model": None,  # PoseTransformer conf dict, used only without a checkpoint (random weights: tests)
    }

    @classmethod
    def missing_inputs(cls, conf: dict) -> str:
        if conf.get("checkpoint") is None:
            return "checkpoint=PATH (a trained pose transformer: forestbench train forestvo)"
        return ""

    def _setup(self) -> None:
        # deferred: torch; this class's module is what `forestbench baselines` imports
        from .pose_transformer import PoseTransformer, load_pose_transformer

        user = dict(self.conf["matcher_conf"] or {})
        mconf = {"device": self.device, "weights_dir": self.conf["weights_dir"], **user}
        if "max_keypoints" not in user:
            mconf["max_keypoints"] = self.conf["max_keypoints"]
        self.matcher = get_baseline(self.conf["matcher"], **mconf)
        if self.conf["checkpoint"]:
            self.model = load_pose_transformer(self.conf["checkpoint"], self.device)
        else:
            logger.warning("forestvo: no checkpoint given; the pose transformer has random weights")
            self.model = PoseTransformer(self.conf["model"] or {}).to(self.device).eval()

    def extract(self, view):
        return self.matcher.extract(view)

    def match(self, f0, f1):
        return self.matcher.match(f0, f1)

    def match_pair(self, view0, view1):
        return self.matcher.match_pair(view0, view1)

    def relative_pose(
        self,
        kpts0: np.ndarray,
        kpts1: np.ndarray,
        scores: np.ndarray | None = None,
        image_size_wh: tuple[int, int] | None = None,
    ) -> np.ndarray:
        """T_rel (4, 4) NED (camera i+1 in camera i) from matched pixels kpts0, kpts1 (M, 2)."""
        import torch  # deferred: torch, as in _setup

        from .pose_transformer import outputs_to_T, pad_batch  # deferred: torch, as in _setup

        coords = np.concatenate([kpts0, kpts1], axis=1).astype(np.float32)
        if len(coords) > self.conf["max_matches"]:
            order = np.argsort(-scores) if scores is not None else np.arange(len(coords))
            coords = coords[np.sort(order[: self.conf["max_matches"]])]
        c, m = pad_batch([coords])
        with torch.no_grad():
            out = self.model(c.to(self.device), m.to(self.device), image_size_wh)
        self.synchronize()
        return outputs_to_T(out["t"], out["R"])[0]
