"""ForestVO's pose transformer: relative camera pose regressed from matched pixel coordinates.

The paper's "pose estimation model":
``Linear(4, 128)`` on matched pixel coordinates ``(x0, y0, x1, y1)`` -> sinusoidal
positional encoding over the sequence index -> 4 post-norm ``TransformerEncoderLayer``
(d=128, 4 heads, ff 256, dropout 0.1, ReLU) -> mean over matches -> ``Linear(128, 3)``
translation and ``Linear(128, 6)`` rotation (the first two columns of R, recovered with
Gram-Schmidt). 531,721 trainable parameters.

Targets and outputs are ``T_rel = inv(T_c2w_i) @ T_c2w_{i+1}`` in TartanAir's NED axes: the
pose of camera i+1 in camera i (it maps camera-(i+1) points into camera i), so a
trajectory is chained as ``T_c2w_{i+1} = T_c2w_i @ T_rel``.

Input scaling: the paper feeds raw pixel coordinates into the first linear layer; that
is the default (``coord_norm="none"``). ``coord_norm="image"`` maps pixels to [-1, 1]
with ``image_size_wh``, which trains faster from scratch; a checkpoint stores its conf,
so a model is always run with the scaling it was trained with.

The mean is over real matches only; ``mean_over_padding=True`` averages the padded tokens too,
which makes a prediction depend on the batch's padding.

Licence: GPL-3.0-or-later (this implementation; trained weights are whatever you train).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from torch import nn

from forestbench.core.errors import ConfigError
from forestbench.core.registry import merge_config

from .weights import load_state_dict_strict, safe_torch_load


# --------------------------------------------------------------------------------------------
# rotation representation
# --------------------------------------------------------------------------------------------
def rotation_6d_to_matrix(r6d: torch.Tensor) -> torch.Tensor:
    """Gram-Schmidt: (..., 6) = (first column, second column) of R -> rotation matrices (..., 3, 3)."""
    a1, a2 = r6d[..., 0:3], r6d[..., 3:6]
    b1 = nn.functional.normalize(a1, dim=-1)
    b2 = nn.functional.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)  # columns


def matrix_to_rotation_6d(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) -> (..., 6): first column then second column."""
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def sinusoidal_encoding(n: int, dim: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """The transformer paper's fixed encoding of sequence positions 0..n-1: (n, dim)."""
    pos = torch.arange(n, device=device, dtype=torch.float32)[:, None]
    freq = torch.exp(torch.arange(0, dim, 2, device=device, dtype=torch.float32) * (-math.log(10000.0) / dim))
    pe = torch.zeros(n, dim, device=device, dtype=torch.float32)
    pe[:, 0::2] = torch.sin(pos * freq)
    pe[:, 1::2] = torch.cos(pos * freq[: dim // 2])
    return pe.to(dtype)


# --------------------------------------------------------------------------------------------
# the model
# --------------------------------------------------------------------------------------------
class PoseTransformer(nn.Module):
    """Relative camera pose from matched pixel coordinates. ``PoseTransformer()`` is the paper's model."""

    default_conf = {
        "input_dim": 4,  # (x0, y0, x1, y1) per match
        "d_model": 128,  # token width (paper: 128)
        "num_heads": 4,  # attention heads per layer (paper: 4)
        "num_layers": 4,  # encoder layers (paper: 4)
        "ff_dim": 256,  # feed-forward width (paper: 256)
        "dropout": 0.1,  # dropout inside every encoder layer (paper: 0.1)
        "positional_encoding": True,  # add the sinusoidal encoding of the sequence index (paper: yes)
        # True: average padded tokens too (github.com/AerialRoboticsGroup/forest-vo's code does)
        "mean_over_padding": False,
        "coord_norm": "none",  # "none": raw pixels (paper); "image": x/w*2-1, y/h*2-1 with image_size_wh;
        # "flow": (x0, y0) as "image" plus the displacement (x1-x0, y1-y0) scaled the same way, times
        # flow_scale
        "flow_scale": 10.0,  # coord_norm="flow": gain on the displacement, which is ~1/50 of the image
        "image_size_wh": [640, 480],  # image size used by coord_norm="image" (TartanAir: 640x480)
    }

    def __init__(self, conf: dict | None = None, **overrides):
        super().__init__()
        self.conf = conf = merge_config(self.default_conf, {**(conf or {}), **overrides}, "PoseTransformer")
        if conf["coord_norm"] not in ("none", "image", "flow"):
            raise ConfigError(
                f"PoseTransformer: coord_norm must be 'none', 'image' or 'flow', got {conf['coord_norm']!r}"
            )
        d = conf["d_model"]
        self.input_proj = nn.Linear(conf["input_dim"], d)
        layer = nn.TransformerEncoderLayer(
            d,
            conf["num_heads"],
            conf["ff_dim"],
            conf["dropout"],
            activation="relu",
            batch_first=True,
            norm_first=False,
        )
        # Nested tensors would drop padded tokens, which mean_over_padding needs to keep.
        self.encoder = nn.TransformerEncoder(layer, conf["num_layers"], enable_nested_tensor=False)
        self.head_t = nn.Linear(d, 3)
        self.head_r = nn.Linear(d, 6)

    def normalize_coords(self, coords: torch.Tensor, image_size_wh=None) -> torch.Tensor:
        """A fixed linear map of the pixels (the first layer could learn it, but slowly)."""
        if self.conf["coord_norm"] == "none":
            return coords
        w, h = (float(v) for v in (image_size_wh or self.conf["image_size_wh"]))
        scale = coords.new_tensor([w, h, w, h])
        x = coords / scale * 2.0 - 1.0
        if self.conf["coord_norm"] == "flow":
            x = torch.cat([x[..., :2], (x[..., 2:] - x[..., :2]) * float(self.conf["flow_scale"])], dim=-1)
        return x

    def forward(
        self,
        coords: torch.Tensor,
        mask: torch.Tensor | None = None,
        image_size_wh: tuple[int, int] | None = None,
    ) -> dict:
        """Predict the relative pose of a batch of match sets.

        coords: (B, N, 4) pixels (x0, y0, x1, y1), padded rows arbitrary.
        mask: (B, N) bool, True for real matches (None: all real).
        image_size_wh: the images' size for coord_norm="image" (default: conf image_size_wh); with
            intrinsics proportional to the image size (TartanAir-like) this makes the model size-agnostic.
        Returns t: (B, 3) translation, r6d: (B, 6), R: (B, 3, 3) -- of T_rel in NED axes.
        """
        B, N, _ = coords.shape
        if mask is None:
            mask = torch.ones(B, N, dtype=torch.bool, device=coords.device)
        mask = mask.bool()
        # A row with no real match would make attention NaN; let it attend to its first slot.
        empty = ~mask.any(dim=1)
        attend = mask.clone()
        if N > 0 and empty.any():
            attend[empty, 0] = True
        x = self.input_proj(self.normalize_coords(coords, image_size_wh))
        if self.conf["positional_encoding"]:
            x = x + sinusoidal_encoding(N, x.shape[-1], x.device, x.dtype)[None]
        x = self.encoder(x, src_key_padding_mask=~attend)
        if self.conf["mean_over_padding"]:
            pooled = x.mean(dim=1)
        else:
            w = mask.to(x.dtype)[..., None]
            pooled = (x * w).sum(dim=1) / w.sum(dim=1).clamp(min=1.0)
        t = self.head_t(pooled)
        r6d = self.head_r(pooled)
        return {"t": t, "r6d": r6d, "R": rotation_6d_to_matrix(r6d)}


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def pad_batch(samples: Sequence[np.ndarray], max_len: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """List of (N_i, 4) arrays -> coords (B, N, 4) float32 zero-padded, mask (B, N) bool."""
    n = max([len(s) for s in samples] + [1])
    if max_len is not None:
        n = min(n, max_len)
    coords = torch.zeros(len(samples), n, 4, dtype=torch.float32)
    mask = torch.zeros(len(samples), n, dtype=torch.bool)
    for b, s in enumerate(samples):
        m = min(len(s), n)
        if m:
            coords[b, :m] = torch.as_tensor(np.asarray(s[:m], dtype=np.float32))
            mask[b, :m] = True
    return coords, mask


def outputs_to_T(t: torch.Tensor, R: torch.Tensor) -> np.ndarray:
    """(B, 3), (B, 3, 3) -> (B, 4, 4) float64 relative poses."""
    B = t.shape[0]
    T = np.tile(np.eye(4), (B, 1, 1))
    T[:, :3, :3] = R.detach().cpu().double().numpy()
    T[:, :3, 3] = t.detach().cpu().double().numpy()
    return T


def load_pose_transformer(path: str | Path, device: str = "cpu") -> PoseTransformer:
    """A PoseTransformer from a forestbench checkpoint (or a bare state dict; then the paper's conf)."""
    ckpt = safe_torch_load(path, map_location=device)
    if isinstance(ckpt, dict) and "model" in ckpt and isinstance(ckpt["model"], dict):
        state, conf = ckpt["model"], ckpt.get("model_conf") or {}
    else:
        state, conf = ckpt, {}
    model = PoseTransformer(conf)
    load_state_dict_strict(model, state, path)
    return model.to(device).eval()
