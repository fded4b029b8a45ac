"""Read the Parquet tables of one or more results folders into one set of frames.

The leaderboard only reads what the runner and the VO bench wrote (schema in
docs/results.md); it never recomputes a metric. The per-pair pose errors of
``per_pair.parquet`` are read only for the paired comparisons (docs/statistics.md).
Missing files and missing optional columns are tolerated (the renderers show "—";
summary tables written before the interval columns have no intervals); a table that
cannot be read, or lacks a column without which it means nothing, is an InputError
that names the file.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from forestbench.core.errors import InputError

log = logging.getLogger(__name__)

RUNS_COLUMNS = (
    "run_id",
    "baseline",
    "config_json",
    "config_hash",
    "pairset",
    "pairset_hash",
    "dataset",
    "max_keypoints",
    "estimator",
    "ransac_th_px",
    "device",
    "threads",
    "torch_version",
    "forestbench_version",
    "git_sha",
    "started_at",
    "licences",
    "weights_sha256",
)
# The runs.parquet columns naming a run's evaluation protocol (docs/results.md); absent in older tables.
PROTOCOL_COLUMNS = ("protocol", "protocol_version", "protocol_hash", "protocol_coverage")
SUMMARY_COLUMNS = ("run_id", "dataset", "group", "metric", "value", "n")
# Interval columns (docs/results.md); absent in tables written before them: NaN, without a warning.
SUMMARY_CI_COLUMNS = ("ci_low", "ci_high")
# What the paired comparisons need of per_pair.parquet (the rest of it is never read).
PER_PAIR_COLUMNS = ("run_id", "pair_idx", "group", "pose_err_deg")
PER_SEQUENCE_COLUMNS = (
    "run_id",
    "method",
    "sequence",
    "frames",
    "ate_m",
    "rpe_trans_m",
    "rpe_rot_deg",
    "rpe1_trans_m",
    "rpe1_rot_deg",
    "kitti_trans_pct",
    "kitti_rot_deg_per_m",
    "fps",
    "scale",
)

# Columns without which a table cannot be shown at all.
_REQUIRED = {
    "summary.parquet": ("metric", "value"),
    "per_sequence.parquet": ("sequence",),
    "runs.parquet": ("run_id",),
}
# Rows that share these keys are the same measurement (the same run read from two folders).
_KEYS = {
    "runs.parquet": ["run_id"],
    "summary.parquet": ["run_id", "dataset", "group", "metric"],
    "per_sequence.parquet": ["run_id", "method", "sequence"],
    "per_pair.parquet": ["run_id", "pair_idx"],
}


@dataclass
class Results:
    """All measured results of a leaderboard build.

    runs: one row per run (RUNS_COLUMNS). summary: long table (SUMMARY_COLUMNS + SUMMARY_CI_COLUMNS).
    per_sequence: one row per VO run x sequence (PER_SEQUENCE_COLUMNS).
    per_pair: PER_PAIR_COLUMNS of per_pair.parquet (empty where no folder has one).
    plots: trajectory PNGs found under ``<results>/plots/`` as (results dir, path).
    Columns beyond the documented ones (runs.parquet gains some over time) are kept as read.
    """

    runs: pd.DataFrame
    summary: pd.DataFrame
    per_sequence: pd.DataFrame
    per_pair: pd.DataFrame = field(default_factory=lambda: pd.DataFrame(columns=list(PER_PAIR_COLUMNS)))
    plots: list[tuple[Path, Path]] = field(default_factory=list)
    sources: list[Path] = field(default_factory=list)
    # run_id -> the results folder it was first read from (the --out of the command that made it)
    run_dirs: dict[str, Path] = field(default_factory=dict)
    # the Parquet tables read, as (results folder, file)
    files: list[tuple[Path, Path]] = field(default_factory=list)
    # values derived once per build (e.g. each run's sorted pair_idx), keyed by what they are
    cache: dict = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        self._by_run = {str(r["run_id"]): r for r in self.runs.to_dict("records")}

    def run_info(self, run_id: str) -> dict:
        """The runs.parquet row of ``run_id`` as a dict ({} when the run is not listed)."""
        return dict(self._by_run.get(str(run_id), {}))


def run_protocol(info: dict) -> dict:
    """A runs.parquet row's PROTOCOL_COLUMNS as text ("" where absent) and coverage as a float (None
    where absent or NaN): a run without a protocol has ``protocol == ""``."""
    out = {k: "" if _isna(info.get(k)) else str(info.get(k)) for k in PROTOCOL_COLUMNS[:3]}
    try:
        cov = float(info.get("protocol_coverage"))
    except (TypeError, ValueError):
        cov = float("nan")
    out["protocol_coverage"] = None if math.isnan(cov) else cov
    return out


def _read_table(path: Path, columns: tuple[str, ...]) -> pd.DataFrame | None:
    if not path.is_file():
        return None
    try:
        df = pd.read_parquet(path)
    except Exception as exc:  # pyarrow raises several types for a corrupt or foreign file
        raise InputError(f"cannot read Parquet table ({type(exc).__name__}: {exc})", path=path) from exc
    for col in _REQUIRED.get(path.name, ()):
        if col not in df.columns:
            raise InputError(
                f"missing column; expected columns {list(columns)}, found {list(df.columns)}",
                path=path,
                key=col,
            )
    for col in columns:
        if col not in df.columns:
            log.warning("%s has no column %r; shown as missing", path, col)
            df[col] = pd.NA
    if "run_id" in df.columns:
        # run ids may be written as ints by one writer and strings by another
        df["run_id"] = df["run_id"].map(lambda v: "—" if _isna(v) else str(v))
    return df


def _isna(v) -> bool:
    try:
        return bool(pd.isna(v))
    except (TypeError, ValueError):
        return False


def _concat(frames: list[pd.DataFrame], columns: tuple[str, ...], name: str) -> pd.DataFrame:
    frames = [f for f in frames if f is not None and not f.empty]
    if not frames:
        return pd.DataFrame({c: pd.Series(dtype="object") for c in columns})
    df = pd.concat(frames, ignore_index=True)
    keys = [k for k in _KEYS[name] if k in df.columns]
    if name == "runs.parquet" and "config_hash" in df.columns:
        clash = df.groupby("run_id")["config_hash"].nunique(dropna=True)
        for run_id in clash[clash > 1].index:
            log.warning(
                "run %s appears with different config hashes in two folders; the first is shown", run_id
            )
    # The same run listed in two folders is one run: keep its first occurrence.
    return df.drop_duplicates(subset=keys, keep="first").reset_index(drop=True)


def _read_per_pair(path: Path) -> pd.DataFrame | None:
    """The columns of per_pair.parquet that the paired comparisons use (None: no usable table)."""
    if not path.is_file():
        return None
    try:
        import pyarrow.parquet as pq

        present = set(pq.read_schema(path).names)
        if not set(PER_PAIR_COLUMNS) <= present:
            log.warning(
                "%s lacks %s; its runs are not compared", path, sorted(set(PER_PAIR_COLUMNS) - present)
            )
            return None
        df = pd.read_parquet(path, columns=list(PER_PAIR_COLUMNS))
    except Exception as exc:  # pyarrow raises several types for a corrupt or foreign file
        raise InputError(f"cannot read Parquet table ({type(exc).__name__}: {exc})", path=path) from exc
    df["run_id"] = df["run_id"].map(lambda v: "—" if _isna(v) else str(v))
    return df


def _fill_summary_defaults(df: pd.DataFrame) -> pd.DataFrame:
    df = df.copy()
    for col in SUMMARY_CI_COLUMNS:
        df[col] = pd.to_numeric(df[col], errors="coerce") if col in df.columns else float("nan")
    df["group"] = df["group"].map(lambda g: "all" if _isna(g) else str(g))
    df["dataset"] = df["dataset"].map(lambda d: "unknown" if _isna(d) else str(d))
    df["metric"] = df["metric"].astype(str)
    df["value"] = pd.to_numeric(df["value"], errors="coerce")
    return df


def load_results(results_dirs: list[Path]) -> Results:
    """Read runs/summary/per_sequence Parquet tables and trajectory plots of every folder.

    Raises InputError when a folder does not exist or a table is unreadable.
    """
    runs, summary, per_seq, per_pair, plots, files = [], [], [], [], [], []
    run_dirs: dict[str, Path] = {}
    for d in map(Path, results_dirs):
        if not d.is_dir():
            raise InputError("results folder does not exist (expected a folder with *.parquet)", path=d)
        found = [p.name for p in d.glob("*.parquet")]
        if not found:
            log.warning("%s holds no Parquet tables", d)
        runs.append(_read_table(d / "runs.parquet", RUNS_COLUMNS))
        if runs[-1] is not None:
            for run_id in runs[-1]["run_id"]:
                run_dirs.setdefault(str(run_id), d)
        files.extend((d, d / name) for name in sorted(found) if name in _KEYS)
        summary.append(_read_table(d / "summary.parquet", SUMMARY_COLUMNS))
        per_seq.append(_read_table(d / "per_sequence.parquet", PER_SEQUENCE_COLUMNS))
        per_pair.append(_read_per_pair(d / "per_pair.parquet"))
        if (d / "plots").is_dir():
            plots.extend((d, p) for p in sorted((d / "plots").rglob("*.png")) if p.is_file())
    res = Results(
        runs=_concat(runs, RUNS_COLUMNS, "runs.parquet"),
        summary=_fill_summary_defaults(_concat(summary, SUMMARY_COLUMNS, "summary.parquet")),
        per_sequence=_concat(per_seq, PER_SEQUENCE_COLUMNS, "per_sequence.parquet"),
        per_pair=_concat(per_pair, PER_PAIR_COLUMNS, "per_pair.parquet"),
        plots=plots,
        sources=[Path(d) for d in results_dirs],
        run_dirs=run_dirs,
        files=files,
    )
    log.info(
        "read %d runs, %d summary rows, %d VO sequences, %d trajectory plots from %d folder(s)",
        len(res.runs),
        len(res.summary),
        len(res.per_sequence),
        len(plots),
        len(results_dirs),
    )
    return res
