"""Held-out evaluation of a trained ForestGlue checkpoint on homography pairs, against three controls.

``forestbench train forestglue --eval`` runs it on ``best.pt`` with the ``[evaluation]`` table of the
training config (its keys: :data:`default_conf`); ``benchmarks/bench_train.py`` on several splits.

Every method matches the *same* keypoints and descriptors of each held-out pair:

* ``forestglue``: the trained matcher; all mutual best matches of its final log-assignment
  (dustbins left out, no threshold), scored by the assignment probability;
* ``step0``: the same architecture and initialisation before any training step (for the
  residual-identity start this is dual-softmax matching of the raw descriptors);
* ``mnn_similarity``: mutual nearest neighbours of the descriptor dot product, scored by it;
* ``mnn_ratio``: the same matches scored by Lowe's ratio (the larger of the two directions'
  nearest / second-nearest descriptor distance; smaller is better).

The metrics (AP, precision@recall, max recall; MAGSAC homographies, corner errors, failure rate,
homography AUC) are defined in ``forestbench/metrics/ranking.py``. Confidence intervals:
percentile bootstrap over *source frames* (all pairs cut from one frame are resampled together,
since they are correlated: the cluster bootstrap of ``forestbench/metrics/bootstrap.py``), the
same resamples for every method, so gains between methods get paired intervals.
"""

from __future__ import annotations

import copy
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from forestbench.baselines.forestglue import build_matcher as build_trained_matcher
from forestbench.baselines.forestglue_checkpoint import load_forestglue_checkpoint
from forestbench.core.cache import atomic_path
from forestbench.core.errors import ConfigError
from forestbench.core.registry import merge_config
from forestbench.loaders import homography
from forestbench.loaders.homography import HomographyPairs, split_sequences
from forestbench.metrics import bootstrap
from forestbench.metrics.ranking import (
    corner_error,
    estimate_homography,
    homography_metrics,
    judge,
    mnn_ratio,
    mnn_similarity,
    mutual_best,
    ranking_metrics,
)
from forestbench.train.forestglue.data import HomographyFeatureData, collate
from forestbench.train.forestglue.extractor import FrozenExtractor
from forestbench.train.forestglue.matcher import forward, initial_models

logger = logging.getLogger(__name__)

METHODS = ("forestglue", "step0", "mnn_similarity", "mnn_ratio")
CONTROLS = ("step0", "mnn_similarity", "mnn_ratio")

#: The [evaluation] table of a ForestGlue training config.
default_conf = {
    "images": "",  # folder of held-out frames (another forest seed / trajectory than data.images)
    "sequences": [],  # only these trajectories under images (names as data.val_sequences); [] = all
    "n_pairs": 64,  # held-out homography pairs
    "seed": 12345,  # seed of the held-out homographies and augmentation
    "augment": True,  # apply the training config's data.augment to the held-out pairs
    "homography": copy.deepcopy(homography.default_conf),  # held-out homographies (loaders/homography.py)
    "recalls": [0.6, 0.7, 0.75],  # recalls of the precision@recall metrics
    "ransac_th_px": 2.0,  # MAGSAC inlier threshold of cv2.findHomography
    "ransac_max_iters": 10000,  # MAGSAC iterations
    "ransac_confidence": 0.9999,  # MAGSAC confidence
    "failure_px": 10.0,  # a pair whose mean corner error exceeds this is a homography failure
    "auc_thresholds_px": [3.0, 5.0],  # corner-error AUC thresholds
    "ratio_th": 0.8,  # MNN + ratio operating point for the homography (Lowe's 0.8)
    "bootstrap": 1000,  # bootstrap resamples of the source frames (0: no intervals)
    "bootstrap_seed": 0,  # seed of the resamples
    "ci": 0.95,  # central coverage of the percentile intervals
    "batch_size": 16,  # pairs per matcher forward
}


@dataclass
class MethodMatches:
    """Per pair: idx0, idx1 (int arrays), score (higher = better), and the operating-point mask."""

    idx0: list = field(default_factory=list)
    idx1: list = field(default_factory=list)
    score: list = field(default_factory=list)
    keep: list = field(default_factory=list)

    def add(self, idx0, idx1, score, keep) -> None:
        self.idx0.append(idx0), self.idx1.append(idx1), self.score.append(score), self.keep.append(keep)


# -- bootstrap --------------------------------------------------------------------------------------
def pair_resamples(frame_of_pair: np.ndarray, n: int, seed: int) -> np.ndarray:
    """(n, n_pairs) multiplicity of every pair when whole source frames are resampled with replacement.

    The two-stage bootstrap with one block as long as each frame's run of pairs: stage 2 then
    keeps every pair of a drawn frame once, so frames are drawn whole (the pairs cut from one
    image share its texture and are not independent).
    """
    _, sizes = np.unique(np.asarray(frame_of_pair), return_counts=True)
    rng = bootstrap.rng_for("heldout", int(seed))
    return bootstrap.two_stage_weights(np.asarray(frame_of_pair), sizes, max(int(n), 1), rng)[0]


def _interval(samples, ci: float):
    lo, hi = bootstrap.percentile_interval(np.asarray(samples, np.float64).reshape(-1, 1), float(ci))
    return float(lo[0]), float(hi[0])


# -- evaluation of matches ----------------------------------------------------------------------------
def _ranking_inputs(mm: MethodMatches, items):
    scores, correct, judged, pair = [], [], [], []
    for p, (it, i0, i1, sc) in enumerate(zip(items, mm.idx0, mm.idx1, mm.score)):
        c, j = judge(it["gt_matches0"], i0, i1)
        scores.append(np.asarray(sc, np.float64))
        correct.append(c)
        judged.append(j)
        pair.append(np.full(len(i0), p))
    cat = lambda xs, dt: np.concatenate(xs).astype(dt) if xs else np.zeros(0, dt)  # noqa: E731
    return cat(scores, np.float64), cat(correct, bool), cat(judged, bool), cat(pair, np.int64)


def _corner_errors(mm: MethodMatches, items, conf: dict) -> np.ndarray:
    errs = []
    for it, i0, i1, keep in zip(items, mm.idx0, mm.idx1, mm.keep):
        H = estimate_homography(it["kpts0"][i0[keep]], it["kpts1"][i1[keep]], conf)
        errs.append(corner_error(H, it["H_0to1"], it["size0"]))
    return np.asarray(errs, np.float64)


def _method_samples(mm, items, n_pos_pair, w_pair, conf):
    """(point metrics, bootstrap metric samples {name: (B,)}) of one method."""
    scores, correct, judged, pair = _ranking_inputs(mm, items)
    recalls = [float(r) for r in conf["recalls"]]
    point = ranking_metrics(scores, correct, judged, n_pos_pair.sum(), recalls)
    errs = _corner_errors(mm, items, conf)
    hom_kw = dict(
        failure_px=float(conf["failure_px"]), auc_thresholds_px=[float(t) for t in conf["auc_thresholds_px"]]
    )
    point.update(homography_metrics(errs, **hom_kw))
    samples = {}
    if w_pair is not None and len(w_pair):  # (B, n_pairs)
        samples = ranking_metrics(
            scores, correct, judged, None, recalls, weights=w_pair[:, pair], weight_pos=w_pair @ n_pos_pair
        )
        hs = [homography_metrics(np.repeat(errs, w.astype(np.int64)), **hom_kw) for w in w_pair]
        for k in hs[0]:
            samples[k] = np.array([h[k] for h in hs])
    return point, samples


def evaluate_matches(matches: dict, items: list, frames: list, conf: dict | None = None, split: str = ""):
    """A long table (pandas DataFrame) of every method's metrics with bootstrap intervals.

    matches: {method: MethodMatches}; items: labelled pairs (kpts0/1, gt_matches0, H_0to1, size0);
    frames: the source frame of each pair (bootstrap unit). Gains of the first method over each
    other method (``gain_vs_<other>:<metric>``) use the same resamples.
    """
    conf = merge_config(default_conf, conf, "evaluation")
    if len(items) != len(frames):
        raise ValueError(f"evaluate_matches: {len(items)} pairs but {len(frames)} source frames")
    names = sorted(set(frames))
    frame_of_pair = np.array([names.index(f) for f in frames], np.int64)
    n_pos_pair = np.array([(np.asarray(it["gt_matches0"]) >= 0).sum() for it in items], np.float64)
    B = int(conf["bootstrap"])
    w_pair = pair_resamples(frame_of_pair, B, int(conf["bootstrap_seed"])) if B > 0 and items else None
    res = {m: _method_samples(mm, items, n_pos_pair, w_pair, conf) for m, mm in matches.items()}
    rows = []
    base = dict(split=split, n_pairs=len(items), n_frames=len(names), n_pos=int(n_pos_pair.sum()))
    for m, (point, samples) in res.items():
        for k, v in point.items():
            lo, hi = _interval(samples[k], conf["ci"]) if samples else (float("nan"), float("nan"))
            rows.append({**base, "method": m, "metric": k, "value": v, "ci_low": lo, "ci_high": hi})
    first = next(iter(matches), None)
    for other in list(matches)[1:]:
        p0, s0 = res[first]
        p1, s1 = res[other]
        for k in p0:
            lo, hi = _interval(s0[k] - s1[k], conf["ci"]) if s0 else (float("nan"), float("nan"))
            rows.append(
                {
                    **base,
                    "method": first,
                    "metric": f"gain_vs_{other}:{k}",
                    "value": p0[k] - p1[k],
                    "ci_low": lo,
                    "ci_high": hi,
                }
            )
    return pd.DataFrame(rows)


def metric(table, method: str, name: str, split: str | None = None) -> float:
    """One value of an evaluation table; KeyError naming what is missing."""
    sel = (table["method"] == method) & (table["metric"] == name)
    if split is not None:
        sel &= table["split"] == split
    if not sel.any():
        raise KeyError(f"evaluation table has no {method}/{name}" + (f" in split {split!r}" if split else ""))
    return float(table.loc[sel, "value"].iloc[0])


# -- running the methods ----------------------------------------------------------------------------
def lightglue_mutual_matches(
    model, items, train_conf: dict, threshold: float, batch_size: int = 16, device: str = "cpu"
) -> MethodMatches:
    """All mutual best matches of the final log-assignment (dustbins left out), scored by exp(la);
    ``keep``: score >= threshold (the matcher's own operating point)."""
    mm = MethodMatches()
    model.eval()
    with torch.no_grad():
        for start in range(0, len(items), batch_size):
            chunk = items[start : start + batch_size]
            la = (
                forward(model, collate(chunk, device), train_conf)["log_assignment"][-1].float().cpu().numpy()
            )
            for b, it in enumerate(chunk):
                n0, n1 = len(it["kpts0"]), len(it["kpts1"])
                i0, i1, s = mutual_best(la[b, :n0, :n1])
                s = np.exp(s)
                mm.add(i0, i1, s, s >= threshold)
    return mm


def descriptor_matches(items, kind: str, ratio_th: float = 0.8) -> MethodMatches:
    """MNN controls: ``mnn_similarity`` (keep all) or ``mnn_ratio`` (keep ratio <= ratio_th)."""
    mm = MethodMatches()
    for it in items:
        if kind == "mnn_similarity":
            i0, i1, s = mnn_similarity(it["desc0"], it["desc1"])
            keep = np.ones(len(i0), bool)
        else:
            i0, i1, s = mnn_ratio(it["desc0"], it["desc1"])
            keep = -s <= float(ratio_th)
        mm.add(i0, i1, s, keep)
    return mm


def load_trained(path) -> tuple:
    """(LightGlue model, training config) of a ForestGlue checkpoint."""
    ck = load_forestglue_checkpoint(path)
    if ck["matcher"]["type"] != "lightglue":
        raise ConfigError(f"{path}: evaluation supports LightGlue checkpoints, got {ck['matcher']['type']!r}")
    conf = ck["train"]["config"]
    return build_trained_matcher("lightglue", ck["matcher"]["conf"], ck["matcher"]["state_dict"]).eval(), conf


def step0_model(train_conf: dict):
    """The matcher as ``train()`` builds it before its first step (:func:`matcher.initial_models`)."""
    if train_conf["train"]["init"] == "scratch":
        raise ConfigError(
            "the step-0 control of init = 'scratch' is the pre-training's checkpoint; evaluate "
            "with init = 'checkpoint' and its best.pt instead"
        )
    return initial_models(train_conf)[1].eval()


def run_methods(
    trained, untrained, items, train_conf: dict, conf: dict | None = None, device: str = "cpu"
) -> dict:
    """{method: MethodMatches} of the trained matcher and the three controls on the same items."""
    conf = merge_config(default_conf, conf, "evaluation")
    th = float(train_conf["validation"]["match_threshold"])
    bs = int(conf["batch_size"])
    out = {"forestglue": lightglue_mutual_matches(trained, items, train_conf, th, bs, device)}
    if untrained is not None:
        out["step0"] = lightglue_mutual_matches(untrained, items, train_conf, th, bs, device)
    out["mnn_similarity"] = descriptor_matches(items, "mnn_similarity")
    out["mnn_ratio"] = descriptor_matches(items, "mnn_ratio", float(conf["ratio_th"]))
    return out


def heldout_data(
    images,
    homography_conf: dict,
    *,
    extractor,
    n_pairs: int,
    seed: int,
    augment_conf=None,
    cache_dir=None,
    pos_th_px: float = 3.0,
    neg_th_px: float = 5.0,
):
    """Fixed held-out homography pairs (features cached under cache_dir) and each pair's source frame."""
    pairs = HomographyPairs(
        list(images), homography_conf, seed=int(seed), augment_conf=augment_conf, length=int(n_pairs)
    )
    data = HomographyFeatureData(
        pairs, extractor, fixed=True, cache_dir=cache_dir, pos_th_px=pos_th_px, neg_th_px=neg_th_px
    )
    frames = [str(pairs.images[i % len(pairs.images)]) for i in range(len(pairs))]
    return data, frames


def table_path(path) -> Path:
    """Where the evaluation table of a checkpoint goes: beside it, ``<stem>.eval.parquet``."""
    p = Path(path)
    return p.with_name(p.stem + ".eval.parquet")


def write_table(table, path) -> Path:
    """Atomic Parquet write."""
    with atomic_path(path, overwrite=True) as tmp:
        table.to_parquet(tmp, index=False)
    return Path(path)


def evaluation_conf(conf: dict) -> dict:
    """:data:`default_conf` <- the ``[evaluation]`` table of a training config (unknown keys: ConfigError)."""
    return merge_config(default_conf, conf.get("evaluation"), "evaluation")


def evaluate_from_config(conf: dict, path, *, device: str = "cpu"):
    """``--eval``: the table of checkpoint ``path`` on the pairs of ``[evaluation]``, written beside it."""
    e, d = evaluation_conf(conf), conf["data"]
    if not e["images"]:
        raise ConfigError(
            "--eval needs evaluation.images: a folder of held-out frames (another forest seed or "
            "trajectory than data.images)"
        )
    rest, chosen = split_sequences(e["images"], e["sequences"], key="evaluation.sequences", need_rest=False)
    images = chosen if e["sequences"] else rest
    extractor = FrozenExtractor(
        conf["extractor"], weights_dir=conf["train"]["weights_dir"] or None, device=device
    )
    cache = (Path(d["cache_dir"]) if d["cache_dir"] else Path(path).parent / "cache") if d["cache"] else None
    data, frames = heldout_data(
        images,
        e["homography"],
        extractor=extractor,
        n_pairs=int(e["n_pairs"]),
        seed=int(e["seed"]),
        augment_conf=d["augment"] if e["augment"] else None,
        cache_dir=cache,
        pos_th_px=float(d["pos_th_px"]),
        neg_th_px=float(d["neg_th_px"]),
    )
    trained, train_conf = load_trained(path)
    items = [data.get(i) for i in range(len(data))]
    matches = run_methods(
        trained.to(device), step0_model(train_conf).to(device), items, train_conf, e, device
    )
    table = evaluate_matches(matches, items, frames, e, split="heldout")
    if data.cache is not None:
        data.cache.close()
    return table, write_table(table, table_path(path))


def summary_lines(table) -> list[str]:
    """Human-readable lines: one per method with AP, max recall and failure rate (95 % intervals)."""
    lines = []
    for split in table["split"].unique():
        t = table[table["split"] == split]
        for m in t["method"].unique():
            parts = []
            for k in ("ap", "max_recall", "failure_rate"):
                r = t[(t["method"] == m) & (t["metric"] == k)]
                if len(r):
                    r = r.iloc[0]
                    parts.append(f"{k}={r['value']:.4f} [{r['ci_low']:.4f}, {r['ci_high']:.4f}]")
            lines.append(f"{split} {m}: " + " ".join(parts))
    return lines
