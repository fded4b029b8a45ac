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


class _FeatureMap:
    """kornia ALIKED's (C, H, W) feature map before its L2 normalisation, read at pixels without being
    built.

    kornia concatenates the gated full-resolution branch ``x1`` with the three coarser branches
    upsampled to full resolution (bilinear, ``align_corners=True``) into a (C = 128, H, W) map: 128
    floats a pixel, about 157 MB at 640x480 and 1.2 GB at 2016x1200, written and read once for a
    descriptor head that reads 9 + 16 x 4 pixels a keypoint. :meth:`at` gives the same vectors at the
    pixels asked for: ``x1`` read there, each coarse branch interpolated there as ``nn.Upsample``
    interpolates it (the source index and weights in float32, as PyTorch's CPU kernel computes them).
    Each branch is kept as rows of pixels (h * w, C/4), so a read copies one pixel's channels at once.
    """

    def __init__(self, x1, coarse, pad_top: int, pad_left: int, size_hw: tuple[int, int]):
        self.padded_hw = tuple(x1.shape[2:])
        self.rows1 = _pixel_rows(x1)  # (Hp * Wp, C/4): the padded full-resolution branch
        self.coarse = [(_pixel_rows(x), tuple(x.shape[2:])) for x in coarse]  # (h * w, C/4), (h, w)
        self.pad_top, self.pad_left = pad_top, pad_left
        self.shape = (x1.shape[1] * (1 + len(coarse)), *size_hw)  # (C, H, W) of the unpadded map
        self.dtype, self.device = x1.dtype, x1.device

    def at(self, ys, xs):
        """The map's vectors (..., C) at integer pixels ``ys``, ``xs`` (same shape) of the unpadded image."""
        import torch

        py, px = ys + self.pad_top, xs + self.pad_left
        parts = [_rows_at(self.rows1, py * self.padded_hw[1] + px)]
        for rows, hw in self.coarse:
            parts.append(_upsampled_at(rows, hw, py, px, self.padded_hw))
        return torch.cat(parts, dim=-1)


def _pixel_rows(x):
    """A (1, C, h, w) map as contiguous (h * w, C) rows, one pixel each (a view when ``x`` is
    channels_last, else a copy: index_select on a strided view reads each channel apart)."""
    return x[0].permute(1, 2, 0).contiguous().view(-1, x.shape[1])


def _rows_at(rows, index):
    """``rows[index]`` for an integer ``index`` of any shape: (..., C)."""
    return rows.index_select(0, index.reshape(-1)).view(*index.shape, rows.shape[1])


def _source_index(dst, in_size: int, out_size: int):
    """``nn.Upsample(mode="bilinear", align_corners=True)``'s source of output indices ``dst`` along one
    axis: (lower index, upper index, lower weight, upper weight)."""
    import torch

    f32 = torch.float32
    scale = torch.tensor(in_size - 1, dtype=f32) / torch.tensor(max(out_size - 1, 1), dtype=f32)
    src = scale * dst.to(f32)
    i0 = src.long()  # src >= 0: truncation is floor
    w1 = (src - i0.to(f32)).clamp(0, 1)
    i1 = i0 + (i0 < in_size - 1).long()
    return i0, i1, (1 - w1)[..., None], w1[..., None]


def _upsampled_at(rows, in_hw, py, px, out_hw):
    """The bilinear upsampling (``align_corners=True``) from ``in_hw`` to ``out_hw`` of a map held as
    ``rows`` (h * w, C), at output pixels ``py``, ``px`` (same shape): (..., C)."""
    y0, y1, wy0, wy1 = _source_index(py, in_hw[0], out_hw[0])
    x0, x1, wx0, wx1 = _source_index(px, in_hw[1], out_hw[1])
    w = in_hw[1]
    top = wx0 * _rows_at(rows, y0 * w + x0) + wx1 * _rows_at(rows, y0 * w + x1)
    bottom = wx0 * _rows_at(rows, y1 * w + x0) + wx1 * _rows_at(rows, y1 * w + x1)
    return wy0 * top + wy1 * bottom


def _dense_maps(model, image):
    """kornia ALIKED's backbone and score head on ``image`` (1, 3, H, W), as ``extract_dense_map`` runs
    them, without the full-resolution concatenated map: the feature map as a :class:`_FeatureMap`
    and the score map (1, 1, H, W).

    The score head's first layer is a 1x1 convolution without bias of the concatenated map, so it is
    the sum of one 1x1 convolution per branch; a 1x1 convolution and bilinear upsampling are both
    linear and act on different axes, so each coarse branch is convolved at its own resolution (to
    8 channels instead of 32) and upsampled after. The padded image enters in the channels_last
    layout, which the convolutions keep: PyTorch's CPU average pooling is several times faster on
    it (the same values), and the full-resolution branch's pixel rows are then a view. Values
    differ from kornia's by float rounding only (tests/test_baselines_speed.py)."""
    import torch
    import torch.nn.functional as F
    from kornia.feature.aliked.aliked import InputPadder

    padder = InputPadder(image.shape[-2], image.shape[-1], 32)
    image = padder.pad(image).contiguous(memory_format=torch.channels_last)
    x1 = model.block1(image)
    x2 = model.block2(model.pool2(x1))
    x3 = model.block3(model.pool4(x2))
    x4 = model.block4(model.pool4(x3))
    x1 = model.gate(model.conv1(x1))
    x2 = model.gate(model.conv2(x2))
    x3 = model.gate(model.conv3(x3))
    x4 = model.gate(model.conv4(x4))
    first, rest = model.score_head[0], model.score_head[1:]
    w = first.weight.split(x1.shape[1], dim=1)  # one (8, C/4, 1, 1) block per branch, in cat order
    s = F.conv2d(x1, w[0])
    for x, wk, up in zip((x2, x3, x4), w[1:], (model.upsample2, model.upsample8, model.upsample32)):
        s = s + up(F.conv2d(x, wk))
    score_map = torch.sigmoid(rest(s))
    pad_left, _, pad_top, _ = padder._pad
    fmap = _FeatureMap(x1, (x2, x3, x4), pad_top, pad_left, (padder.ht, padder.wd))
    return fmap, padder.unpad(score_map)


def _sample_normalized(fmap, ix, iy):
    """Bilinear samples (M, C) of the L2-normalised ``fmap`` (a :class:`_FeatureMap`) at pixel positions
    ``ix``, ``iy`` (M,), zero outside the map: ``grid_sample(normalize(fmap), align_corners=True)``
    with the four corner vectors normalised as they are read, so the full map is never normalised."""
    import torch
    import torch.nn.functional as F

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
        out = out + F.normalize(fmap.at(ys, xs), p=2.0, dim=-1) * torch.where(inside, weight, 0)[:, None]
    return out


def _patches(fmap, kpts_wh, ps: int):
    """kornia's ``get_patches`` on ``fmap`` (a :class:`_FeatureMap`): the (N, C, ps, ps) pixels of the
    ps x ps windows at keypoints ``kpts_wh`` (N, 2) (integer px), clamped inside the map as kornia
    clamps them."""
    import torch

    _c, h, w = fmap.shape
    corner = (kpts_wh - ps / 2 + 1).long()
    cx = corner[:, 0].clamp(min=0, max=w - 1 - ps)
    cy = corner[:, 1].clamp(min=0, max=h - 1 - ps)
    offset = torch.arange(ps, device=corner.device)
    ys = cy[:, None, None] + offset[None, :, None]
    xs = cx[:, None, None] + offset[None, None, :]
    return fmap.at(ys, xs).permute(0, 3, 1, 2)


def _sparse_descriptors(head, fmap, kpts_norm):
    """kornia's SDDH descriptor head (no mask, aggregation weights) for one image's keypoints
    ``kpts_norm`` (N, 2) in [-1, 1] on the unnormalised map ``fmap`` (a :class:`_FeatureMap`): (N, C)."""
    import torch
    import torch.nn.functional as F

    c, h, w = fmap.shape
    wh = torch.tensor(
        [[w - 1, h - 1]], device=fmap.device, dtype=torch.promote_types(fmap.dtype, torch.float32)
    )
    max_offset = max(h, w) / 4.0
    conv_offset, gate, conv_offset_1x1 = head.offset_conv
    kpts_wh = (kpts_norm / 2 + 0.5) * wh
    n = len(kpts_wh)
    patch = F.normalize(_patches(fmap, kpts_wh.long(), head.kernel_size), p=2.0, dim=1)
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
    """Whether ``model`` has the modules :func:`aliked_maps` reads (kornia 0.9's ALIKED), a score head
    that starts with a bias-free 1x1 convolution of its four equal branches, and an SDDH head without
    mask or 1x1 aggregation (the official variants')."""
    try:
        from kornia.feature.aliked.aliked import InputPadder  # noqa: F401
    except ImportError:
        return False
    head = getattr(model, "desc_head", None)
    first = getattr(model, "score_head", [None])[0]
    branches = [getattr(model, f"conv{i}", None) for i in range(1, 5)]
    widths = [getattr(b, "out_channels", None) for b in branches]
    if not (
        getattr(first, "kernel_size", None) == (1, 1)
        and getattr(first, "bias", 0) is None
        and None not in widths
        and len(set(widths)) == 1
        and first.in_channels == sum(widths)
    ):
        return False  # the score head must start with a bias-free 1x1 convolution of the 4 equal branches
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

    kornia builds and normalises the whole (C, H, W) feature map (C = 128 at full resolution) before
    its descriptor head reads it at 9 + 16 x 4 pixels around each keypoint; here the map is never
    built (:class:`_FeatureMap`, :func:`_dense_maps`) and only the pixels the head reads are
    computed and normalised, as it reads them. Values differ from kornia's by float rounding only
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
    desc = _sparse_descriptors(head, fmap, keypoints[0])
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
