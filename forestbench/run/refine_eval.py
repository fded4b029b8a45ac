"""The paper's evaluation of a refined ForestGlue (``forestbench train forestglue-refine``), through the
benchmark runner (``benchmarks/bench_forestglue_refine.py`` runs it).

Every number comes from a benchmark run (``forestbench.run``): the same pair sets, depth labels,
PoseLib LO-RANSAC, per-pair and summary tables as the leaderboard, written to one results folder
(so ``forestbench leaderboard`` shows the refined model beside aliked-lightglue with its paired
"vs best" comparison). Methods (:func:`methods`): the refined checkpoint as the ``forestglue``
baseline at 512 keypoints, and the official ALIKED LightGlue (``aliked-lightglue``) at 512 and
2048 keypoints.

:func:`paired_table` compares two runs pair by pair: for each metric the difference of the
statistic (mean over pairs, or pose AUC) with its paired bootstrap interval, computed by the
leaderboard's method (``metrics.bootstrap.paired_difference``: both runs resampled together,
whole trajectories or blocks of consecutive pairs, t-widened percentile interval).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pandas as pd

from forestbench.core.errors import InputError
from forestbench.metrics import bootstrap
from forestbench.run.benchmark import run_benchmark_detailed
from forestbench.run.results import group_level

logger = logging.getLogger(__name__)

#: Compared metrics: (name, per-pair column, statistic). "mean": NaN-aware mean over pairs (a pair
#: without matches has no precision), scaled by the factor; "auc": pose AUC at the threshold.
METRICS = (
    ("epi_prec@1e-4", "epi_prec@1e-4", ("mean", 1.0)),
    ("epi_prec@5e-4", "epi_prec@5e-4", ("mean", 1.0)),
    ("inlier_pct", "inlier_ratio", ("mean", 100.0)),
    ("pose_auc@5deg", "pose_err_deg", ("auc", 5.0)),
    ("pose_auc@10deg", "pose_err_deg", ("auc", 10.0)),
    ("pose_auc@20deg", "pose_err_deg", ("auc", 20.0)),
    ("n_matches", "n_matches", ("mean", 1.0)),
    ("label_precision", "label_precision", ("mean", 1.0)),
)

REFINED, OFFICIAL_512, OFFICIAL_2048 = "refined@512", "official@512", "official@2048"


def methods(checkpoint, *, refined_kpts: int = 512, official_kpts=(512, 2048)) -> dict[str, tuple[str, dict]]:
    """{label: (baseline, conf)}: the refined checkpoint and the official ALIKED LightGlue."""
    out = {
        f"refined@{refined_kpts}": (
            "forestglue",
            {"checkpoint": str(Path(checkpoint).resolve()), "max_keypoints": int(refined_kpts)},
        )
    }
    for k in official_kpts:
        out[f"official@{k}"] = ("aliked-lightglue", {"max_keypoints": int(k)})
    return out


def run_methods(
    pairset,
    runs: dict[str, tuple[str, dict]],
    results_dir,
    *,
    max_pairs: int | None = None,
    dataset_label: str | None = None,
    progress: bool = False,
) -> dict:
    """{label: per-pair DataFrame} of benchmark runs stored in ``results_dir`` (a finished run resumes)."""
    out = {}
    for label, (baseline, conf) in runs.items():
        logger.info("benchmark %s (%s %s) on %s", label, baseline, conf, pairset)
        res = run_benchmark_detailed(
            pairset,
            baseline,
            conf,
            "poselib",
            None,
            out_dir=results_dir,
            max_pairs=max_pairs,
            progress=progress,
            dataset_label=dataset_label,
        )
        out[label] = res.per_pair
    return out


def _statistic(kind: tuple):
    what, arg = kind
    if what == "auc":
        return lambda v, w: bootstrap.weighted_pose_auc(v, w, float(arg))
    return lambda v, w: float(arg) * bootstrap.weighted_mean(v, w)


def _aligned(a, b):
    """Both per-pair tables in pair order; InputError unless they hold the same pairs."""
    a = a.sort_values("pair_idx", kind="stable").reset_index(drop=True)
    b = b.sort_values("pair_idx", kind="stable").reset_index(drop=True)
    if not np.array_equal(a["pair_idx"].to_numpy(), b["pair_idx"].to_numpy()):
        raise InputError("paired comparison: the two runs were evaluated on different pairs")
    return a, b


def paired_table(per_pair: dict, a: str, b: str, split: str, config=None):
    """Rows (split, metric, a, b, value_a, value_b, diff, ci_low, ci_high, scheme, n_pairs) of a - b."""
    config = bootstrap.BootstrapConfig() if config is None else config
    ta, tb = _aligned(per_pair[a], per_pair[b])
    groups = ta["group"].astype(str).to_numpy()
    rows = []
    for name, column, kind in METRICS:
        va, vb = ta[column].to_numpy(np.float64), tb[column].to_numpy(np.float64)
        stat = _statistic(kind)
        ones = np.ones((1, len(va)))
        d = bootstrap.paired_difference(va, vb, groups, stat, f"{split}:{name}", config)
        rows.append(
            {
                "split": split,
                "metric": name,
                "a": a,
                "b": b,
                "value_a": float(stat(va, ones)[0]),
                "value_b": float(stat(vb, ones)[0]),
                "diff": d.diff,
                "ci_low": d.low,
                "ci_high": d.high,
                "scheme": d.scheme,
                "n_pairs": len(va),
            }
        )
    return pd.DataFrame(rows)


def split_by_level(per_pair: dict) -> dict[str, dict]:
    """{"all": per_pair, "Easy": ..., "Hard": ...}: the levels present in the pair groups."""
    out = {"all": per_pair}
    first = next(iter(per_pair.values()))
    levels = sorted({lv for lv in map(group_level, first["group"].astype(str)) if lv})
    for lv in levels:
        out[lv] = {k: t[t["group"].astype(str).map(group_level) == lv] for k, t in per_pair.items()}
    return out


def comparison_tables(per_pair: dict, pairs_of: list[tuple[str, str]], prefix: str = ""):
    """paired_table for every (a, b) of ``pairs_of`` on all pairs and on each level."""
    tables = []
    for split, sub in split_by_level(per_pair).items():
        for a, b in pairs_of:
            tables.append(paired_table(sub, a, b, prefix + split))
    return pd.concat(tables, ignore_index=True)


def row(table, split: str, a: str, b: str, metric: str) -> dict:
    """The one row of (split, a, b, metric); InputError if absent."""
    sel = table[
        (table["split"] == split) & (table["a"] == a) & (table["b"] == b) & (table["metric"] == metric)
    ]
    if len(sel) != 1:
        raise InputError(f"comparison table has no row {split} {a} - {b} {metric}")
    return sel.iloc[0].to_dict()


def verdict(table, real_table=None) -> dict:
    """The issue's numbers and PASS rule from the held-out ("all") and real-sample tables.

    PASS: strict precision gain (P@1e-4, refined@512 - official@512) > 0 with its interval above 0;
    inlier gain >= 10 percentage points (the paper: 57.6 % -> 67.5 %); AUC@10 of refined@512 not
    below official@2048 beyond its interval (interval high >= 0); real-sample AUC@10 change
    (refined@512 - official@512) >= -0.02 (None when the sample is absent: not checked).
    """
    p = row(table, "all", REFINED, OFFICIAL_512, "epi_prec@1e-4")
    inl = row(table, "all", REFINED, OFFICIAL_512, "inlier_pct")
    a2048 = row(table, "all", REFINED, OFFICIAL_2048, "pose_auc@10deg")
    a512 = row(table, "all", REFINED, OFFICIAL_512, "pose_auc@10deg")
    real = None
    if real_table is not None:
        real = row(real_table, "real:all", REFINED, OFFICIAL_512, "pose_auc@10deg")["diff"]
    checks = {
        "precision": p["diff"] > 0 and p["ci_low"] > 0,
        "inliers": inl["diff"] >= 10.0,
        "auc_vs_2048": a2048["ci_high"] >= 0,
        "real": real is None or real >= -0.02,
    }
    return {
        "precision_gain_1e-4": p["diff"],
        "inlier_gain_pct": inl["diff"],
        "auc10_512_vs_official_2048": a2048["diff"],
        "auc10_gain_512": a512["diff"],
        "real_auc10_change": real,
        "checks": checks,
        "passed": all(checks.values()),
    }


def verdict_line(v: dict) -> str:
    """The bench's last line."""
    real = "nan" if v["real_auc10_change"] is None else f"{v['real_auc10_change']:+.4f}"
    return (
        f"precision_gain_1e-4={v['precision_gain_1e-4']:+.4f} inlier_gain_pct={v['inlier_gain_pct']:+.2f} "
        f"auc10_512_vs_official_2048={v['auc10_512_vs_official_2048']:+.4f} "
        f"auc10_gain_512={v['auc10_gain_512']:+.4f} real_auc10_change={real} "
        f"verdict={'PASS' if v['passed'] else 'FAIL'}"
    )


def format_table(table) -> str:
    """Markdown table of a comparison table (value of a, of b, difference [95 % interval])."""
    lines = [
        "| split | metric | a | b | a value | b value | a - b [95 % CI] | pairs |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for _, r in table.iterrows():
        digits = 2 if r["metric"] in ("inlier_pct", "n_matches") else 4
        lines.append(
            f"| {r['split']} | {r['metric']} | {r['a']} | {r['b']} | {r['value_a']:.{digits}f} | "
            f"{r['value_b']:.{digits}f} | {r['diff']:+.{digits}f} [{r['ci_low']:+.{digits}f}, "
            f"{r['ci_high']:+.{digits}f}] | {int(r['n_pairs'])} |"
        )
    return "\n".join(lines)
