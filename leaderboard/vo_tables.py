"""The visual-odometry tables: per dataset the mean of each run over its sequences (with a
bootstrap interval over sequences), per-sequence RPE / kitti_score and ATE; and the paper's VO tables.

The paper's per-sequence rows (its Table V) join a measured table only for the sequences measured there
by a run on the paper's VO protocol (:data:`forestbench.leaderboard.paper_tables.PAPER_VO_PROTOCOL`, at
its installed version; the VO bench records it with ``[bench] protocol``); the others are in the
"reported in the paper" part. Each measured row names its run's protocol (a detail column).
"""

from __future__ import annotations

import math

import pandas as pd

from forestbench.metrics.bootstrap import VO_MIN_SEQUENCES, mean_interval

from . import runinfo
from .cells import (
    GT_SCALE,
    GT_SCALE_NOTE,
    MEASURED,
    MISSING,
    RANK,
    REPORTED,
    REPORTED_SECTION,
    Cell,
    Column,
    Row,
    Table,
    fmt_interval,
    fmt_metric,
    fmt_number,
    fmt_reported,
    fmt_text,
    hardware_cell,
    isna,
    protocol_text,
    rank_and_bold,
    slug,
    source_cell,
)
from .paper_tables import PAPER_VO_PROTOCOL, on_protocol
from .reported import ReportedValue, pivot
from .results import Results

VO_PARQUET = ("runs.parquet", "per_sequence.parquet")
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
    Column("protocol", "Protocol", detail=True),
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
    Column("protocol", "Protocol", detail=True),
    Column("run", "Run", detail=True),
]


def _paper_columns(columns: list[Column]) -> list[Column]:
    """A VO table's columns for the paper's rows alone: nothing it does not print, hardware shown."""
    return [
        Column(c.key, c.label, c.numeric)
        for c in columns
        if c.key not in ("pipeline", "frames", "fps", "run", "scale", "protocol")
    ]


def _vo_dataset(rec: dict, info: dict) -> str:
    """A sequence's dataset: per_sequence's own column where it has one, else its run's (one name)."""
    for v in (rec.get("dataset"), info.get("dataset")):
        if not isna(v) and str(v):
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


def _gt_scaled(info: dict) -> bool:
    """Whether the run's steps are scaled to the ground truth (geometric VO, docs/vo.md)."""
    return str(info.get("method", "")).casefold() == "geometric"


def _vo_method(rec: dict, info: dict) -> Cell:
    """The method's name (and the bench's name of the run), with where its matcher or files came
    from when not a built-in; geometric VO carries the GT-scale badge."""
    m = rec.get("method")
    b = info.get("baseline")
    if isna(m):
        cell = fmt_text(None if isna(b) else runinfo.with_source(str(b), info))
    else:
        cell = fmt_text(runinfo.with_source(str(m) if isna(b) or str(b) == str(m) else f"{m} ({b})", info))
    if _gt_scaled(info):
        cell.badge = GT_SCALE
    return cell


def _note_gt_scale(t: Table) -> Table:
    """Explain the GT-scale badge under a table that shows one."""
    if any(r.cells.get("method") is not None and r.cells["method"].badge == GT_SCALE for r in t.rows):
        t.note = f"{t.note} {GT_SCALE_NOTE}".strip()
    return t


def _vo_pipeline(info: dict) -> Cell:
    """ "geometric + sift-nn" from the VO bench's runs row (its method and matcher columns)."""
    parts = [str(info[k]) for k in ("method", "matcher") if not isna(info.get(k)) and str(info.get(k))]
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
    Column("protocol", "Protocol", detail=True),
    Column("run", "Run", detail=True),
]


def _vo_mean_tables(results: Results) -> list[Table]:
    """Per dataset, per VO run: the mean of each metric over its sequences of that dataset, with an
    interval."""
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
            f"vo-mean-{slug(ds)}",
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
                "hardware": hardware_cell(info),
                "protocol": fmt_text(protocol_text(info)),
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
        tables.append(_note_gt_scale(t))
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
        "source": source_cell(MEASURED),
        "method": _vo_method(rec, info),
        "pipeline": _vo_pipeline(info),
        "sequence": fmt_text(rec.get("sequence")),
        "frames": fmt_metric("frames", rec.get("frames")),
        "hardware": hardware_cell(info),
        "protocol": fmt_text(protocol_text(info)),
        "run": fmt_text(run_id),
    }
    cells.update({key: fmt_metric(col, rec.get(col)) for key, col in fields.items()})
    return Row(MEASURED, cells, run_id, command=runinfo.vo_command(results, run_id))


def _reported_vo_row(first: ReportedValue, met: dict, fields: dict[str, str], columns: list[Column]) -> Row:
    cells = {c.key: Cell(MISSING) for c in columns}
    cells.update(
        {
            "source": source_cell(REPORTED, first.paper_table),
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


def vo_tables(results: Results, reported: list[ReportedValue]) -> tuple[list[Table], list[Table]]:
    """(measured VO tables, the paper's VO tables); the paper's per-sequence rows join a measured
    table only for the sequences measured there on the paper's VO protocol."""
    measured_seqs = {
        str(rec.get("sequence"))
        for rec, info, _ in _vo_measured(results)
        if on_protocol(info, PAPER_VO_PROTOCOL)
    }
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
    return [*_vo_mean_tables(results), _note_gt_scale(rpe), _note_gt_scale(ate)], [p_rpe, p_ate]
