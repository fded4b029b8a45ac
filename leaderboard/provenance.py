"""The provenance table (where and how each measured run was made) and the text of its
config and weight cells, all from runs.parquet."""

from __future__ import annotations

import json

from .cells import (
    MEASURED,
    MISSING,
    Column,
    Row,
    Table,
    budget_cell,
    estimator_cell,
    fmt_number,
    fmt_text,
    isna,
)
from .results import Results
from .runinfo import with_source

# What identifies a run stays in the table (the git sha whole: 40 hex digits); the rest is in each
# row's details, so the table fits 1400 px (tests/test_leaderboard_chromium.py) without scrolling.
PROVENANCE_COLUMNS = [
    Column("run", "Run"),
    Column("method", "Baseline"),
    Column("dataset", "Dataset"),
    Column("budget", "Keypoint budget", True),
    Column("device", "Device"),
    Column("threads", "Threads", True),
    Column("git", "git sha"),
    Column("started", "Started"),
    Column("pairset", "Pair set", detail=True),
    Column("estimator", "Estimator", detail=True),
    Column("torch", "torch", detail=True),
    Column("forestbench", "forestbench", detail=True),
    Column("config_hash", "Config hash", detail=True),
    Column("pairset_hash", "Pair-set hash", detail=True),
    Column("licences", "Licences", detail=True),
]


def provenance_table(results: Results) -> Table:
    t = Table(
        "provenance",
        "Provenance",
        "Provenance of every measured run",
        "Where and how each run was made (pair set, estimator, versions, hashes and licences in the "
        "row's details); the full config and weight checksums are listed below.",
        PROVENANCE_COLUMNS,
        parquet=("runs.parquet",),
    )
    for rec in results.runs.to_dict("records"):
        t.rows.append(
            Row(
                MEASURED,
                {
                    "run": fmt_text(rec.get("run_id")),
                    "method": fmt_text(
                        None if isna(rec.get("baseline")) else with_source(str(rec["baseline"]), rec)
                    ),
                    "dataset": fmt_text(rec.get("dataset")),
                    "pairset": fmt_text(_basename(rec.get("pairset"))),
                    "budget": budget_cell(rec),
                    "estimator": estimator_cell(rec),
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
    return None if isna(v) else str(v).replace("\\", "/").rstrip("/").rsplit("/", 1)[-1]


def _flat(v):
    """Licences may be a JSON list, a Python list or plain text; show them as one line."""
    if isna(v):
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
    if isna(v):
        return MISSING
    try:
        return json.dumps(v, indent=2, sort_keys=True, default=str, ensure_ascii=False)
    except TypeError:
        return str(v)
