"""The matchers ForestGlue trains: builders, initialisations, and the training forward.

Both matchers come from their one builder each (``baselines/lightglue.py``, ``baselines/superglue.py``);
``default_conf`` holds the ``[lightglue]`` and ``[superglue]`` tables of a training config.

kornia's ``LightGlue.forward`` is an inference path (early stopping, point pruning,
one log-assignment). Training needs deep supervision, so :func:`train_forward` runs the
model's own submodules layer by layer -- input projection, positional encoding,
``transformers[i]``, ``log_assignment[i]``, ``token_confidence[i]`` -- with padding masks,
no pruning and no early stopping. The weights stay kornia's, so a trained state dict loads
into ``kornia.feature.LightGlue(features=None, **conf)`` unchanged.
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch
import torch.nn.functional as F
from kornia.feature.lightglue import filter_matches, normalize_keypoints
from torch import nn
from torch.utils.checkpoint import checkpoint as recompute

from forestbench.baselines import lightglue as lightglue_home
from forestbench.baselines.forestglue_checkpoint import load_forestglue_checkpoint
from forestbench.baselines.superglue import SUPERGLUE_WEIGHTS, build_superglue
from forestbench.baselines.weights import find_weight, load_state_dict_strict, safe_torch_load
from forestbench.core.errors import ConfigError, WeightsError

from .extractor import FrozenExtractor

logger = logging.getLogger(__name__)

default_conf = {
    # the one LightGlue config of baselines/lightglue.py (kornia keywords, each commented there; defaults:
    # the official v0.1 architecture for SuperPoint; ALIKED-t16 needs input_dim 64)
    "lightglue": dict(lightglue_home.default_conf),
    "superglue": {
        "descriptor_dim": 256,  # must equal the extractor's descriptor size
        "n_layers": 9,  # self+cross layer pairs (official: 9)
        "keypoint_encoder": [32, 64, 128, 256],  # hidden widths of the keypoint encoder
        "num_heads": 4,  # attention heads
        "sinkhorn_iterations": 100,  # Sinkhorn iterations of the optimal transport
        "match_threshold": 0.2,  # assignment probability threshold at inference
    },
}

#: Fill for padded entries of the similarity matrix: exp() of it is 0 even in float16.
_MASK_FILL = -1e4
#: Strict matcher loads: only derived buffers (kornia's confidence_thresholds) may be absent from older files.
_DERIVED_BUFFERS = ("confidence_thresholds",)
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
    if float(temperature) <= 0:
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
        scale = (d**0.5 / float(temperature)) ** 0.5
        head.final_proj.weight.copy_(torch.eye(d, dtype=head.final_proj.weight.dtype) * scale)
        head.final_proj.bias.zero_()
        head.matchability.weight.zero_()
        head.matchability.bias.fill_(float(matchability_bias))


def masked_log_assignment(
    head,
    desc0: torch.Tensor,
    desc1: torch.Tensor,
    mask0: torch.Tensor | None = None,
    mask1: torch.Tensor | None = None,
) -> torch.Tensor:
    """Log-assignment (B, M+1, N+1) of a kornia ``MatchAssignment`` head, padding excluded.

    Same maths as kornia's ``sigmoid_log_double_softmax``; padded rows/columns are filled
    before the two softmaxes so that real keypoints never share mass with padding.
    desc0: (B, M, D), desc1: (B, N, D), masks (B, M) / (B, N) bool.
    """
    d = desc0.shape[-1]
    md0 = head.final_proj(desc0) / d**0.25
    md1 = head.final_proj(desc1) / d**0.25
    sim = torch.einsum("bmd,bnd->bmn", md0, md1)
    if mask0 is not None and mask1 is not None:
        sim = sim.masked_fill(~(mask0[:, :, None] & mask1[:, None, :]), _MASK_FILL)
    z0, z1 = head.matchability(desc0), head.matchability(desc1)  # (B, M, 1), (B, N, 1)
    b, m, n = sim.shape
    la = sim.new_zeros((b, m + 1, n + 1), dtype=torch.float32)
    la[:, :m, :n] = (
        F.log_softmax(sim.float(), 2)
        + F.log_softmax(sim.float(), 1)
        + F.logsigmoid(z0.float())
        + F.logsigmoid(z1.float()).transpose(1, 2)
    )
    la[:, :m, n] = F.logsigmoid(-z0.float().squeeze(-1))
    la[:, m, :n] = F.logsigmoid(-z1.float().squeeze(-1))
    return la


def train_forward(model, data: dict, *, checkpointing: bool = False) -> dict:
    """Run every layer of a kornia LightGlue and return all supervision targets.

    data: kpts0 (B, M, 2), kpts1 (B, N, 2) pixels; desc0 (B, M, Din), desc1 (B, N, Din);
    size0, size1 (B, 2) image (W, H); optional mask0 (B, M), mask1 (B, N) bool (True = real).
    Returns {"log_assignment": [L x (B, M+1, N+1)], "tokens": [(L-1) x ((B, M), (B, N))]}.
    """
    enc0, enc1 = positional_encodings(model, data)
    desc0 = model.input_proj(data["desc0"].contiguous())
    desc1 = model.input_proj(data["desc1"].contiguous())
    return layers_forward(
        model, desc0, desc1, enc0, enc1, data.get("mask0"), data.get("mask1"), checkpointing=checkpointing
    )


def positional_encodings(model, data: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """LightGlue's rotary encodings of both images' keypoints (normalised by their image sizes)."""
    dtype = model.posenc.Wr.weight.dtype
    return tuple(
        model.posenc(normalize_keypoints(data[f"kpts{s}"], data[f"size{s}"]).to(dtype)) for s in "01"
    )


def layers_forward(
    model, desc0, desc1, enc0, enc1, mask0=None, mask1=None, *, start: int = 0, checkpointing: bool = False
) -> dict:
    """Layers ``start, start + 1, ...`` of a kornia LightGlue on hidden states (B, M, D), (B, N, D).

    Returns {"log_assignment": [one per layer run], "tokens": [one per layer run but the last layer]}.
    """
    if mask0 is not None and mask1 is not None and bool(mask0.all()) and bool(mask1.all()):
        mask0 = mask1 = None  # no padding: the unmasked attention is faster
    # kornia's masked attention broadcasts (B, 1, M, 1) masks to (B, heads, M, N)
    am0 = None if mask0 is None else mask0[:, None, :, None]
    am1 = None if mask1 is None else mask1[:, None, :, None]
    las, tokens, n_layers = [], [], len(model.transformers)
    for i in range(start, n_layers):
        layer = model.transformers[i]
        if checkpointing and torch.is_grad_enabled():
            desc0, desc1 = recompute(layer, desc0, desc1, enc0, enc1, am0, am1, use_reentrant=False)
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
    m0, m1, s0, _ = filter_matches(la, threshold)
    return m0.long(), m1.long(), s0.float()


def build_matcher(conf: dict, input_dim: int, device: str = "cpu"):
    """(model on ``device``, matcher_conf: its builder's keywords) with random weights for train.matcher.

    ``input_dim`` (the extractor's descriptor size) must be the matcher's. With train.init =
    "official" the configured architecture must be the official file's.
    """
    if conf["train"]["matcher"] == "lightglue":
        mc = dict(conf["lightglue"])
        if int(mc["input_dim"]) != int(input_dim):
            raise ConfigError(
                f"lightglue.input_dim {mc['input_dim']} != extractor descriptor size {input_dim} "
                f"({conf['extractor']['name']})"
            )
        if conf["train"]["init"] == "official":
            _check_official_architecture(mc, conf)
        return lightglue_home.build_lightglue(mc, where="lightglue", device=device), mc
    s = conf["superglue"]
    mc = {
        "descriptor_dim": int(s["descriptor_dim"]),
        "keypoint_encoder": list(s["keypoint_encoder"]),
        "GNN_layers": ["self", "cross"] * int(s["n_layers"]),
        "num_heads": int(s["num_heads"]),
        "sinkhorn_iterations": int(s["sinkhorn_iterations"]),
        "match_threshold": float(s["match_threshold"]),
    }
    if mc["descriptor_dim"] != int(input_dim):
        raise ConfigError(
            f"superglue.descriptor_dim {mc['descriptor_dim']} != extractor descriptor size {input_dim}"
        )
    return build_superglue(mc, where="superglue", unknown="error").to(device), mc


def _check_official_architecture(mc: dict, conf: dict) -> None:
    features = conf["extractor"]["name"]  # the official LightGlue file of that feature
    official = lightglue_home.official_conf(features)
    wrong = {
        k: mc[k] for k in ("input_dim", "descriptor_dim", "n_layers", "num_heads") if mc[k] != official[k]
    }
    if wrong:
        fname = lightglue_home.lightglue_weight_spec(features).filename
        note = (
            " (aliked_lightglue.pth was trained on aliked-n16's 128-D descriptors)"
            if features == "aliked"
            else ""
        )
        raise ConfigError(
            f"train.init = 'official' starts from {fname}, whose architecture is "
            + ", ".join(f"lightglue.{k}={official[k]}" for k in wrong)
            + "; the config has "
            + ", ".join(f"lightglue.{k}={v}" for k, v in wrong.items())
            + note
            + ". Set these keys to the official values (--set lightglue.KEY=VALUE)"
        )


def official_matcher_state(conf: dict, weights_dir) -> tuple[Path, dict]:
    """(path, state dict in the builder's names) of the official matcher file train.init = "official" reads.

    The file is found by its official name in the weights folder (``baselines/weights.py``); a missing
    file is a WeightsError naming it, where it is published and where to put it.
    """
    lightglue = conf["train"]["matcher"] == "lightglue"
    spec = (
        lightglue_home.lightglue_weight_spec(conf["extractor"]["name"])
        if lightglue
        else SUPERGLUE_WEIGHTS["outdoor"]
    )
    try:
        path = find_weight(spec, weights_dir)
    except WeightsError as exc:
        raise WeightsError(
            f"train.init = 'official': {exc}; in a training config the folder is train.weights_dir "
            f"(--set train.weights_dir=DIR), and `forestbench weights fetch {spec.filename}` "
            f"downloads the file on a machine with network"
        ) from None
    state = safe_torch_load(path)
    return path, lightglue_home.v01_to_kornia(state) if lightglue else state


def init_matcher(model, conf: dict, weights_dir) -> str:
    """Load the initial matcher weights per train.init; returns a provenance string."""
    t = conf["train"]
    init = t["init"]
    if init == "random":
        if t["matcher_init"] == "residual_identity":
            residual_identity_init(
                model,
                temperature=float(t["init_temperature"]),
                matchability_bias=float(t["init_matchability_bias"]),
            )
            return "random:residual_identity"
        return "random"
    if init == "official":
        path, state = official_matcher_state(conf, weights_dir)
        load_state_dict_strict(model, state, path, allow_missing=_DERIVED_BUFFERS)
        return f"official:{path.name}"
    # checkpoint (also the second stage of scratch)
    path = Path(t["init_checkpoint"])
    ck = load_forestglue_checkpoint(path)
    if ck["matcher"]["type"] != t["matcher"]:
        raise ConfigError(
            f"{path}: checkpoint matcher is {ck['matcher']['type']!r} but train.matcher is {t['matcher']!r}"
        )
    load_state_dict_strict(model, ck["matcher"]["state_dict"], path, allow_missing=_DERIVED_BUFFERS)
    return f"checkpoint:{path}"


def initial_models(conf: dict, device: str = "cpu") -> tuple:
    """(frozen extractor, matcher, matcher conf, provenance) as training builds them before its first
    step: seeded, then the extractor (whose construction draws random numbers too), then the matcher
    and its init."""
    t = conf["train"]
    torch.manual_seed(int(t["seed"]))
    weights_dir = t["weights_dir"] or None
    extractor = FrozenExtractor(conf["extractor"], weights_dir=weights_dir, device=device)
    model, matcher_conf = build_matcher(conf, extractor.descriptor_dim, device)
    return extractor, model, matcher_conf, init_matcher(model, conf, weights_dir)


def freeze_parameters(model, prefixes) -> int:
    """Set ``requires_grad = False`` on parameters named ``prefix`` or ``prefix.*``; returns how many.

    A prefix that names no parameter is a ConfigError (a typo would silently train everything).
    """
    prefixes = [str(p) for p in (prefixes or [])]
    hit = {p: 0 for p in prefixes}
    for name, param in model.named_parameters():
        for p in prefixes:
            if name == p or name.startswith(p + "."):
                param.requires_grad_(False)
                hit[p] += 1
                break
    n = sum(hit.values())
    unknown = [p for p, k in hit.items() if k == 0]
    if unknown:
        tops = sorted({name.split(".")[0] for name, _ in model.named_parameters()})
        raise ConfigError(
            f"train.frozen_prefixes: {unknown} name no matcher parameter; top-level modules: {tops}"
        )
    if n:
        logger.info("froze %d parameter tensors (%s)", n, ", ".join(prefixes))
    return n


def forward(model, batch: dict, conf: dict) -> dict:
    """{"log_assignment": [per layer (B, M+1, N+1)], "tokens": [...]} for either matcher."""
    if conf["train"]["matcher"] == "lightglue":
        return train_forward(
            model,
            batch,
            checkpointing=bool(conf["train"]["grad_checkpointing"]) and batch["kpts0"].device.type == "cuda",
        )
    data = {
        f"image{s}": {
            "keypoints": batch[f"kpts{s}"],
            "keypoint_scores": batch[f"scores{s}"],
            "descriptors": batch[f"desc{s}"],
            "image_size": batch[f"size{s}"],
            "keypoint_mask": batch[f"mask{s}"],
        }
        for s in "01"
    }
    return {"log_assignment": [model(data)["log_assignment"].float()], "tokens": []}


def predict_matches(la, conf: dict) -> torch.Tensor:
    """matches0 (B, M) from the final log-assignment at the validation threshold (SuperGlue: its own)."""
    lightglue = conf["train"]["matcher"] == "lightglue"
    return extract_matches(la, float(conf["validation" if lightglue else "superglue"]["match_threshold"]))[0]
