"""SuperGlue feature matcher (Sarlin et al., CVPR 2020), written from the paper.

Architecture: a keypoint encoder MLP lifts (x, y, score) to the descriptor dimension and is added
to the descriptors; an attentional graph network alternates self- and cross-attention layers
(each: 4-head attention, then an MLP on [x, message] added residually); a final linear projection;
scores = <f0_i, f1_j> / sqrt(D); an optimal-transport assignment with one learned dustbin score,
solved by log-space Sinkhorn iterations. Matches are mutual argmaxes of the assignment whose
probability exceeds ``match_threshold``.

The ``superpoint-superglue`` baseline is in ``baselines/superpoint_superglue.py``. Module names
equal the official release (``kenc.encoder.{i}``, ``gnn.layers.{i}.attn.{merge,proj}``,
``gnn.layers.{i}.mlp``, ``final_proj``, ``bin_score``), so ``superglue_outdoor.pth`` and
``superglue_indoor.pth`` load with ``strict=True``. The official weights are under the Magic Leap
non-commercial licence (this code: GPL-3.0-or-later).
"""

from __future__ import annotations

import copy
import logging

import torch
import torch.nn.functional as F
from torch import nn

from forestbench.core.errors import ConfigError, did_you_mean
from forestbench.core.types import Features, Matches

from .catalog import SUPERGLUE_WEIGHTS  # noqa: F401 - the releases, also imported from here
from .weights import load_state_dict_strict

logger = logging.getLogger(__name__)

#: Value given to padded (masked) entries in log space: exp() of it is 0 in float32 and float16.
_MASKED = -1e4


def _mlp(channels: list[int]) -> nn.Sequential:
    """1x1 Conv1d layers with BatchNorm + ReLU between them (not after the last)."""
    layers: list[nn.Module] = []
    for i in range(1, len(channels)):
        layers.append(nn.Conv1d(channels[i - 1], channels[i], kernel_size=1, bias=True))
        if i < len(channels) - 1:
            layers += [nn.BatchNorm1d(channels[i]), nn.ReLU()]
    return nn.Sequential(*layers)


class KeypointEncoder(nn.Module):
    def __init__(self, feature_dim: int, layers: list[int]):
        super().__init__()
        self.encoder = _mlp([3] + list(layers) + [feature_dim])
        nn.init.constant_(self.encoder[-1].bias, 0.0)  # starts as "add nothing" to the descriptors

    def forward(self, kpts: torch.Tensor, scores: torch.Tensor) -> torch.Tensor:
        """kpts (B, N, 2) normalised, scores (B, N) -> (B, D, N)."""
        return self.encoder(torch.cat([kpts.transpose(1, 2), scores[:, None]], dim=1))


class MultiHeadedAttention(nn.Module):
    def __init__(self, num_heads: int, d_model: int):
        super().__init__()
        if d_model % num_heads:
            raise ConfigError(f"SuperGlue: descriptor_dim {d_model} is not divisible by {num_heads} heads")
        self.num_heads = num_heads
        self.head_dim = d_model // num_heads
        self.merge = nn.Conv1d(d_model, d_model, kernel_size=1)
        self.proj = nn.ModuleList([copy.deepcopy(self.merge) for _ in range(3)])

    def forward(self, query, key, value, key_mask=None):
        """query (B, D, N), key/value (B, D, M), key_mask (B, M) bool or None -> (B, D, N)."""
        B = query.shape[0]
        # Channels are split head-minor (channel = d * heads + h), the layout the released weights use.
        q, k, v = (
            p(x).view(B, self.head_dim, self.num_heads, -1).permute(0, 2, 3, 1)
            for p, x in zip(self.proj, (query, key, value))
        )  # (B, H, N, head_dim)
        bias = None
        if key_mask is not None:  # additive, so a pair without valid keys gives no NaN
            bias = torch.zeros(key_mask.shape, dtype=q.dtype, device=q.device).masked_fill(~key_mask, _MASKED)
            bias = bias[:, None, None, :]
        # The fused kernel is memory-efficient on GPU (training) and scales by 1/sqrt(head_dim).
        msg = F.scaled_dot_product_attention(q, k, v, attn_mask=bias)  # (B, H, N, head_dim)
        return self.merge(msg.permute(0, 3, 1, 2).reshape(B, self.head_dim * self.num_heads, -1))


class AttentionalPropagation(nn.Module):
    def __init__(self, feature_dim: int, num_heads: int):
        super().__init__()
        self.attn = MultiHeadedAttention(num_heads, feature_dim)
        self.mlp = _mlp([feature_dim * 2, feature_dim * 2, feature_dim])
        nn.init.constant_(self.mlp[-1].bias, 0.0)

    def forward(self, x, source, source_mask=None):
        """x (B, D, N), source (B, D, M) -> residual update (B, D, N)."""
        return self.mlp(torch.cat([x, self.attn(x, source, source, source_mask)], dim=1))


class AttentionalGNN(nn.Module):
    def __init__(self, feature_dim: int, layer_names: list[str], num_heads: int = 4):
        super().__init__()
        for n in layer_names:
            if n not in ("self", "cross"):
                raise ConfigError(f"SuperGlue: GNN layer names must be 'self' or 'cross', got {n!r}")
        self.layers = nn.ModuleList([AttentionalPropagation(feature_dim, num_heads) for _ in layer_names])
        self.names = list(layer_names)

    def forward(self, desc0, desc1, mask0=None, mask1=None):
        for layer, name in zip(self.layers, self.names):
            if name == "cross":
                src0, src1, m0, m1 = desc1, desc0, mask1, mask0
            else:
                src0, src1, m0, m1 = desc0, desc1, mask0, mask1
            # Both updates read the pre-layer descriptors.
            delta0, delta1 = layer(desc0, src0, m0), layer(desc1, src1, m1)
            desc0, desc1 = desc0 + delta0, desc1 + delta1
        return desc0, desc1


def log_optimal_transport(
    scores: torch.Tensor,
    bin_score: torch.Tensor,
    iters: int,
    mask0: torch.Tensor | None = None,
    mask1: torch.Tensor | None = None,
) -> torch.Tensor:
    """Log-space Sinkhorn on scores (B, M, N) augmented with a dustbin row and column.

    Target marginals (before the final rescaling) are 1/(M+N) for each real point, N/(M+N) for
    the dustbin row and M/(M+N) for the dustbin column; the result is multiplied by M+N, so each
    real row and column of exp(result) sums to 1, the dustbin row to N and the dustbin column
    to M (columns exactly, rows up to convergence: the column update runs last).
    With masks (B, M) / (B, N) bool, M and N are the per-pair counts of valid points and padded
    entries get log-probability ~ -1e4. Returns (B, M+1, N+1).
    """
    B, M, N = scores.shape
    dev, dt = scores.device, scores.dtype
    if mask0 is None:
        mask0 = torch.ones(B, M, dtype=torch.bool, device=dev)
    if mask1 is None:
        mask1 = torch.ones(B, N, dtype=torch.bool, device=dev)
    ms = mask0.sum(1).to(dt)  # (B,)
    ns = mask1.sum(1).to(dt)
    alpha = bin_score.to(dt)
    couplings = torch.cat(
        [
            torch.cat([scores, alpha.expand(B, M, 1)], dim=2),
            torch.cat([alpha.expand(B, 1, N), alpha.expand(B, 1, 1)], dim=2),
        ],
        dim=1,
    )
    rows = torch.cat([mask0, mask0.new_ones(B, 1)], 1)  # the dustbins are always valid
    cols = torch.cat([mask1, mask1.new_ones(B, 1)], 1)
    valid = rows[:, :, None] & cols[:, None, :]
    couplings = couplings.masked_fill(~valid, _MASKED)

    def log_count(c):  # a pair without valid points gets an empty (not -inf) dustbin
        return torch.where(c > 0, c.clamp_min(1).log(), torch.full_like(c, _MASKED))

    norm = -(ms + ns).clamp_min(1).log()  # (B,)
    log_mu = torch.where(mask0, norm[:, None], torch.full_like(norm[:, None], _MASKED))
    log_mu = torch.cat([log_mu, (log_count(ns) + norm)[:, None]], dim=1)  # (B, M+1)
    log_nu = torch.where(mask1, norm[:, None], torch.full_like(norm[:, None], _MASKED))
    log_nu = torch.cat([log_nu, (log_count(ms) + norm)[:, None]], dim=1)  # (B, N+1)

    u = torch.zeros_like(log_mu)
    v = torch.zeros_like(log_nu)
    for _ in range(int(iters)):
        u = log_mu - torch.logsumexp(couplings + v[:, None, :], dim=2)
        v = log_nu - torch.logsumexp(couplings + u[:, :, None], dim=1)
    Z = couplings + u[:, :, None] + v[:, None, :]
    Z = Z - norm[:, None, None]
    return Z.masked_fill(~valid, _MASKED)


def assignment_to_matches(log_assignment: torch.Tensor, threshold: float):
    """Mutual argmax of the (B, M+1, N+1) log-assignment, kept where exp(score) > threshold.

    Returns matches0 (B, M), matches1 (B, N) int64 (-1 unmatched), matching_scores0/1 (B, M)/(B, N).
    """
    P = log_assignment[:, :-1, :-1]
    B, M, N = P.shape
    if M == 0 or N == 0:
        return (
            P.new_full((B, M), -1, dtype=torch.int64),
            P.new_full((B, N), -1, dtype=torch.int64),
            P.new_zeros(B, M),
            P.new_zeros(B, N),
        )
    max0, max1 = P.max(2), P.max(1)
    idx0, idx1 = max0.indices, max1.indices
    mutual0 = torch.arange(M, device=P.device)[None] == idx1.gather(1, idx0)
    mutual1 = torch.arange(N, device=P.device)[None] == idx0.gather(1, idx1)
    zero = P.new_zeros(())
    mscores0 = torch.where(mutual0, max0.values.exp(), zero)
    mscores1 = torch.where(mutual1, mscores0.gather(1, idx1), zero)
    valid0 = mutual0 & (mscores0 > threshold)
    valid1 = mutual1 & valid0.gather(1, idx1)
    m0 = torch.where(valid0, idx0, idx0.new_full((), -1))
    m1 = torch.where(valid1, idx1, idx1.new_full((), -1))
    return m0, m1, mscores0, mscores1


def normalize_keypoints(kpts: torch.Tensor, size_wh: torch.Tensor) -> torch.Tensor:
    """Pixels (B, N, 2) -> centred and divided by 0.7 * max(W, H), as SuperGlue was trained."""
    size = size_wh.to(kpts)
    if size.ndim == 1:
        size = size[None].expand(kpts.shape[0], 2)
    center = size / 2
    scale = size.max(1, keepdim=True).values * 0.7
    return (kpts - center[:, None]) / scale[:, None]


def _inputs(data: dict, i: int) -> dict:
    """One image's inputs from the nested (kornia LightGlue style) or flat layout."""
    if f"image{i}" in data and isinstance(data[f"image{i}"], dict):
        d = data[f"image{i}"]
        get = d.get
        names = {
            "keypoints": "keypoints",
            "descriptors": "descriptors",
            "image_size": "image_size",
            "mask": "keypoint_mask" if "keypoint_mask" in d else "mask",
            "scores": "keypoint_scores" if "keypoint_scores" in d else "scores",
        }
        where = f"data['image{i}']"
    else:
        get = data.get
        names = {
            "keypoints": f"keypoints{i}",
            "descriptors": f"descriptors{i}",
            "image_size": f"image_size{i}",
            "mask": f"mask{i}",
            "scores": f"keypoint_scores{i}" if f"keypoint_scores{i}" in data else f"scores{i}",
        }
        where = "data"
    out = {k: get(v) for k, v in names.items()}
    for k in ("keypoints", "descriptors", "scores", "image_size"):
        if out[k] is None:
            raise ConfigError(f"SuperGlue: {where} lacks {names[k]!r}")
    return out


class SuperGlue(nn.Module):
    default_conf = {
        "descriptor_dim": 256,  # SuperPoint descriptor size; also the width of every GNN layer
        # which release the architecture/weights follow: "outdoor" | "indoor" (same shapes)
        "weights": "outdoor",
        "keypoint_encoder": [32, 64, 128, 256],  # hidden widths of the (x, y, score) encoder MLP
        "GNN_layers": ["self", "cross"] * 9,  # 18 alternating attention layers, as released
        "num_heads": 4,  # attention heads per layer
        "sinkhorn_iterations": 100,  # official model default (its demo/eval scripts pass 20)
        "match_threshold": 0.2,  # minimum assignment probability of a mutual match
    }

    def __init__(self, **conf):
        super().__init__()
        unknown = set(conf) - set(self.default_conf)
        if unknown:
            raise ConfigError(
                f"SuperGlue: unknown config keys {sorted(unknown)}"
                f"{did_you_mean(sorted(unknown), self.default_conf)}; "
                f"valid: {', '.join(self.default_conf)}"
            )
        self.conf = {**copy.deepcopy(self.default_conf), **conf}
        d = int(self.conf["descriptor_dim"])
        self.kenc = KeypointEncoder(d, self.conf["keypoint_encoder"])
        self.gnn = AttentionalGNN(d, self.conf["GNN_layers"], int(self.conf["num_heads"]))
        self.final_proj = nn.Conv1d(d, d, kernel_size=1, bias=True)
        self.register_parameter("bin_score", nn.Parameter(torch.tensor(1.0)))

    def forward(self, data: dict) -> dict:
        """Match two sets of keypoints.

        data: either nested, ``{"image0": {...}, "image1": {...}}`` with ``keypoints`` (B, N, 2) pixels,
        ``keypoint_scores`` (or ``scores``) (B, N), ``descriptors`` (B, N, D), ``image_size`` (B, 2) or (2,)
        as (W, H) and optional ``keypoint_mask``/``mask`` (B, N) bool for padded batches -- the SuperPoint
        output plus image_size -- or flat, with keys ``keypoints0``, ``scores0`` (or ``keypoint_scores0``),
        ``descriptors0``, ``image_size0``, ``mask0`` and the same with 1.
        Returns matches0 (B, N0), matches1 (B, N1) int64 (-1 unmatched), matching_scores0 (B, N0),
        matching_scores1 (B, N1) and log_assignment (B, N0+1, N1+1) (last row/column: dustbin).
        """
        a, b = _inputs(data, 0), _inputs(data, 1)
        kpts0, kpts1 = a["keypoints"], b["keypoints"]
        B, N0, N1 = kpts0.shape[0], kpts0.shape[1], kpts1.shape[1]
        if N0 == 0 or N1 == 0:
            la = kpts0.new_zeros(B, N0 + 1, N1 + 1)
            m0, m1, s0, s1 = assignment_to_matches(la, float(self.conf["match_threshold"]))
            return {
                "matches0": m0,
                "matches1": m1,
                "matching_scores0": s0,
                "matching_scores1": s1,
                "log_assignment": la,
            }
        mask0, mask1 = a["mask"], b["mask"]
        desc0 = a["descriptors"].transpose(1, 2)
        desc1 = b["descriptors"].transpose(1, 2)
        desc0 = desc0 + self.kenc(normalize_keypoints(kpts0, a["image_size"]), a["scores"].to(desc0))
        desc1 = desc1 + self.kenc(normalize_keypoints(kpts1, b["image_size"]), b["scores"].to(desc1))
        desc0, desc1 = self.gnn(desc0, desc1, mask0, mask1)
        mdesc0, mdesc1 = self.final_proj(desc0), self.final_proj(desc1)
        scores = torch.einsum("bdn,bdm->bnm", mdesc0, mdesc1) / mdesc0.shape[1] ** 0.5
        la = log_optimal_transport(
            scores, self.bin_score, int(self.conf["sinkhorn_iterations"]), mask0, mask1
        )
        m0, m1, s0, s1 = assignment_to_matches(la, float(self.conf["match_threshold"]))
        return {
            "matches0": m0,
            "matches1": m1,
            "matching_scores0": s0,
            "matching_scores1": s1,
            "log_assignment": la,
        }


def build_superglue(
    conf: dict | None = None,
    state_dict: dict | None = None,
    *,
    where: str = "superglue",
    unknown: str = "warn",
) -> SuperGlue:
    """Our SuperGlue from ``conf`` (``SuperGlue.default_conf`` keys), ``state_dict`` loaded strictly.

    The one SuperGlue builder (superpoint-superglue, the forestglue baseline and ForestGlue training).
    ``unknown="warn"`` logs and drops keys SuperGlue does not know (stored checkpoint confs);
    ``"error"`` refuses them.
    """
    conf = dict(conf or {})
    extra = sorted(set(conf) - set(SuperGlue.default_conf))
    if extra and unknown == "error":
        raise ConfigError(
            f"{where}: unknown SuperGlue config keys {extra}; valid: {', '.join(SuperGlue.default_conf)}"
        )
    if extra:
        logger.warning("%s: ignoring config keys SuperGlue does not use: %s", where, ", ".join(extra))
    model = SuperGlue(**{k: v for k, v in conf.items() if k in SuperGlue.default_conf})
    if state_dict is not None:
        load_state_dict_strict(model, state_dict, where)
    return model


def features_to_superglue_input(f: Features, device="cpu") -> dict:
    """One Features object -> the nested SuperGlue input of one image (batch of 1)."""
    w, h = f.image_size_wh
    if w <= 0 or h <= 0:
        raise ConfigError(
            f"SuperGlue needs Features.image_size_wh (to normalise keypoints); got {f.image_size_wh}"
        )
    return {
        "keypoints": torch.from_numpy(f.keypoints)[None].to(device),
        "keypoint_scores": torch.from_numpy(f.scores)[None].to(device),
        "descriptors": torch.from_numpy(f.descriptors.astype("float32", copy=False))[None].to(device),
        "image_size": torch.tensor([[float(w), float(h)]], device=device),
    }


@torch.inference_mode()
def superglue_match(model: SuperGlue, f0: Features, f1: Features, device="cpu") -> Matches:
    """Run SuperGlue on two Features and return the mutual matches above its threshold."""
    out = model(
        {"image0": features_to_superglue_input(f0, device), "image1": features_to_superglue_input(f1, device)}
    )
    m0 = out["matches0"][0].cpu().numpy()
    s0 = out["matching_scores0"][0].float().cpu().numpy()
    idx0 = (m0 > -1).nonzero()[0]
    return Matches.from_indices(f0, f1, idx0, m0[idx0], s0[idx0])
