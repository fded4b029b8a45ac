"""The paper's Tables I-VII rebuilt from measured runs: rows and columns as the paper prints them,
each cell ``measured [interval] | reported | difference``.

A measured cell is read from the run the paper's row names on the paper's protocol
(``forestbench.protocols``): a matching row from summary.parquet (group ``all``) of the run whose
runs.parquet row has that protocol and version, the row's baseline (or, for a ForestGlue row, the
``paper_row`` label that ``forestbench reproduce paper`` records), the protocol's keypoint budget,
PoseLib and the protocol's RANSAC threshold; a VO row from per_sequence.parquet of the ForestVO
run on the VO protocol. Where several runs qualify, the latest (``started_at``) is used. The
difference (measured - reported) is given only for runs on a full pair set of the protocol: on a
partial one the pairs differ from the paper's. Nothing is recomputed but the mean over sequences
of Tables V and VII (with its bootstrap interval over sequences, docs/statistics.md).

    tables = build_paper_tables(load_results([Path("results")]), load_reported())
    Path("table-I.md").write_text(paper_markdown(tables[0]))
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass, field

from forestbench.core.errors import ConfigError
from forestbench.metrics.bootstrap import mean_interval
from forestbench.protocols import Protocol, get_protocol

from .reported import PAPER, ReportedValue
from .results import Results, run_protocol

MISSING = "—"

# The protocol each of the paper's evaluations ran on (docs/protocols.md)
TARTANAIR_TEST = "tartanair-forest-test"
FINNFOREST = "finnforest-paper"
VO_FULL = "tartanair-forest-vo"
VO_200 = "tartanair-forest-vo200"
#: The protocol of the paper's matching tables on each dataset (the leaderboard's dataset key), and of
#: its per-sequence VO table
PAPER_PROTOCOLS = {"tartanair": TARTANAIR_TEST, "finnforest": FINNFOREST}
PAPER_VO_PROTOCOL = VO_FULL


@dataclass(frozen=True)
class ValueColumn:
    """A column of numbers: the forestbench metric it measures and the paper's number it is set beside.

    metric: a summary.parquet metric (matching) or a per_sequence.parquet column (VO). reported:
    a metric of the paper's csv, or ``field:matches`` / ``field:keypoints`` for the csv's own columns.
    """

    label: str
    metric: str
    reported: str


@dataclass(frozen=True)
class MatchingRow:
    """One row of a matching table: the texts of its first columns and what it was measured with.

    baseline: the registered baseline of a pretrained row; ``paper_row``: the label of a ForestGlue
    checkpoint row (``lightglue-refined``, ...), whose run ``reproduce paper`` marks with it.
    """

    keys: tuple[str, ...]
    reported: dict  # the csv fields that select this row's published values
    protocol: str
    baseline: str = ""
    paper_row: str = ""


@dataclass(frozen=True)
class MatchingSpec:
    label: str  # "Table I", as in the paper
    table: str  # the csv's table value
    title: str
    key_labels: tuple[str, ...]
    columns: tuple[ValueColumn, ...]
    rows: tuple[MatchingRow, ...]


@dataclass
class PaperCell:
    """One measured number beside the published one; ``text`` renders it."""

    measured: float | None = None
    low: float | None = None
    high: float | None = None
    reported_text: str = ""  # as printed in the paper ("" where it printed none)
    comparable: bool = True  # False: measured on a partial pair set, no difference
    decimals: int = 3

    @property
    def reported(self) -> float | None:
        try:
            return float(self.reported_text) if self.reported_text else None
        except ValueError:
            return None

    @property
    def difference(self) -> float | None:
        if self.measured is None or self.reported is None or not self.comparable:
            return None
        return self.measured - self.reported

    def parts(self) -> tuple[str, str, str]:
        """(measured [interval], reported, difference) as text; "—" where there is none."""
        d = self.decimals
        if self.measured is None:
            measured = MISSING
        elif math.isinf(self.measured):
            measured = "inf"
        else:
            measured = f"{self.measured:.{d}f}"
            if self.low is not None and self.high is not None:
                measured += f" [{self.low:.{d}f}, {self.high:.{d}f}]"
        diff = self.difference
        difference = MISSING if diff is None or not math.isfinite(diff) else f"{diff:+.{d}f}"
        if self.measured is not None and self.reported is not None and not self.comparable:
            difference = "— (partial pair set)"
        return measured, self.reported_text or MISSING, difference

    @property
    def text(self) -> str:
        return " | ".join(self.parts())


@dataclass
class PaperRow:
    keys: tuple[str, ...]
    cells: list[PaperCell]
    run_ids: list[str] = field(default_factory=list)


@dataclass
class PaperTable:
    """One of the paper's tables with measured cells; ``protocols`` says what the runs were on."""

    label: str  # "Table I"
    stem: str  # file name: "table-I"
    title: str
    key_labels: tuple[str, ...]
    column_labels: tuple[str, ...]
    rows: list[PaperRow]
    protocols: list[str] = field(default_factory=list)  # one line per protocol used
    notes: list[str] = field(default_factory=list)


def _auc_columns() -> tuple[ValueColumn, ...]:
    return tuple(ValueColumn(f"AUC@{t}°", f"pose_auc@{t}deg", f"pose_auc@{t}deg") for t in (5, 10, 20))


KEYPOINTS = ValueColumn("Keypoints", "mean_n_kpts", "field:keypoints")
MATCHES = ValueColumn("Matches", "mean_n_matches", "field:matches")
PRECISION = tuple(
    ValueColumn(f"P@{t}", f"epi_prec@{t}", f"epi_prec@{t}") for t in ("1e-4", "5e-4", "1e-3", "5e-3", "1e-2")
)


def _pretrained(extractor: str, matcher: str, baseline: str, **extra) -> MatchingRow:
    sel = {"extractor": extractor, "matcher": matcher, "training": "pretrained"}
    return MatchingRow((extractor, matcher), sel, TARTANAIR_TEST, baseline=baseline, **extra)


def _finn(matcher: str, training: str, printed: str) -> MatchingRow:
    """A FinnForest row: Baseline is the pretrained SuperPoint + matcher, the others ForestGlue rows."""
    sel = {"extractor": "SuperPoint", "matcher": matcher, "training": training}
    if training == "pretrained":
        return MatchingRow((matcher, printed), sel, FINNFOREST, baseline=f"superpoint-{matcher.lower()}")
    return MatchingRow((matcher, printed), sel, FINNFOREST, paper_row=f"{matcher.lower()}-{training}")


def _epipolar(dataset: str, protocol: str, training: str) -> MatchingRow:
    sel = {"extractor": "SuperPoint", "matcher": "LightGlue", "training": training, "dataset": dataset}
    printed = "Epipolar" if training == "epipolar" else "Baseline"
    keys = ("LightGlue", dataset, printed)
    if training == "pretrained":
        return MatchingRow(keys, sel, protocol, baseline="superpoint-lightglue")
    return MatchingRow(keys, sel, protocol, paper_row="lightglue-epipolar")


# Tables II and III: the same rows, in the paper's order
FINN_ROWS = (
    _finn("LightGlue", "scratch", "Scratch"),
    _finn("LightGlue", "refined", "Refined"),
    _finn("LightGlue", "pretrained", "Baseline"),
    _finn("SuperGlue", "refined", "Refined"),
    _finn("SuperGlue", "pretrained", "Baseline"),
)
MATCHING_SPECS = (
    MatchingSpec(
        "Table I",
        "pretrained_pose",
        "TartanAir pre-trained models' relative pose error",
        ("Extractor", "Matcher"),
        (
            MATCHES,
            KEYPOINTS,
            *_auc_columns(),
            ValueColumn("Time (ms)", "median_time_per_pair_ms", "time_per_pair"),
        ),
        (
            _pretrained("SuperPoint", "LightGlue", "superpoint-lightglue"),
            _pretrained("SuperPoint", "SuperGlue", "superpoint-superglue"),
            # LoFTR detects no keypoints; the paper prints it twice, once per extractor it lists
            _pretrained("SuperPoint", "LoFTR", "loftr"),
            _pretrained("ALIKED", "NN", "aliked-nn"),
            _pretrained("SIFT", "LoFTR", "loftr"),
            _pretrained("DISK", "NN", "disk-nn"),
        ),
    ),
    MatchingSpec(
        "Table II",
        "refined_precision",
        "FinnForest refined models' precision and RANSAC inliers",
        ("Matcher", "Training"),
        (*PRECISION, ValueColumn("Inliers %", "inlier_pct", "ransac_inliers")),
        FINN_ROWS,
    ),
    MatchingSpec(
        "Table III",
        "refined_pose",
        "FinnForest refined models' pose estimation errors",
        ("Matcher", "Training"),
        (KEYPOINTS, MATCHES, *_auc_columns()),
        FINN_ROWS,
    ),
    MatchingSpec(
        "Table IV",
        "epipolar_loss",
        "Epipolar pose estimation",
        ("Matcher", "Dataset", "Mode"),
        (KEYPOINTS, MATCHES, *_auc_columns()),
        (
            _epipolar("TartanAir", TARTANAIR_TEST, "epipolar"),
            _epipolar("TartanAir", TARTANAIR_TEST, "pretrained"),
            _epipolar("FinnForest", FINNFOREST, "epipolar"),
            _epipolar("FinnForest", FINNFOREST, "pretrained"),
        ),
    ),
)
#: The ForestGlue checkpoint rows of the matching tables (``--forestglue ROW=CKPT``), and their budgets
#: (the paper's keypoints column: 512 for the refined models, 2048 for scratch and epipolar)
FORESTGLUE_ROWS = {
    "lightglue-refined": 512,
    "superglue-refined": 512,
    "lightglue-scratch": 2048,
    "lightglue-epipolar": 2048,
}

VO_RPE_COLUMNS = (
    ValueColumn("rpe_score Δt (m)", "rpe1_trans_m", "rpe_t"),
    ValueColumn("rpe_score Δr (°)", "rpe1_rot_deg", "rpe_r"),
    ValueColumn("kitti_score Δt (%)", "kitti_trans_pct", "kitti_t"),
    ValueColumn("kitti_score Δr (°/m)", "kitti_rot_deg_per_m", "kitti_r"),
)
VO_DIRECT_METRICS = (
    ("ATE (m)", "ate_m", "ate"),
    ("Δt (m)", "rpe_trans_m", "rpe_t"),
    ("Δr (°)", "rpe_rot_deg", "rpe_r"),
)
# Table VI's environments: (printed, csv sequence, TartanAir environment, level)
VO_ENVIRONMENTS = (
    ("Autumn + Static", "autumn+static", "seasonsforest", "Easy"),
    ("Autumn + Dynamic", "autumn+dynamic", "seasonsforest", "Hard"),
    ("Winter + Static", "winter+static", "seasonsforest_winter", "Easy"),
    ("Winter + Dynamic", "winter+dynamic", "seasonsforest_winter", "Hard"),
)
VO_ATE_METHODS = ("ORB-SLAM", "DeepV2D", "TartanVO", "ForestVO")  # the paper's "Ours" is ForestVO
# The paper's names of the six VO test sequences (Table V), by TartanAir trajectory
VO_SEQUENCE_NAMES = {
    "gascola/Easy/P008": "Gascola_Easy_P008",
    "gascola/Hard/P009": "Gascola_Hard_P009",
    "seasonsforest/Easy/P011": "Seasons_Forest_Easy_P011",
    "seasonsforest/Hard/P006": "Seasons_Forest_Hard_P006",
    "seasonsforest_winter/Easy/P009": "Seasons_Forest_Winter_Easy_P009",
    "seasonsforest_winter/Hard/P018": "Seasons_Forest_Winter_Hard_P018",
}


# ---------------------------------------------------------------- runs


def installed_protocol(name: str) -> Protocol | None:
    """The installed protocol ``name``; None when this forestbench has none of that name."""
    try:
        return get_protocol(name)
    except ConfigError:
        return None


def _float(v) -> float | None:
    try:
        x = float(v)
    except (TypeError, ValueError):
        return None
    return None if math.isnan(x) else x


def on_protocol(info: dict, name: str, full: bool = True) -> bool:
    """Whether a runs.parquet row is a run of protocol ``name`` at its installed version (and, with
    ``full``, on all of its pairs): the runs the paper's numbers may be set beside."""
    p, run = installed_protocol(name), run_protocol(info)
    if p is None or run["protocol"] != name or run["protocol_version"] != p.version:
        return False
    return not full or run["protocol_coverage"] == 1.0


def protocol_runs(results: Results, name: str) -> list[dict]:
    """runs.parquet rows on protocol ``name`` at its installed version, latest first."""
    if results.runs.empty:
        return []
    rows = [r for r in results.runs.to_dict("records") if on_protocol(r, name, full=False)]
    return sorted(rows, key=lambda r: str(r.get("started_at") or ""), reverse=True)


def matching_run(results: Results, row: MatchingRow) -> dict | None:
    """The latest run that measures ``row``: its baseline or paper_row, the protocol's budget, PoseLib at the
    protocol's threshold."""
    p = installed_protocol(row.protocol)
    if p is None:
        return None
    for r in protocol_runs(results, row.protocol):
        if row.paper_row:
            if str(r.get("paper_row") or "") != row.paper_row:
                continue
            budget = FORESTGLUE_ROWS[row.paper_row]
        else:
            if str(r.get("baseline")) != row.baseline:
                continue
            budget = p.keypoint_budget(row.baseline)
        th = _float(r.get("ransac_th_px"))
        if (
            _float(r.get("max_keypoints")) == budget
            and str(r.get("estimator")) == "poselib"
            and th is not None
            and abs(th - p.ransac_th_px) < 1e-9
        ):
            return r
    return None


def vo_run(results: Results, protocol: str, method: str = "forestvo") -> dict | None:
    """The latest VO bench run of ``method`` (forestvo / geometric) on ``protocol``."""
    for r in protocol_runs(results, protocol):
        if str(r.get("kind")) == "vo" and str(r.get("method")) == method:
            return r
    return None


def _full(run: dict) -> bool:
    return run_protocol(run)["protocol_coverage"] == 1.0


def protocol_line(results: Results, name: str, runs: list[dict]) -> str:
    """What the measured rows of a table were run on: protocol, version, hash, coverage."""
    p = installed_protocol(name)
    if p is None:
        return f"protocol {name}: not installed"
    if not runs:
        return f"protocol {name} v{p.version}: no measured run"
    hashes = sorted({run_protocol(r)["protocol_hash"][:12] for r in runs})
    cover = sorted({run_protocol(r)["protocol_coverage"] for r in runs}, key=lambda c: -1 if c is None else c)
    cov = ", ".join(
        "unknown" if c is None else "full" if c == 1.0 else f"partial, {100 * c:.1f} %" for c in cover
    )
    return f"protocol {name} v{p.version} (hash {', '.join(hashes)}; coverage {cov} of its pairs)"


# ---------------------------------------------------------------- cells


def _decimals(text: str, default: int) -> int:
    if not text:
        return default
    return len(text.split(".", 1)[1]) if "." in text else 0


def _metric_lookup(results: Results, run_id: str) -> dict[str, tuple]:
    s = results.summary
    if s.empty:
        return {}
    rows = s[(s["run_id"] == run_id) & (s["group"] == "all")]
    return {
        m: (v, lo, hi) for m, v, lo, hi in zip(rows["metric"], rows["value"], rows["ci_low"], rows["ci_high"])
    }


def _reported_text(values: list[ReportedValue], column: ValueColumn) -> str:
    if not values:
        return ""
    if column.reported.startswith("field:"):
        return getattr(values[0], column.reported.split(":", 1)[1])
    for v in values:
        if v.metric == column.reported:
            return v.text
    return ""


def _select(reported: list[ReportedValue], table: str, sel: dict) -> list[ReportedValue]:
    return [v for v in reported if v.table == table and all(getattr(v, k) == want for k, want in sel.items())]


def _cell(value, low, high, reported_text: str, comparable: bool, default_decimals: int = 3) -> PaperCell:
    x = _float(value)
    lo, hi = _float(low), _float(high)
    return PaperCell(
        measured=x,
        low=lo if x is not None and hi is not None else None,
        high=hi if x is not None and lo is not None else None,
        reported_text=reported_text,
        comparable=comparable,
        decimals=_decimals(reported_text, default_decimals),
    )


def _matching_table(results: Results, reported: list[ReportedValue], spec: MatchingSpec) -> PaperTable:
    rows, used = [], {}
    for row in spec.rows:
        run = matching_run(results, row)
        met = _metric_lookup(results, str(run["run_id"])) if run else {}
        vals = _select(reported, spec.table, row.reported)
        cells = [
            _cell(*met.get(c.metric, (None, None, None)), _reported_text(vals, c), bool(run) and _full(run))
            for c in spec.columns
        ]
        rows.append(PaperRow(row.keys, cells, [str(run["run_id"])] if run else []))
        if run:
            used.setdefault(row.protocol, []).append(run)
    protocols = dict.fromkeys(r.protocol for r in spec.rows)
    return PaperTable(
        spec.label,
        _stem(spec.label),
        spec.title,
        spec.key_labels,
        tuple(c.label for c in spec.columns),
        rows,
        [protocol_line(results, name, used.get(name, [])) for name in protocols],
    )


def _stem(label: str) -> str:
    """The file name of a paper table: "Table IV" -> "table-IV"."""
    return "table-" + label.split(" ", 1)[1]


# ---------------------------------------------------------------- VO tables


def _sequences(results: Results, run: dict | None) -> dict[str, dict]:
    if run is None or results.per_sequence.empty:
        return {}
    df = results.per_sequence
    rows = df[df["run_id"] == str(run["run_id"])].to_dict("records")
    return {str(r["sequence"]): r for r in rows}


def _mean_cell(recs: list[dict], metric: str, key: str, reported_text: str, comparable: bool) -> PaperCell:
    vals = [_float(r.get(metric)) for r in recs]
    vals = [v for v in vals if v is not None]
    if not vals:
        return _cell(None, None, None, reported_text, comparable)
    mean, iv = mean_interval(vals, key)
    return _cell(mean, iv.low, iv.high, reported_text, comparable)


def _vo_rpe_table(results: Results, reported: list[ReportedValue]) -> PaperTable:
    run = vo_run(results, VO_FULL)
    seqs = _sequences(results, run)
    ok = bool(run) and _full(run)
    rows = []
    for traj, printed in VO_SEQUENCE_NAMES.items():
        vals = _select(reported, "vo_rpe", {"sequence": traj})
        rec = seqs.get(traj, {})
        cells = [_cell(rec.get(c.metric), None, None, _reported_text(vals, c), ok) for c in VO_RPE_COLUMNS]
        rows.append(PaperRow((printed,), cells, [str(run["run_id"])] if rec else []))
    recs = [seqs[t] for t in VO_SEQUENCE_NAMES if t in seqs]
    avg = _select(reported, "vo_rpe", {"sequence": "average"})
    all_six = len(recs) == len(VO_SEQUENCE_NAMES)
    cells = [
        _mean_cell(recs if all_six else [], c.metric, f"{VO_FULL}/{c.metric}", _reported_text(avg, c), ok)
        for c in VO_RPE_COLUMNS
    ]
    rows.append(PaperRow(("Average",), cells, [str(run["run_id"])] if all_six else []))
    return PaperTable(
        "Table V",
        "table-V",
        "TartanAir relative pose estimation results (ForestVO)",
        ("Sequence",),
        tuple(c.label for c in VO_RPE_COLUMNS),
        rows,
        [protocol_line(results, VO_FULL, [run] if run else [])],
        ["The average is the mean over the six sequences, with its 95 % bootstrap interval over sequences."],
    )


def _vo_direct_table(results: Results, reported: list[ReportedValue]) -> PaperTable:
    run = vo_run(results, VO_200)
    seqs = _sequences(results, run)
    p = installed_protocol(VO_200)
    trajectories = list(p.trajectories) if p else []
    ok = bool(run) and _full(run)
    rows = []
    for printed, csv_seq, env, level in VO_ENVIRONMENTS:
        # the protocol's one trajectory of this environment and level
        traj = next((t for t in trajectories if t.startswith(f"{env}/{level}/")), "")
        rec = seqs.get(traj, {})
        cells = []
        for method, measured in (("ForestVO", rec), ("DSO", {})):
            vals = _select(reported, "vo_direct", {"sequence": csv_seq, "extractor": method})
            cells += [
                _cell(measured.get(m), None, None, _reported_text(vals, ValueColumn(lab, m, rep)), ok)
                for lab, m, rep in VO_DIRECT_METRICS
            ]
        rows.append(PaperRow((printed,), cells, [str(run["run_id"])] if rec else []))
    labels = tuple(f"{method} {lab}" for method in ("ForestVO", "DSO") for lab, _, _ in VO_DIRECT_METRICS)
    return PaperTable(
        "Table VI",
        _stem("Table VI"),
        "Direct vs indirect methods (200-frame sequences)",
        ("Environment",),
        labels,
        rows,
        [protocol_line(results, VO_200, [run] if run else [])],
        [
            "Static = Easy, dynamic = Hard; autumn = seasonsforest, winter = seasonsforest_winter (the "
            f"{VO_200} trajectory of each). DSO is not part of forestbench: its cells are the paper's only.",
        ],
    )


def _vo_ate_table(results: Results, reported: list[ReportedValue]) -> PaperTable:
    run = vo_run(results, VO_FULL)
    seqs = _sequences(results, run)
    ok = bool(run) and _full(run)
    recs = [seqs[t] for t in VO_SEQUENCE_NAMES if t in seqs]
    all_six = len(recs) == len(VO_SEQUENCE_NAMES)
    cells = []
    for method in VO_ATE_METHODS:
        text = _reported_text(_select(reported, "vo_ate", {"extractor": method}), ValueColumn("", "", "ate"))
        if method == "ForestVO":
            cells.append(_mean_cell(recs if all_six else [], "ate_m", f"{VO_FULL}/ate_m", text, ok))
        else:
            cells.append(_cell(None, None, None, text, ok))
    return PaperTable(
        "Table VII",
        _stem("Table VII"),
        "TartanAir ATE results",
        ("Method",),
        tuple("Ours (ForestVO)" if m == "ForestVO" else m for m in VO_ATE_METHODS),
        [PaperRow(("ATE (m)",), cells, [str(run["run_id"])] if all_six else [])],
        [protocol_line(results, VO_FULL, [run] if run else [])],
        [
            "ForestVO's ATE is the mean over the six forest test sequences (the paper averages ForestVO "
            "over forest scenes only); ORB-SLAM, DeepV2D and TartanVO are not part of forestbench: "
            "the paper's only.",
        ],
    )


# ---------------------------------------------------------------- assembly and text


def build_paper_tables(results: Results, reported: list[ReportedValue]) -> list[PaperTable]:
    """Tables I-VII in the paper's order, measured cells from ``results`` (empty where not measured)."""
    tables = [_matching_table(results, reported, spec) for spec in MATCHING_SPECS]
    tables += [
        _vo_rpe_table(results, reported),
        _vo_direct_table(results, reported),
        _vo_ate_table(results, reported),
    ]
    return tables


def has_measured(table: PaperTable) -> bool:
    return any(c.measured is not None for r in table.rows for c in r.cells)


def _md_escape(text: str) -> str:
    return text.replace("\\", "\\\\").replace("|", "\\|").replace("<", "&lt;").replace(">", "&gt;")


CELL_LEGEND = (
    "Each cell: measured [95 % bootstrap interval] | reported in the paper | difference "
    "(measured − reported; only on a full pair set of the protocol). — : none."
)


def paper_markdown(t: PaperTable) -> str:
    """The table as a Markdown section: title, protocol lines, the table, notes."""
    head = [*t.key_labels, *t.column_labels]
    lines = [f"## {t.label}: {t.title}", ""]
    lines += [f"Measured on {_md_escape(p)}." for p in t.protocols]
    lines += ["", CELL_LEGEND, ""]
    lines.append("| " + " | ".join(_md_escape(h) for h in head) + " |")
    lines.append("|" + "---|" * len(head))
    for r in t.rows:
        texts = [*r.keys, *(c.text for c in r.cells)]
        lines.append("| " + " | ".join(_md_escape(x) for x in texts) + " |")
    if t.notes:
        lines.append("")
        lines += [_md_escape(n) for n in t.notes]
    lines += ["", f"Reported values: {PAPER['title']} ({PAPER['url']}).", ""]
    return "\n".join(lines)


def paper_csv(t: PaperTable) -> str:
    """The table as CSV: the key columns, then per paper column ``measured``, ``low``, ``high``,
    ``reported`` (as printed) and ``difference``, full precision; then the run ids."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    parts = ("measured", "low", "high", "reported", "difference")
    w.writerow([*t.key_labels, *(f"{label} {p}" for label in t.column_labels for p in parts), "runs"])

    def num(x):
        return "" if x is None else repr(float(x))

    for r in t.rows:
        row = list(r.keys)
        for c in r.cells:
            row += [num(c.measured), num(c.low), num(c.high), c.reported_text, num(c.difference)]
        w.writerow([*row, " ".join(r.run_ids)])
    return buf.getvalue()
