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


def _dense_maps(model, image):
    """kornia ALIKED's backbone and score head on ``image`` (1, 3, H, W), as ``extract_dense_map`` runs
    them, but with the (1, C, H, W) feature map returned *before* its per-pixel L2 normalisation (a
    view cropped out of the padding) and the score map (1, 1, H, W).

    The four branches are made channels_last before they are upsampled and concatenated, so the map
    comes out with each pixel's C channels side by side: the descriptor head then reads whole
    pixels (from the default layout, one pixel's reads touch C planes, and they cost more than the
    normalisation saved), and kornia itself transposes the whole map to that layout to normalise it."""
    import torch
    from kornia.feature.aliked.aliked import InputPadder

    padder = InputPadder(image.shape[-2], image.shape[-1], 32)
    image = padder.pad(image)
    x1 = model.block1(image)
    x2 = model.block2(model.pool2(x1))
    x3 = model.block3(model.pool4(x2))
    x4 = model.block4(model.pool4(x3))
    cl = torch.channels_last  # see the docstring
    x1 = model.gate(model.conv1(x1.contiguous(memory_format=cl)))
    x2 = model.gate(model.conv2(x2)).contiguous(memory_format=cl)
    x3 = model.gate(model.conv3(x3)).contiguous(memory_format=cl)
    x4 = model.gate(model.conv4(x4)).contiguous(memory_format=cl)
    x1234 = torch.cat([x1, model.upsample2(x2), model.upsample8(x3), model.upsample32(x4)], dim=1)
    score_map = torch.sigmoid(model.score_head(x1234))
    return padder.unpad(x1234), padder.unpad(score_map)


def _normalized_at(fmap, ys, xs):
    """The L2-normalised feature vectors of the (C, H, W) map ``fmap`` at integer pixels: (..., C)."""
    import torch.nn.functional as F

    return F.normalize(fmap.permute(1, 2, 0)[ys, xs], p=2.0, dim=-1)


def _sample_normalized(fmap, ix, iy):
    """Bilinear samples (M, C) of the L2-normalised ``fmap`` (C, H, W) at pixel positions ``ix``, ``iy``
    (M,), zero outside the map: ``grid_sample(normalize(fmap), align_corners=True)`` with the four
    corner vectors normalised as they are read, so the full map is never normalised."""
    import torch

    _c, h, w = fmap.shape
    x0, y0 = ix.floor(), iy.floor()
    x1, y1 = x0 + 1, y0 + 1
    out = 0
    for cx, cy, weight in (
        (x0, y0, (x1 - ix) * (y1 - iy)),
        (x1, y0, (ix - x0) * (y1 - iy)),
        (x0, y1, (x1 - ix) * (iy - y0)),
        (x1, y1, (ix - x0) * (iy - y0)),
    ):
        inside = (cx >= 0) & (cx <= w - 1) & (cy >= 0) & (cy <= h - 1)
        xs = cx.clamp(0, w - 1).long()
        ys = cy.clamp(0, h - 1).long()
        out = out + _normalized_at(fmap, ys, xs) * torch.where(inside, weight, 0)[:, None]
    return out


def _sparse_descriptors(head, fmap, kpts_norm):
    """kornia's SDDH descriptor head (no mask, aggregation weights) for one image's keypoints
    ``kpts_norm`` (N, 2) in [-1, 1] on the unnormalised map ``fmap`` (C, H, W): (N, C)."""
    import torch
    import torch.nn.functional as F
    from kornia.feature.aliked.aliked import get_patches

    c, h, w = fmap.shape
    wh = torch.tensor(
        [[w - 1, h - 1]], device=fmap.device, dtype=torch.promote_types(fmap.dtype, torch.float32)
    )
    max_offset = max(h, w) / 4.0
    conv_offset, gate, conv_offset_1x1 = head.offset_conv
    kpts_wh = (kpts_norm / 2 + 0.5) * wh
    n = len(kpts_wh)
    patch = F.normalize(get_patches(fmap, kpts_wh.long(), head.kernel_size), p=2.0, dim=1)
    offset = gate(
        F.linear(patch.flatten(1), conv_offset.weight.flatten(1), conv_offset.bias)[:, :, None, None]
    )
    offset = F.linear(offset.flatten(1), conv_offset_1x1.weight.flatten(1), conv_offset_1x1.bias)
    offset = offset.clamp(-max_offset, max_offset).view(n, 2, head.n_pos).permute(0, 2, 1)
    pos = 2.0 * (kpts_wh.unsqueeze(1) + offset) / wh[None] - 1  # (N, n_pos, 2) in [-1, 1]
    pos = pos.reshape(-1, 2).to(fmap.dtype)
    # grid_sample's own mapping of a normalised coordinate to pixels (align_corners=True)
    ix, iy = (pos[:, 0] + 1) / 2 * (w - 1), (pos[:, 1] + 1) / 2 * (h - 1)
    features = _sample_normalized(fmap, ix, iy).reshape(n, head.n_pos, c)
    features = torch.selu_(F.linear(features, head.sf_conv.weight.flatten(1), head.sf_conv.bias))
    descs = features.flatten(1) @ head.agg_weights.flatten(0, 1)
    return F.normalize(descs, p=2.0, dim=1)


def _reads_like_kornia_0_9(model) -> bool:
    """Whether ``model`` has the modules :func:`aliked_maps` reads (kornia 0.9's ALIKED) and an SDDH
    head without mask or 1x1 aggregation (the official variants')."""
    try:
        from kornia.feature.aliked.aliked import InputPadder, get_patches  # noqa: F401
    except ImportError:
        return False
    head = getattr(model, "desc_head", None)
    parts = ("block1", "block4", "conv4", "upsample32", "score_head", "dkd", "gate", "pool4")
    return (
        all(hasattr(model, a) for a in parts)
        and head is not None
        and not getattr(head, "mask", True)
        and not getattr(head, "conv2d", True)
        and hasattr(head, "agg_weights")
        and len(getattr(head, "offset_conv", ())) == 3
    )


def aliked_maps(model, image):
    """kornia ALIKED on ``image`` (1, 3, H, W): (keypoints (N, 2) px, scores (N,), descriptors (N, D)),
    as ``model(image)[0]`` gives them.

    kornia normalises the whole (C, H, W) feature map (C = 128 at full resolution) before its
    descriptor head reads it at 9 + 16 pixels around each keypoint; here only the pixels the head
    reads are normalised, as it reads them. Values differ from kornia's by float rounding only
    (tests/test_baselines_speed.py). A head other than the official variants' (mask or 1x1
    aggregation), or a kornia without the pieces used here, runs through kornia's forward.
    """
    import torch

    head = getattr(model, "desc_head", None)
    if not (_reads_like_kornia_0_9(model) and image.shape[1] == 3):
        f = model(image)[0]
        return f.keypoints, f.keypoint_scores, f.descriptors
    fmap, score_map = _dense_maps(model, image)
    keypoints, scores, _ = model.dkd(score_map)
    desc = _sparse_descriptors(head, fmap[0], keypoints[0])
    h, w = image.shape[2:]
    wh = torch.tensor(
        [w - 1, h - 1], device=image.device, dtype=torch.promote_types(image.dtype, torch.float32)
    )
    return wh * (keypoints[0] + 1) / 2.0, scores[0], desc


def aliked_features(model, view: View, device: str = "cpu") -> Features:
    """Run ALIKED on one RGB view: keypoints (N, 2) px sorted by score, descriptors (N, D) L2-normalised."""
    import torch

    x = image_to_tensor(view.image, device)
    with torch.inference_mode():
        kpts, scores, desc = aliked_maps(model, x)
    kpts = kpts.float().cpu().numpy()
    scores = scores.float().cpu().numpy()
    desc = desc.float().cpu().numpy()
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
