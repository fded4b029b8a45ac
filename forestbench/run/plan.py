"""Planning a run: everything that names it (config, weights, cache path, run id), before any model is
built."""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from forestbench.baselines import BaselineSource, resolve
from forestbench.baselines.base import COMMON_CONF, check_common_conf
from forestbench.baselines.weights import find_weight
from forestbench.core.cache import config_hash, file_digest
from forestbench.core.errors import ConfigError
from forestbench.core.features_cache import features_cache_config, features_cache_path
from forestbench.core.registry import merge_config
from forestbench.loaders import PairSet
from forestbench.metrics.estimation import ESTIMATORS, default_ransac_th

log = logging.getLogger(__name__)

#: Config keys that locate things on this machine and never change a prediction.
UNHASHED_CONF_KEYS = ("weights_dir",)


@dataclass
class RunPlan:
    """What one run computes and where; built by :func:`plan_run`, consumed by the stages."""

    pairset_path: Path
    pairset: object  # forestbench.loaders.PairSet
    baseline: str  # the name it runs under (any form resolve_baseline takes; files:DIR absolute)
    baseline_cls: type
    conf: dict  # merged baseline config (weights_dir included)
    weights_sha256: dict  # {file name: sha256}
    estimator: str
    ransac_th_px: float
    seed: int
    pair_indices: np.ndarray  # (P,) int64 into the pair set
    cache_config: dict  # what the cache's header records and a reopened cache must match
    run_hash: str
    cache_path: Path
    run_id: str
    out_dir: Path
    dataset: str = ""  # label of the tables' dataset column: dataset_label, else the pair set's dataset
    features_config: dict | None = None  # the features cache's header config (sparse baselines)
    features_path: Path | None = None  # the features cache, shared by configs with one extractor config
    resize_long_side: int | None = None  # images with a longer side are resized to it; None: native
    source: BaselineSource | None = None  # where the baseline's class comes from (runs.parquet baseline_*)

    @property
    def kind(self) -> str:
        """ "sparse" (extract per frame, match per pair) or "dense" (match_pair on two views)."""
        return getattr(self.baseline_cls, "kind", "sparse")

    @property
    def frame_indices(self) -> np.ndarray:
        """Distinct frames (sorted) of the selected pairs: each is extracted once."""
        pf = np.asarray(self.pairset.pair_frames)[self.pair_indices]
        return np.unique(pf.reshape(-1)).astype(np.int64)


def open_pairset(path: str | Path, source_root: str | Path | None = None):
    """``PairSet.open`` of the pair-set file ``path``."""
    return PairSet.open(path, source_root=source_root)


def weights_digests(baseline_cls, conf: dict) -> dict:
    """sha256 of the weight files a baseline config loads; WeightsError names a missing one.

    Every file the config loads (``required_weights(conf)``: a class may list variants of which a
    config loads one) must be there, so a run with a missing file stops at planning, before any work.
    """
    specs = baseline_cls.required_weights(conf)
    return {s.filename: file_digest(find_weight(s, conf.get("weights_dir"))) for s in specs}


def hash_name(source: BaselineSource) -> str:
    """The baseline's name in cache and run hashes: its target, but plain "files" for files:DIR (the
    files' digests identify it, so a moved folder keeps its run ids)."""
    return "files" if source.origin == "files" else source.target


def file_slug(source: BaselineSource) -> str:
    """The baseline's part of a cache file name (a registered name as it is)."""
    name = f"files-{source.label}" if source.origin == "files" else source.target
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name)


def check_resize_long_side(value) -> int | None:
    """``resize_long_side`` as an int (None: off); ConfigError unless None or an integer >= 16."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or int(value) < 16:
        raise ConfigError(f"resize_long_side must be an integer >= 16 (pixels) or absent, got {value!r}")
    return int(value)


def select_pairs(n_pairs: int, max_pairs: int | None = None, stride: int = 1) -> np.ndarray:
    """Indices of the evaluated pairs: every ``stride``-th, then the first ``max_pairs`` of those."""
    if stride < 1:
        raise ConfigError(f"pair stride must be >= 1, got {stride}")
    idx = np.arange(0, n_pairs, stride, dtype=np.int64)
    if max_pairs is not None:
        if max_pairs < 1:
            raise ConfigError(f"--max-pairs must be >= 1, got {max_pairs}")
        idx = idx[:max_pairs]
    return idx


def protocol_defaults(
    ps, baseline: str, conf: dict | None, ransac_th: float | None
) -> tuple[dict, float | None]:
    """(conf, ransac_th) of a run on ``ps``: on a pair set built with a protocol, its keypoint budget for
    ``baseline`` and its RANSAC threshold where the caller gave none; an explicit value wins (and the
    run records it, with a warning that the run is not the protocol's)."""
    conf = dict(conf or {})
    proto = ps.config.get("protocol") if isinstance(getattr(ps, "config", None), dict) else None
    if not isinstance(proto, dict):
        return conf, ransac_th
    name = proto.get("protocol")
    budget = int(proto.get("max_keypoints_by_baseline", {}).get(baseline, proto["max_keypoints"]))
    th = float(proto["ransac_th_px"])
    for what, given, default in (
        ("keypoint budget", conf.get("max_keypoints"), budget),
        ("RANSAC threshold", ransac_th, th),
    ):
        if given is not None and float(given) != float(default):
            log.warning("%s: %s %s instead of protocol %s's %s", baseline, what, given, name, default)
    conf.setdefault("max_keypoints", budget)
    return conf, th if ransac_th is None else ransac_th


def _baseline_config(baseline: str, conf: dict | None) -> tuple[type, BaselineSource, dict]:
    cls, source = resolve(baseline)
    if cls.kind not in ("sparse", "dense"):
        raise ConfigError(
            f"baseline {baseline!r} is a {cls.kind} method; `forestbench run` benchmarks "
            f"matchers (use `forestbench vo` for visual odometry)"
        )
    merged = merge_config({**COMMON_CONF, **cls.default_conf}, conf or {}, f"baseline {baseline!r}")
    check_common_conf(merged, f"baseline {baseline!r}")  # before any cache file is made
    return cls, source, merged


def plan_run(
    pairset_path: str | Path,
    baseline: str,
    conf: dict | None = None,
    estimator: str = "poselib",
    ransac_th: float | None = None,
    out_dir: str | Path = "results",
    *,
    max_pairs: int | None = None,
    pair_stride: int = 1,
    seed: int = 0,
    pairset=None,
    source_root: str | Path | None = None,
    dataset_label: str | None = None,
    resize_long_side: int | None = None,
) -> RunPlan:
    """Resolve a run: merged config, weight digests, cache path and run id (builds no model).

    The matches cache is ``out_dir/cache/<pairset hash>-<baseline>-<run hash>.h5``, the run hash
    covering the pair set, the baseline, its merged config, its weight digests, the features
    cache's hash and, for a baseline from outside forestbench, its code (module file sha256 and
    version; the result files of files:DIR); a sparse run's features cache is
    ``out_dir/cache/features/<pairset hash>-<extractor>-<features hash>.h5``
    (``forestbench.core.features_cache``).
    pairset: an open PairSet of ``pairset_path`` (else it is opened). source_root: where the pair
    set's images are now, when they moved since it was built. dataset_label: name of the dataset
    in the tables (e.g. "synthforest"); the RANSAC default still follows the pair set's dataset.
    resize_long_side: the model sees every image whose long side is longer resized to this many
    pixels (keypoints and matches are mapped back to the original pixels); it enters both cache
    hashes when set (None: native resolution, the paper's protocol).
    """
    if estimator not in ESTIMATORS:
        raise ConfigError(f"unknown estimator {estimator!r}; valid: {', '.join(ESTIMATORS)}")
    pairset_path = Path(pairset_path).resolve()
    ps = pairset if pairset is not None else open_pairset(pairset_path, source_root)
    conf, ransac_th = protocol_defaults(ps, baseline, conf, ransac_th)
    cls, source, merged = _baseline_config(baseline, conf)
    weights = weights_digests(cls, merged)
    hashed = {k: v for k, v in merged.items() if k not in UNHASHED_CONF_KEYS}
    out_dir = Path(out_dir)
    code, slug = source.identity(), file_slug(source)
    features_config = features_cache_config(
        cls, hash_name(source), hashed, str(ps.config_hash), weights, code
    )
    resize = check_resize_long_side(resize_long_side)
    if features_config is not None and resize is not None:
        features_config["resize_long_side"] = resize
    features_hash, features_path = None, None
    if features_config is not None:
        features_hash = config_hash(features_config)
        features_path = features_cache_path(out_dir / "cache", features_config, slug)
    cache_config = {
        "pairset_hash": str(ps.config_hash),
        "baseline": hash_name(source),
        "conf": hashed,
        "weights_sha256": weights,
        "features_hash": features_hash,
    }
    if code is not None:  # registered baselines: forestbench's version covers their code
        cache_config["baseline_code"] = code
    if resize is not None:  # only when set: the caches and run ids of native runs stay as they were
        cache_config["resize_long_side"] = resize
    run_hash = config_hash(cache_config)
    cache_path = out_dir / "cache" / f"{ps.config_hash}-{slug}-{run_hash}.h5"
    th = float(ransac_th) if ransac_th is not None else default_ransac_th(ps.dataset)
    pairs = select_pairs(len(ps), max_pairs, pair_stride)
    cls.check_pairs(merged, ps, pairs)
    run_id = config_hash(
        {
            "run_hash": run_hash,
            "estimator": estimator,
            "ransac_th_px": th,
            "seed": int(seed),
            "pairs": config_hash(pairs.tolist()),
        }
    )
    return RunPlan(
        pairset_path,
        ps,
        source.target,
        cls,
        merged,
        weights,
        estimator,
        th,
        int(seed),
        pairs,
        cache_config,
        run_hash,
        cache_path,
        run_id,
        out_dir,
        str(dataset_label or ps.dataset),
        features_config,
        features_path,
        resize,
        source,
    )
