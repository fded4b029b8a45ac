"""SuperPoint keypoint detector and descriptor (DeTone et al., CVPR-W 2018), written from the paper.

The layer names and shapes equal the official release (``superpoint_v1.pth``), so that file loads
with ``strict=True``: a VGG-style encoder ``conv1a..conv4b`` (three 2x2 max-pools, stride 8), a
detector head ``convPa, convPb`` (65 channels: 64 positions of an 8x8 cell plus a "no keypoint"
dustbin) and a descriptor head ``convDa, convDb`` (256 channels, bilinearly interpolated and
L2-normalised). ForestGlue's multi-modal variants only change the input channels of ``conv1a``
(gray 1, rgb 3, rgbd 4, stereo 6); :func:`multimodal_from_pretrained` initialises them from the
1-channel weights.

Official weights: Magic Leap non-commercial licence (this code: GPL-3.0-or-later).
"""

from __future__ import annotations

import logging

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from forestbench.core.errors import ConfigError, InputError, did_you_mean
from forestbench.core.types import Features, View

from .catalog import spec as catalog_spec
from .weights import WeightSpec, load_state_dict_strict, safe_torch_load

logger = logging.getLogger(__name__)

#: superpoint_v1.pth (Magic Leap non-commercial); the spec lives in the weights catalog.
SUPERPOINT_WEIGHTS: WeightSpec = catalog_spec("superpoint_v1.pth")

#: Keypoint scores closer than this are tied and ordered by raster position (see strongest_first).
SCORE_RESOLUTION = 2.0**-16

#: Input channels of each ForestGlue input mode.
INPUT_CHANNELS = {"gray": 1, "rgb": 3, "rgbd": 4, "stereo": 6}

#: Depth above this (metres) is sky or a far-plane placeholder (TartanAir uses ~1e4), not geometry.
MAX_VALID_DEPTH_M = 1000.0

# (name, in, out, kernel) of every convolution, in the order of the official state dict.
_ENCODER = (
    ("conv1a", None, 64),
    ("conv1b", 64, 64),
    ("conv2a", 64, 64),
    ("conv2b", 64, 64),
    ("conv3a", 64, 128),
    ("conv3b", 128, 128),
    ("conv4a", 128, 128),
    ("conv4b", 128, 128),
)


def input_channels(input_mode: str) -> int:
    try:
        return INPUT_CHANNELS[input_mode]
    except KeyError:
        raise ConfigError(f"unknown input_mode {input_mode!r}; valid: {', '.join(INPUT_CHANNELS)}") from None


class SuperPoint(nn.Module):
    default_conf = {
        "input_channels": 1,  # 1 gray (official), 3 rgb, 4 rgb+depth, 6 left+right rgb (ForestGlue)
        "descriptor_dim": 256,  # channels of convDb; 256 in the official model
        "nms_radius": 4,  # non-maximum suppression radius in pixels (window 2r+1)
        "max_num_keypoints": None,  # keep the top-k by score; None keeps all above the threshold
        "detection_threshold": 0.005,  # minimum keypoint probability (softmax over the 65 cell bins)
        "remove_borders": 4,  # drop keypoints closer than this many pixels to the heatmap border
    }
    cell = 8  # stride of the encoder (three 2x2 pools)

    def __init__(self, **conf):
        super().__init__()
        unknown = set(conf) - set(self.default_conf)
        if unknown:
            raise ConfigError(
                f"SuperPoint: unknown config keys {sorted(unknown)}"
                f"{did_you_mean(sorted(unknown), self.default_conf)}; "
                f"valid: {', '.join(self.default_conf)}"
            )
        self.conf = {**self.default_conf, **conf}
        c_in = int(self.conf["input_channels"])
        for name, cin, cout in _ENCODER:
            setattr(self, name, nn.Conv2d(c_in if cin is None else cin, cout, 3, padding=1))
        self.convPa = nn.Conv2d(128, 256, 3, padding=1)
        self.convPb = nn.Conv2d(256, self.cell * self.cell + 1, 1)
        self.convDa = nn.Conv2d(128, 256, 3, padding=1)
        self.convDb = nn.Conv2d(256, int(self.conf["descriptor_dim"]), 1)

    # -- network ----------------------------------------------------------------------------
    def encode(self, image: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) image -> (B, 128, H/8, W/8) shared features."""
        x = image
        for i, (name, _, _) in enumerate(_ENCODER):
            x = F.relu(getattr(self, name)(x))
            if i in (1, 3, 5):  # after conv1b, conv2b, conv3b
                x = F.max_pool2d(x, 2, 2)
        return x

    def heatmap(self, feats: torch.Tensor) -> torch.Tensor:
        """(B, 128, Hc, Wc) -> (B, 8*Hc, 8*Wc) keypoint probability per pixel."""
        logits = self.convPb(F.relu(self.convPa(feats)))
        prob = logits.softmax(1)[:, :-1]  # drop the "no keypoint" dustbin
        return F.pixel_shuffle(prob, self.cell)[:, 0]

    def dense_descriptors(self, feats: torch.Tensor) -> torch.Tensor:
        """(B, 128, Hc, Wc) -> (B, D, Hc, Wc) L2-normalised descriptor map."""
        return F.normalize(self.convDb(F.relu(self.convDa(feats))), p=2, dim=1)

    def forward(self, data: dict) -> dict:
        """Detect and describe keypoints.

        data["image"]: (B, C, H, W) float in [0, 1], C = conf input_channels.
        Returns keypoints (B, N, 2) float32 (x, y) pixels, keypoint_scores (B, N),
        descriptors (B, N, D) L2-normalised, and keypoint_mask (B, N) bool.
        With B = 1, N is whatever was detected. With B > 1 the images are padded to the largest
        count in the batch (padding: keypoint (0, 0), score 0, zero descriptor, mask False); set
        max_num_keypoints when fixed-size batches are needed (then N <= max_num_keypoints).
        """
        image = data["image"]
        if image.ndim != 4 or image.shape[1] != self.conv1a.in_channels:
            raise ConfigError(
                f"SuperPoint expects image (B, {self.conv1a.in_channels}, H, W), got {tuple(image.shape)}"
            )
        feats = self.encode(image)
        scores = nms(self.heatmap(feats), int(self.conf["nms_radius"]))
        desc_map = self.dense_descriptors(feats)
        per_image = [self._select(s) for s in scores]
        n_max = max((len(k) for k, _ in per_image), default=0)
        B, D = len(per_image), desc_map.shape[1]
        kpts = image.new_zeros(B, n_max, 2)
        kscores = image.new_zeros(B, n_max)
        mask = torch.zeros(B, n_max, dtype=torch.bool, device=image.device)
        for b, (k, s) in enumerate(per_image):
            kpts[b, : len(k)] = k
            kscores[b, : len(k)] = s
            mask[b, : len(k)] = True
        desc = sample_descriptors(kpts, desc_map, self.cell) * mask[..., None]
        return {
            "keypoints": kpts.float(),
            "keypoint_scores": kscores,
            "descriptors": desc.reshape(B, n_max, D),
            "keypoint_mask": mask,
        }

    def _select(self, scores: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(H, W) suppressed heatmap -> keypoints (N, 2) (x, y) and their scores, best first
        (:func:`strongest_first`: ties by raster position)."""
        h, w = scores.shape
        r = int(self.conf["remove_borders"])
        if r > 0:
            inner = torch.zeros_like(scores, dtype=torch.bool)
            inner[r : h - r, r : w - r] = True
            scores = scores.masked_fill(~inner, 0.0)
        yx = torch.nonzero(scores > float(self.conf["detection_threshold"]))
        xy = yx.flip(1).to(scores.dtype)
        s = scores[yx[:, 0], yx[:, 1]]
        # Not topk: its order of (near-)tied scores differs between batched and single runs.
        order = strongest_first(xy, s)
        k = self.conf["max_num_keypoints"]
        if k is not None and int(k) >= 0:
            order = order[: int(k)]
        return xy[order], s[order]


def strongest_first(kpts: torch.Tensor, scores: torch.Tensor) -> torch.Tensor:
    """Permutation ordering keypoints by score (descending, on the SCORE_RESOLUTION grid), then by
    y, then by x (ascending).

    kpts: (N, 2) (x, y) pixels; scores: (N,). Returns (N,) int64 indices.
    Convolutions give scores that differ in their last bits between a batched and a single-image
    run (and between CPUs); sorting on the raw float would let that noise reorder near-equal
    keypoints, and with them the match tables and every RANSAC draw. A grid of 2**-16 is far below
    a meaningful score difference and far above float32 rounding of a probability.
    """
    order = torch.arange(len(scores), device=scores.device)
    # Least significant key first; each stable sort keeps the previous order among ties.
    for key in (kpts[:, 0], kpts[:, 1]):
        order = order[torch.sort(key[order], stable=True).indices]
    cells = torch.round(scores.double() / SCORE_RESOLUTION)
    return order[torch.sort(cells[order], descending=True, stable=True).indices]


def nms(scores: torch.Tensor, radius: int, rounds: int = 2) -> torch.Tensor:
    """Non-maximum suppression of (B, H, W) scores in (2r+1)^2 windows; suppressed pixels become 0.

    A pixel that is the maximum of its window is kept. A plain single pass would also drop pixels
    whose only stronger neighbour was itself suppressed, so a few extra rounds re-admit maxima of
    the regions that no kept point covers.
    """
    if radius <= 0:
        return scores

    def pool(x):
        return F.max_pool2d(x[:, None], 2 * radius + 1, stride=1, padding=radius)[:, 0]

    keep = scores == pool(scores)
    for _ in range(rounds):
        covered = pool(keep.to(scores.dtype)) > 0
        free = scores.masked_fill(covered, 0.0)
        keep = keep | ((free == pool(free)) & ~covered)
    return scores * keep


def sample_descriptors(kpts: torch.Tensor, desc_map: torch.Tensor, cell: int = 8) -> torch.Tensor:
    """Bilinear descriptors at pixel keypoints, L2-normalised.

    kpts: (B, N, 2) (x, y) pixels; desc_map: (B, D, Hc, Wc). Returns (B, N, D).
    The pixel -> grid mapping reproduces the one the released SuperPoint was used with (pixel
    (cell/2 - 0.5) is the first descriptor column and the last one sits half a pixel before
    the image end), so pretrained matchers see the descriptors they were trained on.
    """
    B, D, hc, wc = desc_map.shape
    if kpts.shape[1] == 0:
        return desc_map.new_zeros(B, 0, D)
    first = cell / 2 - 0.5
    span = kpts.new_tensor([wc * cell - cell / 2 - 0.5, hc * cell - cell / 2 - 0.5])
    grid = (kpts - first) / span * 2 - 1
    out = F.grid_sample(desc_map, grid[:, None].to(desc_map.dtype), mode="bilinear", align_corners=True)
    return F.normalize(out[:, :, 0].transpose(1, 2), p=2, dim=-1)


def multimodal_from_pretrained(state_dict: dict, input_mode: str) -> dict:
    """Copy of a 1-channel SuperPoint state dict with conv1a widened for ``input_mode``.

    The pretrained (64, 1, 3, 3) kernel is repeated over the C input channels and divided by C
    (the ForestVO/ForestGlue paper's multi-modal initialisation): an image whose C channels all equal
    a gray image then gives exactly the 1-channel response, so the pretrained detector is the starting
    point of every mode.
    """
    c = input_channels(input_mode)
    w = state_dict.get("conv1a.weight")
    if w is None or w.ndim != 4:
        raise ConfigError("multimodal_from_pretrained: state dict has no 4-D 'conv1a.weight'")
    if w.shape[1] != 1:
        raise ConfigError(
            f"multimodal_from_pretrained: conv1a.weight has {w.shape[1]} input channels; "
            f"expected the 1-channel pretrained kernel (64, 1, 3, 3)"
        )
    out = dict(state_dict)
    out["conv1a.weight"] = w.repeat(1, c, 1, 1) / c
    return out


# -- building inputs from a View -------------------------------------------------------------
_GRAY_WEIGHTS = np.array([0.299, 0.587, 0.114], dtype=np.float32)  # ITU-R BT.601 luma, as cv2 gray


def normalise_depth(depth: np.ndarray) -> np.ndarray:
    """(H, W) metres -> (H, W) float32 in [0, 1]: depth / max valid depth of this image.

    Invalid depth (NaN, inf, <= 0, or above MAX_VALID_DEPTH_M, i.e. sky) becomes 0, the value a
    zero-padded convolution sees outside the image. A per-image maximum keeps the channel in the
    range of the colour channels whatever the scene scale; an image without valid depth gives 0.
    """
    d = np.asarray(depth, dtype=np.float32)
    valid = np.isfinite(d) & (d > 0) & (d <= MAX_VALID_DEPTH_M)
    if not valid.any():
        return np.zeros(d.shape, dtype=np.float32)
    return np.where(valid, d / d[valid].max(), 0.0).astype(np.float32)


def _rgb01(img: np.ndarray, what: str, name: str) -> np.ndarray:
    a = np.asarray(img)
    if a.ndim != 3 or a.shape[2] != 3:
        raise InputError(f"{what} must be (H, W, 3) RGB, got shape {a.shape}", path=name or "<view>")
    return a.astype(np.float32) / (255.0 if a.dtype == np.uint8 else 1.0)


def view_to_input(view: View, input_mode: str = "gray") -> np.ndarray:
    """The (C, H, W) float32 network input of one view for ``input_mode``.

    gray: BT.601 luma (1); rgb (3); rgbd: RGB + :func:`normalise_depth` (4);
    stereo: left RGB + right RGB from ``view.image_right`` (6). Values in [0, 1].
    """
    c = input_channels(input_mode)
    name = view.name or "<view>"
    rgb = _rgb01(view.image, "view.image", name)
    if input_mode == "gray":
        planes = [rgb @ _GRAY_WEIGHTS]
    elif input_mode == "rgb":
        planes = [rgb[..., i] for i in range(3)]
    elif input_mode == "rgbd":
        if view.depth is None:
            raise InputError(
                "input_mode 'rgbd' needs view.depth (H, W) metres, but the view has no depth; "
                "use a pair set built with depth",
                path=name,
            )
        d = np.asarray(view.depth)
        if d.shape != rgb.shape[:2]:
            raise InputError(f"depth shape {d.shape} differs from image shape {rgb.shape[:2]}", path=name)
        planes = [rgb[..., i] for i in range(3)] + [normalise_depth(d)]
    else:  # stereo
        if view.image_right is None:
            raise InputError(
                "input_mode 'stereo' needs view.image_right (the rectified right image), but "
                "the view has none; use a pair set with right images",
                path=name,
            )
        right = _rgb01(view.image_right, "view.image_right", name)
        if right.shape != rgb.shape:
            raise InputError(f"right image shape {right.shape} differs from left {rgb.shape}", path=name)
        planes = [rgb[..., i] for i in range(3)] + [right[..., i] for i in range(3)]
    out = np.stack(planes, 0).astype(np.float32)
    assert out.shape[0] == c
    return out


@torch.inference_mode()
def superpoint_features(model: SuperPoint, view: View, input_mode: str = "gray", device="cpu") -> Features:
    """Run ``model`` on one view and return its Features (keypoints float32 (N, 2) pixels).

    ``input_mode`` must match the model's conv1a input channels (see :func:`view_to_input`).
    """
    c = input_channels(input_mode)
    if model.conv1a.in_channels != c:
        raise ConfigError(
            f"input_mode {input_mode!r} gives {c} channels but the SuperPoint model takes "
            f"{model.conv1a.in_channels}"
        )
    x = torch.from_numpy(view_to_input(view, input_mode))[None].to(device)
    out = model({"image": x})
    h, w = x.shape[-2:]
    return Features(
        keypoints=out["keypoints"][0].cpu().numpy(),
        scores=out["keypoint_scores"][0].float().cpu().numpy(),
        descriptors=out["descriptors"][0].float().cpu().numpy(),
        image_size_wh=(int(w), int(h)),
    )


def load_superpoint(path, **conf) -> SuperPoint:
    """A 1-channel SuperPoint in eval mode with the official file at ``path`` loaded strictly."""
    model = SuperPoint(**conf)
    load_state_dict_strict(model, safe_torch_load(path), path)
    return model.eval()
