"""Leaderboard tables in the paper's shape, as format-neutral rows (rendered by markdown.py / html.py).

Every matching number comes straight from a Parquet cell or from the paper's csv, with its
bootstrap interval (``ci_low``/``ci_high``) where summary.parquet has one; nothing is
recomputed here. Two statistics are derived (docs/statistics.md): the paired comparison of
each run with the best one of the pose table (compare.py, from per_pair.parquet) and the VO
mean over sequences with its interval. Measured rows and rows "reported in the paper" live
in the same table, distinguished by their ``source`` and a Source column, so they sit side
by side and are never mixed up; reported rows have no interval (the paper gives none).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import pandas as pd

from .reported import REPORTED_LABEL, ReportedValue, pivot
from .results import Results

MISSING = "—"
MEASURED = "measured"
REPORTED = "reported"

EPI_THRESHOLDS = ("1e-4", "5e-4", "1e-3", "5e-3", "1e-2")
AUC_THRESHOLDS_MAIN = ("5", "10", "20")

# metric -> decimals shown (the paper prints AUC and precision with 3 decimals, counts as integers)
DECIMALS = {
    "mean_n_kpts": 0, "mean_n_matches": 0, "inlier_pct": 1,
    "median_extract_ms": 1, "median_match_ms": 1, "median_estimate_ms": 1, "median_time_per_pair_ms": 1,
    "max_keypoints": 0, "frames": 0, "n": 0, "n_pairs": 0, "failure_pct": 1,
    "ate_m": 3, "rpe_trans_m": 3, "rpe_rot_deg": 3, "rpe1_trans_m": 3, "rpe1_rot_deg": 3,
    "kitti_trans_pct": 3, "kitti_rot_deg_per_m": 3, "fps": 2, "scale": 4,
}
DEFAULT_DECIMALS = 3  # fractions: pose_auc@*, epi_prec@*, reproj_prec@*, label_*


@dataclass
class Column:
    key: str
    label: str
    numeric: bool = False


@dataclass
class Cell:
    """``text`` is what is printed; ``sort`` orders the column (None sorts last)."""

    text: str
    sort: float | str | None = None


@dataclass
class Row:
    source: str  # MEASURED or REPORTED
    cells: dict[str, Cell]
    run_id: str | None = None


@dataclass
class Table:
    id: str  # stable, generated here (safe as an HTML id)
    section: str
    title: str
    caption: str
    columns: list[Column]
    rows: list[Row] = field(default_factory=list)
    note: str = ""  # one sentence shown under the table (what a mark means)

    def column_texts(self, key: str) -> list[str]:
        return [r.cells.get(key, Cell(MISSING)).text for r in self.rows]


# ---------------------------------------------------------------- formatting

def _isna(v) -> bool:
    if v is None:
        return True
    try:
        return bool(pd.isna(v))
    except (TypeError, ValueError):
        return False


def fmt_number(value, decimals: int = DEFAULT_DECIMALS) -> Cell:
    """A measured number with fixed decimals; "—" when missing, "inf" kept visible."""
    if _isna(value):
        return Cell(MISSING, None)
    try:
        x = float(value)
    except (TypeError, ValueError):
        return Cell(str(value), str(value))
    if math.isinf(x):
        return Cell("inf" if x > 0 else "-inf", x)
    return Cell(f"{x:.{decimals}f}", x)


def fmt_metric(metric: str, value) -> Cell:
    return fmt_number(value, DECIMALS.get(metric, DEFAULT_DECIMALS))


def fmt_interval(metric: str, value, low, high) -> Cell:
    """``0.605 [0.55, 0.66]``: the value, then its interval with one decimal less; the value alone
    where there is no interval (NaN bounds, tables written before intervals)."""
    cell = fmt_metric(metric, value)
    if cell.text == MISSING or _isna(low) or _isna(high):
        return cell
    d = max(0, DECIMALS.get(metric, DEFAULT_DECIMALS) - 1)
    return Cell(f"{cell.text} [{float(low):.{d}f}, {float(high):.{d}f}]", cell.sort)


def fmt_text(value) -> Cell:
    if _isna(value) or str(value) == "":
        return Cell(MISSING, None)
    return Cell(str(value), str(value).casefold())


def fmt_reported(v: ReportedValue | None) -> Cell:
    """A published number exactly as printed in the paper."""
    return Cell(MISSING, None) if v is None else Cell(v.text, v.value)


def _reported_int_text(text: str) -> Cell:
    if not text:
        return Cell(MISSING, None)
    try:
        return Cell(text, float(text))
    except ValueError:
        return Cell(text, text)


# ---------------------------------------------------------------- measured helpers

def _hardware(info: dict) -> Cell:
    device = info.get("device")
    if _isna(device):
        return Cell(MISSING, None)
    threads = info.get("threads")
    text = str(device) if _isna(threads) else f"{device}, {_int_text(threads)} threads"
    return Cell(text, text.casefold())


def _int_text(v) -> str:
    try:
        return str(int(float(v)))
    except (TypeError, ValueError):
        return str(v)


def _estimator(info: dict) -> Cell:
    est, th = info.get("estimator"), info.get("ransac_th_px")
    if _isna(est):
        return Cell(MISSING, None)
    text = str(est) if _isna(th) else f"{est}, {float(th):g} px"
    return Cell(text, text.casefold())


def _method(info: dict, run_id: str) -> Cell:
    b = info.get("baseline")
    return fmt_text(run_id if _isna(b) else b)


def _metric_lookup(summary: pd.DataFrame) -> dict[tuple[str, str, str], dict[str, tuple]]:
    """(run_id, dataset, group) -> {metric: (value, n, ci_low, ci_high)}."""
    out: dict[tuple[str, str, str], dict[str, tuple]] = {}
    for rec in summary.itertuples(index=False):
        key = (rec.run_id, rec.dataset, rec.group)
        out.setdefault(key, {})[rec.metric] = (rec.value, rec.n, rec.ci_low, rec.ci_high)
    return out


def _dataset_key(name: str) -> str:
    return str(name).casefold()


def _measured_rows(results: Results, dataset: str, group: str | None = "all"):
    """Yield (run_id, group, run info, {metric: (value, n)}) for one dataset, ordered by baseline and budget."""
    lookup = _metric_lookup(results.summary)
    keys = [k for k in lookup if _dataset_key(k[1]) == dataset and (group is None or k[2] == group)]

    def order(k):
        info = results.run_info(k[0])
        budget = info.get("max_keypoints")
        return (_method(info, k[0]).text, -1 if _isna(budget) else float(budget), k[0], k[2])

    for k in sorted(keys, key=order):
        yield k[0], k[2], results.run_info(k[0]), lookup[k]


def _budget(info: dict) -> Cell:
    """The run's keypoint cap; the runner writes -1 for methods without one (dense matchers)."""
    b = info.get("max_keypoints")
    if not _isna(b) and float(b) < 0:
        return Cell("no cap", None)
    return fmt_metric("max_keypoints", b)


def _m(metrics: dict, name: str) -> Cell:
    """A summary value with its interval where it has one."""
    v = metrics.get(name)
    return fmt_metric(name, None) if v is None else fmt_interval(name, v[0], v[2], v[3])


def _pairs(metrics: dict) -> Cell:
    if "n_pairs" in metrics and not _isna(metrics["n_pairs"][0]):
        return fmt_number(metrics["n_pairs"][0], 0)
    for name in ("pose_auc@10deg", "mean_n_matches"):
        if name in metrics and not _isna(metrics[name][1]):
            return fmt_number(metrics[name][1], 0)
    return Cell(MISSING, None)


def _source_cell(source: str, paper_table: str = "") -> Cell:
    if source == MEASURED:
        return Cell(MEASURED, 0)
    text = f"{REPORTED_LABEL} ({paper_table})" if paper_table else REPORTED_LABEL
    return Cell(text, 1)


# ---------------------------------------------------------------- matching tables

POSE_COLUMNS = [
    Column("source", "Source"), Column("method", "Method"), Column("training", "Training"),
    Column("estimator", "Estimator"), Column("budget", "Keypoint budget", True),
    Column("kpts", "Keypoints (mean)", True), Column("matches", "Matches (mean)", True),
    Column("auc5", "AUC@5°", True), Column("auc10", "AUC@10°", True), Column("auc20", "AUC@20°", True),
    Column("vs_best", "vs best (AUC@10°)", True),
    Column("time", "Time per pair (ms)", True), Column("pairs", "Pairs", True),
    Column("hardware", "Hardware"), Column("run", "Run"),
]
TIE_MARK = "≈"
INTERVALS_NOTE = ("A measured value followed by [low, high] carries its 95 % bootstrap confidence interval "
                  "(docs/statistics.md); the paper's reported numbers carry none, and timings and counts have none.")
VS_BEST_NOTE = (f"vs best: AUC@10° of the run minus that of the best measured run, on the same pairs, with its 95 % "
                f"paired-bootstrap interval; {TIE_MARK} marks a run tied with the best (the interval contains 0, so "
                "the gap may be noise), and runs on other pairs are not compared (docs/statistics.md).")
PRECISION_COLUMNS = [
    Column("source", "Source"), Column("method", "Method"), Column("training", "Training"),
    *[Column(f"p{t}", f"P@{t}", True) for t in EPI_THRESHOLDS],
    Column("inliers", "Inliers %", True), Column("hardware", "Hardware"), Column("run", "Run"),
]
DETAIL_METRICS = [
    ("reproj_prec@1px", "Reproj P@1px"), ("reproj_prec@3px", "Reproj P@3px"), ("reproj_prec@5px", "Reproj P@5px"),
    ("label_precision", "Label precision"), ("label_recall", "Label recall"),
    ("median_extract_ms", "Extract (ms)"), ("median_match_ms", "Match (ms)"),
    ("median_estimate_ms", "Estimate (ms)"), ("failure_pct", "Pose failures %"),
]
GROUP_COLUMNS = [
    Column("method", "Method"), Column("group", "Group"), Column("budget", "Keypoint budget", True),
    Column("matches", "Matches (mean)", True),
    Column("auc5", "AUC@5°", True), Column("auc10", "AUC@10°", True), Column("auc20", "AUC@20°", True),
    Column("p1e-3", "P@1e-3", True), Column("pairs", "Pairs", True), Column("run", "Run"),
]


def _pose_table(results: Results, dkey: str, dname: str, reported: list[ReportedValue]) -> Table:
    t = Table(f"pose-{_slug(dkey)}", dname, f"{dname}: relative pose",
              "LO-RANSAC pose AUC at 5/10/20 degrees (fraction), mean keypoints and matches per pair, "
              "median time per pair (extract + match + estimate).", POSE_COLUMNS)
    measured = list(_measured_rows(results, dkey))
    vs_best = _vs_best_cells(results, {run_id: met for run_id, _, _, met in measured})
    for run_id, _, info, met in measured:
        t.rows.append(Row(MEASURED, {
            "source": _source_cell(MEASURED), "method": _method(info, run_id), "training": Cell(MISSING),
            "estimator": _estimator(info), "budget": _budget(info),
            "kpts": _m(met, "mean_n_kpts"), "matches": _m(met, "mean_n_matches"),
            "auc5": _m(met, "pose_auc@5deg"), "auc10": _m(met, "pose_auc@10deg"), "auc20": _m(met, "pose_auc@20deg"),
            "vs_best": vs_best.get(run_id, Cell(MISSING)),
            "time": _m(met, "median_time_per_pair_ms"), "pairs": _pairs(met),
            "hardware": _hardware(info), "run": fmt_text(run_id),
        }, run_id))
    if vs_best:
        t.note = VS_BEST_NOTE
    pose_tables = ("pretrained_pose", "refined_pose", "epipolar_loss")
    vals = [v for v in reported if v.table in pose_tables and _dataset_key(v.dataset) == dkey]
    for first, met in pivot(vals, ("table", "extractor", "matcher", "training", "keypoints", "matches")):
        t.rows.append(Row(REPORTED, {
            "source": _source_cell(REPORTED, first.paper_table), "method": fmt_text(first.method),
            "training": fmt_text(first.training), "estimator": Cell("LO-RANSAC", "lo-ransac"),
            "budget": _reported_int_text(first.keypoints), "kpts": Cell(MISSING),
            "matches": _reported_int_text(first.matches),
            "auc5": fmt_reported(met.get("pose_auc@5deg")), "auc10": fmt_reported(met.get("pose_auc@10deg")),
            "auc20": fmt_reported(met.get("pose_auc@20deg")), "vs_best": Cell(MISSING),
            "time": fmt_reported(met.get("time_per_pair")),
            "pairs": Cell(MISSING), "hardware": fmt_text(first.hardware or "not stated"), "run": Cell(MISSING),
        }))
    return t


def _vs_best_cells(results: Results, metrics: dict[str, dict]) -> dict[str, Cell]:
    """run_id -> its "vs best" cell: "best", "≈ -0.012 [-0.03, +0.01]" (tied), "-0.080 [...]", "not compared"."""
    from .compare import BEST, COMPARE_METRIC, TIED, compare_to_best

    values = {r: float(m[COMPARE_METRIC][0]) for r, m in metrics.items()
              if COMPARE_METRIC in m and not _isna(m[COMPARE_METRIC][0])}
    cells = {}
    for run_id, c in compare_to_best(results, values).items():
        if c.status == BEST:
            cells[run_id] = Cell("best", 0.0)
        elif _isna(c.low):
            cells[run_id] = Cell(f"not compared ({c.status})", None)
        else:
            text = f"{c.diff:+.3f} [{c.low:+.2f}, {c.high:+.2f}]"
            cells[run_id] = Cell(f"{TIE_MARK} {text}" if c.status == TIED else text, c.diff)
    return cells


def _precision_table(results: Results, dkey: str, dname: str, reported: list[ReportedValue]) -> Table:
    t = Table(f"precision-{_slug(dkey)}", dname, f"{dname}: epipolar precision",
              "Fraction of matches whose symmetric epipolar error (normalised coordinates) is below each "
              "threshold, and RANSAC inliers as % of matches.", PRECISION_COLUMNS)
    for run_id, _, info, met in _measured_rows(results, dkey):
        if not any(f"epi_prec@{th}" in met for th in EPI_THRESHOLDS) and "inlier_pct" not in met:
            continue
        cells = {"source": _source_cell(MEASURED), "method": _method(info, run_id), "training": Cell(MISSING),
                 "inliers": _m(met, "inlier_pct"), "hardware": _hardware(info), "run": fmt_text(run_id)}
        cells.update({f"p{th}": _m(met, f"epi_prec@{th}") for th in EPI_THRESHOLDS})
        t.rows.append(Row(MEASURED, cells, run_id))
    vals = [v for v in reported if v.table == "refined_precision" and _dataset_key(v.dataset) == dkey]
    for first, met in pivot(vals, ("table", "extractor", "matcher", "training")):
        cells = {"source": _source_cell(REPORTED, first.paper_table), "method": fmt_text(first.method),
                 "training": fmt_text(first.training), "inliers": fmt_reported(met.get("ransac_inliers")),
                 "hardware": fmt_text(first.hardware or "not stated"), "run": Cell(MISSING)}
        cells.update({f"p{th}": fmt_reported(met.get(f"epi_prec@{th}")) for th in EPI_THRESHOLDS})
        t.rows.append(Row(REPORTED, cells))
    return t


def _detail_table(results: Results, dkey: str, dname: str) -> Table:
    cols = [Column("method", "Method"), Column("budget", "Keypoint budget", True)]
    cols += [Column(m, label, True) for m, label in DETAIL_METRICS] + [Column("run", "Run")]
    t = Table(f"details-{_slug(dkey)}", dname, f"{dname}: depth metrics and timings (measured)",
              "Reprojection precision and label precision/recall need depth (absent: —); median stage times.", cols)
    for run_id, _, info, met in _measured_rows(results, dkey):
        cells = {"method": _method(info, run_id), "budget": _budget(info),
                 "run": fmt_text(run_id)}
        cells.update({m: _m(met, m) for m, _ in DETAIL_METRICS})
        t.rows.append(Row(MEASURED, cells, run_id))
    return t


def _group_table(results: Results, dkey: str, dname: str) -> Table:
    t = Table(f"groups-{_slug(dkey)}", dname, f"{dname}: per difficulty / sequence group (measured)",
              "The same metrics restricted to each group of pairs.", GROUP_COLUMNS)
    for run_id, group, info, met in _measured_rows(results, dkey, group=None):
        if group == "all":
            continue
        t.rows.append(Row(MEASURED, {
            "method": _method(info, run_id), "group": fmt_text(group),
            "budget": _budget(info),
            "matches": _m(met, "mean_n_matches"), "auc5": _m(met, "pose_auc@5deg"),
            "auc10": _m(met, "pose_auc@10deg"), "auc20": _m(met, "pose_auc@20deg"),
            "p1e-3": _m(met, "epi_prec@1e-3"), "pairs": _pairs(met), "run": fmt_text(run_id),
        }, run_id))
    return t


def _multimodal_table(dname: str, reported: list[ReportedValue]) -> Table:
    t = Table("multimodal-reported", dname, f"{dname}: multi-modal SuperPoint ({REPORTED_LABEL} only)",
              "Maximum relative pose score per input modality, as stated in the paper's text.",
              [Column("source", "Source"), Column("method", "Method"), Column("training", "Training"),
               Column("auc_max", "Max pose AUC", True)])
    for first, met in pivot([v for v in reported if v.table == "multimodal_max_pose"], ("extractor", "matcher")):
        t.rows.append(Row(REPORTED, {"source": _source_cell(REPORTED, first.paper_table),
                                     "method": fmt_text(first.method), "training": fmt_text(first.training),
                                     "auc_max": fmt_reported(met.get("pose_auc_max"))}))
    return t


# ---------------------------------------------------------------- VO tables

VO_RPE_COLUMNS = [
    Column("source", "Source"), Column("method", "Method"), Column("pipeline", "Pipeline"),
    Column("sequence", "Sequence"), Column("frames", "Frames", True),
    Column("rpe1_t", "RPE Δt (m, consecutive)", True), Column("rpe1_r", "RPE Δr (°, consecutive)", True),
    Column("kitti_t", "kitti Δt (%)", True), Column("kitti_r", "kitti Δr (°/m)", True),
    Column("fps", "Frames/s", True), Column("hardware", "Hardware"), Column("run", "Run"),
]
VO_ATE_COLUMNS = [
    Column("source", "Source"), Column("method", "Method"), Column("pipeline", "Pipeline"),
    Column("sequence", "Sequence"), Column("frames", "Frames", True), Column("ate", "ATE (m)", True),
    Column("rpe_t", "RPE t (m)", True), Column("rpe_r", "RPE r (°)", True), Column("scale", "Scale", True),
    Column("hardware", "Hardware"), Column("run", "Run"),
]


def _vo_measured(results: Results):
    df = results.per_sequence
    if df.empty:
        return
    order = sorted(range(len(df)), key=lambda i: (str(df["method"].iloc[i]), str(df["sequence"].iloc[i]),
                                                  str(df["run_id"].iloc[i])))
    for i in order:
        rec = df.iloc[i].to_dict()
        run_id = rec.get("run_id")
        yield rec, results.run_info(run_id), run_id


def _vo_method(rec: dict, info: dict) -> Cell:
    m = rec.get("method")
    b = info.get("baseline")
    if _isna(m):
        return fmt_text(b)
    return fmt_text(m if _isna(b) or str(b) == str(m) else f"{m} ({b})")


def _vo_pipeline(info: dict) -> Cell:
    """"geometric + sift-nn" from the VO bench's runs row (its method and matcher columns)."""
    parts = [str(info[k]) for k in ("method", "matcher") if not _isna(info.get(k)) and str(info.get(k))]
    return Cell(" + ".join(parts), " + ".join(parts).casefold()) if parts else Cell(MISSING, None)


VO_MEAN_METRICS = [("ate_m", "ATE (m)"), ("rpe_trans_m", "RPE t (m)"), ("rpe_rot_deg", "RPE r (°)"),
                   ("rpe1_trans_m", "RPE Δt (m, consecutive)"), ("rpe1_rot_deg", "RPE Δr (°, consecutive)")]
VO_MEAN_COLUMNS = [Column("method", "Method"), Column("pipeline", "Pipeline"), Column("sequences", "Sequences", True),
                   *[Column(k, label, True) for k, label in VO_MEAN_METRICS], Column("interval", "Interval"),
                   Column("run", "Run")]


def _vo_mean_table(results: Results) -> Table:
    """Per VO run: the mean of each metric over its sequences, with an interval over sequences."""
    from forestbench.metrics.bootstrap import VO_MIN_SEQUENCES, mean_interval

    t = Table("vo-mean", "Visual odometry", "Visual odometry: mean over sequences (measured)",
              f"Mean of the per-sequence values of each run; the 95 % interval is a bootstrap over sequences "
              f"(each sequence one independent draw), given only for runs with at least {VO_MIN_SEQUENCES} "
              "sequences: with fewer, an interval over sequences says nothing.", VO_MEAN_COLUMNS)
    df = results.per_sequence
    if df.empty:
        return t
    for run_id in sorted(set(df["run_id"].astype(str))):
        rows = df[df["run_id"].astype(str) == run_id]
        info, rec = results.run_info(run_id), rows.iloc[0].to_dict()
        n_seq = int(rows["sequence"].astype(str).nunique())
        cells = {"method": _vo_method(rec, info), "pipeline": _vo_pipeline(info),
                 "sequences": fmt_number(n_seq, 0), "run": fmt_text(run_id)}
        for key, _ in VO_MEAN_METRICS:
            mean, iv = mean_interval(pd.to_numeric(rows[key], errors="coerce").to_numpy(float), f"{run_id}/{key}")
            cells[key] = fmt_interval(key, mean, iv.low, iv.high)
        why = (f"bootstrap over {n_seq} sequences" if n_seq >= VO_MIN_SEQUENCES
               else f"none: {n_seq} sequence{'s' if n_seq != 1 else ''}, fewer than {VO_MIN_SEQUENCES}")
        cells["interval"] = Cell(why, why)
        t.rows.append(Row(MEASURED, cells, run_id))
    return t


def _vo_rpe_table(results: Results, reported: list[ReportedValue]) -> Table:
    t = Table("vo-rpe", "Visual odometry", "Visual odometry: per-sequence RPE and kitti_score",
              "TartanAir evaluator semantics. RPE between consecutive frames (the paper's rpe_score); "
              "kitti_score over 5..40 m segments (translation in %, rotation in °/m).", VO_RPE_COLUMNS)
    for rec, info, run_id in _vo_measured(results):
        t.rows.append(Row(MEASURED, {
            "source": _source_cell(MEASURED), "method": _vo_method(rec, info),
            "pipeline": _vo_pipeline(info), "sequence": fmt_text(rec.get("sequence")),
            "frames": fmt_metric("frames", rec.get("frames")),
            "rpe1_t": fmt_metric("rpe1_trans_m", rec.get("rpe1_trans_m")),
            "rpe1_r": fmt_metric("rpe1_rot_deg", rec.get("rpe1_rot_deg")),
            "kitti_t": fmt_metric("kitti_trans_pct", rec.get("kitti_trans_pct")),
            "kitti_r": fmt_metric("kitti_rot_deg_per_m", rec.get("kitti_rot_deg_per_m")),
            "fps": fmt_metric("fps", rec.get("fps")), "hardware": _hardware(info), "run": fmt_text(run_id),
        }, run_id))
    for first, met in pivot([v for v in reported if v.table == "vo_rpe"], ("extractor", "sequence")):
        t.rows.append(Row(REPORTED, {
            "source": _source_cell(REPORTED, first.paper_table), "method": fmt_text(first.method),
            "pipeline": Cell(MISSING), "sequence": fmt_text(first.sequence), "frames": Cell(MISSING),
            "rpe1_t": fmt_reported(met.get("rpe_t")), "rpe1_r": fmt_reported(met.get("rpe_r")),
            "kitti_t": fmt_reported(met.get("kitti_t")), "kitti_r": fmt_reported(met.get("kitti_r")),
            "fps": Cell(MISSING), "hardware": fmt_text(first.hardware or "not stated"), "run": Cell(MISSING),
        }))
    return t


def _vo_ate_table(results: Results, reported: list[ReportedValue]) -> Table:
    t = Table("vo-ate", "Visual odometry", "Visual odometry: ATE per sequence",
              "ATE after Horn alignment (the evaluator's scale when Scale ≠ 1); RPE over the evaluator's "
              "seeded random frame pairs. Reported rows: ForestVO vs DSO on 200-frame sequences (Table VI) "
              "and the paper's ATE comparison (Table VII).", VO_ATE_COLUMNS)
    for rec, info, run_id in _vo_measured(results):
        t.rows.append(Row(MEASURED, {
            "source": _source_cell(MEASURED), "method": _vo_method(rec, info),
            "pipeline": _vo_pipeline(info), "sequence": fmt_text(rec.get("sequence")),
            "frames": fmt_metric("frames", rec.get("frames")), "ate": fmt_metric("ate_m", rec.get("ate_m")),
            "rpe_t": fmt_metric("rpe_trans_m", rec.get("rpe_trans_m")),
            "rpe_r": fmt_metric("rpe_rot_deg", rec.get("rpe_rot_deg")),
            "scale": fmt_metric("scale", rec.get("scale")), "hardware": _hardware(info), "run": fmt_text(run_id),
        }, run_id))
    vals = [v for v in reported if v.table in ("vo_direct", "vo_ate")]
    for first, met in pivot(vals, ("table", "extractor", "sequence")):
        t.rows.append(Row(REPORTED, {
            "source": _source_cell(REPORTED, first.paper_table), "method": fmt_text(first.method),
            "pipeline": Cell(MISSING), "sequence": fmt_text(first.sequence), "frames": Cell(MISSING),
            "ate": fmt_reported(met.get("ate")),
            "rpe_t": fmt_reported(met.get("rpe_t")), "rpe_r": fmt_reported(met.get("rpe_r")), "scale": Cell(MISSING),
            "hardware": fmt_text(first.hardware or "not stated"), "run": Cell(MISSING),
        }))
    return t


# ---------------------------------------------------------------- provenance

PROVENANCE_COLUMNS = [
    Column("run", "Run"), Column("method", "Baseline"), Column("dataset", "Dataset"), Column("pairset", "Pair set"),
    Column("budget", "Keypoint budget", True), Column("estimator", "Estimator"), Column("device", "Device"),
    Column("threads", "Threads", True), Column("torch", "torch"), Column("forestbench", "forestbench"),
    Column("git", "git sha"), Column("config_hash", "Config hash"), Column("pairset_hash", "Pair-set hash"),
    Column("started", "Started"), Column("licences", "Licences"),
]


def provenance_table(results: Results) -> Table:
    t = Table("provenance", "Provenance", "Provenance of every measured run",
              "Where and how each run was made; the full config and weight checksums are listed below.",
              PROVENANCE_COLUMNS)
    for rec in results.runs.to_dict("records"):
        t.rows.append(Row(MEASURED, {
            "run": fmt_text(rec.get("run_id")), "method": fmt_text(rec.get("baseline")),
            "dataset": fmt_text(rec.get("dataset")), "pairset": fmt_text(_basename(rec.get("pairset"))),
            "budget": _budget(rec), "estimator": _estimator(rec),
            "device": fmt_text(rec.get("device")), "threads": fmt_number(rec.get("threads"), 0),
            "torch": fmt_text(rec.get("torch_version")), "forestbench": fmt_text(rec.get("forestbench_version")),
            "git": fmt_text(rec.get("git_sha")), "config_hash": fmt_text(rec.get("config_hash")),
            "pairset_hash": fmt_text(rec.get("pairset_hash")), "started": fmt_text(rec.get("started_at")),
            "licences": fmt_text(_flat(rec.get("licences"))),
        }, str(rec.get("run_id"))))
    return t


def _basename(v):
    """Pair sets are stored as full paths; the table shows the file name (the details the path)."""
    return None if _isna(v) else str(v).replace("\\", "/").rstrip("/").rsplit("/", 1)[-1]


def _flat(v):
    """Licences may be a JSON list, a Python list or plain text; show them as one line."""
    if _isna(v):
        return None
    if isinstance(v, str):
        try:
            v = json.loads(v)
        except ValueError:
            return v
    if isinstance(v, dict):
        return ", ".join(f"{k}: {val}" for k, val in v.items())
    if isinstance(v, (list, tuple)) or hasattr(v, "tolist"):
        return ", ".join(map(str, list(v)))
    return str(v)


def pretty_json(v) -> str:
    """Indented JSON of a config/weights cell (the raw text where it is not JSON)."""
    if isinstance(v, str):
        try:
            return json.dumps(json.loads(v), indent=2, sort_keys=True, ensure_ascii=False)
        except ValueError:
            return v
    if _isna(v):
        return MISSING
    try:
        return json.dumps(v, indent=2, sort_keys=True, default=str, ensure_ascii=False)
    except TypeError:
        return str(v)


# ---------------------------------------------------------------- assembly

def _slug(s: str) -> str:
    out = "".join(c if c.isascii() and c.isalnum() else "-" for c in s.casefold()).strip("-")
    return out or "x"


# how the paper spells the datasets that the runner names in lower case
PRETTY_DATASETS = {"tartanair": "TartanAir", "finnforest": "FinnForest", "synthetic": "Synthetic forest"}


def datasets(results: Results, reported: list[ReportedValue]) -> list[tuple[str, str]]:
    """(key, display name) of every matching dataset: measured ones first, then reported-only ones."""
    out: dict[str, str] = {}
    for d in results.summary["dataset"]:
        out.setdefault(_dataset_key(d), PRETTY_DATASETS.get(_dataset_key(d), str(d)))
    matching = {"pretrained_pose", "refined_pose", "epipolar_loss", "refined_precision", "multimodal_max_pose"}
    for v in reported:
        if v.table in matching:
            out.setdefault(_dataset_key(v.dataset), v.dataset)
    return list(out.items())


def build_tables(results: Results, reported: list[ReportedValue]) -> list[Table]:
    """Every leaderboard table, in page order; empty tables are left out."""
    tables: list[Table] = []
    seen_ids: set[str] = set()
    for dkey, dname in datasets(results, reported):
        for t in (_pose_table(results, dkey, dname, reported), _precision_table(results, dkey, dname, reported),
                  _detail_table(results, dkey, dname), _group_table(results, dkey, dname)):
            if t.rows:
                tables.append(t)
        if dkey == "tartanair":
            mm = _multimodal_table(dname, reported)
            if mm.rows:
                tables.append(mm)
    for t in (_vo_mean_table(results), _vo_rpe_table(results, reported), _vo_ate_table(results, reported)):
        if t.rows:
            tables.append(t)
    for t in tables:  # two display names may slug alike ("Tartan Air", "tartan-air")
        base, k = t.id, 2
        while t.id in seen_ids:
            t.id, k = f"{base}-{k}", k + 1
        seen_ids.add(t.id)
    return tables
