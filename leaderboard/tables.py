"""Leaderboard tables in the paper's shape, as format-neutral rows (rendered by markdown.py / html.py).

Every matching number comes straight from a Parquet cell or from the paper's csv, with its
bootstrap interval (``ci_low``/``ci_high``) where summary.parquet has one; nothing is
recomputed here. Two statistics are derived (docs/statistics.md): the paired comparison of
each run with the best run on the same pairs (compare.py, from per_pair.parquet) and the VO
mean over the sequences of one dataset with its interval.

Page layout (docs/leaderboard.md): one measured section per dataset, one pose / precision /
details / groups table per set of pairs (pair set and number of pairs, named in the table),
each ordered by its primary metric with a rank and the best measured value of each column in
bold; the paper's numbers share a table with measured rows only when those were measured on
the paper's scenes (:data:`PAPER_SCENES`), else they sit in one "reported in the paper" part.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import pandas as pd

from forestbench.metrics.bootstrap import VO_MIN_SEQUENCES, mean_interval

from . import runinfo
from .compare import BEST, COMPARE_METRIC, NO_PER_PAIR, TIED, compare_to_best
from .reported import REPORTED_LABEL, ReportedValue, pivot
from .results import Results

MISSING = "—"
MEASURED = "measured"
REPORTED = "reported"
REPORTED_SECTION = "Reported in the paper"

EPI_THRESHOLDS = ("1e-4", "5e-4", "1e-3", "5e-3", "1e-2")
AUC_THRESHOLDS_MAIN = ("5", "10", "20")

# metric -> decimals shown: fractions 3 (the paper's), percentages 1, counts 0; times: fmt_time
DECIMALS = {
    "mean_n_kpts": 0,
    "mean_n_matches": 0,
    "inlier_pct": 1,
    "max_keypoints": 0,
    "frames": 0,
    "n": 0,
    "n_pairs": 0,
    "failure_pct": 1,
    "ate_m": 3,
    "rpe_trans_m": 3,
    "rpe_rot_deg": 3,
    "rpe1_trans_m": 3,
    "rpe1_rot_deg": 3,
    "kitti_trans_pct": 3,
    "kitti_rot_deg_per_m": 3,
    "fps": 2,
    "scale": 4,
}
TIME_METRICS = {"median_extract_ms", "median_match_ms", "median_estimate_ms", "median_time_per_pair_ms"}
DEFAULT_DECIMALS = 3  # fractions: pose_auc@*, epi_prec@*, reproj_prec@*, label_*

# The scenes of the paper's matching evaluations (REFERENCE.md §1-2): a measured table shows
# the paper's rows only when its pairs come from exactly these scenes.
PAPER_SCENES = {
    "tartanair": (
        frozenset({"gascola", "seasonsforest", "seasonsforest_winter"}),
        "paper, all forest scenes",
    ),
    "finnforest": (frozenset({"S01_13Hz", "S02_13Hz", "W07_10Hz"}), "paper, sequences S01, S02, W07"),
}


@dataclass
class Column:
    key: str
    label: str
    numeric: bool = False
    detail: bool = False  # HTML: shown in the row's details, not as a column (the page fits 1400 px)
    better: str | None = None  # "high" / "low": the best measured value of the column is bold


@dataclass
class Cell:
    """``text`` is what is printed; ``sort`` orders the column (None sorts last); low/high: its interval."""

    text: str
    sort: float | str | None = None
    low: float | None = None
    high: float | None = None
    bold: bool = False


@dataclass
class Row:
    source: str  # MEASURED or REPORTED
    cells: dict[str, Cell]
    run_id: str | None = None
    extra: list[tuple[str, str]] = field(default_factory=list)  # (label, text) shown in the row's details
    command: str = ""  # the command line that reproduces the row


@dataclass
class Table:
    id: str  # stable, generated here (safe as an HTML id)
    section: str
    title: str
    caption: str
    columns: list[Column]
    rows: list[Row] = field(default_factory=list)
    note: str = ""  # shown under the table (what a mark means, which runs were compared)
    pairsets: list[str] = field(default_factory=list)  # which pairs the measured rows are on
    parquet: tuple[str, ...] = ()  # the Parquet tables its measured rows come from
    links: list[tuple[str, str]] = field(default_factory=list)  # (label, href): filled in by the site
    plot_key: str = ""  # plots drawn for this table's rows are anchored here


# ---------------------------------------------------------------- formatting

_isna = runinfo.isna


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


def time_decimals(ms: float) -> int:
    """Three significant digits up to 100 ms, whole milliseconds above (5.25, 88.0, 11234)."""
    a = abs(ms)
    return 2 if a < 10 else 1 if a < 100 else 0


def fmt_time(value) -> Cell:
    cell = fmt_number(value, 0)
    if isinstance(cell.sort, float) and math.isfinite(cell.sort):
        return fmt_number(value, time_decimals(cell.sort))
    return cell


def fmt_metric(metric: str, value) -> Cell:
    if metric in TIME_METRICS:
        return fmt_time(value)
    return fmt_number(value, DECIMALS.get(metric, DEFAULT_DECIMALS))


def fmt_interval(metric: str, value, low, high) -> Cell:
    """``0.605 [0.552, 0.660]``: the value, then its interval with the same decimals; the value
    alone where there is no interval (NaN bounds, tables written before intervals)."""
    cell = fmt_metric(metric, value)
    if cell.text == MISSING or _isna(low) or _isna(high):
        return cell
    d = DECIMALS.get(metric, DEFAULT_DECIMALS)
    return Cell(f"{cell.text} [{float(low):.{d}f}, {float(high):.{d}f}]", cell.sort, float(low), float(high))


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


def plain(v) -> str:
    """A provenance value as text: whole floats as integers (``n_pairs 68``), others with up to 6 digits."""
    if _isna(v):
        return MISSING
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, float):
        return str(int(v)) if v.is_integer() else f"{v:.6g}"
    return str(v)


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
    return fmt_text(runinfo.variant_label(info, run_id))


def _metric_lookup(summary: pd.DataFrame) -> dict[tuple[str, str, str], dict[str, tuple]]:
    """(run_id, dataset, group) -> {metric: (value, n, ci_low, ci_high)}."""
    out: dict[tuple[str, str, str], dict[str, tuple]] = {}
    for rec in summary.itertuples(index=False):
        key = (rec.run_id, rec.dataset, rec.group)
        out.setdefault(key, {})[rec.metric] = (rec.value, rec.n, rec.ci_low, rec.ci_high)
    return out


def _dataset_key(name: str) -> str:
    return str(name).casefold()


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


def _value(metrics: dict, name: str) -> float:
    v = metrics.get(name)
    return float("nan") if v is None or _isna(v[0]) else float(v[0])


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


def _by_metric(rows: list, metric_of) -> list:
    """Rows ordered by a metric, highest first, missing last (stable)."""
    return sorted(
        rows, key=lambda r: (math.isnan(metric_of(r)), -metric_of(r) if not math.isnan(metric_of(r)) else 0.0)
    )


def rank_and_bold(t: Table) -> None:
    """Rank the measured rows in their (already sorted) order and bold the best measured value per column.

    Equal values of the ranking column share a rank; a column's best is compared on the printed
    value, so two runs that read the same are both bold.
    """
    measured = [r for r in t.rows if r.source == MEASURED]
    if any(c.key == "rank" for c in t.columns):
        prev, rank = None, 0
        for i, r in enumerate(measured, start=1):
            key = r.cells.get("_rank_key", Cell(MISSING)).text
            if key != prev or key == MISSING:
                rank, prev = i, key
            r.cells["rank"] = Cell(str(rank), float(rank))
        for r in t.rows:
            r.cells.pop("_rank_key", None)
            r.cells.setdefault("rank", Cell(MISSING, None))
    for c in t.columns:
        if not c.better:
            continue
        vals = [(r, r.cells.get(c.key)) for r in measured]
        nums = [
            (r, cell)
            for r, cell in vals
            if cell is not None and isinstance(cell.sort, float) and math.isfinite(cell.sort)
        ]
        if len(nums) < 2:
            continue
        best = (max if c.better == "high" else min)(cell.sort for _, cell in nums)
        best_text = next(cell.text.split(" ")[0] for _, cell in nums if cell.sort == best)
        for _, cell in nums:
            cell.bold = cell.text.split(" ")[0] == best_text


# ---------------------------------------------------------------- matching tables

RANK = Column("rank", "Rank", True)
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
    Column("run", "Run", detail=True),
]
SOURCE = Column("source", "Source")
TRAINING = Column("training", "Training")
TIE_MARK = "≈"
INTERVALS_NOTE = (
    "A measured value followed by [low, high] carries its 95 % bootstrap confidence interval "
    "(docs/statistics.md); the paper's reported numbers carry none, and timings and counts have none."
)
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
PRECISION_DETAIL = [Column("hardware", "Hardware", detail=True), Column("run", "Run", detail=True)]
DETAIL_METRICS = [  # metric, label, which value is best, shown in the row's details only (the page fits 1400 px)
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
VO_PARQUET = ("runs.parquet", "per_sequence.parquet")
_POSE_PAPER_TABLES = ("pretrained_pose", "refined_pose", "epipolar_loss")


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
    paper: bool = False  # the runs are on the paper's scenes: its rows share the tables


def pair_groups(results: Results, dkey: str, dname: str, paper_rows: bool) -> list[PairGroup]:
    """The dataset's runs grouped by (pair-set hash, number of pairs), most pairs first."""
    lookup = _metric_lookup(results.summary)
    by_key: dict[tuple, list] = {}
    for (run_id, ds, group), met in lookup.items():
        if _dataset_key(ds) != dkey or group != "all":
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
        )
        want = PAPER_SCENES.get(dkey)
        g.paper = bool(
            paper_rows and want and runinfo.scenes(runinfo.trajectories(results, ids)) == set(want[0])
        )
        out.append(g)
    return out


def _pose_table(results: Results, g: PairGroup, reported: list[ReportedValue]) -> Table:
    vals = (
        [v for v in reported if v.table in _POSE_PAPER_TABLES and _dataset_key(v.dataset) == g.dkey]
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
        f"pose-{_slug(g.dkey)}{g.id_suffix}",
        g.dname,
        f"{g.dname}: relative pose{g.title_suffix}",
        "LO-RANSAC pose AUC at 5/10/20 degrees (fraction), median time per pair (extract + match); "
        "the row's details hold the estimator, mean keypoints and matches, pairs, hardware, run and "
        f"the command that reproduces it. {POSE_ORDER}",
        cols,
        pairsets=[g.describe],
        parquet=MATCHING_PARQUET,
        plot_key=f"pose-{_slug(g.dkey)}" if not g.id_suffix else "",
    )
    runs = _by_metric(g.runs, lambda r: _value(r[2], "pose_auc@10deg"))
    vs_best, note = _vs_best(results, runs)
    for run_id, info, met in runs:
        cells = {
            "source": _source_cell(MEASURED),
            "method": _method(info, run_id),
            "training": Cell(MISSING),
            "estimator": _estimator(info),
            "budget": _budget(info),
            "kpts": _m(met, "mean_n_kpts"),
            "matches": _m(met, "mean_n_matches"),
            "auc5": _m(met, "pose_auc@5deg"),
            "auc10": _m(met, "pose_auc@10deg"),
            "auc20": _m(met, "pose_auc@20deg"),
            "vs_best": vs_best.get(run_id, (Cell(MISSING), ""))[0],
            "time": _m(met, "median_time_per_pair_ms"),
            "pairs": _pairs(met),
            "hardware": _hardware(info),
            "run": fmt_text(run_id),
        }
        cells["_rank_key"] = Cell(cells["auc10"].text.split(" ")[0])
        extra = [("Pairs evaluated on", g.describe)]
        if vs_best.get(run_id, (None, ""))[1]:
            extra.append(("Compared with", vs_best[run_id][1]))
        t.rows.append(Row(MEASURED, cells, run_id, extra, runinfo.run_command(results, run_id)))
    t.note = note
    for first, met in _by_metric(
        pivot(vals, ("table", "extractor", "matcher", "training", "keypoints", "matches")),
        lambda r: r[1]["pose_auc@10deg"].value if "pose_auc@10deg" in r[1] else math.nan,
    ):
        t.rows.append(_reported_pose_row(first, met))
    if vals:
        t.caption += (
            f" Rows {REPORTED_LABEL} were measured by the paper on the same scenes, not on these pairs."
        )
    rank_and_bold(t)
    return t


def _reported_pose_row(first: ReportedValue, met: dict) -> Row:
    return Row(
        REPORTED,
        {
            "source": _source_cell(REPORTED, first.paper_table),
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
            "run": Cell(MISSING),
        },
    )


def _vs_best(results: Results, runs: list) -> tuple[dict[str, tuple[Cell, str]], str]:
    """run_id -> ("vs best" cell, whom it was compared with), and the note naming the compared runs."""
    values = {r: _value(m, COMPARE_METRIC) for r, _, m in runs}
    values = {r: v for r, v in values.items() if not math.isnan(v)}
    comps, groups = compare_to_best(results, values)
    labels = {
        r: f"{runinfo.variant_label(i, r)}"
        + (f" ({_budget(i).text} kp)" if _budget(i).text not in (MISSING, "no cap") else "")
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
        elif _isna(c.low):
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
        [v for v in reported if v.table == "refined_precision" and _dataset_key(v.dataset) == g.dkey]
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
        f"precision-{_slug(g.dkey)}{g.id_suffix}",
        g.dname,
        f"{g.dname}: epipolar precision{g.title_suffix}",
        "Fraction of matches whose symmetric epipolar error (normalised coordinates) is below each "
        f"threshold, and RANSAC inliers as % of matches. {PRECISION_ORDER}",
        cols,
        pairsets=[g.describe],
        parquet=MATCHING_PARQUET,
        plot_key=f"precision-{_slug(g.dkey)}" if not g.id_suffix else "",
    )
    runs = [
        r for r in g.runs if any(f"epi_prec@{th}" in r[2] for th in EPI_THRESHOLDS) or "inlier_pct" in r[2]
    ]
    for run_id, info, met in _by_metric(runs, lambda r: _value(r[2], "epi_prec@1e-3")):
        cells = {
            "source": _source_cell(MEASURED),
            "method": _method(info, run_id),
            "training": Cell(MISSING),
            "budget": _budget(info),
            "inliers": _m(met, "inlier_pct"),
            "hardware": _hardware(info),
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
        "source": _source_cell(REPORTED, first.paper_table),
        "method": fmt_text(first.method),
        "training": fmt_text(first.training),
        "inliers": fmt_reported(met.get("ransac_inliers")),
        "budget": Cell(MISSING),
        "hardware": fmt_text(first.hardware or "not stated"),
        "run": Cell(MISSING),
    }
    cells.update({f"p{th}": fmt_reported(met.get(f"epi_prec@{th}")) for th in EPI_THRESHOLDS})
    return Row(REPORTED, cells)


def _detail_table(results: Results, g: PairGroup) -> Table:
    cols = [RANK, Column("method", "Method"), Column("budget", "Keypoint budget", True)]
    cols += [Column(m, label, True, detail=d, better=b) for m, label, b, d in DETAIL_METRICS]
    cols.append(Column("run", "Run", detail=True))
    t = Table(
        f"details-{_slug(g.dkey)}{g.id_suffix}",
        g.dname,
        f"{g.dname}: depth metrics and timings (measured){g.title_suffix}",
        "Reprojection precision and label precision/recall need depth (absent: —); median stage times. "
        "Ranked as the pose table (by AUC@10°); the best value of each column is bold.",
        cols,
        pairsets=[g.describe],
        parquet=MATCHING_PARQUET,
    )
    for run_id, info, met in _by_metric(g.runs, lambda r: _value(r[2], "pose_auc@10deg")):
        cells = {"method": _method(info, run_id), "budget": _budget(info), "run": fmt_text(run_id)}
        cells.update({m: _m(met, m) for m, _, _, _ in DETAIL_METRICS})
        cells["_rank_key"] = _m(met, "pose_auc@10deg")
        t.rows.append(Row(MEASURED, cells, run_id, command=runinfo.run_command(results, run_id)))
    rank_and_bold(t)
    return t


def _group_table(results: Results, g: PairGroup) -> Table:
    t = Table(
        f"groups-{_slug(g.dkey)}{g.id_suffix}",
        g.dname,
        f"{g.dname}: per difficulty / sequence group (measured){g.title_suffix}",
        "The same metrics restricted to each group of pairs; ordered by group, then AUC@10°.",
        GROUP_COLUMNS,
        pairsets=[g.describe],
        parquet=MATCHING_PARQUET,
    )
    lookup = _metric_lookup(results.summary)
    ids = {r[0] for r in g.runs}
    keys = [k for k in lookup if k[0] in ids and _dataset_key(k[1]) == g.dkey and k[2] != "all"]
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
                    "method": _method(info, run_id),
                    "group": fmt_text(group),
                    "budget": _budget(info),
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


def _reported_pose_table(dkey: str, dname: str, reported: list[ReportedValue]) -> Table:
    label = PAPER_SCENES.get(dkey, (None, "paper"))[1]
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
        f"paper-pose-{_slug(dkey)}",
        REPORTED_SECTION,
        f"{dname}: relative pose ({label})",
        "The paper's LO-RANSAC pose AUC at 5/10/20 degrees and time per pair on its own hardware, as "
        "printed; ordered by AUC@10°. Not measured by forestbench, and not on the pairs of any measured "
        "table.",
        cols,
    )
    vals = [v for v in reported if v.table in _POSE_PAPER_TABLES and _dataset_key(v.dataset) == dkey]
    for first, met in _by_metric(
        pivot(vals, ("table", "extractor", "matcher", "training", "keypoints", "matches")),
        lambda r: r[1]["pose_auc@10deg"].value if "pose_auc@10deg" in r[1] else math.nan,
    ):
        t.rows.append(_reported_pose_row(first, met))
    return t


def _reported_precision_table(dkey: str, dname: str, reported: list[ReportedValue]) -> Table:
    label = PAPER_SCENES.get(dkey, (None, "paper"))[1]
    cols = [
        SOURCE,
        Column("method", "Method"),
        TRAINING,
        *[Column(f"p{t}", f"P@{t}", True) for t in EPI_THRESHOLDS],
        Column("inliers", "Inliers %", True),
        Column("hardware", "Hardware"),
    ]
    t = Table(
        f"paper-precision-{_slug(dkey)}",
        REPORTED_SECTION,
        f"{dname}: epipolar precision ({label})",
        "The paper's epipolar precision and RANSAC inliers, as printed; ordered by P@1e-3.",
        cols,
    )
    vals = [v for v in reported if v.table == "refined_precision" and _dataset_key(v.dataset) == dkey]
    for first, met in _by_metric(
        pivot(vals, ("table", "extractor", "matcher", "training")),
        lambda r: r[1]["epi_prec@1e-3"].value if "epi_prec@1e-3" in r[1] else math.nan,
    ):
        t.rows.append(_reported_precision_row(first, met))
    return t


def _multimodal_table(dname: str, reported: list[ReportedValue]) -> Table:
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
                    "source": _source_cell(REPORTED, first.paper_table),
                    "method": fmt_text(first.method),
                    "training": fmt_text(first.training),
                    "auc_max": fmt_reported(met.get("pose_auc_max")),
                },
            )
        )
    return t


# ---------------------------------------------------------------- VO tables

VO_SECTION = "Visual odometry"
VO_RPE_COLUMNS = [
    Column("source", "Source"),
    Column("method", "Method"),
    Column("pipeline", "Pipeline"),
    Column("sequence", "Sequence"),
    Column("frames", "Frames", True),
    Column("rpe1_t", "RPE Δt (m, consecutive)", True),
    Column("rpe1_r", "RPE Δr (°, consecutive)", True),
    Column("kitti_t", "kitti Δt (%)", True),
    Column("kitti_r", "kitti Δr (°/m)", True),
    Column("fps", "Frames/s", True),
    Column("hardware", "Hardware", detail=True),
    Column("run", "Run", detail=True),
]
VO_ATE_COLUMNS = [
    Column("source", "Source"),
    Column("method", "Method"),
    Column("pipeline", "Pipeline"),
    Column("sequence", "Sequence"),
    Column("frames", "Frames", True),
    Column("ate", "ATE (m)", True),
    Column("rpe_t", "RPE t (m)", True),
    Column("rpe_r", "RPE r (°)", True),
    Column("scale", "Scale", True),
    Column("hardware", "Hardware", detail=True),
    Column("run", "Run", detail=True),
]


def _paper_columns(columns: list[Column]) -> list[Column]:
    """A VO table's columns for the paper's rows alone: nothing it does not print, hardware shown."""
    return [
        Column(c.key, c.label, c.numeric)
        for c in columns
        if c.key not in ("pipeline", "frames", "fps", "run", "scale")
    ]


def _vo_dataset(rec: dict, info: dict) -> str:
    """A sequence's dataset: per_sequence's own column where it has one, else its run's (one name)."""
    for v in (rec.get("dataset"), info.get("dataset")):
        if not _isna(v) and str(v):
            return str(v)
    return "unknown"


def _vo_measured(results: Results):
    df = results.per_sequence
    recs = [df.iloc[i].to_dict() for i in range(len(df))]
    recs.sort(
        key=lambda r: (
            str(r.get("sequence")),
            _num(r.get("ate_m")),
            str(r.get("method")),
            str(r.get("run_id")),
        )
    )
    for rec in recs:
        yield rec, results.run_info(rec.get("run_id")), rec.get("run_id")


def _num(v) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        return math.inf
    return math.inf if math.isnan(x) else x


def _vo_method(rec: dict, info: dict) -> Cell:
    m = rec.get("method")
    b = info.get("baseline")
    if _isna(m):
        return fmt_text(b)
    return fmt_text(m if _isna(b) or str(b) == str(m) else f"{m} ({b})")


def _vo_pipeline(info: dict) -> Cell:
    """ "geometric + sift-nn" from the VO bench's runs row (its method and matcher columns)."""
    parts = [str(info[k]) for k in ("method", "matcher") if not _isna(info.get(k)) and str(info.get(k))]
    return Cell(" + ".join(parts), " + ".join(parts).casefold()) if parts else Cell(MISSING, None)


VO_MEAN_METRICS = [
    ("ate_m", "ATE (m)"),
    ("rpe_trans_m", "RPE t (m)"),
    ("rpe_rot_deg", "RPE r (°)"),
    ("rpe1_trans_m", "RPE Δt (m, consecutive)"),
    ("rpe1_rot_deg", "RPE Δr (°, consecutive)"),
]
VO_MEAN_COLUMNS = [
    RANK,
    Column("method", "Method"),
    Column("pipeline", "Pipeline"),
    Column("sequences", "Sequences", True),
    *[Column(k, label, True, better="low") for k, label in VO_MEAN_METRICS],
    Column("interval", "Interval"),
    Column("hardware", "Hardware", detail=True),
    Column("run", "Run", detail=True),
]


def _vo_mean_tables(results: Results) -> list[Table]:
    """Per dataset, per VO run: the mean of each metric over its sequences of that dataset, with an interval."""
    df = results.per_sequence
    if df.empty:
        return []
    by_ds: dict[str, dict[str, list[dict]]] = {}
    for i in range(len(df)):
        rec = df.iloc[i].to_dict()
        run_id = str(rec.get("run_id"))
        by_ds.setdefault(_vo_dataset(rec, results.run_info(run_id)), {}).setdefault(run_id, []).append(rec)
    tables = []
    for ds in sorted(by_ds):
        mixed = "," in ds
        t = Table(
            f"vo-mean-{_slug(ds)}",
            VO_SECTION,
            f"Visual odometry: mean over {ds} sequences (measured)",
            f"Mean of the per-sequence values of each run over its sequences of dataset {ds} only; the 95 % "
            "interval is a bootstrap over sequences (each sequence one independent draw), given only for "
            f"runs with at least {VO_MIN_SEQUENCES} sequences: with fewer, an interval over sequences says "
            "nothing. Ordered by ATE (lowest first); the best value of each column is bold.",
            VO_MEAN_COLUMNS,
            parquet=VO_PARQUET,
        )
        if mixed:
            t.caption += (
                f" These runs list several datasets ({ds}) and per_sequence.parquet does not say which "
                "sequence is which, so no mean is taken."
            )
        rows = []
        for run_id, recs in by_ds[ds].items():
            info = results.run_info(run_id)
            seqs = sorted({str(r.get("sequence")) for r in recs})
            cells = {
                "method": _vo_method(recs[0], info),
                "pipeline": _vo_pipeline(info),
                "sequences": fmt_number(len(seqs), 0),
                "run": fmt_text(run_id),
                "hardware": _hardware(info),
            }
            for key, _ in VO_MEAN_METRICS:
                if mixed:
                    cells[key] = Cell(MISSING, None)
                    continue
                vals = pd.to_numeric(pd.Series([r.get(key) for r in recs]), errors="coerce").to_numpy(float)
                mean, iv = mean_interval(vals, f"{run_id}/{key}")
                cells[key] = fmt_interval(key, mean, iv.low, iv.high)
            n = len(seqs)
            why = (
                "none: sequences of several datasets"
                if mixed
                else f"bootstrap over {n} sequences"
                if n >= VO_MIN_SEQUENCES
                else f"none: {n} sequence{'s' if n != 1 else ''}, fewer than {VO_MIN_SEQUENCES}"
            )
            cells["interval"] = Cell(why, why)
            cells["_rank_key"] = Cell(cells["ate_m"].text.split(" ")[0])
            rows.append(
                Row(
                    MEASURED,
                    cells,
                    run_id,
                    [("Sequences", ", ".join(seqs))],
                    runinfo.vo_command(results, run_id),
                )
            )
        t.rows = sorted(rows, key=lambda r: (_num(r.cells["ate_m"].sort), r.run_id))
        rank_and_bold(t)
        tables.append(t)
    return tables


# table column -> per_sequence.parquet column, and -> the paper's csv metric
VO_RPE_FIELDS = {
    "rpe1_t": "rpe1_trans_m",
    "rpe1_r": "rpe1_rot_deg",
    "kitti_t": "kitti_trans_pct",
    "kitti_r": "kitti_rot_deg_per_m",
    "fps": "fps",
}
VO_RPE_PAPER = {"rpe1_t": "rpe_t", "rpe1_r": "rpe_r", "kitti_t": "kitti_t", "kitti_r": "kitti_r"}
VO_ATE_FIELDS = {"ate": "ate_m", "rpe_t": "rpe_trans_m", "rpe_r": "rpe_rot_deg", "scale": "scale"}
VO_ATE_PAPER = {"ate": "ate", "rpe_t": "rpe_t", "rpe_r": "rpe_r"}


def _vo_row(rec: dict, info: dict, run_id, results: Results, fields: dict[str, str]) -> Row:
    cells = {
        "source": _source_cell(MEASURED),
        "method": _vo_method(rec, info),
        "pipeline": _vo_pipeline(info),
        "sequence": fmt_text(rec.get("sequence")),
        "frames": fmt_metric("frames", rec.get("frames")),
        "hardware": _hardware(info),
        "run": fmt_text(run_id),
    }
    cells.update({key: fmt_metric(col, rec.get(col)) for key, col in fields.items()})
    return Row(MEASURED, cells, run_id, command=runinfo.vo_command(results, run_id))


def _reported_vo_row(first: ReportedValue, met: dict, fields: dict[str, str], columns: list[Column]) -> Row:
    cells = {c.key: Cell(MISSING) for c in columns}
    cells.update(
        {
            "source": _source_cell(REPORTED, first.paper_table),
            "method": fmt_text(first.method),
            "sequence": fmt_text(first.sequence),
            "hardware": fmt_text(first.hardware or "not stated"),
        }
    )
    cells.update({key: fmt_reported(met.get(metric)) for key, metric in fields.items()})
    return Row(REPORTED, cells)


_VO_RPE_CAPTION = (
    "TartanAir evaluator semantics. RPE between consecutive frames (the paper's rpe_score); "
    "kitti_score over 5..40 m segments (translation in %, rotation in °/m)."
)
_VO_ATE_CAPTION = (
    "ATE after Horn alignment (the evaluator's scale when Scale ≠ 1); RPE over the evaluator's "
    "seeded random frame pairs."
)


def _vo_tables(results: Results, reported: list[ReportedValue]) -> tuple[list[Table], list[Table]]:
    """(measured VO tables, the paper's VO tables); the paper's per-sequence rows join a measured
    table only for the sequences measured there."""
    measured_seqs = (
        set(results.per_sequence["sequence"].astype(str)) if not results.per_sequence.empty else set()
    )
    rpe_paper = pivot([v for v in reported if v.table == "vo_rpe"], ("extractor", "sequence"))
    ate_paper = pivot(
        [v for v in reported if v.table in ("vo_direct", "vo_ate")], ("table", "extractor", "sequence")
    )
    order = " Ordered by sequence, then the error (lowest first)."
    rpe = Table(
        "vo-rpe",
        VO_SECTION,
        "Visual odometry: per-sequence RPE and kitti_score",
        _VO_RPE_CAPTION + order,
        VO_RPE_COLUMNS,
        parquet=VO_PARQUET,
    )
    rpe.rows = [_vo_row(rec, info, rid, results, VO_RPE_FIELDS) for rec, info, rid in _vo_measured(results)]
    ate = Table(
        "vo-ate",
        VO_SECTION,
        "Visual odometry: ATE per sequence",
        _VO_ATE_CAPTION + order,
        VO_ATE_COLUMNS,
        parquet=VO_PARQUET,
        plot_key="vo-ate",
    )
    ate.rows = [_vo_row(rec, info, rid, results, VO_ATE_FIELDS) for rec, info, rid in _vo_measured(results)]
    shared = [(f, m) for f, m in rpe_paper if f.sequence in measured_seqs]
    rpe.rows += [_reported_vo_row(f, m, VO_RPE_PAPER, VO_RPE_COLUMNS) for f, m in shared]
    ate_shared = [(f, m) for f, m in ate_paper if f.sequence in measured_seqs]
    ate.rows += [_reported_vo_row(f, m, VO_ATE_PAPER, VO_ATE_COLUMNS) for f, m in ate_shared]
    rpe.rows.sort(
        key=lambda r: (r.cells["sequence"].text, r.source != MEASURED, _num(r.cells["rpe1_t"].sort))
    )
    ate.rows.sort(key=lambda r: (r.cells["sequence"].text, r.source != MEASURED, _num(r.cells["ate"].sort)))
    p_rpe = Table(
        "paper-vo-rpe",
        REPORTED_SECTION,
        "Visual odometry: per-sequence RPE and kitti_score (paper)",
        _VO_RPE_CAPTION + " ForestVO on the paper's TartanAir forest test sequences (Table V).",
        _paper_columns(VO_RPE_COLUMNS),
    )
    p_rpe.rows = [
        _reported_vo_row(f, m, VO_RPE_PAPER, VO_RPE_COLUMNS)
        for f, m in rpe_paper
        if f.sequence not in measured_seqs
    ]
    p_ate = Table(
        "paper-vo-ate",
        REPORTED_SECTION,
        "Visual odometry: ATE per sequence (paper)",
        _VO_ATE_CAPTION + " ForestVO vs DSO on 200-frame sequences (Table VI) and the paper's ATE "
        "comparison (Table VII).",
        _paper_columns(VO_ATE_COLUMNS),
    )
    p_ate.rows = [
        _reported_vo_row(f, m, VO_ATE_PAPER, VO_ATE_COLUMNS)
        for f, m in ate_paper
        if f.sequence not in measured_seqs
    ]
    return [*_vo_mean_tables(results), rpe, ate], [p_rpe, p_ate]


# ---------------------------------------------------------------- provenance

PROVENANCE_COLUMNS = [
    Column("run", "Run"),
    Column("method", "Baseline"),
    Column("dataset", "Dataset"),
    Column("pairset", "Pair set"),
    Column("budget", "Keypoint budget", True),
    Column("estimator", "Estimator"),
    Column("device", "Device"),
    Column("threads", "Threads", True),
    Column("torch", "torch"),
    Column("forestbench", "forestbench"),
    Column("git", "git sha"),
    Column("config_hash", "Config hash"),
    Column("pairset_hash", "Pair-set hash"),
    Column("started", "Started"),
    Column("licences", "Licences"),
]


def provenance_table(results: Results) -> Table:
    t = Table(
        "provenance",
        "Provenance",
        "Provenance of every measured run",
        "Where and how each run was made; the full config and weight checksums are listed below.",
        PROVENANCE_COLUMNS,
        parquet=("runs.parquet",),
    )
    for rec in results.runs.to_dict("records"):
        t.rows.append(
            Row(
                MEASURED,
                {
                    "run": fmt_text(rec.get("run_id")),
                    "method": fmt_text(rec.get("baseline")),
                    "dataset": fmt_text(rec.get("dataset")),
                    "pairset": fmt_text(_basename(rec.get("pairset"))),
                    "budget": _budget(rec),
                    "estimator": _estimator(rec),
                    "device": fmt_text(rec.get("device")),
                    "threads": fmt_number(rec.get("threads"), 0),
                    "torch": fmt_text(rec.get("torch_version")),
                    "forestbench": fmt_text(rec.get("forestbench_version")),
                    "git": fmt_text(rec.get("git_sha")),
                    "config_hash": fmt_text(rec.get("config_hash")),
                    "pairset_hash": fmt_text(rec.get("pairset_hash")),
                    "started": fmt_text(rec.get("started_at")),
                    "licences": fmt_text(_flat(rec.get("licences"))),
                },
                str(rec.get("run_id")),
            )
        )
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


def datasets(results: Results) -> list[tuple[str, str]]:
    """(key, display name) of every measured matching dataset, in the order of the summary."""
    out: dict[str, str] = {}
    for d in results.summary["dataset"]:
        out.setdefault(_dataset_key(d), PRETTY_DATASETS.get(_dataset_key(d), str(d)))
    return list(out.items())


def paper_datasets(reported: list[ReportedValue]) -> list[tuple[str, str]]:
    """(key, the paper's name) of every dataset the paper reports matching numbers on."""
    out: dict[str, str] = {}
    matching = {"pretrained_pose", "refined_pose", "epipolar_loss", "refined_precision"}
    for v in reported:
        if v.table in matching:
            out.setdefault(_dataset_key(v.dataset), v.dataset)
    return list(out.items())


def paper_matched(results: Results, reported: list[ReportedValue]) -> set[str]:
    """Datasets whose first measured pose table shares its rows with the paper's (the same scenes)."""
    return {
        dkey
        for dkey, dname in datasets(results)
        if any(g.paper for g in pair_groups(results, dkey, dname, bool(reported)))
    }


def build_tables(results: Results, reported: list[ReportedValue]) -> list[Table]:
    """Every leaderboard table, in page order; empty tables are left out.

    Measured datasets first (one table set per group of runs on the same pairs), then visual
    odometry, then the paper's numbers that share no measured table, in one "reported" part.
    """
    tables: list[Table] = []
    shared_pose, shared_precision = set(), set()
    for dkey, dname in datasets(results):
        for g in pair_groups(results, dkey, dname, bool(reported)):
            tables += [
                t
                for t in (
                    _pose_table(results, g, reported),
                    _precision_table(results, g, reported),
                    _detail_table(results, g),
                    _group_table(results, g),
                )
                if t.rows
            ]
            if g.paper:
                shared_pose.add(dkey)
                shared_precision.add(dkey)
    vo, vo_paper = _vo_tables(results, reported)
    tables += [t for t in vo if t.rows]
    for dkey, dname in paper_datasets(reported):
        if dkey not in shared_pose:
            tables.append(_reported_pose_table(dkey, dname, reported))
        if dkey not in shared_precision:
            tables.append(_reported_precision_table(dkey, dname, reported))
        if dkey == "tartanair":
            tables.append(_multimodal_table(dname, reported))
    tables += vo_paper
    tables = [t for t in tables if t.rows]
    seen_ids: set[str] = set()
    for t in tables:  # two display names may slug alike ("Tartan Air", "tartan-air")
        base, k = t.id, 2
        while t.id in seen_ids:
            t.id, k = f"{base}-{k}", k + 1
        seen_ids.add(t.id)
    return tables
