"""Planning a run: everything that names it (config, weights, cache path, run id), before any model is built."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..cache import config_hash, file_digest
from ..errors import ConfigError, WeightsError
from ..estimation import ESTIMATORS, default_ransac_th

#: Config keys that locate things on this machine and never change a prediction.
UNHASHED_CONF_KEYS = ("weights_dir",)


@dataclass
class RunPlan:
    """What one run computes and where; built by :func:`plan_run`, consumed by the stages."""

    pairset_path: Path
    pairset: object  # forestbench.loaders.PairSet
    baseline: str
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

    @property
    def kind(self) -> str:
        """"sparse" (extract per frame, match per pair) or "dense" (match_pair on two views)."""
        return getattr(self.baseline_cls, "kind", "sparse")

    @property
    def frame_indices(self) -> np.ndarray:
        """Distinct frames (sorted) of the selected pairs: each is extracted once."""
        pf = np.asarray(self.pairset.pair_frames)[self.pair_indices]
        return np.unique(pf.reshape(-1)).astype(np.int64)


def open_pairset(path: str | Path, source_root: str | Path | None = None):
    """``PairSet.open``, importing the loaders only when a run opens a pair set."""
    from forestbench.loaders import PairSet

    return PairSet.open(path, source_root=source_root)


def weights_digests(baseline_cls, conf: dict) -> dict:
    """sha256 of the weight files a baseline config loads; WeightsError names a missing one.

    A baseline class may define ``required_weights(conf) -> specs`` (the files this config
    loads). Without it, every present file of ``cls.weights`` is hashed (a class may list several
    variants of which a config loads one), and a class with weights of which none is present
    raises for the one its ``model_name`` names, else the first.
    """
    from forestbench.baselines.weights import find_weight

    weights_dir = conf.get("weights_dir")
    required = getattr(baseline_cls, "required_weights", None)
    if required is not None:
        return {s.filename: file_digest(find_weight(s, weights_dir)) for s in required(conf)}
    digests, errors = {}, {}
    for spec in baseline_cls.weights:
        try:
            digests[spec.filename] = file_digest(find_weight(spec, weights_dir))
        except WeightsError as exc:
            errors[spec.filename] = exc
    if baseline_cls.weights and not digests:
        wanted = str(conf.get("model_name", "")) or "\0"
        named = [e for f, e in errors.items() if f.startswith(wanted)]
        raise (named or list(errors.values()))[0]
    return digests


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


def _baseline_config(baseline: str, conf: dict | None) -> tuple[type, dict]:
    from forestbench.baselines import REGISTRY
    from forestbench.baselines.base import COMMON_CONF
    from forestbench.registry import merge_config

    cls = REGISTRY.get(baseline)
    if getattr(cls, "kind", "sparse") not in ("sparse", "dense"):
        raise ConfigError(f"baseline {baseline!r} is a {cls.kind} method; `forestbench run` benchmarks "
                          f"matchers (use `forestbench vo` for visual odometry)")
    return cls, merge_config({**COMMON_CONF, **cls.default_conf}, conf or {}, f"baseline {baseline!r}")


def plan_run(pairset_path: str | Path, baseline: str, conf: dict | None = None, estimator: str = "poselib",
             ransac_th: float | None = None, out_dir: str | Path = "results", *, max_pairs: int | None = None,
             pair_stride: int = 1, seed: int = 0, pairset=None, source_root: str | Path | None = None,
             dataset_label: str | None = None) -> RunPlan:
    """Resolve a run: merged config, weight digests, cache path and run id (builds no model).

    The cache file is ``out_dir/cache/<pairset hash>-<baseline>-<run hash>.h5``, the run hash
    covering the pair set, the baseline, its merged config and its weight digests.
    pairset: an open PairSet of ``pairset_path`` (else it is opened). source_root: where the pair
    set's images are now, when they moved since it was built. dataset_label: name of the dataset
    in the tables (e.g. "synthforest"); the RANSAC default still follows the pair set's dataset.
    """
    if estimator not in ESTIMATORS:
        raise ConfigError(f"unknown estimator {estimator!r}; valid: {', '.join(ESTIMATORS)}")
    pairset_path = Path(pairset_path).resolve()
    ps = pairset if pairset is not None else open_pairset(pairset_path, source_root)
    cls, merged = _baseline_config(baseline, conf)
    weights = weights_digests(cls, merged)
    hashed = {k: v for k, v in merged.items() if k not in UNHASHED_CONF_KEYS}
    cache_config = {"pairset_hash": str(ps.config_hash), "baseline": baseline, "conf": hashed,
                    "weights_sha256": weights}
    run_hash = config_hash(cache_config)
    out_dir = Path(out_dir)
    cache_path = out_dir / "cache" / f"{ps.config_hash}-{baseline}-{run_hash}.h5"
    th = float(ransac_th) if ransac_th is not None else default_ransac_th(ps.dataset)
    pairs = select_pairs(len(ps), max_pairs, pair_stride)
    run_id = config_hash({"run_hash": run_hash, "estimator": estimator, "ransac_th_px": th, "seed": int(seed),
                          "pairs": config_hash(pairs.tolist())})
    return RunPlan(pairset_path, ps, baseline, cls, merged, weights, estimator, th, int(seed), pairs,
                   cache_config, run_hash, cache_path, run_id, out_dir, str(dataset_label or ps.dataset))
