"""ForestGlue: multi-modal SuperPoint + a retrained LightGlue or SuperGlue (the paper's method): its
models and checkpoint; the ``forestglue`` baseline that runs them is ``baselines/forestglue_baseline.py``.

A ForestGlue model is stored as one checkpoint file, a plain dict of tensors and JSON-able values,
so the weights-only loader reads it (this is the contract with the training code, which writes it)::

    {"format": "forestglue", "version": 1,
     "extractor": {"name": "superpoint"|"aliked", "input_mode": "gray"|"rgb"|"rgbd"|"stereo",
                   "conf": dict, "state_dict": dict},
     "matcher": {"type": "lightglue"|"superglue", "conf": dict, "state_dict": dict},
     "train": dict}   # json-able: config, epoch, metrics

``conf`` values are str/int/float/bool/None, lists or nested dicts of those. The extractor conf
holds SuperPoint keys (``SuperPoint.default_conf``), or for ``"aliked"`` (an extension the training
code uses for its small CPU recipes; input_mode "rgb") kornia ALIKED keywords ``model_name,
max_num_keypoints, detection_threshold, nms_radius``; the matcher conf holds kornia ``LightGlue``
keys (``input_dim``, ``descriptor_dim``, ``n_layers``, ``num_heads``, ``depth_confidence`` ...) or
``SuperGlue.default_conf`` keys. Keys a model does not know are logged and ignored (the strict
state-dict load still catches any architecture mismatch). LightGlue state dicts may use kornia's
names (``transformers.{i}.self_attn``) or the v0.1 release names (``self_attn.{i}``).

Without a trained checkpoint, ``from_official`` (or :func:`convert_official`) builds the paper's
starting point: ``superpoint_v1.pth`` widened to the input mode (pretrained kernel repeated over
the channels and divided by their count) + ``superpoint_lightglue.pth`` or ``superglue_outdoor.pth``.
"""

from __future__ import annotations

import logging
import math
import os
from pathlib import Path

import torch

from forestbench.core.cache import atomic_path
from forestbench.core.errors import ConfigError, WeightsError

from . import lightglue
from .aliked import ALIKED_CONF_KEYS, build_aliked
from .catalog import spec as catalog_spec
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

FORMAT = "forestglue"
VERSION = 1
MATCHERS = ("lightglue", "superglue")
EXTRACTORS = ("superpoint", "aliked")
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


# -- checkpoint format ----------------------------------------------------------------------
def _jsonable(value, key: str):
    """Copy of ``value`` with tuples as lists; ConfigError naming ``key`` for anything not json-able."""
    if value is None or isinstance(value, (str, bool, int)):
        return value
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ConfigError(f"checkpoint {key}: {value} is not finite (JSON has no NaN/inf)")
        return value
    if isinstance(value, (list, tuple)):
        return [_jsonable(v, f"{key}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise ConfigError(f"checkpoint {key}: keys must be str, got {k!r}")
            out[k] = _jsonable(v, f"{key}.{k}")
        return out
    raise ConfigError(
        f"checkpoint {key}: {type(value).__name__} is not allowed (only str/int/float/bool/None, "
        f"lists and dicts, so the file loads with weights_only=True and the config is JSON)"
    )


def _plain_state(state: dict, key: str) -> dict:
    if not isinstance(state, dict) or not state:
        raise ConfigError(f"checkpoint {key}: expected a non-empty state dict")
    out = {}
    for k, v in state.items():
        if not isinstance(v, torch.Tensor):
            raise ConfigError(f"checkpoint {key}[{k!r}]: expected a tensor, got {type(v).__name__}")
        out[str(k)] = v.detach().cpu().contiguous()
    return out


def make_forestglue_checkpoint(
    *,
    input_mode: str,
    extractor_conf: dict,
    extractor_state: dict,
    matcher_type: str,
    matcher_conf: dict,
    matcher_state: dict,
    train: dict | None = None,
    extractor_name: str = "superpoint",
) -> dict:
    """The checkpoint dict (see the module docstring), validated; nothing is written."""
    input_channels(input_mode)
    if extractor_name not in EXTRACTORS:
        raise ConfigError(f"extractor_name must be one of {', '.join(EXTRACTORS)}, got {extractor_name!r}")
    if matcher_type not in MATCHERS:
        raise ConfigError(f"matcher_type must be one of {', '.join(MATCHERS)}, got {matcher_type!r}")
    return {
        "format": FORMAT,
        "version": VERSION,
        "extractor": {
            "name": extractor_name,
            "input_mode": input_mode,
            "conf": _jsonable(dict(extractor_conf), "extractor.conf"),
            "state_dict": _plain_state(extractor_state, "extractor.state_dict"),
        },
        "matcher": {
            "type": matcher_type,
            "conf": _jsonable(dict(matcher_conf), "matcher.conf"),
            "state_dict": _plain_state(matcher_state, "matcher.state_dict"),
        },
        "train": _jsonable(dict(train or {}), "train"),
    }


def save_forestglue_checkpoint(
    path,
    *,
    input_mode: str,
    extractor_conf: dict,
    extractor_state: dict,
    matcher_type: str,
    matcher_conf: dict,
    matcher_state: dict,
    train: dict | None = None,
    extractor_name: str = "superpoint",
) -> Path:
    """Write a ForestGlue checkpoint atomically (temporary file, then rename); returns the path."""
    ckpt = make_forestglue_checkpoint(
        input_mode=input_mode,
        extractor_conf=extractor_conf,
        extractor_state=extractor_state,
        matcher_type=matcher_type,
        matcher_conf=matcher_conf,
        matcher_state=matcher_state,
        train=train,
        extractor_name=extractor_name,
    )
    return _write(ckpt, path)


def _write(ckpt: dict, path) -> Path:
    with atomic_path(path, overwrite=True) as tmp:
        torch.save(ckpt, tmp)
    return Path(path)


def validate_forestglue_checkpoint(ckpt, where: str = "<checkpoint>") -> dict:
    """Check format, version and every required key; WeightsError naming the first problem."""

    def need(d, key, typ, prefix):
        if not isinstance(d, dict) or key not in d:
            raise WeightsError(
                f"{where}: missing key {prefix + key!r} (not a ForestGlue checkpoint version {VERSION}?)"
            )
        if not isinstance(d[key], typ):
            raise WeightsError(
                f"{where}: key {prefix + key!r} must be {typ.__name__ if isinstance(typ, type) else typ}"
                f", got {type(d[key]).__name__}"
            )
        return d[key]

    if not isinstance(ckpt, dict):
        raise WeightsError(f"{where}: a ForestGlue checkpoint is a dict, got {type(ckpt).__name__}")
    if ckpt.get("format") != FORMAT:
        raise WeightsError(
            f"{where}: key 'format' is {ckpt.get('format')!r}, expected {FORMAT!r} "
            f"(write checkpoints with save_forestglue_checkpoint)"
        )
    if ckpt.get("version") != VERSION:
        raise WeightsError(
            f"{where}: ForestGlue checkpoint version {ckpt.get('version')!r}; this forestbench "
            f"reads version {VERSION}"
        )
    ex = need(ckpt, "extractor", dict, "")
    if need(ex, "name", str, "extractor.") not in EXTRACTORS:
        raise WeightsError(
            f"{where}: key 'extractor.name' is {ex['name']!r}, expected one of {', '.join(EXTRACTORS)}"
        )
    if need(ex, "input_mode", str, "extractor.") not in INPUT_CHANNELS:
        raise WeightsError(
            f"{where}: key 'extractor.input_mode' is {ex['input_mode']!r}, expected one of "
            f"{', '.join(INPUT_CHANNELS)}"
        )
    need(ex, "conf", dict, "extractor.")
    need(ex, "state_dict", dict, "extractor.")
    ma = need(ckpt, "matcher", dict, "")
    if need(ma, "type", str, "matcher.") not in MATCHERS:
        raise WeightsError(
            f"{where}: key 'matcher.type' is {ma['type']!r}, expected one of {', '.join(MATCHERS)}"
        )
    need(ma, "conf", dict, "matcher.")
    need(ma, "state_dict", dict, "matcher.")
    need(ckpt, "train", dict, "")
    if ex["name"] == "aliked":
        if ex["input_mode"] != "rgb":
            raise WeightsError(
                f"{where}: key 'extractor.input_mode' must be 'rgb' for ALIKED, got {ex['input_mode']!r}"
            )
        return ckpt
    w = ex["state_dict"].get("conv1a.weight")
    c = INPUT_CHANNELS[ex["input_mode"]]
    if not isinstance(w, torch.Tensor) or w.ndim != 4 or w.shape[1] != c:
        got = tuple(w.shape) if isinstance(w, torch.Tensor) else type(w).__name__
        raise WeightsError(
            f"{where}: extractor.state_dict['conv1a.weight'] is {got}; input_mode "
            f"{ex['input_mode']!r} needs (64, {c}, 3, 3)"
        )
    return ckpt


def load_forestglue_checkpoint(path) -> dict:
    """Read (weights_only=True) and validate a ForestGlue checkpoint."""
    path = Path(path).expanduser()
    if not path.is_file():
        raise WeightsError(
            f"ForestGlue checkpoint {path} does not exist (write one with `forestbench train "
            f"forestglue` or convert_official)"
        )
    return validate_forestglue_checkpoint(safe_torch_load(path), str(path))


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
    return _write(official_checkpoint(weights_dir, input_mode, matcher), out)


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
