"""The paper's published numbers, shipped as data (``data/reported_results.csv``, see data/SOURCE.md).

They are shown next to measured results as rows labelled "reported in the paper" and are
never mixed into measured ones. Values keep the text the paper printed (e.g. "0.640") so the
leaderboard shows them exactly as published.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from forestbench.core.errors import InputError

PAPER = {
    "title": "ForestVO: Enhancing Visual Odometry in Forest Environments through ForestGlue",
    "authors": "Thomas Pritchard, Saifullah Ijaz, Ronald Clark, Basaran Bahadir Kocer",
    "arxiv": "2504.01261",
    "url": "https://arxiv.org/abs/2504.01261",
}
REPORTED_LABEL = "reported in the paper"

# csv `table` value -> where it is printed in the paper (data/SOURCE.md explains the mapping)
PAPER_TABLES = {
    "pretrained_pose": "Table I",
    "refined_precision": "Table II",
    "refined_pose": "Table III",
    "epipolar_loss": "Table IV",
    "vo_rpe": "Table V",
    "vo_direct": "Table VI",
    "vo_ate": "Table VII",
    "multimodal_max_pose": "Sec. multi-modal",
}
CSV_COLUMNS = (
    "table",
    "dataset",
    "sequence",
    "extractor",
    "matcher",
    "training",
    "keypoints",
    "matches",
    "metric",
    "value",
    "unit",
    "hardware",
)


@dataclass(frozen=True)
class ReportedValue:
    """One published number: ``text`` as printed, ``value`` as a float."""

    table: str
    dataset: str
    sequence: str
    extractor: str
    matcher: str
    training: str
    keypoints: str
    matches: str
    metric: str
    text: str
    value: float
    unit: str
    hardware: str

    @property
    def method(self) -> str:
        """ "SuperPoint + LightGlue", or the one name where there is no separate matcher."""
        return f"{self.extractor} + {self.matcher}" if self.matcher else self.extractor

    @property
    def paper_table(self) -> str:
        return PAPER_TABLES.get(self.table, self.table)


def default_csv_path() -> Path:
    return Path(str(resources.files("forestbench.leaderboard") / "data" / "reported_results.csv"))


def load_reported(path: str | Path | None = None) -> list[ReportedValue]:
    """Parse the reported-results csv (the packaged copy by default); InputError names file and line."""
    path = default_csv_path() if path is None else Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise InputError(f"cannot read reported results ({exc})", path=path) from exc
    reader = csv.DictReader(io.StringIO(text))
    if tuple(reader.fieldnames or ()) != CSV_COLUMNS:
        raise InputError(
            f"expected header {','.join(CSV_COLUMNS)}, found {reader.fieldnames}", path=path, line=1
        )
    out = []
    for lineno, row in enumerate(reader, start=2):
        raw = (row.get("value") or "").strip()
        try:
            value = float(raw)
        except ValueError:
            raise InputError(f"value {raw!r} is not a number", path=path, line=lineno, key="value") from None
        fields = {k: (row.get(k) or "").strip() for k in CSV_COLUMNS if k != "value"}
        out.append(ReportedValue(text=raw, value=value, **fields))
    return out


ReportedRow = tuple[ReportedValue, dict[str, ReportedValue]]


def pivot(values: list[ReportedValue], key_fields: tuple[str, ...]) -> list[ReportedRow]:
    """Group values into rows by ``key_fields`` (first-seen order): [(first value, {metric: value})]."""
    rows: dict[tuple, tuple[ReportedValue, dict[str, ReportedValue]]] = {}
    for v in values:
        k = tuple(getattr(v, f) for f in key_fields)
        if k not in rows:
            rows[k] = (v, {})
        rows[k][1][v.metric] = v
    return list(rows.values())
