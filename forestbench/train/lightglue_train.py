"""A training forward for kornia's LightGlue: every layer's log-assignment and token confidences.

kornia's ``LightGlue.forward`` is an inference path (early stopping, point pruning,
one log-assignment). Training needs deep supervision, so :func:`train_forward` runs the
model's own submodules layer by layer -- input projection, positional encoding,
``transformers[i]``, ``log_assignment[i]``, ``token_confidence[i]`` -- with padding masks,
no pruning and no early stopping. The weights stay kornia's, so a trained state dict loads
into ``kornia.feature.LightGlue(features=None, **conf)`` unchanged.
"""

from __future__ import annotations

import torch

from forestbench.baselines import lightglue as _home

#: The ``[lightglue]`` table of a training config: the one LightGlue config of ``baselines/lightglue.py``
#: (kornia keywords; defaults = the official v0.1 architecture for SuperPoint; ALIKED-t16 needs input_dim 64).
default_conf = dict(_home.default_conf)

#: Fill for padded entries of the similarity matrix: exp() of it is 0 even in float16.
_MASK_FILL = -1e4


#: Values of ``train.matcher_init``: kornia's random initialisation, or :func:`residual_identity_init`.
MATCHER_INITS = ("kornia", "residual_identity")


@torch.no_grad()
def residual_identity_init(model, *, temperature: float = 0.1, matchability_bias: float = 4.0) -> None:
    """Initialise a kornia LightGlue so that, untrained, it is dual-softmax matching of the raw descriptors.

    * ``input_proj``: identity when the dimensions agree (kornia then has no projection at
      all), else a (semi-)orthogonal matrix, so inner products of unit descriptors survive;
    * the last linear layer of every self/cross-attention FFN is zero: each residual branch
      adds nothing, so every layer starts as the identity and training can only add context;
    * every ``log_assignment`` head: ``final_proj = s * I`` with ``s**2 / sqrt(d) = 1 / temperature``,
      i.e. similarity = descriptor dot product / temperature, and a matchability of constant
      ``sigmoid(matchability_bias)`` (weights zero), close to 1 so that mutual best matches
      are kept as mutual nearest neighbour keeps them.

    Token-confidence heads keep kornia's initialisation (they only steer inference-time
    early stopping). The gradients of the zeroed layers are not zero, so all of it trains.
    """
    import torch.nn as nn

    if float(temperature) <= 0:
        from forestbench.errors import ConfigError

        raise ConfigError(f"train.init_temperature must be > 0, got {temperature}")
    if isinstance(model.input_proj, nn.Linear):
        w = model.input_proj.weight  # (descriptor_dim, input_dim)
        if w.shape[0] == w.shape[1]:
            w.copy_(torch.eye(w.shape[0], dtype=w.dtype))
        else:
            nn.init.orthogonal_(w)
        if model.input_proj.bias is not None:
            model.input_proj.bias.zero_()
    for layer in model.transformers:
        for block in (layer.self_attn, layer.cross_attn):
            out = block.ffn[-1]
            out.weight.zero_()
            out.bias.zero_()
    for head in model.log_assignment:
        d = head.final_proj.weight.shape[0]
        scale = (d ** 0.5 / float(temperature)) ** 0.5
        head.final_proj.weight.copy_(torch.eye(d, dtype=head.final_proj.weight.dtype) * scale)
        head.final_proj.bias.zero_()
        head.matchability.weight.zero_()
        head.matchability.bias.fill_(float(matchability_bias))


def masked_log_assignment(head, desc0: torch.Tensor, desc1: torch.Tensor, mask0: torch.Tensor | None = None,
                          mask1: torch.Tensor | None = None) -> torch.Tensor:
    """Log-assignment (B, M+1, N+1) of a kornia ``MatchAssignment`` head, padding excluded.

    Same maths as kornia's ``sigmoid_log_double_softmax``; padded rows/columns are filled
    before the two softmaxes so that real keypoints never share mass with padding.
    desc0: (B, M, D), desc1: (B, N, D), masks (B, M) / (B, N) bool.
    """
    import torch.nn.functional as F

    d = desc0.shape[-1]
    md0 = head.final_proj(desc0) / d ** 0.25
    md1 = head.final_proj(desc1) / d ** 0.25
    sim = torch.einsum("bmd,bnd->bmn", md0, md1)
    if mask0 is not None and mask1 is not None:
        sim = sim.masked_fill(~(mask0[:, :, None] & mask1[:, None, :]), _MASK_FILL)
    z0, z1 = head.matchability(desc0), head.matchability(desc1)  # (B, M, 1), (B, N, 1)
    b, m, n = sim.shape
    la = sim.new_zeros((b, m + 1, n + 1), dtype=torch.float32)
    la[:, :m, :n] = (F.log_softmax(sim.float(), 2) + F.log_softmax(sim.float(), 1)
                     + F.logsigmoid(z0.float()) + F.logsigmoid(z1.float()).transpose(1, 2))
    la[:, :m, n] = F.logsigmoid(-z0.float().squeeze(-1))
    la[:, m, :n] = F.logsigmoid(-z1.float().squeeze(-1))
    return la


def train_forward(model, data: dict, *, checkpointing: bool = False) -> dict:
    """Run every layer of a kornia LightGlue and return all supervision targets.

    data: kpts0 (B, M, 2), kpts1 (B, N, 2) pixels; desc0 (B, M, Din), desc1 (B, N, Din);
    size0, size1 (B, 2) image (W, H); optional mask0 (B, M), mask1 (B, N) bool (True = real).
    Returns {"log_assignment": [L x (B, M+1, N+1)], "tokens": [(L-1) x ((B, M), (B, N))]}.
    """
    from kornia.feature.lightglue import normalize_keypoints

    mask0, mask1 = data.get("mask0"), data.get("mask1")
    if mask0 is not None and mask1 is not None and bool(mask0.all()) and bool(mask1.all()):
        mask0 = mask1 = None  # no padding: the unmasked attention is faster
    k0 = normalize_keypoints(data["kpts0"], data["size0"])
    k1 = normalize_keypoints(data["kpts1"], data["size1"])
    pe_dtype = model.posenc.Wr.weight.dtype
    enc0, enc1 = model.posenc(k0.to(pe_dtype)), model.posenc(k1.to(pe_dtype))
    desc0 = model.input_proj(data["desc0"].contiguous())
    desc1 = model.input_proj(data["desc1"].contiguous())
    # kornia's masked attention broadcasts (B, 1, M, 1) masks to (B, heads, M, N)
    am0 = None if mask0 is None else mask0[:, None, :, None]
    am1 = None if mask1 is None else mask1[:, None, :, None]
    las, tokens = [], []
    n_layers = len(model.transformers)
    for i, layer in enumerate(model.transformers):
        if checkpointing and torch.is_grad_enabled():
            from torch.utils.checkpoint import checkpoint

            desc0, desc1 = checkpoint(layer, desc0, desc1, enc0, enc1, am0, am1, use_reentrant=False)
        else:
            desc0, desc1 = layer(desc0, desc1, enc0, enc1, mask0=am0, mask1=am1)
        las.append(masked_log_assignment(model.log_assignment[i], desc0, desc1, mask0, mask1))
        if i < n_layers - 1:
            tokens.append(model.token_confidence[i](desc0, desc1))
    return {"log_assignment": las, "tokens": tokens}


def extract_matches(la: torch.Tensor, threshold: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Mutual-best matches above ``threshold`` from a log-assignment (B, M+1, N+1).

    Returns matches0 (B, M) int64 (-1 unmatched), matches1 (B, N), scores0 (B, M) float32.
    """
    from kornia.feature.lightglue import filter_matches

    m0, m1, s0, _ = filter_matches(la, threshold)
    return m0.long(), m1.long(), s0.float()
