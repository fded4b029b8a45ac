"""The ForestGlue checkpoint file: what training writes and the ``forestglue`` baseline reads.

One file, a plain dict of tensors and JSON-able values, so that ``torch.load(..., weights_only=True)``
reads it::

    {"format": "forestglue", "version": 1,
     "extractor": {"name": "superpoint"|"aliked", "input_mode": "gray"|"rgb"|"rgbd"|"stereo",
                   "conf": dict, "state_dict": dict},
     "matcher": {"type": "lightglue"|"superglue", "conf": dict, "state_dict": dict},
     "train": dict}   # json-able: config, step, metrics, provenance

``conf`` values are str/int/float/bool/None, lists or nested dicts of those. The extractor conf
holds SuperPoint keys (``SuperPoint.default_conf``), or for ``"aliked"`` (input_mode "rgb") kornia
ALIKED keywords ``model_name, max_num_keypoints, detection_threshold, nms_radius``; the matcher conf
holds kornia ``LightGlue`` keys (``input_dim``, ``descriptor_dim``, ``n_layers``, ``num_heads`` ...)
or ``SuperGlue.default_conf`` keys. LightGlue state dicts may use kornia's names
(``transformers.{i}.self_attn``) or the v0.1 release names (``self_attn.{i}``).
"""

from __future__ import annotations

import math
from pathlib import Path

import torch

from forestbench.core.cache import atomic_path
from forestbench.core.errors import ConfigError, WeightsError

from .superpoint import INPUT_CHANNELS, input_channels
from .weights import safe_torch_load

FORMAT = "forestglue"
VERSION = 1
MATCHERS = ("lightglue", "superglue")
EXTRACTORS = ("superpoint", "aliked")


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


def write_forestglue_checkpoint(ckpt: dict, path) -> Path:
    """Write a checkpoint dict of :func:`make_forestglue_checkpoint` atomically; returns the path."""
    with atomic_path(path, overwrite=True) as tmp:
        torch.save(ckpt, tmp)
    return Path(path)


def save_forestglue_checkpoint(path, **parts) -> Path:
    """:func:`make_forestglue_checkpoint` of the keyword ``parts``, written atomically; returns the path."""
    return write_forestglue_checkpoint(make_forestglue_checkpoint(**parts), path)


def _need(d, key: str, typ, prefix: str, where: str):
    """``d[key]``; WeightsError naming the dotted key when it is missing or not a ``typ``."""
    if not isinstance(d, dict) or key not in d:
        raise WeightsError(
            f"{where}: missing key {prefix + key!r} (not a ForestGlue checkpoint version {VERSION}?)"
        )
    if not isinstance(d[key], typ):
        raise WeightsError(
            f"{where}: key {prefix + key!r} must be {typ.__name__}, got {type(d[key]).__name__}"
        )
    return d[key]


def _one_of(value: str, valid, key: str, where: str) -> None:
    if value not in valid:
        raise WeightsError(f"{where}: key {key!r} is {value!r}, expected one of {', '.join(valid)}")


def validate_forestglue_checkpoint(ckpt, where: str = "<checkpoint>") -> dict:
    """Check format, version and every required key; WeightsError naming the first problem."""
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
    ex = _need(ckpt, "extractor", dict, "", where)
    _one_of(_need(ex, "name", str, "extractor.", where), EXTRACTORS, "extractor.name", where)
    _one_of(_need(ex, "input_mode", str, "extractor.", where), INPUT_CHANNELS, "extractor.input_mode", where)
    _need(ex, "conf", dict, "extractor.", where)
    _need(ex, "state_dict", dict, "extractor.", where)
    ma = _need(ckpt, "matcher", dict, "", where)
    _one_of(_need(ma, "type", str, "matcher.", where), MATCHERS, "matcher.type", where)
    _need(ma, "conf", dict, "matcher.", where)
    _need(ma, "state_dict", dict, "matcher.", where)
    _need(ckpt, "train", dict, "", where)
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
