"""The matching tables: per dataset and set of pairs, relative pose, epipolar precision, depth
metrics and timings, per-group values; and the paper's matching tables.

A measured dataset's runs are grouped by the pairs they were evaluated on (:func:`pair_groups`: pair-set
hash and number of pairs), one table set per group, each ordered by its primary metric, its pair-set
line naming the runs' protocol and version (and the coverage of a partial pair set). The paper's
numbers join a measured table only when every run in it is on a full pair set of the paper's protocol
for that dataset (:data:`forestbench.leaderboard.paper_tables.PAPER_PROTOCOLS`, at its installed
version); else they sit in the "reported in the paper" part (:func:`reported_pose_table`,
:func:`reported_precision_table`, :func:`multimodal_table`). "vs best" is the paired comparison of
compare.py.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pandas as pd

from . import runinfo
from .cells import (
    MEASURED,
    MISSING,
    RANK,
    REPORTED,
    REPORTED_SECTION,
    Cell,
    Column,
    Row,
    Table,
    budget_cell,
    dataset_key,
    estimator_cell,
    fmt_interval,
    fmt_metric,
    fmt_number,
    fmt_reported,
    fmt_text,
    hardware_cell,
    isna,
    memory_cell,
    rank_and_bold,
    slug,
    source_cell,
)
from .compare import BEST, COMPARE_METRIC, NO_PER_PAIR, TIED, compare_to_best
from .paper_tables import PAPER_PROTOCOLS, installed_protocol, on_protocol
from .reported import REPORTED_LABEL, ReportedValue, pivot
from .results import Results

EPI_THRESHOLDS = ("1e-4", "5e-4", "1e-3", "5e-3", "1e-2")
AUC_THRESHOLDS_MAIN = ("5", "10", "20")

POSE_MAIN = [
    RANK,
    Column("method", "Method"),
    Column("budget", "Keypoint budget", True),
    Column("auc10", "AUC@10°", True, better="high"),
    Column("vs_best", "vs best (AUC@10°)", True),
    Column("auc5", "AUC@5°", True, better="high"),
    Column("auc20", "AUC@20°", True, better="high"),
    Column("time", "Time per pair (ms)", True, better="low"),
]
POSE_DETAIL = [
    Column("estimator", "Estimator", detail=True),
    Column("kpts", "Keypoints (mean)", True, detail=True),
    Column("matches", "Matches (mean)", True, detail=True),
    Column("pairs", "Pairs", True, detail=True),
    Column("hardware", "Hardware", detail=True),
    Column("memory", "Peak memory", True, detail=True),
    Column("run", "Run", detail=True),
]
SOURCE = Column("source", "Source")
TRAINING = Column("training", "Training")
TIE_MARK = "≈"
VS_BEST_NOTE = (
    f"vs best: AUC@10° of the run minus that of the best run evaluated on exactly the same pairs "
    f"(same pair set, same pair_idx), with its 95 % paired-bootstrap interval, "
    f"all compared runs tested together (the best is picked from the same data); {TIE_MARK} marks a run "
    "tied with the best (the interval contains 0, so the gap may be noise); a run without another on "
    "its pairs, or without per-pair rows, is not compared (docs/statistics.md)."
)
POSE_ORDER = (
    "Ordered by AUC@10° (the primary metric), best first; the best measured value of each column is bold."
)
PRECISION_ORDER = (
    "Ordered by P@1e-3 (the primary metric), best first; the best measured value of each column is bold."
)
PRECISION_MAIN = [
    RANK,
    Column("method", "Method"),
    Column("budget", "Keypoint budget", True),
    *[Column(f"p{t}", f"P@{t}", True, better="high") for t in EPI_THRESHOLDS],
    Column("inliers", "Inliers %", True, better="high"),
]
PRECISION_DETAIL = [
    Column("hardware", "Hardware", detail=True),
    Column("memory", "Peak memory", True, detail=True),
    Column("run", "Run", detail=True),
]
# metric, label, which value is best, shown in the row's details only (the page fits 1400 px)
DETAIL_METRICS = [
    ("reproj_prec@3px", "Reproj P@3px", "high", False),
    ("label_precision", "Label precision", "high", False),
    ("label_recall", "Label recall", "high", False),
    ("median_extract_ms", "Extract (ms)", "low", False),
    ("median_match_ms", "Match (ms)", "low", False),
    ("failure_pct", "Pose failures %", "low", False),
    ("reproj_prec@1px", "Reproj P@1px", "high", True),
    ("reproj_prec@5px", "Reproj P@5px", "high", True),
    ("median_estimate_ms", "Estimate (ms)", "low", True),
]
GROUP_COLUMNS = [
    Column("method", "Method"),
    Column("group", "Group"),
    Column("budget", "Keypoint budget", True),
    Column("matches", "Matches (mean)", True),
    Column("auc5", "AUC@5°", True),
    Column("auc10", "AUC@10°", True),
    Column("auc20", "AUC@20°", True),
    Column("p1e-3", "P@1e-3", True),
    Column("pairs", "Pairs", True),
    Column("run", "Run", detail=True),
]
MATCHING_PARQUET = ("runs.parquet", "summary.parquet", "per_pair.parquet")
_POSE_PAPER_TABLES = ("pretrained_pose", "refined_pose", "epipolar_loss")


def _method(results: Results, run_id: str) -> Cell:
    """The run's variant label, with where its baseline came from when not a built-in."""
    return fmt_text(runinfo.with_source(runinfo.variant_label(results, run_id), results.run_info(run_id)))


def _metric_lookup(summary: pd.DataFrame) -> dict[tuple[str, str, str], dict[str, tuple]]:
    """(run_id, dataset, group) -> {metric: (value, n, ci_low, ci_high)}."""
    out: dict[tuple[str, str, str], dict[str, tuple]] = {}
    for rec in summary.itertuples(index=False):
        key = (rec.run_id, rec.dataset, rec.group)
        out.setdefault(key, {})[rec.metric] = (rec.value, rec.n, rec.ci_low, rec.ci_high)
    return out


def _m(metrics: dict, name: str) -> Cell:
    """A summary value with its interval where it has one."""
    v = metrics.get(name)
    return fmt_metric(name, None) if v is None else fmt_interval(name, v[0], v[2], v[3])


def _value(metrics: dict, name: str) -> float:
    v = metrics.get(name)
    return float("nan") if v is None or isna(v[0]) else float(v[0])


def _pairs(metrics: dict) -> Cell:
    if "n_pairs" in metrics and not isna(metrics["n_pairs"][0]):
        return fmt_number(metrics["n_pairs"][0], 0)
    for name in ("pose_auc@10deg", "mean_n_matches"):
        if name in metrics and not isna(metrics[name][1]):
            return fmt_number(metrics[name][1], 0)
    return Cell(MISSING, None)


def _by_metric(rows: list, metric_of) -> list:
    """Rows ordered by a metric, highest first, missing last (stable)."""
    return sorted(
        rows, key=lambda r: (math.isnan(metric_of(r)), -metric_of(r) if not math.isnan(metric_of(r)) else 0.0)
    )


def _reported_int_text(text: str) -> Cell:
    if not text:
        return Cell(MISSING, None)
    try:
        return Cell(text, float(text))
    except ValueError:
        return Cell(text, text)


@dataclass
class PairGroup:
    """The measured runs of one dataset evaluated on one set of pairs (one table each)."""

    dkey: str
    dname: str
    runs: list[tuple[str, dict, dict]]  # (run_id, run info, {metric: (value, n, low, high)}) of group "all"
    n: int
    describe: str
    id_suffix: str = ""
    title_suffix: str = ""
    paper: bool = False  # every run is on a full pair set of the paper's protocol: its rows share the tables
    few_note: str = ""  # runinfo.few_trajectories_note: why the intervals are wide, if they are


def pair_groups(results: Results, dkey: str, dname: str, paper_rows: bool) -> list[PairGroup]:
    """The dataset's runs grouped by (pair-set hash, number of pairs), most pairs first."""
    lookup = _metric_lookup(results.summary)
    by_key: dict[tuple, list] = {}
    for (run_id, ds, group), met in lookup.items():
        if dataset_key(ds) != dkey or group != "all":
            continue
        by_key.setdefault(runinfo.pair_key(results, run_id, met), []).append(
            (run_id, results.run_info(run_id), met)
        )
    out = []
    keys = sorted(by_key, key=lambda k: (-k[1], k[0]))
    names = {k: ", ".join(sorted({runinfo.pairset_name(r[1]) for r in by_key[k]})) for k in keys}
    for i, key in enumerate(keys):
        runs = sorted(by_key[key], key=lambda r: r[0])
        ids = [r[0] for r in runs]
        n = key[1] if key[1] >= 0 else None
        name = names[key]
        if sum(1 for k in keys if names[k] == name and k[0] != key[0]):  # one file name, two pair sets
            name += f" {key[0][:8] or 'no hash'}"
        g = PairGroup(
            dkey,
            dname,
            runs,
            key[1],
            runinfo.describe_pairs(results, ids, dname, n),
            id_suffix="" if i == 0 else f"-{i + 1}",
            title_suffix="" if len(keys) == 1 else f" ({name}, {n if n is not None else '?'} pairs)",
            few_note=runinfo.few_trajectories_note(results, ids),
        )
        want = PAPER_PROTOCOLS.get(dkey)
        g.paper = bool(paper_rows and want and all(on_protocol(info, want) for _, info, _ in runs))
        out.append(g)
    return out


#: The details of a DISK row: where a reader meets its AUC (docs/baselines.md, measured there).
WHOLE_PIXEL_NOTE = (
    "whole pixels (DISK's NMS maxima, as in the official code; no sub-pixel step). Not the cause of a "
    "low pose AUC: rounding ALIKED's keypoints to whole pixels moves aliked-lightglue's AUC@10 on the "
    "TartanAir sample from 0.894 to 0.890 (docs/baselines.md)"
)


def _pose_table(results: Results, g: PairGroup, reported: list[ReportedValue]) -> Table:
    vals = (
        [v for v in reported if v.table in _POSE_PAPER_TABLES and dataset_key(v.dataset) == g.dkey]
        if g.paper
        else []
    )
    cols = (
        POSE_MAIN[:1]
        + ([SOURCE] if vals else [])
        + POSE_MAIN[1:]
        + ([TRAINING] if vals else [])
        + POSE_DETAIL
    )
    t = Table(
        f"pose-{slug(g.dkey)}{g.id_suffix}",
        g.dname,
        f"{g.dname}: relative pose{g.title_suffix}",
        "LO-RANSAC pose AUC at 5/10/20 degrees (fraction), median time per pair (extract + match); "
        "the row's details hold the estimator, mean keypoints and matches, pairs, hardware, peak memory, "
        f"run and the command that reproduces it. {POSE_ORDER}",
        cols,
        pairsets=[g.describe + g.few_note],
        parquet=MATCHING_PARQUET,
        plot_key=f"pose-{slug(g.dkey)}" if not g.id_suffix else "",
    )
    runs = _by_metric(g.runs, lambda r: _value(r[2], "pose_auc@10deg"))
    vs_best, note = _vs_best(results, runs)
    for run_id, info, met in runs:
        cells = {
            "source": source_cell(MEASURED),
            "method": _method(results, run_id),
            "training": Cell(MISSING),
            "estimator": estimator_cell(info),
            "budget": budget_cell(info),
            "kpts": _m(met, "mean_n_kpts"),
            "matches": _m(met, "mean_n_matches"),
            "auc5": _m(met, "pose_auc@5deg"),
            "auc10": _m(met, "pose_auc@10deg"),
            "auc20": _m(met, "pose_auc@20deg"),
            "vs_best": vs_best.get(run_id, (Cell(MISSING), ""))[0],
            "time": _m(met, "median_time_per_pair_ms"),
            "pairs": _pairs(met),
            "hardware": hardware_cell(info),
            "memory": memory_cell(info),
            "run": fmt_text(run_id),
        }
        cells["_rank_key"] = Cell(cells["auc10"].text.split(" ")[0])
        extra = [("Pairs evaluated on", g.describe)]
        if vs_best.get(run_id, (None, ""))[1]:
            extra.append(("Compared with", vs_best[run_id][1]))
        if str(info.get("baseline", "")).startswith("disk-"):
            extra.append(("Keypoints", WHOLE_PIXEL_NOTE))
        t.rows.append(Row(MEASURED, cells, run_id, extra, runinfo.run_command(results, run_id)))
    t.note = note
    for first, met in _by_metric(
        pivot(vals, ("table", "extractor", "matcher", "training", "keypoints", "matches")),
        lambda r: r[1]["pose_auc@10deg"].value if "pose_auc@10deg" in r[1] else math.nan,
    ):
        t.rows.append(_reported_pose_row(first, met))
    if vals:
        t.caption += (
            f" Rows {REPORTED_LABEL} are the paper's, measured by it on the protocol of these pairs "
            f"({PAPER_PROTOCOLS[g.dkey]})."
        )
    rank_and_bold(t)
    return t


def _reported_pose_row(first: ReportedValue, met: dict) -> Row:
    return Row(
        REPORTED,
        {
            "source": source_cell(REPORTED, first.paper_table),
            "method": fmt_text(first.method),
            "training": fmt_text(first.training),
            "estimator": Cell("LO-RANSAC", "lo-ransac"),
            "budget": _reported_int_text(first.keypoints),
            "kpts": Cell(MISSING),
            "matches": _reported_int_text(first.matches),
            "auc5": fmt_reported(met.get("pose_auc@5deg")),
            "auc10": fmt_reported(met.get("pose_auc@10deg")),
            "auc20": fmt_reported(met.get("pose_auc@20deg")),
            "vs_best": Cell(MISSING),
            "time": fmt_reported(met.get("time_per_pair")),
            "pairs": Cell(MISSING),
            "hardware": fmt_text(first.hardware or "not stated"),
            "memory": Cell(MISSING),
            "run": Cell(MISSING),
        },
    )


def _vs_best(results: Results, runs: list) -> tuple[dict[str, tuple[Cell, str]], str]:
    """run_id -> ("vs best" cell, whom it was compared with), and the note naming the compared runs."""
    values = {r: _value(m, COMPARE_METRIC) for r, _, m in runs}
    values = {r: v for r, v in values.items() if not math.isnan(v)}
    comps, groups = compare_to_best(results, values)
    labels = {
        r: runinfo.variant_label(results, r)
        + (f" ({budget_cell(i).text} kp)" if budget_cell(i).text not in (MISSING, "no cap") else "")
        for r, i, _ in runs
    }
    cells: dict[str, tuple[Cell, str]] = {}
    best_of = {r: g for g in groups for r in g.runs}
    for run_id, c in comps.items():
        g = best_of.get(run_id)
        whom = ""
        if g is not None and len(g.runs) > 1:
            whom = f"the best of {len(g.runs)} runs on the same {g.n_pairs} pairs: " + ", ".join(
                f"{labels[r]} [{r}]" for r in g.runs
            )
        if c.status == BEST:
            cells[run_id] = (Cell("best", 0.0), whom)
        elif isna(c.low):
            cells[run_id] = (Cell(f"not compared ({c.status})", None), whom)
        else:
            text = f"{c.diff:+.3f} [{c.low:+.3f}, {c.high:+.3f}]"
            cells[run_id] = (Cell(f"{TIE_MARK} {text}" if c.status == TIED else text, c.diff), whom)
    if not comps:
        return cells, ""
    parts = []
    for g in groups:
        if len(g.runs) > 1:
            parts.append(
                f"compared on the same {g.n_pairs} pairs: "
                + ", ".join(labels[r] + (" (best)" if k == 0 else "") for k, r in enumerate(g.runs))
            )
        else:
            parts.append(f"{labels[g.runs[0]]} alone on its {g.n_pairs} pairs (not compared)")
    no_pairs = [r for r, c in comps.items() if c.status == NO_PER_PAIR]
    if no_pairs:
        parts.append("without per-pair rows (not compared): " + ", ".join(labels[r] for r in no_pairs))
    return cells, VS_BEST_NOTE + " Here " + "; ".join(parts) + "."


def _precision_table(results: Results, g: PairGroup, reported: list[ReportedValue]) -> Table:
    vals = (
        [v for v in reported if v.table == "refined_precision" and dataset_key(v.dataset) == g.dkey]
        if g.paper
        else []
    )
    cols = (
        PRECISION_MAIN[:1]
        + ([SOURCE] if vals else [])
        + PRECISION_MAIN[1:]
        + ([TRAINING] if vals else [])
        + PRECISION_DETAIL
    )
    t = Table(
        f"precision-{slug(g.dkey)}{g.id_suffix}",
        g.dname,
        f"{g.dname}: epipolar precision{g.title_suffix}",
        "Fraction of matches whose symmetric epipolar error (normalised coordinates) is below each "
        f"threshold, and RANSAC inliers as % of matches. {PRECISION_ORDER}",
        cols,
        pairsets=[g.describe + g.few_note],
        parquet=MATCHING_PARQUET,
        plot_key=f"precision-{slug(g.dkey)}" if not g.id_suffix else "",
    )
    runs = [
        r for r in g.runs if any(f"epi_prec@{th}" in r[2] for th in EPI_THRESHOLDS) or "inlier_pct" in r[2]
    ]
    for run_id, info, met in _by_metric(runs, lambda r: _value(r[2], "epi_prec@1e-3")):
        cells = {
            "source": source_cell(MEASURED),
            "method": _method(results, run_id),
            "training": Cell(MISSING),
            "budget": budget_cell(info),
            "inliers": _m(met, "inlier_pct"),
            "hardware": hardware_cell(info),
            "memory": memory_cell(info),
            "run": fmt_text(run_id),
        }
        cells.update({f"p{th}": _m(met, f"epi_prec@{th}") for th in EPI_THRESHOLDS})
        cells["_rank_key"] = Cell(cells["p1e-3"].text.split(" ")[0])
        t.rows.append(
            Row(
                MEASURED,
                cells,
                run_id,
                [("Pairs evaluated on", g.describe)],
                runinfo.run_command(results, run_id),
            )
        )
    for first, met in _by_metric(
        pivot(vals, ("table", "extractor", "matcher", "training")),
        lambda r: r[1]["epi_prec@1e-3"].value if "epi_prec@1e-3" in r[1] else math.nan,
    ):
        t.rows.append(_reported_precision_row(first, met))
    rank_and_bold(t)
    return t


def _reported_precision_row(first: ReportedValue, met: dict) -> Row:
    cells = {
        "source": source_cell(REPORTED, first.paper_table),
        "method": fmt_text(first.method),
        "training": fmt_text(first.training),
        "inliers": fmt_reported(met.get("ransac_inliers")),
        "budget": Cell(MISSING),
        "hardware": fmt_text(first.hardware or "not stated"),
        "memory": Cell(MISSING),
        "run": Cell(MISSING),
    }
    cells.update({f"p{th}": fmt_reported(met.get(f"epi_prec@{th}")) for th in EPI_THRESHOLDS})
    return Row(REPORTED, cells)


def _detail_table(results: Results, g: PairGroup) -> Table:
    cols = [RANK, Column("method", "Method"), Column("budget", "Keypoint budget", True)]
    cols += [Column(m, label, True, detail=d, better=b) for m, label, b, d in DETAIL_METRICS]
    cols.append(Column("run", "Run", detail=True))
    t = Table(
        f"details-{slug(g.dkey)}{g.id_suffix}",
        g.dname,
        f"{g.dname}: depth metrics and timings (measured){g.title_suffix}",
        "Reprojection precision and label precision/recall need depth (absent: —); median stage times. "
        "Ranked as the pose table (by AUC@10°); the best value of each column is bold.",
        cols,
        pairsets=[g.describe + g.few_note],
        parquet=MATCHING_PARQUET,
    )
    for run_id, info, met in _by_metric(g.runs, lambda r: _value(r[2], "pose_auc@10deg")):
        cells = {"method": _method(results, run_id), "budget": budget_cell(info), "run": fmt_text(run_id)}
        cells.update({m: _m(met, m) for m, _, _, _ in DETAIL_METRICS})
        cells["_rank_key"] = _m(met, "pose_auc@10deg")
        t.rows.append(Row(MEASURED, cells, run_id, command=runinfo.run_command(results, run_id)))
    rank_and_bold(t)
    return t


def _group_table(results: Results, g: PairGroup) -> Table:
    t = Table(
        f"groups-{slug(g.dkey)}{g.id_suffix}",
        g.dname,
        f"{g.dname}: per difficulty / sequence group (measured){g.title_suffix}",
        "The same metrics restricted to each group of pairs; ordered by group, then AUC@10°.",
        GROUP_COLUMNS,
        pairsets=[g.describe + g.few_note],
        parquet=MATCHING_PARQUET,
    )
    lookup = _metric_lookup(results.summary)
    ids = {r[0] for r in g.runs}
    keys = [k for k in lookup if k[0] in ids and dataset_key(k[1]) == g.dkey and k[2] != "all"]
    keys.sort(
        key=lambda k: (
            k[2],
            -_value(lookup[k], "pose_auc@10deg")
            if not math.isnan(_value(lookup[k], "pose_auc@10deg"))
            else math.inf,
            k[0],
        )
    )
    for run_id, _, group in keys:
        info, met = results.run_info(run_id), lookup[(run_id, _, group)]
        t.rows.append(
            Row(
                MEASURED,
                {
                    "method": _method(results, run_id),
                    "group": fmt_text(group),
                    "budget": budget_cell(info),
                    "matches": _m(met, "mean_n_matches"),
                    "auc5": _m(met, "pose_auc@5deg"),
                    "auc10": _m(met, "pose_auc@10deg"),
                    "auc20": _m(met, "pose_auc@20deg"),
                    "p1e-3": _m(met, "epi_prec@1e-3"),
                    "pairs": _pairs(met),
                    "run": fmt_text(run_id),
                },
                run_id,
            )
        )
    return t


# ---------------------------------------------------------------- the paper's matching tables


def _paper_label(dkey: str) -> str:
    """How a reported-only table names the pairs the paper measured on: its protocol and version."""
    name = PAPER_PROTOCOLS.get(dkey)
    p = installed_protocol(name) if name else None
    return "paper" if p is None else f"paper, protocol {p.name} v{p.version}"


def reported_pose_table(dkey: str, dname: str, reported: list[ReportedValue]) -> Table:
    label = _paper_label(dkey)
    cols = [
        SOURCE,
        Column("method", "Method"),
        TRAINING,
        Column("budget", "Keypoint budget", True),
        Column("matches", "Matches (mean)", True),
        Column("auc10", "AUC@10°", True),
        Column("auc5", "AUC@5°", True),
        Column("auc20", "AUC@20°", True),
        Column("time", "Time per pair (ms)", True),
        Column("hardware", "Hardware"),
    ]
    t = Table(
        f"paper-pose-{slug(dkey)}",
        REPORTED_SECTION,
        f"{dname}: relative pose ({label})",
        "The paper's LO-RANSAC pose AUC at 5/10/20 degrees and time per pair on its own hardware, as "
        "printed; ordered by AUC@10°. Not measured by forestbench, and not on the pairs of any measured "
        "table.",
        cols,
    )
    vals = [v for v in reported if v.table in _POSE_PAPER_TABLES and dataset_key(v.dataset) == dkey]
    for first, met in _by_metric(
        pivot(vals, ("table", "extractor", "matcher", "training", "keypoints", "matches")),
        lambda r: r[1]["pose_auc@10deg"].value if "pose_auc@10deg" in r[1] else math.nan,
    ):
        t.rows.append(_reported_pose_row(first, met))
    return t


def reported_precision_table(dkey: str, dname: str, reported: list[ReportedValue]) -> Table:
    label = _paper_label(dkey)
    cols = [
        SOURCE,
        Column("method", "Method"),
        TRAINING,
        *[Column(f"p{t}", f"P@{t}", True) for t in EPI_THRESHOLDS],
        Column("inliers", "Inliers %", True),
        Column("hardware", "Hardware"),
    ]
    t = Table(
        f"paper-precision-{slug(dkey)}",
        REPORTED_SECTION,
        f"{dname}: epipolar precision ({label})",
        "The paper's epipolar precision and RANSAC inliers, as printed; ordered by P@1e-3.",
        cols,
    )
    vals = [v for v in reported if v.table == "refined_precision" and dataset_key(v.dataset) == dkey]
    for first, met in _by_metric(
        pivot(vals, ("table", "extractor", "matcher", "training")),
        lambda r: r[1]["epi_prec@1e-3"].value if "epi_prec@1e-3" in r[1] else math.nan,
    ):
        t.rows.append(_reported_precision_row(first, met))
    return t


def multimodal_table(dname: str, reported: list[ReportedValue]) -> Table:
    t = Table(
        "multimodal-reported",
        REPORTED_SECTION,
        f"{dname}: multi-modal SuperPoint ({REPORTED_LABEL} only)",
        "Maximum relative pose score per input modality, as stated in the paper's text.",
        [
            Column("source", "Source"),
            Column("method", "Method"),
            Column("training", "Training"),
            Column("auc_max", "Max pose AUC", True),
        ],
    )
    for first, met in pivot(
        [v for v in reported if v.table == "multimodal_max_pose"], ("extractor", "matcher")
    ):
        t.rows.append(
            Row(
                REPORTED,
                {
                    "source": source_cell(REPORTED, first.paper_table),
                    "method": fmt_text(first.method),
                    "training": fmt_text(first.training),
                    "auc_max": fmt_reported(met.get("pose_auc_max")),
                },
            )
        )
    return t


# ---------------------------------------------------------------- datasets

# how the paper spells the datasets that the runner names in lower case
PRETTY_DATASETS = {"tartanair": "TartanAir", "finnforest": "FinnForest", "synthetic": "Synthetic forest"}


def datasets(results: Results) -> list[tuple[str, str]]:
    """(key, display name) of every measured matching dataset, in the order of the summary."""
    out: dict[str, str] = {}
    for d in results.summary["dataset"]:
        out.setdefault(dataset_key(d), PRETTY_DATASETS.get(dataset_key(d), str(d)))
    return list(out.items())


def paper_datasets(reported: list[ReportedValue]) -> list[tuple[str, str]]:
    """(key, the paper's name) of every dataset the paper reports matching numbers on."""
    out: dict[str, str] = {}
    matching = {"pretrained_pose", "refined_pose", "epipolar_loss", "refined_precision"}
    for v in reported:
        if v.table in matching:
            out.setdefault(dataset_key(v.dataset), v.dataset)
    return list(out.items())


def paper_matched(results: Results, reported: list[ReportedValue]) -> set[str]:
    """Datasets whose first measured pose table shares its rows with the paper's (the paper's protocol)."""
    return {
        dkey
        for dkey, dname in datasets(results)
        if any(g.paper for g in pair_groups(results, dkey, dname, bool(reported)))
    }


def pair_tables(results: Results, g: PairGroup, reported: list[ReportedValue]) -> list[Table]:
    """The pose, precision, details and groups tables of one set of pairs (empty ones included)."""
    return [
        _pose_table(results, g, reported),
        _precision_table(results, g, reported),
        _detail_table(results, g),
        _group_table(results, g),
    ]
