"""The leaderboard's format-neutral table model and how a value becomes a cell.

:class:`Table` holds :class:`Row` s of :class:`Cell` s under :class:`Column` s; markdown.py and html.py
render them. A cell's ``text`` is the value as printed (fixed decimals per metric, its bootstrap
interval where it has one, "—" when missing) and its ``sort`` the value it sorts by. Also here: what a
missing value is (:func:`isna`), the cells every table shares (hardware, estimator, keypoint budget,
source, protocol), HTML-safe ids (:func:`slug`), the dataset key, and ranking with the best value in bold.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import pandas as pd

from .reported import REPORTED_LABEL, ReportedValue
from .results import run_protocol

MISSING = "—"
MEASURED = "measured"
REPORTED = "reported"
REPORTED_SECTION = "Reported in the paper"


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
    badge: str = ""  # a short mark shown after the value (GT_SCALE), explained in the table's note


#: The badge of a VO row whose scale comes from the ground truth, and the note under its table.
GT_SCALE = "GT scale"
GT_SCALE_NOTE = (
    f"{GT_SCALE}: geometric VO (the essential matrix gives the direction of each step, not its length) "
    "scales each step's translation to the ground-truth step length, the usual monocular protocol. "
    "Its ATE and RPE therefore use ground truth that a method predicting its steps whole (ForestVO) "
    "does not get: compare such rows with each other, not with the rest."
)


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


def isna(v) -> bool:
    """A missing Parquet value: None, NaN, NaT or pandas' NA (not an empty string)."""
    if v is None:
        return True
    try:
        return bool(pd.isna(v))
    except (TypeError, ValueError):
        return False


# ---------------------------------------------------------------- formatting


def fmt_number(value, decimals: int = DEFAULT_DECIMALS) -> Cell:
    """A measured number with fixed decimals; "—" when missing, "inf" kept visible."""
    if isna(value):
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
    if cell.text == MISSING or isna(low) or isna(high):
        return cell
    d = DECIMALS.get(metric, DEFAULT_DECIMALS)
    return Cell(f"{cell.text} [{float(low):.{d}f}, {float(high):.{d}f}]", cell.sort, float(low), float(high))


def fmt_text(value) -> Cell:
    if isna(value) or str(value) == "":
        return Cell(MISSING, None)
    return Cell(str(value), str(value).casefold())


def fmt_reported(v: ReportedValue | None) -> Cell:
    """A published number exactly as printed in the paper."""
    return Cell(MISSING, None) if v is None else Cell(v.text, v.value)


def plain(v) -> str:
    """A provenance value as text: whole floats as integers (``n_pairs 68``), others with up to 6 digits."""
    if isna(v):
        return MISSING
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, float):
        return str(int(v)) if v.is_integer() else f"{v:.6g}"
    return str(v)


# ---------------------------------------------------------------- shared cells


def hardware_cell(info: dict) -> Cell:
    """``cpu, 2 threads`` from a runs.parquet row (its device and threads)."""
    device = info.get("device")
    if isna(device):
        return Cell(MISSING, None)
    threads = info.get("threads")
    text = str(device) if isna(threads) else f"{device}, {_int_text(threads)} threads"
    return Cell(text, text.casefold())


def memory_cell(info: dict) -> Cell:
    """A run's peak memory (runs.parquet ``peak_rss_mb``, MiB) and, when its images were resized
    (``resize_long_side`` > 0), to what; MISSING for runs that did not record it (older tables)."""
    peak, resize = info.get("peak_rss_mb"), info.get("resize_long_side")
    text = MISSING if isna(peak) else f"{float(peak):,.0f} MiB"
    if not isna(resize) and int(resize) > 0:
        text += f" (images resized to {int(resize)} px long side)"
    return Cell(text, None if isna(peak) else float(peak))


def _int_text(v) -> str:
    try:
        return str(int(float(v)))
    except (TypeError, ValueError):
        return str(v)


def estimator_cell(info: dict) -> Cell:
    """``poselib, 0.5 px`` from a runs.parquet row (its estimator and RANSAC threshold)."""
    est, th = info.get("estimator"), info.get("ransac_th_px")
    if isna(est):
        return Cell(MISSING, None)
    text = str(est) if isna(th) else f"{est}, {float(th):g} px"
    return Cell(text, text.casefold())


def protocol_text(info: dict) -> str:
    """What a run's pairs are, from its runs.parquet row: ``protocol tartanair-forest-test v1``, with
    ``, partial: 85.7 % of its pairs`` on a partial pair set; ``no protocol`` without one."""
    p = run_protocol(info)
    if not p["protocol"]:
        return "no protocol"
    text = f"protocol {p['protocol']} v{p['protocol_version']}"
    cov = p["protocol_coverage"]
    return text if cov is None or cov >= 1.0 else f"{text}, partial: {100 * cov:.1f} % of its pairs"


def dataset_key(name: str) -> str:
    """The key that makes "TartanAir" and "tartanair" one dataset."""
    return str(name).casefold()


def budget_cell(info: dict) -> Cell:
    """The run's keypoint cap; the runner writes -1 for methods without one (dense matchers)."""
    b = info.get("max_keypoints")
    if not isna(b) and float(b) < 0:
        return Cell("no cap", None)
    return fmt_metric("max_keypoints", b)


def source_cell(source: str, paper_table: str = "") -> Cell:
    """A row's Source: measured (sorts first), or reported with the paper's table."""
    if source == MEASURED:
        return Cell(MEASURED, 0)
    text = f"{REPORTED_LABEL} ({paper_table})" if paper_table else REPORTED_LABEL
    return Cell(text, 1)


def slug(s: str) -> str:
    """An HTML-id- and file-name-safe form of a name ("TartanAir v1" -> "tartanair-v1")."""
    out = "".join(c if c.isascii() and c.isalnum() else "-" for c in s.casefold()).strip("-")
    return out or "x"


# ---------------------------------------------------------------- ranking

RANK = Column("rank", "Rank", True)
INTERVALS_NOTE = (
    "A measured value followed by [low, high] carries its 95 % bootstrap confidence interval "
    "(docs/statistics.md); the paper's reported numbers carry none, and timings and counts have none."
)
# Said on both pages of a site built without its plots, so that no reader looks for missing figures.
NO_PLOTS_NOTE = "No plots: this site was built with --no-plots (a build without it draws them)."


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
