"""ForestGlue: multi-modal SuperPoint + a retrained LightGlue or SuperGlue (the paper's method): its
models; the ``forestglue`` baseline that runs them is ``baselines/forestglue_baseline.py``.

A ForestGlue model is one checkpoint file (its format: ``baselines/forestglue_checkpoint.py``, the
contract with the training code, which writes it). Keys of a stored conf that a model does not know
are logged and ignored (the strict state-dict load still catches any architecture mismatch).

Without a trained checkpoint, ``from_official`` (or :func:`convert_official`) builds the paper's
starting point: ``superpoint_v1.pth`` widened to the input mode (pretrained kernel repeated over
the channels and divided by their count) + ``superpoint_lightglue.pth`` or ``superglue_outdoor.pth``.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import torch

from forestbench.core.errors import ConfigError, WeightsError

from . import lightglue
from .aliked import ALIKED_CONF_KEYS, build_aliked
from .catalog import spec as catalog_spec
from .forestglue_checkpoint import (
    EXTRACTORS,
    MATCHERS,
    load_forestglue_checkpoint,
    make_forestglue_checkpoint,
    validate_forestglue_checkpoint,
    write_forestglue_checkpoint,
)
from .superglue import SUPERGLUE_WEIGHTS, build_superglue
from .superpoint import (
    INPUT_CHANNELS,
    SUPERPOINT_WEIGHTS,
    SuperPoint,
    input_channels,
    multimodal_from_pretrained,
)
from .weights import WeightSpec, find_weight, load_state_dict_strict, safe_torch_load

logger = logging.getLogger(__name__)

SUPERPOINT_LIGHTGLUE_WEIGHTS: WeightSpec = catalog_spec("superpoint_lightglue.pth")

#: LightGlue architecture of superpoint_lightglue.pth (kornia's names), from the one LightGlue home.
LIGHTGLUE_SUPERPOINT_CONF = lightglue.official_conf("superpoint")


# -- models ------------------------------------------------------------------------------------
def _known(conf: dict, valid: dict, what: str) -> dict:
    extra = sorted(set(conf) - set(valid))
    if extra:
        logger.warning("%s: ignoring config keys the model does not use: %s", what, ", ".join(extra))
    return {k: v for k, v in conf.items() if k in valid}


def build_extractor(
    input_mode: str,
    conf: dict | None = None,
    state_dict: dict | None = None,
    where: str = "extractor",
    name: str = "superpoint",
) -> torch.nn.Module:
    """A SuperPoint with the input channels of ``input_mode`` (or a kornia ALIKED when ``name`` is
    "aliked"); ``state_dict`` loaded strictly if given."""
    if name == "aliked":
        return _build_aliked(input_mode, conf, state_dict, where)
    if name != "superpoint":
        raise ConfigError(f"{where}: extractor name must be one of {', '.join(EXTRACTORS)}, got {name!r}")
    c = input_channels(input_mode)
    conf = _known(dict(conf or {}), SuperPoint.default_conf, f"{where}.conf")
    if int(conf.get("input_channels", c)) != c:
        raise WeightsError(
            f"{where}: conf input_channels {conf['input_channels']} does not match input_mode "
            f"{input_mode!r} ({c} channels)"
        )
    conf["input_channels"] = c
    model = SuperPoint(**conf)
    if state_dict is not None:
        load_state_dict_strict(model, state_dict, where)
    return model


def _build_aliked(input_mode, conf, state_dict, where):
    if input_mode != "rgb":
        raise WeightsError(f"{where}: an ALIKED extractor takes input_mode 'rgb', got {input_mode!r}")
    return build_aliked(
        _known(dict(conf or {}), dict.fromkeys(ALIKED_CONF_KEYS), f"{where}.conf"), state_dict, where=where
    )


def build_matcher(
    matcher_type: str,
    conf: dict | None = None,
    state_dict: dict | None = None,
    where: str = "matcher",
    device: str = "cpu",
) -> torch.nn.Module:
    """kornia LightGlue (``baselines/lightglue.py``'s builder) or our SuperGlue; state loaded strictly."""
    if matcher_type == "superglue":
        return build_superglue(conf, state_dict, where=where).to(device)
    if matcher_type != "lightglue":
        raise ConfigError(f"{where}: matcher type must be one of {', '.join(MATCHERS)}, got {matcher_type!r}")
    return lightglue.build_lightglue(conf, state_dict, where=where, device=device)


# -- the official starting point ----------------------------------------------------------
def official_checkpoint(weights_dir, input_mode: str = "gray", matcher: str = "lightglue") -> dict:
    """The paper's starting point as an in-memory checkpoint, from the official files in ``weights_dir``.

    superpoint_v1.pth (conv1a widened by :func:`multimodal_from_pretrained`) + superpoint_lightglue.pth
    (v0.1 names renamed to kornia's) or superglue_outdoor.pth.
    """
    input_channels(input_mode)
    if matcher not in MATCHERS:
        raise ConfigError(f"matcher must be one of {', '.join(MATCHERS)}, got {matcher!r}")
    sp_path = find_weight(SUPERPOINT_WEIGHTS, weights_dir)
    sp_state = safe_torch_load(sp_path)
    build_extractor("gray", {}, sp_state, str(sp_path))  # strict check of the official file itself
    sp_state = multimodal_from_pretrained(sp_state, input_mode)
    if matcher == "lightglue":
        m_path = find_weight(SUPERPOINT_LIGHTGLUE_WEIGHTS, weights_dir)
        m_conf = dict(LIGHTGLUE_SUPERPOINT_CONF)
        m_state = build_matcher("lightglue", m_conf, safe_torch_load(m_path), str(m_path)).state_dict()
    else:
        m_path = find_weight(SUPERGLUE_WEIGHTS["outdoor"], weights_dir)
        m_conf = {"weights": "outdoor", "sinkhorn_iterations": 20, "match_threshold": 0.2}
        m_state = build_matcher("superglue", m_conf, safe_torch_load(m_path), str(m_path)).state_dict()
    sp_conf = {k: v for k, v in SuperPoint.default_conf.items()}
    sp_conf["input_channels"] = INPUT_CHANNELS[input_mode]
    return make_forestglue_checkpoint(
        input_mode=input_mode,
        extractor_conf=sp_conf,
        extractor_state=sp_state,
        matcher_type=matcher,
        matcher_conf=m_conf,
        matcher_state=m_state,
        train={"init": "official", "sources": [sp_path.name, m_path.name], "epoch": 0},
    )


def convert_official(weights_dir, out, input_mode: str = "gray", matcher: str = "lightglue") -> Path:
    """Write :func:`official_checkpoint` to ``out`` (a ForestGlue checkpoint file); returns ``out``."""
    return write_forestglue_checkpoint(official_checkpoint(weights_dir, input_mode, matcher), out)


def build_forestglue_models(
    ckpt_or_conf,
    *,
    extractor_overrides: dict | None = None,
    matcher_overrides: dict | None = None,
    device="cpu",
):
    """(extractor, matcher) in eval mode on ``device`` from a checkpoint or a build conf.

    The extractor is our SuperPoint (or kornia ALIKED for an "aliked" checkpoint); the matcher is
    kornia LightGlue or our SuperGlue.

    ``ckpt_or_conf``: a checkpoint dict, a checkpoint path, or ``{"from_official": True,
    "weights_dir": ..., "input_mode": ..., "matcher": ...}``. Overrides replace inference keys of
    the stored confs (e.g. ``{"max_num_keypoints": 512}``, ``{"depth_confidence": -1}``); call
    ``.train()`` on the models to fine-tune them.
    """
    if isinstance(ckpt_or_conf, (str, os.PathLike)):
        ckpt, where = load_forestglue_checkpoint(ckpt_or_conf), str(ckpt_or_conf)
    elif isinstance(ckpt_or_conf, dict) and "format" in ckpt_or_conf:
        ckpt, where = validate_forestglue_checkpoint(ckpt_or_conf), "<checkpoint>"
    elif isinstance(ckpt_or_conf, dict) and ckpt_or_conf.get("from_official"):
        c = ckpt_or_conf
        ckpt = official_checkpoint(
            c.get("weights_dir"), c.get("input_mode") or "gray", c.get("matcher") or "lightglue"
        )
        where = "official weights"
    else:
        raise ConfigError(
            "build_forestglue_models: give a checkpoint (dict or path) or a dict with from_official=True"
        )
    ex, ma = ckpt["extractor"], ckpt["matcher"]
    sp = build_extractor(
        ex["input_mode"],
        {**ex["conf"], **(extractor_overrides or {})},
        ex["state_dict"],
        f"{where}: extractor",
        ex["name"],
    )
    matcher = build_matcher(
        ma["type"],
        {**ma["conf"], **(matcher_overrides or {})},
        ma["state_dict"],
        f"{where}: matcher",
        device=device,
    )
    return sp.eval().to(device), matcher.eval().to(device)
