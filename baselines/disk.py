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


def _sparse_head(model):
    """The last convolution of kornia's DISK U-Net and the blocks before it, or None if the network is
    not built the way :func:`_disk_dense_input` reads it (then the whole network runs)."""
    import torch.nn as nn

    try:
        from kornia.feature.disk.detector import heatmap_to_keypoints  # noqa: F401 - what disk_maps uses
    except ImportError:
        return None
    up = getattr(getattr(model, "unet", None), "path_up", None)
    block = up[-1] if up is not None and len(up) else None
    layers = list(getattr(block, "conv", ()))
    if len(layers) != 4 or not isinstance(layers[3], nn.Conv2d):
        return None
    conv = layers[3]
    k = conv.kernel_size
    same = conv.padding == "same" or conv.padding == (k[0] // 2, k[1] // 2)
    if not (same and k[0] % 2 and k[0] == k[1] and conv.stride == (1, 1) and conv.dilation == (1, 1)):
        return None
    if conv.groups != 1 or conv.out_channels != model.desc_dim + 1 or conv.bias is None:
        return None
    return conv


def _disk_last_input(model, x):
    """The U-Net of ``model`` on ``x`` (B, 3, H, W) up to the input of its last convolution:
    (B, C, H, W), after that block's upsampling, concatenation, instance norm and PReLU."""
    import torch

    unet = model.unet
    features = [x]
    for layer in unet.path_down:
        features.append(layer(features[-1]))
    bottom, horizontal = features[-1], features[-2::-1]
    for layer, hor in zip(unet.path_up[:-1], horizontal):
        bottom = layer(bottom, hor)
    last = unet.path_up[-1]
    combined = torch.cat([last.upsample(bottom), horizontal[len(unet.path_up) - 1]], dim=1)
    norm, gate, dropout, _conv = last.conv
    return dropout(gate(norm(combined)))


def _conv_at(z, conv, channels: slice, xy):
    """``conv`` (zero "same" padding) of the (C, H, W) map ``z`` evaluated at the integer pixels ``xy``
    (N, 2), output ``channels`` only: (N, len(channels)). One matrix product over the N windows."""
    import torch

    c, h, w = z.shape
    k = conv.kernel_size[0]
    steps = torch.arange(k, device=z.device) - k // 2
    ys = xy[:, 1, None] + steps  # (N, k)
    xs = xy[:, 0, None] + steps
    inside = ((ys >= 0) & (ys < h))[:, :, None] & ((xs >= 0) & (xs < w))[:, None, :]  # (N, k, k)
    window = z[:, ys.clamp(0, h - 1)[:, :, None], xs.clamp(0, w - 1)[:, None, :]]  # (C, N, k, k)
    window = (window * inside).permute(1, 0, 2, 3).reshape(len(xy), c * k * k)
    weight = conv.weight[channels].reshape(-1, c * k * k)
    return torch.addmm(conv.bias[channels], window, weight.T)


def disk_maps(model, x, max_keypoints: int, nms_window: int, score_threshold: float):
    """DISK on ``x`` (1, 3, H, W): (keypoints (N, 2) integer pixels in raster order, logits (N,),
    descriptors (N, D) L2-normalised), as ``model(x, n, window_size, score_threshold,
    pad_if_not_divisible=True)`` gives them.

    kornia's forward runs the U-Net's last convolution (C -> D + 1 channels, k x k) on every pixel, but
    only the heatmap channel is needed everywhere: the D descriptor channels are read at the N
    keypoints only. Here the heatmap is that convolution's last output channel alone, and the
    descriptors are the same convolution evaluated at the keypoints' windows (about three quarters of
    DISK's CPU time at 640x480 was the dense descriptor map). Values differ from kornia's by float
    rounding only (tests/test_baselines_speed.py).
    """
    import torch
    import torch.nn.functional as F
    from kornia.feature.disk.detector import heatmap_to_keypoints

    conv = _sparse_head(model)
    h, w = x.shape[2:]
    if conv is None:
        f = model(
            x,
            n=max_keypoints,
            window_size=nms_window,
            score_threshold=score_threshold,
            pad_if_not_divisible=True,
        )[0]
        return f.keypoints, f.detection_scores, f.descriptors
    # Zero padding to a multiple of 16 at the bottom and right, as kornia's pad_if_not_divisible does;
    # the heatmap is cropped back before the suppression, so keypoints never fall in it.
    x = F.pad(x, (0, -w % 16, 0, -h % 16), value=0.0)
    z = _disk_last_input(model, x)
    d = model.desc_dim
    k = conv.kernel_size[0]
    heatmap = F.conv2d(z, conv.weight[d:], conv.bias[d:], padding=k // 2)[..., :h, :w]
    kp = heatmap_to_keypoints(
        heatmap, n=max_keypoints, window_size=nms_window, score_threshold=score_threshold
    )
    xy = kp[0].xys
    desc = F.normalize(_conv_at(z[0], conv, slice(0, d), xy), dim=-1)
    return xy.to(torch.promote_types(desc.dtype, torch.float32)), kp[0].detection_logp, desc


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
        kpts, scores, desc = disk_maps(model, x, int(max_keypoints), int(nms_window), float(score_threshold))
    kpts = kpts.float().cpu().numpy()
    scores = scores.float().cpu().numpy()
    desc = desc.float().cpu().numpy()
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
