"""The paper's tables rebuilt from measured runs (leaderboard/paper_tables.py): which run fills which
cell, the measured | reported | difference text against hand-computed values, partial pair sets
without a difference, and the Markdown / CSV shapes."""

from __future__ import annotations

import csv
import io
import json
import statistics
from pathlib import Path

import pandas as pd
import pytest

from forestbench.leaderboard import load_reported, load_results
from forestbench.leaderboard.paper_tables import (
    VO_SEQUENCE_NAMES,
    build_paper_tables,
    paper_csv,
    paper_markdown,
)
from forestbench.protocols import get_protocol

TEST = get_protocol("tartanair-forest-test")
FINN = get_protocol("finnforest-paper")


def _run(run_id, baseline, protocol, *, budget=2048, th=0.5, coverage=1.0, started="2026-02-01", **extra):
    p = get_protocol(protocol)
    return {
        "run_id": run_id,
        "baseline": baseline,
        "config_json": json.dumps({"max_keypoints": budget}),
        "dataset": p.dataset,
        "max_keypoints": budget,
        "estimator": "poselib",
        "ransac_th_px": th,
        "device": "cpu",
        "threads": 1,
        "started_at": started,
        "protocol": protocol,
        "protocol_version": p.version,
        "protocol_hash": p.protocol_hash() if not p.has_all_frames else "f" * 64,
        "protocol_coverage": coverage,
        "paper_row": extra.pop("paper_row", None),
        "kind": extra.pop("kind", "matching"),
        "method": extra.pop("method", None),
    }


# run_id -> {metric: (value, ci_low, ci_high)}
SUMMARY = {
    "aliked": {
        "pose_auc@5deg": (0.5, 0.45, 0.55),
        "pose_auc@10deg": (0.6126, 0.6, 0.63),
        "pose_auc@20deg": (0.7, 0.69, 0.71),
        "mean_n_kpts": (2000.4, None, None),
        "mean_n_matches": (1400.6, None, None),
        "median_time_per_pair_ms": (530.25, None, None),
    },
    "aliked-old": {"pose_auc@10deg": (0.1, None, None)},  # an earlier run of the same cell
    "aliked-1024": {"pose_auc@10deg": (0.2, None, None)},  # another budget
    "aliked-opencv": {"pose_auc@10deg": (0.3, None, None)},  # another estimator
    "sp-partial": {"pose_auc@10deg": (0.75, 0.7, 0.8)},
    "sp-finn": {"pose_auc@10deg": (0.5, 0.4, 0.6), "epi_prec@1e-3": (0.3124, 0.3, 0.33)},
    "fg-refined": {"pose_auc@10deg": (0.6251, 0.6, 0.65), "inlier_pct": (70.3, 69.0, 71.5)},
}
VO_ATE = dict(zip(VO_SEQUENCE_NAMES, (1.5, 2.5, 0.5, 1.0, 2.0, 3.0)))


def write(root: Path) -> Path:
    runs = [
        _run("aliked", "aliked-nn", "tartanair-forest-test"),
        _run("aliked-old", "aliked-nn", "tartanair-forest-test", started="2026-01-01"),
        _run("aliked-1024", "aliked-nn", "tartanair-forest-test", budget=1024, started="2026-03-01"),
        _run("sp-partial", "superpoint-lightglue", "tartanair-forest-test", coverage=0.5),
        _run("sp-finn", "superpoint-lightglue", "finnforest-paper", th=1.0),
        _run(
            "fg-refined", "forestglue", "finnforest-paper", budget=512, th=1.0, paper_row="lightglue-refined"
        ),
        _run("vo-fvo", "forestvo", "tartanair-forest-vo", kind="vo", method="forestvo"),
        _run("vo-geo", "geometric", "tartanair-forest-vo", kind="vo", method="geometric"),
    ]
    opencv = _run("aliked-opencv", "aliked-nn", "tartanair-forest-test", started="2026-04-01")
    runs.append({**opencv, "estimator": "opencv"})
    root.mkdir(parents=True, exist_ok=True)
    pd.DataFrame(runs).to_parquet(root / "runs.parquet", index=False)
    summary = [
        {
            "run_id": r,
            "dataset": "x",
            "group": "all",
            "metric": m,
            "value": v,
            "n": 3,
            "ci_low": lo,
            "ci_high": hi,
        }
        for r, met in SUMMARY.items()
        for m, (v, lo, hi) in met.items()
    ]
    pd.DataFrame(summary).to_parquet(root / "summary.parquet", index=False)
    per_seq = [
        {
            "run_id": rid,
            "method": rid,
            "sequence": s,
            "frames": 300,
            "ate_m": ate * k,
            "rpe1_trans_m": 0.25 * k,
        }
        for rid, k in (("vo-fvo", 1.0), ("vo-geo", 10.0))
        for s, ate in VO_ATE.items()
    ]
    pd.DataFrame(per_seq).to_parquet(root / "per_sequence.parquet", index=False)
    return root


@pytest.fixture(scope="module")
def tables(tmp_path_factory):
    res = load_results([write(tmp_path_factory.mktemp("paper") / "results")])
    return {t.label: t for t in build_paper_tables(res, load_reported())}


def _row(table, *keys):
    return next(r for r in table.rows if r.keys == keys)


def _col(table, label):
    return table.column_labels.index(label)


def test_every_paper_table_in_the_papers_shape(tables):
    assert list(tables) == [f"Table {n}" for n in ("I", "II", "III", "IV", "V", "VI", "VII")]
    t1 = tables["Table I"]
    assert t1.key_labels == ("Extractor", "Matcher")
    assert t1.column_labels == ("Matches", "Keypoints", "AUC@5°", "AUC@10°", "AUC@20°", "Time (ms)")
    assert [r.keys for r in t1.rows] == [
        ("SuperPoint", "LightGlue"),
        ("SuperPoint", "SuperGlue"),
        ("SuperPoint", "LoFTR"),
        ("ALIKED", "NN"),
        ("SIFT", "LoFTR"),
        ("DISK", "NN"),
    ]
    assert [r.keys for r in tables["Table II"].rows][:3] == [
        ("LightGlue", "Scratch"),
        ("LightGlue", "Refined"),
        ("LightGlue", "Baseline"),
    ]
    assert [r.keys[0] for r in tables["Table V"].rows][-1] == "Average"
    assert tables["Table VII"].column_labels == ("ORB-SLAM", "DeepV2D", "TartanVO", "Ours (ForestVO)")


def test_the_latest_run_of_the_protocol_cell_fills_it(tables):
    t1 = tables["Table I"]
    row = _row(t1, "ALIKED", "NN")
    assert row.run_ids == ["aliked"]  # not the older run, nor another budget or estimator
    # 0.6126 - 0.865 (the paper's ALIKED + NN AUC@10) = -0.2524: three decimals as printed
    assert row.cells[_col(t1, "AUC@10°")].text == "0.613 [0.600, 0.630] | 0.865 | -0.252"
    assert row.cells[_col(t1, "Time (ms)")].text == "530 | 411 | +119"  # whole ms, as the paper
    assert row.cells[_col(t1, "Matches")].text == "1401 | 1473 | -72"
    # no run of SuperPoint + SuperGlue: the paper's value alone
    assert _row(t1, "SuperPoint", "SuperGlue").cells[_col(t1, "AUC@10°")].text == "— | 0.744 | —"


def test_a_partial_pair_set_has_no_difference(tables):
    t1 = tables["Table I"]
    cell = _row(t1, "SuperPoint", "LightGlue").cells[_col(t1, "AUC@10°")]
    assert cell.measured == 0.75 and cell.difference is None
    assert cell.text == "0.750 [0.700, 0.800] | 0.745 | — (partial pair set)"
    assert any("partial, 50.0 %" in line and "full" in line for line in t1.protocols)


def test_finnforest_rows_by_baseline_and_by_paper_row(tables):
    t2, t3 = tables["Table II"], tables["Table III"]
    assert (
        _row(t2, "LightGlue", "Baseline").cells[_col(t2, "P@1e-3")].text
        == "0.312 [0.300, 0.330] | 0.333 | -0.021"
    )
    refined = _row(t2, "LightGlue", "Refined")
    assert refined.run_ids == ["fg-refined"]
    assert refined.cells[_col(t2, "Inliers %")].text == "70.3 [69.0, 71.5] | 67.5 | +2.8"
    assert (
        _row(t3, "LightGlue", "Refined")
        .cells[_col(t3, "AUC@10°")]
        .text.startswith("0.625 [0.600, 0.650] | 0.607")
    )
    assert _row(t2, "SuperGlue", "Refined").run_ids == []
    assert any(
        line.startswith(f"protocol finnforest-paper v{FINN.version} (hash {FINN.protocol_hash()[:12]}")
        for line in t2.protocols
    )


def test_vo_tables_use_the_forestvo_run_and_its_mean(tables):
    t5, t7 = tables["Table V"], tables["Table VII"]
    row = _row(t5, "Seasons_Forest_Easy_P011")
    assert row.cells[_col(t5, "rpe_score Δt (m)")].text == "0.250 | 0.952 | -0.702"
    avg = _row(t5, "Average").cells[_col(t5, "rpe_score Δt (m)")]
    assert avg.measured == pytest.approx(0.25) and avg.low is not None  # six sequences: an interval
    ate = t7.rows[0].cells[-1]
    assert ate.measured == pytest.approx(statistics.mean(VO_ATE.values()))  # 1.75
    assert ate.text.startswith("1.75 [") and ate.text.endswith(" | 1.95 | -0.20")
    assert t7.rows[0].cells[0].text == "— | 5.06 | —"
    # Table VI is on the 200-frame protocol: no run here
    assert all(c.measured is None for r in tables["Table VI"].rows for c in r.cells)


def test_markdown_and_csv_keep_the_shape(tables):
    t1 = tables["Table I"]
    md = paper_markdown(t1)
    rows = [line for line in md.splitlines() if line.startswith("| ")]
    assert len(rows) == 1 + len(t1.rows)
    # an escaped pipe separates measured | reported | difference inside a cell
    for line in rows:
        cells = [c for c in line.replace("\\|", "¦").strip("|").split("|")]
        assert len(cells) == len(t1.key_labels) + len(t1.column_labels)
    assert "0.613 [0.600, 0.630] \\| 0.865 \\| -0.252" in md
    got = list(csv.DictReader(io.StringIO(paper_csv(t1))))
    aliked = next(r for r in got if r["Extractor"] == "ALIKED")
    assert float(aliked["AUC@10° measured"]) == 0.6126
    assert float(aliked["AUC@10° difference"]) == pytest.approx(0.6126 - 0.865)
    assert aliked["AUC@10° reported"] == "0.865" and aliked["runs"] == "aliked"
    assert float(aliked["AUC@10° low"]) == 0.6


def test_the_site_has_the_reproduction_page(tmp_path):
    from forestbench.leaderboard import build_site

    index = build_site([write(tmp_path / "results")], tmp_path / "site", plots=False)  # the paper page only
    page = (index.parent / "paper.html").read_text()
    assert "Table VII" in page and "<script" not in page
    assert '<span class="meas" title="measured">0.613 [0.600, 0.630]</span>' in page
    assert '<span class="rep" title="reported in the paper">0.865</span>' in page
    rows = list(csv.DictReader(io.StringIO((index.parent / "data" / "table-I.csv").read_text())))
    assert [r["Extractor"] for r in rows] == [
        "SuperPoint",
        "SuperPoint",
        "SuperPoint",
        "ALIKED",
        "SIFT",
        "DISK",
    ]
