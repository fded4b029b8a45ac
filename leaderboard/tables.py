"""Every leaderboard table in page order, as format-neutral rows (rendered by markdown.py / html.py).

Every matching number comes straight from a Parquet cell or from the paper's csv, with its
bootstrap interval (``ci_low``/``ci_high``) where summary.parquet has one; nothing is
recomputed here. Two statistics are derived (docs/statistics.md): the paired comparison of
each run with the best run on the same pairs (compare.py, from per_pair.parquet) and the VO
mean over the sequences of one dataset with its interval.

Page layout (docs/leaderboard.md): one measured section per dataset, one pose / precision /
details / groups table per set of pairs (matching_tables.py), then visual odometry
(vo_tables.py), then the paper's numbers that share no measured table, in one "reported in the
paper" part. The table model and the cell formats are in cells.py, the provenance table in
provenance.py; the names a caller of the tables uses are importable from here too.
"""

from __future__ import annotations

from .cells import Table, fmt_interval, fmt_metric, plain
from .matching_tables import (
    VS_BEST_NOTE,
    datasets,
    multimodal_table,
    pair_groups,
    pair_tables,
    paper_datasets,
    reported_pose_table,
    reported_precision_table,
)
from .provenance import provenance_table
from .reported import ReportedValue
from .results import Results
from .vo_tables import vo_tables

__all__ = [
    "VS_BEST_NOTE",
    "Table",
    "build_tables",
    "fmt_interval",
    "fmt_metric",
    "plain",
    "provenance_table",
]


def build_tables(results: Results, reported: list[ReportedValue]) -> list[Table]:
    """Every leaderboard table, in page order; empty tables are left out.

    Measured datasets first (one table set per group of runs on the same pairs), then visual
    odometry, then the paper's numbers that share no measured table, in one "reported" part.
    """
    tables: list[Table] = []
    shared: set[str] = set()  # datasets whose paper rows sit in a measured pose and precision table
    for dkey, dname in datasets(results):
        for g in pair_groups(results, dkey, dname, bool(reported)):
            tables += [t for t in pair_tables(results, g, reported) if t.rows]
            if g.paper:
                shared.add(dkey)
    vo, vo_paper = vo_tables(results, reported)
    tables += [t for t in vo if t.rows]
    for dkey, dname in paper_datasets(reported):
        if dkey not in shared:
            tables += [
                reported_pose_table(dkey, dname, reported),
                reported_precision_table(dkey, dname, reported),
            ]
        if dkey == "tartanair":
            tables.append(multimodal_table(dname, reported))
    tables += vo_paper
    tables = [t for t in tables if t.rows]
    _unique_ids(tables)
    return tables


def _unique_ids(tables: list[Table]) -> None:
    """Two display names may slug alike ("Tartan Air", "tartan-air"): the later tables get -2, -3, ..."""
    seen_ids: set[str] = set()
    for t in tables:
        base, k = t.id, 2
        while t.id in seen_ids:
            t.id, k = f"{base}-{k}", k + 1
        seen_ids.add(t.id)
