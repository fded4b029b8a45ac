"""Leaderboard: built from small Parquet fixtures written here (schema of docs/architecture.md).

The rendered numbers are parsed back out of leaderboard.md / index.html and compared with the
fixture values; reported rows are checked against the csv read independently.
"""

from __future__ import annotations

import csv
import html
import json
import re
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

EVIL = "<script>alert(1)</script>"
EVIL_NAME = EVIL + " | `x`"  # also a pipe and backticks, which must not break a Markdown table
N_PAIRS = 59
EVIL_CONFIG = json.dumps({"name": 'a "quoted" & <b>bold</b>', "max_keypoints": 512})

RUNS = [
    # run_id, baseline, dataset, max_keypoints, estimator, th, device, threads
    ("r-sift-1024", "sift-nn", "tartanair", 1024, "poselib", 0.5, "cpu", 2),
    ("r-aliked-512", "aliked-nn", "tartanair", 512, "poselib", 0.5, "cpu", 2),
    ("r-aliked-1024", "aliked-nn", "tartanair", 1024, "poselib", 0.5, "cuda:0 (NVIDIA H100)", 16),
    ("r-evil", EVIL_NAME, "tartanair", 2048, "opencv", 1.0, "cpu", 1),
    ("r-loftr", "loftr", "tartanair", -1, "poselib", 0.5, "cpu", 2),  # the runner writes -1: no keypoint cap
]

# run_id -> {metric: value}; r-evil lacks timings and precision on purpose (shown as "—")
SUMMARY = {
    "r-sift-1024": {
        "pose_auc@5deg": 0.1234,
        "pose_auc@10deg": 0.2345,
        "pose_auc@20deg": 0.3456,
        "pose_auc@1deg": 0.01,
        "pose_auc@2.5deg": 0.05,
        "pose_auc@7.5deg": 0.18,
        "pose_auc@15deg": 0.29,
        "epi_prec@1e-4": 0.011,
        "epi_prec@5e-4": 0.052,
        "epi_prec@1e-3": 0.103,
        "epi_prec@5e-3": 0.404,
        "epi_prec@1e-2": 0.555,
        "mean_n_kpts": 1011.4,
        "mean_n_matches": 321.6,
        "inlier_pct": 44.44,
        "median_time_per_pair_ms": 55.55,
        "median_extract_ms": 20.25,
        "median_match_ms": 10.5,
        "median_estimate_ms": 4.75,
        "reproj_prec@3px": 0.6789,
        "label_precision": 0.7777,
        "label_recall": 0.3333,
        "n_pairs": N_PAIRS,
        "failure_pct": 3.3898,
    },
    "r-aliked-512": {
        "pose_auc@5deg": 0.4001,
        "pose_auc@10deg": 0.5002,
        "pose_auc@20deg": 0.6003,
        "epi_prec@1e-4": 0.031,
        "epi_prec@5e-4": 0.132,
        "epi_prec@1e-3": 0.233,
        "epi_prec@5e-3": 0.634,
        "epi_prec@1e-2": 0.835,
        "mean_n_kpts": 512.0,
        "mean_n_matches": 250.2,
        "inlier_pct": 61.25,
        "median_time_per_pair_ms": 120.04,
    },
    "r-aliked-1024": {
        "pose_auc@5deg": 0.4501,
        "pose_auc@10deg": 0.5502,
        "pose_auc@20deg": 0.6503,
        "epi_prec@1e-4": 0.041,
        "epi_prec@5e-4": 0.142,
        "epi_prec@1e-3": 0.243,
        "epi_prec@5e-3": 0.644,
        "epi_prec@1e-2": 0.845,
        "mean_n_kpts": 1020.0,
        "mean_n_matches": 480.7,
        "inlier_pct": 66.5,
        "median_time_per_pair_ms": 210.0,
    },
    "r-evil": {
        "pose_auc@5deg": 0.0,
        "pose_auc@10deg": 0.0125,
        "pose_auc@20deg": 0.0375,
        "mean_n_matches": 12.0,
    },
    "r-loftr": {
        "pose_auc@5deg": 0.7001,
        "pose_auc@10deg": 0.8002,
        "pose_auc@20deg": 0.9003,
        "mean_n_kpts": 3000.0,
        "mean_n_matches": 2900.0,
        "median_time_per_pair_ms": 900.0,
    },
}
GROUP = "abandonedfactory/Easy/P000"

PER_SEQUENCE = [
    # run_id, method, sequence, frames, ate, rpe_t, rpe_r, rpe1_t, rpe1_r, kitti_t, kitti_r, fps, scale
    (
        "vo-forestvo",
        "forestvo",
        "gascola/Easy/P008",
        301,
        2.3456,
        1.111,
        12.345,
        0.8765,
        3.21,
        3.4567,
        0.3654,
        8.13,
        1.0,
    ),
    (
        "vo-geometric",
        "geometric",
        "gascola/Easy/P008",
        301,
        1.2345,
        0.555,
        5.432,
        0.1234,
        0.987,
        1.2345,
        0.1111,
        3.5,
        1.0781,
    ),
]


def _runs_frame(rows) -> pd.DataFrame:
    recs = []
    for run_id, baseline, dataset, mk, est, th, dev, threads in rows:
        recs.append(
            {
                "run_id": run_id,
                "baseline": baseline,
                "config_json": EVIL_CONFIG if run_id == "r-evil" else json.dumps({"max_keypoints": mk}),
                "config_hash": f"cfg{abs(hash(run_id)) % 10**8:08d}",
                "pairset": f"{dataset}-demo.h5",
                "pairset_hash": "ps0123456789abcd",
                "dataset": dataset,
                "max_keypoints": mk,
                "estimator": est,
                "ransac_th_px": th,
                "device": dev,
                "threads": threads,
                "torch_version": "2.13.0",
                "forestbench_version": "0.1.0",
                "git_sha": "deadbeefcafe",
                "started_at": "2026-12-13T22:00:00Z",
                "licences": json.dumps(["BSD-3-Clause"]),
                "weights_sha256": json.dumps({"aliked-n16.pth": "ab" * 32}),
            }
        )
    return pd.DataFrame(recs)


def _summary_frame(summary: dict, dataset: str = "tartanair") -> pd.DataFrame:
    recs = []
    for run_id, met in summary.items():
        for metric, value in met.items():
            recs.append(
                {
                    "run_id": run_id,
                    "dataset": dataset,
                    "group": "all",
                    "metric": metric,
                    "value": float(value),
                    "n": N_PAIRS,
                }
            )
            # a per-group row with a different value, which must not leak into the "all" tables
            recs.append(
                {
                    "run_id": run_id,
                    "dataset": dataset,
                    "group": GROUP,
                    "metric": metric,
                    "value": float(value) / 2,
                    "n": 20,
                }
            )
    return pd.DataFrame(recs, columns=["run_id", "dataset", "group", "metric", "value", "n"])


def _per_sequence_frame(rows) -> pd.DataFrame:
    cols = [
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
    ]
    return pd.DataFrame(rows, columns=cols)


def _png(path: Path, value: int) -> None:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    img = np.full((24, 32, 3), value, np.uint8)
    img[4:20, 8:24] = 255 - value
    assert cv2.imwrite(str(path), img)


def write_results(
    root: Path, *, runs=RUNS, summary=SUMMARY, per_sequence=PER_SEQUENCE, trajectories=True
) -> Path:
    """Write a results folder in the runner/VO-bench schema; returns the folder."""
    root.mkdir(parents=True, exist_ok=True)
    vo_runs = [(r[0], r[1], "tartanair", None, None, None, "cpu", 2) for r in per_sequence]
    runs_df = _runs_frame(list(runs) + vo_runs)
    # the VO bench adds these columns to its runs rows
    vo = runs_df["run_id"].isin([r[0] for r in per_sequence])
    runs_df["kind"] = np.where(vo, "vo", "matching")
    runs_df["method"] = [r if v else None for r, v in zip(runs_df["baseline"], vo)]
    runs_df["matcher"] = np.where(vo, "sift-nn", None)
    runs_df.to_parquet(root / "runs.parquet", index=False)
    _summary_frame(summary).to_parquet(root / "summary.parquet", index=False)
    if per_sequence:
        _per_sequence_frame(per_sequence).to_parquet(root / "per_sequence.parquet", index=False)
    if trajectories:
        _png(root / "plots" / "forestvo_gascola_Easy_P008.png", 40)
        _png(root / "plots" / "geometric" / "gascola Easy P008.png", 90)
    return root


# ------------------------------------------------------------------ parsing helpers


def parse_md_tables(text: str) -> dict[str, list[dict[str, str]]]:
    """{### title: [ {column label: cell text} ]} with the italics of reported rows removed."""
    tables, title, lines = {}, None, text.splitlines()
    i = 0
    while i < len(lines):
        line = lines[i]
        if line.startswith("### "):
            title = _md_plain(line[4:].strip())
        elif (
            line.startswith("| ")
            and title is not None
            and i + 1 < len(lines)
            and lines[i + 1].startswith("|-")
        ):
            header = _split_row(line)
            rows = []
            i += 2
            while i < len(lines) and lines[i].startswith("| "):
                cells = [_md_plain(c) for c in _split_row(lines[i])]
                assert len(cells) == len(header), lines[i]
                rows.append(dict(zip(header, cells)))
                i += 1
            tables[title] = rows
            title = None
            continue
        i += 1
    return tables


def _md_plain(cell: str) -> str:
    """A Markdown cell as read: italics of reported rows, bold of best values and escapes removed."""
    if len(cell) > 1 and cell.startswith("*") and cell.endswith("*") and not cell.startswith("**"):
        cell = cell[1:-1]
    cell = re.sub(r"(?<!\\)\*\*(.*?)\*\*", r"\1", cell)
    return re.sub(r"\\(.)", r"\1", cell)


def _split_row(line: str) -> list[str]:
    parts = re.split(r"(?<!\\)\|", line.strip())
    return [p.strip() for p in parts[1:-1]]


class _Cells(HTMLParser):
    """Collects, per table id, rows of (class, [(data-sort, text)])."""

    def __init__(self):
        super().__init__()
        self.tables: dict[str, list[tuple[str, list[tuple[str, str]]]]] = {}
        self.headers: dict[str, list[str]] = {}
        self._table = self._row = self._cell = None
        self.tags: list[tuple[str, dict]] = []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        self.tags.append((tag, a))
        if tag == "table":
            self._table = a.get("id")
            self.tables[self._table] = []
            self.headers[self._table] = []
        elif tag == "tr" and self._table:
            self._row = (a.get("class", ""), [], a.get("data-run"))
        elif tag == "td" and self._row is not None:
            self._cell = [a.get("data-sort"), ""]
        elif tag == "th" and self._table:
            self._cell = ["th", ""]

    def handle_endtag(self, tag):
        if tag == "td" and self._cell is not None and self._row is not None:
            self._row[1].append(tuple(self._cell))
            self._cell = None
        elif tag == "th" and self._cell is not None:
            self.headers[self._table].append(self._cell[1])
            self._cell = None
        elif tag == "tr" and self._row is not None:
            if self._row[1]:
                self.tables[self._table].append(self._row)
            self._row = None
        elif tag == "table":
            self._table = None

    def handle_data(self, data):
        if self._cell is not None:
            self._cell[1] += data


def parse_html(text: str) -> _Cells:
    p = _Cells()
    p.feed(text)
    p.close()
    return p


def html_rows(parsed: _Cells, table_id: str) -> list[dict[str, tuple[str, str]]]:
    """The main rows of a table (the hidden details rows left out) as {header: (data-sort, text)}."""
    head = parsed.headers[table_id]
    return [
        dict(zip(head, cells)) | {"_class": row_cls, "_run": run}
        for row_cls, cells, run in parsed.tables[table_id]
        if row_cls != "detail"
    ]


# ------------------------------------------------------------------ fixtures


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    from forestbench.leaderboard import build_site

    root = tmp_path_factory.mktemp("lb")
    a = write_results(root / "results_a")
    # the second folder repeats r-sift-1024 (same run) and adds a FinnForest run
    b = root / "results_b"
    b.mkdir()
    _runs_frame([RUNS[0], ("r-ff", "sift-nn", "finnforest", 2048, "poselib", 1.0, "cpu", 2)]).to_parquet(
        b / "runs.parquet", index=False
    )
    pd.concat(
        [
            _summary_frame({"r-sift-1024": SUMMARY["r-sift-1024"]}),
            _summary_frame({"r-ff": {"pose_auc@10deg": 0.3131, "epi_prec@1e-3": 0.2121}}, "finnforest"),
        ]
    ).to_parquet(b / "summary.parquet", index=False)
    index = build_site([a, b], root / "site")
    return index.parent


def _md(site: Path) -> dict[str, list[dict[str, str]]]:
    return parse_md_tables((site / "leaderboard.md").read_text(encoding="utf-8"))


def _close(text: str, value: float, decimals: int) -> bool:
    return abs(float(text) - value) <= 0.5 * 10**-decimals + 1e-12


# ------------------------------------------------------------------ tests


def test_pose_table_numbers_equal_fixture(site):
    rows = [r for r in _md(site)["TartanAir: relative pose"] if r.get("Source", "measured") == "measured"]
    by_run = {r["Run"]: r for r in rows}
    assert set(by_run) == set(SUMMARY), "every measured run appears exactly once"
    for run_id, met in SUMMARY.items():
        r = by_run[run_id]
        for th in ("5", "10", "20"):
            assert _close(r[f"AUC@{th}°"], met[f"pose_auc@{th}deg"], 3), (run_id, th, r)
        assert _close(r["Matches (mean)"], met["mean_n_matches"], 0)
        if "median_time_per_pair_ms" in met:
            assert _close(r["Time per pair (ms)"], met["median_time_per_pair_ms"], 1)
        assert r["Pairs"] == str(N_PAIRS)
    info = {r[0]: r for r in RUNS}
    assert by_run["r-aliked-512"]["Keypoint budget"] == "512"
    assert by_run["r-aliked-1024"]["Hardware"] == f"{info['r-aliked-1024'][6]}, 16 threads"
    assert by_run["r-evil"]["Estimator"] == "opencv, 1 px"
    assert by_run["r-loftr"]["Keypoint budget"] == "no cap"
    # ordered by AUC@10 (the primary metric), best first, and ranked
    by_auc = sorted(SUMMARY, key=lambda r: -SUMMARY[r]["pose_auc@10deg"])
    assert [r["Run"] for r in rows] == by_auc and [r["Rank"] for r in rows] == ["1", "2", "3", "4", "5"]
    # the best measured value of each column is bold: AUC@10 of r-loftr, the time of r-sift-1024
    md = (site / "leaderboard.md").read_text(encoding="utf-8")
    line = next(ln for ln in md.splitlines() if ln.startswith("| 1 |") and "r-loftr" in ln)
    assert "**0.800**" in line and "**0.900**" in line and "**900" not in line
    sift = next(ln for ln in md.splitlines() if ln.startswith("| ") and "| r-sift-1024 |" in ln)
    assert "**55.5**" in sift


def test_missing_metrics_show_dash(site):
    rows = {
        r["Run"]: r
        for r in _md(site)["TartanAir: relative pose"]
        if r.get("Source", "measured") == "measured"
    }
    assert rows["r-evil"]["Time per pair (ms)"] == "—"
    assert rows["r-evil"]["Keypoints (mean)"] == "—"
    details = {r["Run"]: r for r in _md(site)["TartanAir: depth metrics and timings (measured)"]}
    assert details["r-aliked-512"]["Reproj P@3px"] == "—"
    assert _close(details["r-sift-1024"]["Reproj P@3px"], 0.6789, 3)
    assert _close(details["r-sift-1024"]["Label recall"], 0.3333, 3)
    assert (
        details["r-sift-1024"]["Pose failures %"] == "3.4"
        and details["r-aliked-512"]["Pose failures %"] == "—"
    )
    # r-evil has no precision metrics at all: it is left out of the precision table rather than all dashes
    prec = {
        r["Run"]
        for r in _md(site)["TartanAir: epipolar precision"]
        if r.get("Source", "measured") == "measured"
    }
    assert "r-evil" not in prec and "r-sift-1024" in prec


def test_precision_table_and_groups(site):
    tables = _md(site)
    rows = {
        r["Run"]: r
        for r in tables["TartanAir: epipolar precision"]
        if r.get("Source", "measured") == "measured"
    }
    for run_id in ("r-sift-1024", "r-aliked-512", "r-aliked-1024"):
        for th in ("1e-4", "5e-4", "1e-3", "5e-3", "1e-2"):
            assert _close(rows[run_id][f"P@{th}"], SUMMARY[run_id][f"epi_prec@{th}"], 3)
        assert _close(rows[run_id]["Inliers %"], SUMMARY[run_id]["inlier_pct"], 1)
    groups = tables["TartanAir: per difficulty / sequence group (measured)"]
    g = {r["Run"]: r for r in groups}
    assert all(r["Group"] == GROUP for r in groups)
    assert _close(g["r-aliked-512"]["AUC@10°"], SUMMARY["r-aliked-512"]["pose_auc@10deg"] / 2, 3)
    assert g["r-aliked-512"]["Pairs"] == "20"


def _csv_rows(table: str) -> list[dict[str, str]]:
    path = Path(__file__).resolve().parents[1] / "leaderboard" / "data" / "reported_results.csv"
    with open(path, newline="") as f:
        return [r for r in csv.DictReader(f) if r["table"] == table]


def test_reported_rows_present_and_labelled(site):
    tables = _md(site)
    # the fixture's runs are on no protocol (tables older than the protocol columns): no paper row beside them
    assert all(r.get("Source", "measured") == "measured" for r in tables["TartanAir: relative pose"])
    assert all(r.get("Source", "measured") == "measured" for r in tables["FinnForest: relative pose"])
    pose = tables["TartanAir: relative pose (paper, protocol tartanair-forest-test v1)"]
    rep = [r for r in pose if r.get("Source", "measured") != "measured"]
    assert rep and all(r["Source"].startswith("reported in the paper (") for r in rep)
    assert len(rep) == len(pose)
    # every Table I number appears in the row of its method, exactly as printed
    t1 = [r for r in rep if r["Source"] == "reported in the paper (Table I)"]
    expect = {}
    for c in _csv_rows("pretrained_pose"):
        method = f"{c['extractor']} + {c['matcher']}"
        expect.setdefault(method, {})[c["metric"]] = (c["value"], c["hardware"], c["matches"])
    assert {r["Method"] for r in t1} == set(expect)
    col = {
        "pose_auc@5deg": "AUC@5°",
        "pose_auc@10deg": "AUC@10°",
        "pose_auc@20deg": "AUC@20°",
        "time_per_pair": "Time per pair (ms)",
    }
    for r in t1:
        for metric, (value, hw, matches) in expect[r["Method"]].items():
            assert r[col[metric]] == value
            assert r["Hardware"] == hw == "GTX 1080"
            assert r["Matches (mean)"] == matches
    aucs = [float(r["AUC@10°"]) for r in pose]
    assert aucs == sorted(aucs, reverse=True), "the paper's rows are ordered by AUC@10 too"
    # FinnForest: a measured run from the second folder; the paper's Tables II-IV in the paper part
    ff = tables["FinnForest: relative pose"]
    assert [r["Run"] for r in ff] == ["r-ff"]
    ff_paper = tables["FinnForest: relative pose (paper, protocol finnforest-paper v1)"]
    assert {r["Source"] for r in ff_paper} == {
        "reported in the paper (Table III)",
        "reported in the paper (Table IV)",
    }
    prec = tables["FinnForest: epipolar precision (paper, protocol finnforest-paper v1)"]
    refined_lg = next(
        r for r in prec if r["Method"] == "SuperPoint + LightGlue" and r["Training"] == "refined"
    )
    assert (refined_lg["P@1e-4"], refined_lg["P@1e-2"], refined_lg["Inliers %"]) == ("0.053", "0.940", "67.5")
    mm_table = tables["TartanAir: multi-modal SuperPoint (reported in the paper only)"]
    mm = {r["Method"]: r["Max pose AUC"] for r in mm_table}
    assert mm["SuperPoint-RGBD + LightGlue"] == "0.244"


def test_vo_tables(site):
    tables = _md(site)
    rpe = tables["Visual odometry: per-sequence RPE and kitti_score"]
    measured = {r["Run"]: r for r in rpe if r.get("Source", "measured") == "measured"}
    for run_id, method, seq, frames, ate, rpe_t, rpe_r, rpe1_t, rpe1_r, kt, kr, fps, scale in PER_SEQUENCE:
        r = measured[run_id]
        assert r["Sequence"] == seq and r["Frames"] == str(frames) and r["Pipeline"] == f"{method} + sift-nn"
        assert _close(r["RPE Δt (m, consecutive)"], rpe1_t, 3) and _close(
            r["RPE Δr (°, consecutive)"], rpe1_r, 3
        )
        assert _close(r["kitti Δt (%)"], kt, 3) and _close(r["kitti Δr (°/m)"], kr, 3)
        assert _close(r["Frames/s"], fps, 2)
    # the fixture's VO runs name no protocol: the paper's Table V rows stay in the reported part
    assert all(r.get("Source", "measured") == "measured" for r in rpe)
    paper_rpe = tables["Visual odometry: per-sequence RPE and kitti_score (paper)"]
    assert "gascola/Easy/P008" in {r["Sequence"] for r in paper_rpe} and len(paper_rpe) == 7
    ate = tables["Visual odometry: ATE per sequence"]
    am = {r["Run"]: r for r in ate if r.get("Source", "measured") == "measured"}
    assert _close(am["vo-geometric"]["ATE (m)"], 1.2345, 3) and _close(am["vo-geometric"]["Scale"], 1.0781, 4)
    assert _close(am["vo-forestvo"]["RPE r (°)"], 12.345, 3)
    reported = {(r["Method"], r["Sequence"]): r for r in tables["Visual odometry: ATE per sequence (paper)"]}
    assert reported[("DSO", "winter+dynamic")]["ATE (m)"] == "3.707"
    assert reported[("TartanVO", "all (forest only for ForestVO)")]["ATE (m)"] == "1.92"
    assert reported[("TartanVO", "all (forest only for ForestVO)")]["RPE t (m)"] == "—"


def test_vo_paper_rows_join_only_runs_on_the_vo_protocol(tmp_path):
    """Table V's row of a sequence joins the measured VO table when a run measured it on a full
    tartanair-forest-vo (installed version); a run on the 200-frame cut does not bring it."""
    from forestbench.leaderboard import build_site
    from forestbench.protocols import get_protocol

    def build(name: str, protocol: str) -> dict:
        res = write_results(tmp_path / name, runs=(), summary={}, trajectories=False)
        runs = pd.read_parquet(res / "runs.parquet")
        p = get_protocol(protocol)
        h = "f" * 64 if p.has_all_frames else p.protocol_hash()  # vo's lengths come from the download
        runs = runs.assign(
            protocol=p.name, protocol_version=p.version, protocol_hash=h, protocol_coverage=1.0
        )
        runs.to_parquet(res / "runs.parquet", index=False)
        return _md(build_site([res], tmp_path / f"site-{name}", plots=False).parent)

    full = build("full", "tartanair-forest-vo")
    rpe = full["Visual odometry: per-sequence RPE and kitti_score"]
    p008 = next(r for r in rpe if r["Source"] == "reported in the paper (Table V)")
    assert (
        p008["Sequence"],
        p008["RPE Δt (m, consecutive)"],
        p008["RPE Δr (°, consecutive)"],
        p008["kitti Δt (%)"],
        p008["kitti Δr (°/m)"],
        p008["Hardware"],
    ) == ("gascola/Easy/P008", "1.895", "32.591", "3.448", "0.365", "RTX 3080 laptop")
    assert len([r for r in rpe if r["Source"] != "measured"]) == 1, (
        "only the paper's rows of measured sequences"
    )
    measured = [r for r in rpe if r["Source"] == "measured"]
    assert {r["Protocol"] for r in measured} == {
        f"protocol tartanair-forest-vo v{get_protocol('tartanair-forest-vo').version}"
    }
    paper_rpe = full["Visual odometry: per-sequence RPE and kitti_score (paper)"]
    assert "gascola/Easy/P008" not in {r["Sequence"] for r in paper_rpe} and len(paper_rpe) == 6
    cut = build("cut", "tartanair-forest-vo200")
    assert all(r["Source"] == "measured" for r in cut["Visual odometry: per-sequence RPE and kitti_score"])


def test_duplicate_run_across_folders_is_one_run(site):
    html_text = (site / "index.html").read_text(encoding="utf-8")
    parsed = parse_html(html_text)
    prov = [r["Run"][1] for r in html_rows(parsed, "provenance")]
    assert sorted(prov) == sorted(set(prov))
    assert prov.count("r-sift-1024") == 1 and "r-ff" in prov and "vo-forestvo" in prov


def test_html_escapes_data_strings(site):
    text = (site / "index.html").read_text(encoding="utf-8")
    assert EVIL not in text
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in text
    # exactly one real script element: the page's own inline script
    assert text.count("<script>") == 1 and "<script src" not in text
    # the config with quotes and ampersands is shown escaped inside <pre>
    assert "&quot;quoted&quot;" not in text or "a \\&quot;quoted\\&quot; &amp; &lt;b&gt;" in text
    assert 'a \\"quoted\\" & <b>' not in text
    assert "&amp; &lt;b&gt;bold&lt;/b&gt;" in text
    parsed = parse_html(text)
    evil_rows = [r for r in html_rows(parsed, "pose-tartanair") if r["Method"][1] == EVIL_NAME]
    assert len(evil_rows) == 1, "the name round-trips through the parser as data, not markup"
    # Markdown: no raw HTML either
    md = (site / "leaderboard.md").read_text(encoding="utf-8")
    assert EVIL not in md
    rows = {
        r["Run"]: r
        for r in parse_md_tables(md)["TartanAir: relative pose"]
        if r.get("Source", "measured") == "measured"
    }
    assert rows["r-evil"]["Method"] == "&lt;script&gt;alert(1)&lt;/script&gt; | `x`"
    assert "&lt;script&gt;alert(1)&lt;/script&gt; \\| \\`x\\`" in md  # the pipe and backticks escaped


def test_html_has_no_network_resources(site):
    text = (site / "index.html").read_text(encoding="utf-8")
    parsed = parse_html(text)
    for tag, attrs in parsed.tags:
        assert tag not in ("link", "iframe", "object", "embed"), tag
        for key in ("src", "srcset", "data", "poster"):
            assert not re.match(r"(?i)\s*(https?:|//)", attrs.get(key) or ""), (tag, attrs)
    assert not re.search(r"(?i)url\(\s*['\"]?(https?:|//)", text) and "@import" not in text
    csp = [
        a["content"]
        for t, a in parsed.tags
        if t == "meta" and a.get("http-equiv") == "Content-Security-Policy"
    ]
    assert len(csp) == 1 and "default-src 'none'" in csp[0] and "http" not in csp[0]
    imgs = [a["src"] for t, a in parsed.tags if t == "img"]
    assert imgs and all((site / src).is_file() for src in imgs)


def test_run_cells_link_to_their_provenance(site):
    text = (site / "index.html").read_text(encoding="utf-8")
    details = dict(re.findall(r'<details class="run" id="(run-[0-9]+)" data-run="([^"]*)"', text))
    assert len(details) == len(set(details.values())) == len(RUNS) + len(PER_SEQUENCE) + 1  # + r-ff
    links = re.findall(r'<td[^>]*><a href="#(run-[0-9]+)">([^<]*)</a></td>', text)
    assert links and all(details[anchor] == run for anchor, run in links)
    assert {run for _, run in links} >= {r[0] for r in RUNS}


def test_html_sort_keys_keep_full_precision(site):
    parsed = parse_html((site / "index.html").read_text(encoding="utf-8"))
    rows = {r["_run"]: r for r in html_rows(parsed, "pose-tartanair") if r["_class"] == "measured"}
    assert float(rows["r-sift-1024"]["AUC@10°"][0]) == SUMMARY["r-sift-1024"]["pose_auc@10deg"]
    assert rows["r-sift-1024"]["AUC@10°"][1] == "0.234"
    assert rows["r-evil"]["Time per pair (ms)"] == ("", "—")  # missing sorts last (empty key)
    reported = html_rows(parsed, "paper-pose-tartanair")
    assert reported and all("reported in the paper" in r["Source"][1] for r in reported)
    assert all(r["_class"] == "reported" for r in reported)


def test_plots_are_valid_pngs(site):
    import cv2

    expected = [
        "precision_vs_threshold_tartanair.png",
        "auc_vs_keypoints_tartanair.png",
        "auc_vs_threshold_tartanair.png",
        "runtime_vs_accuracy_tartanair.png",
        "vo_ate_per_sequence.png",
        "precision_vs_threshold_finnforest.png",
    ]
    for name in expected:
        data = (site / "plots" / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n", name
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        assert img is not None and img.shape[0] > 100 and img.shape[1] > 100 and img.std() > 0, name
    traj = sorted((site / "plots" / "trajectories").glob("*.png"))
    assert [p.name for p in traj] == ["forestvo_gascola_Easy_P008.png", "geometric_gascola-Easy-P008.png"]
    copied = cv2.imread(str(traj[0]))
    assert copied.shape == (24, 32, 3) and int(copied[0, 0, 0]) == 40  # the file itself, unchanged
    md = (site / "leaderboard.md").read_text(encoding="utf-8")
    html_text = (site / "index.html").read_text(encoding="utf-8")
    for p in [*expected, *(f"trajectories/{t.name}" for t in traj)]:
        assert f"(plots/{p})" in md and f'src="plots/{p}"' in html_text and f'href="plots/{p}"' in html_text


def test_no_reported_leaves_paper_rows_out(tmp_path):
    from forestbench.leaderboard import build_site

    res = write_results(
        tmp_path / "res",
        runs=RUNS[:1],
        summary={"r-sift-1024": SUMMARY["r-sift-1024"]},
        per_sequence=(),
        trajectories=False,
    )
    build_site([res], tmp_path / "site", reported=False)
    md = (tmp_path / "site" / "leaderboard.md").read_text(encoding="utf-8")
    tables = parse_md_tables(md)
    assert "reported in the paper" not in md
    assert "reported in the paper" not in (tmp_path / "site" / "index.html").read_text()
    assert set(tables) == {
        "TartanAir: relative pose",
        "TartanAir: epipolar precision",
        "TartanAir: depth metrics and timings (measured)",
        "TartanAir: per difficulty / sequence group (measured)",
    }
    assert not (tmp_path / "site" / "plots" / "vo_ate_per_sequence.png").exists()


def test_tolerates_missing_columns_and_tables(tmp_path):
    """A runs.parquet with only run_id/baseline and a summary without n: values shown, the rest '—'."""
    from forestbench.leaderboard import build_site

    res = tmp_path / "res"
    res.mkdir()
    pd.DataFrame({"run_id": [7], "baseline": ["orb-nn"]}).to_parquet(res / "runs.parquet")
    pd.DataFrame(
        {
            "run_id": [7, 7],
            "dataset": ["synthetic"] * 2,
            "group": ["all"] * 2,
            "metric": ["pose_auc@10deg", "mean_n_matches"],
            "value": [0.25, 99.0],
        }
    ).to_parquet(res / "summary.parquet")
    build_site(
        [res, tmp_path], tmp_path / "site", reported=False, plots=False
    )  # tmp_path holds no tables: a warning only
    rows = parse_md_tables((tmp_path / "site" / "leaderboard.md").read_text())[
        "Synthetic forest: relative pose"
    ]
    assert len(rows) == 1
    r = rows[0]
    assert (r["Method"], r["Run"], r["AUC@10°"], r["Matches (mean)"]) == ("orb-nn", "7", "0.250", "99")
    assert r["AUC@5°"] == r["Hardware"] == r["Pairs"] == r["Keypoint budget"] == r["Peak memory"] == "—"


def test_row_details_show_the_peak_memory_and_a_resize(tmp_path):
    """runs.parquet's peak_rss_mb and resize_long_side in the row's details; runs of a table written
    before those columns (the second folder) show '—'."""
    from forestbench.leaderboard import build_site

    new = write_results(tmp_path / "new", runs=RUNS[:2], per_sequence=[], trajectories=False)
    runs = pd.read_parquet(new / "runs.parquet")
    runs["peak_rss_mb"] = [314.2, 6977.0]
    runs["resize_long_side"] = [0, 1024]
    runs.to_parquet(new / "runs.parquet", index=False)
    old = write_results(tmp_path / "old", runs=RUNS[2:3], per_sequence=[], trajectories=False)
    build_site([new, old], tmp_path / "site", reported=False, plots=False)
    md = parse_md_tables((tmp_path / "site" / "leaderboard.md").read_text(encoding="utf-8"))
    for kind in ("TartanAir: relative pose", "TartanAir: epipolar precision"):
        memory = {r["Run"]: r["Peak memory"] for t, rows in md.items() if t.startswith(kind) for r in rows}
        assert memory.pop("r-sift-1024") == "314 MiB"
        assert memory.pop("r-aliked-512") == "6,977 MiB (images resized to 1024 px long side)"
        assert set(memory.values()) == {"—"} and "r-aliked-1024" in memory  # summaries without runs rows too
    html = (tmp_path / "site" / "index.html").read_text(encoding="utf-8")
    assert "6,977 MiB (images resized to 1024 px long side)" in html


def test_bad_inputs_name_the_file(tmp_path):
    from forestbench.core.errors import CacheExistsError, InputError
    from forestbench.leaderboard import build_site

    with pytest.raises(InputError, match="does-not-exist"):
        build_site([tmp_path / "does-not-exist"], tmp_path / "site")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "summary.parquet").write_bytes(b"not parquet")
    with pytest.raises(InputError, match=r"summary\.parquet"):
        build_site([bad], tmp_path / "site")
    nometric = tmp_path / "nometric"
    nometric.mkdir()
    pd.DataFrame({"run_id": ["a"], "value": [1.0]}).to_parquet(nometric / "summary.parquet")
    with pytest.raises(InputError, match=r"summary\.parquet.*key 'metric'"):
        build_site([nometric], tmp_path / "site")
    # never writes into a folder it did not make (e.g. a results folder passed as --out)
    res = write_results(tmp_path / "res", per_sequence=(), trajectories=True)
    with pytest.raises(CacheExistsError):
        build_site([res], res)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    with pytest.raises(CacheExistsError, match="not empty"):
        build_site([res], foreign)
    assert (foreign / "notes.txt").read_text() == "keep me"


def test_cli_build_and_rebuild(tmp_path, capsys, monkeypatch):
    from forestbench.cli import main

    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    res = write_results(
        tmp_path / "res",
        runs=RUNS[:2],
        summary={k: SUMMARY[k] for k in ("r-sift-1024", "r-aliked-512")},
        per_sequence=(),
        trajectories=False,
    )
    site = tmp_path / "site"
    assert main(["leaderboard", "build", str(res), "--out", str(site), "--no-reported"]) == 0
    assert str(site / "index.html") in capsys.readouterr().out
    first = {p.relative_to(site): p.read_bytes() for p in site.rglob("*") if p.is_file()}
    assert "2023-11-14 22:13:20 UTC" in (site / "leaderboard.md").read_text()
    (site / "plots" / "stale.png").write_bytes(b"old")
    assert main(["leaderboard", "build", str(res), "--out", str(site), "--no-reported"]) == 0  # a rebuild
    again = {p.relative_to(site): p.read_bytes() for p in site.rglob("*") if p.is_file()}
    assert again == first, "same results give byte-identical files, and stale plots are removed"
    assert "reported in the paper" not in (site / "leaderboard.md").read_text()
    assert main(["leaderboard", "build", str(tmp_path / "missing"), "--out", str(site)]) == 1
    assert "missing" in capsys.readouterr().err


def test_no_plots_draws_none_and_both_pages_say_so(tmp_path, capsys):
    """--no-plots: nothing under plots/ (drawn or copied trajectory PNGs), no figure on either page,
    the note on both and the same tables; over a site built with plots it removes them."""
    from forestbench.cli import main
    from forestbench.leaderboard.cells import NO_PLOTS_NOTE

    with pytest.raises(SystemExit):
        main(["leaderboard", "build", "--help"])
    assert "--no-plots" in capsys.readouterr().out
    res = write_results(tmp_path / "res", trajectories=True)
    drawn, bare = tmp_path / "drawn", tmp_path / "bare"
    assert main(["leaderboard", "build", str(res), "--out", str(drawn), "--no-progress"]) == 0
    assert main(["leaderboard", "build", str(res), "--out", str(bare), "--no-plots", "--no-progress"]) == 0
    assert (drawn / "plots" / "auc_vs_threshold_tartanair.png").is_file()
    assert any((drawn / "plots" / "trajectories").glob("*.png"))
    for out, note in ((drawn, False), (bare, True)):
        md = (out / "leaderboard.md").read_text(encoding="utf-8")
        page = (out / "index.html").read_text(encoding="utf-8")
        assert (NO_PLOTS_NOTE in md, html.escape(NO_PLOTS_NOTE) in page) == (note, note), out
        assert ("<img" in page, "](plots/" in md) == (not note, not note), out
    assert not (bare / "plots").exists() or not any((bare / "plots").rglob("*"))
    assert _md(bare) == _md(drawn)
    assert main(["leaderboard", "build", str(res), "--out", str(drawn), "--no-plots", "--no-progress"]) == 0
    assert not (drawn / "plots").exists() or not any((drawn / "plots").rglob("*"))
    capsys.readouterr()


def test_packaged_csv_equals_shared_numbers(shared_dir):
    from forestbench.leaderboard import load_reported

    ours = load_reported()
    theirs = load_reported(shared_dir / "paper" / "reported_results.csv")
    assert len(ours) == len(theirs) == 138
    assert [(v.table, v.method, v.sequence, v.metric, v.value, v.hardware) for v in ours] == [
        (v.table, v.method, v.sequence, v.metric, v.value, v.hardware) for v in theirs
    ]


def test_reported_csv_errors_name_line(tmp_path):
    from forestbench.core.errors import InputError
    from forestbench.leaderboard import load_reported

    src = Path(__file__).resolve().parents[1] / "leaderboard" / "data" / "reported_results.csv"
    lines = src.read_text().splitlines()
    lines[3] = lines[3].replace("0.812", "n/a")
    bad = tmp_path / "r.csv"
    bad.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match=r"r\.csv, line 4, key 'value'"):
        load_reported(bad)


def test_empty_results_folder_gives_the_reported_tables_only(tmp_path):
    from forestbench.leaderboard import build_site

    (tmp_path / "res").mkdir()
    build_site([tmp_path / "res"], tmp_path / "site")
    md = (tmp_path / "site" / "leaderboard.md").read_text(encoding="utf-8")
    tables = parse_md_tables(md)
    assert tables["TartanAir: relative pose (paper, protocol tartanair-forest-test v1)"]
    assert tables["Visual odometry: ATE per sequence (paper)"]
    for rows in tables.values():
        assert all(r["Source"].startswith("reported in the paper") for r in rows)
    n_vo_rpe = sum(1 for c in _csv_rows("vo_rpe") if c["metric"] == "rpe_t")
    assert len(tables["Visual odometry: per-sequence RPE and kitti_score (paper)"]) == n_vo_rpe == 7
    # no measured section and no plot: the paper's numbers are one part of the page
    assert [ln for ln in md.splitlines() if ln.startswith("## ")] == ["## Reported in the paper"]
    assert not (tmp_path / "site" / "plots").exists() or not list((tmp_path / "site" / "plots").iterdir())


# ------------------------------------------------------------------ intervals and paired comparisons


def _ci_results(root: Path) -> tuple[Path, pd.DataFrame, dict]:
    """A results folder made by results.summarise from per-pair errors (intervals included).

    strong: good poses; strong-again: the same per-pair values under another run id (the same
    method run twice); weak: every pair clearly worse; other-set: a run on another pair set.
    VO: a run over 6 sequences (with an interval) and one over 3 (without).
    """
    from forestbench.run.results import _summary_columns, summarise

    rng = np.random.default_rng(4)
    n_groups, per_group = 12, 25
    n = n_groups * per_group
    base = pd.DataFrame({c: rng.random(n) for c in _summary_columns()})
    base["pair_idx"] = np.arange(n)
    base["group"] = [f"env{i // per_group}/Easy/P000" for i in range(n)]
    good = rng.exponential(6.0, n)
    errs = {
        "strong": good,
        "strong-again": good.copy(),
        "weak": good * 2.0 + 3.0,
        "other-set": rng.exponential(6.0, n),
    }
    per_pair, summary = [], []
    for run_id, e in errs.items():
        df = base.assign(run_id=run_id, pose_err_deg=e)
        per_pair.append(df)
        summary.append(summarise(df, run_id, "tartanair"))
    runs = _runs_frame(
        [
            (r, EVIL_NAME if r == "weak" else f"m-{r}", "tartanair", 1024, "poselib", 0.5, "cpu", 2)
            for r in errs
        ]
    )
    runs.loc[runs["run_id"] == "other-set", "pairset_hash"] = "psother"
    root.mkdir(parents=True, exist_ok=True)
    runs_vo = _runs_frame(
        [
            ("vo-six", "forestvo", "tartanair", None, None, None, "cpu", 2),
            ("vo-three", "geometric", "tartanair", None, None, None, "cpu", 2),
        ]
    )
    pd.concat([runs, runs_vo], ignore_index=True).to_parquet(root / "runs.parquet", index=False)
    pd.concat(per_pair, ignore_index=True).to_parquet(root / "per_pair.parquet", index=False)
    summary = pd.concat(summary, ignore_index=True)
    summary.to_parquet(root / "summary.parquet", index=False)
    ate = {"vo-six": [1.0, 2.0, 1.5, 3.0, 2.5, 0.5], "vo-three": [1.0, 2.0, 4.0]}
    vo_rows = [
        (run_id, run_id[3:], f"seq{k}", 100, a, 0.1 * a, 1.0, 0.01, 0.1, 1.0, 0.01, 5.0, 1.0)
        for run_id, vals in ate.items()
        for k, a in enumerate(vals)
    ]
    _per_sequence_frame(vo_rows).to_parquet(root / "per_sequence.parquet", index=False)
    return root, summary, ate


@pytest.fixture(scope="module")
def ci_site(tmp_path_factory):
    from forestbench.leaderboard import build_site

    root = tmp_path_factory.mktemp("lbci")
    res, summary, ate = _ci_results(root / "results")
    return build_site([res], root / "site").parent, summary, ate


def _md_text(cell: str) -> str:
    """A Markdown cell as rendered (md_escape backslash-escapes brackets)."""
    return re.sub(r"\\(.)", r"\1", cell)


def _expected_cell(summary: pd.DataFrame, run_id: str, metric: str) -> str:
    r = summary[
        (summary["run_id"] == run_id) & (summary["group"] == "all") & (summary["metric"] == metric)
    ].iloc[0]
    assert np.isfinite(r["ci_low"]) and np.isfinite(r["ci_high"])
    return f"{r['value']:.3f} [{r['ci_low']:.3f}, {r['ci_high']:.3f}]"


def _titled(tables: dict, prefix: str) -> dict[str, dict[str, str]]:
    """{run: row} of every table whose title starts with ``prefix`` (one per set of pairs)."""
    found = [rows for title, rows in tables.items() if title.startswith(prefix)]
    assert found, (prefix, list(tables))
    return {r["Run"]: r for rows in found for r in rows if r.get("Source", "measured") == "measured"}


def test_values_show_their_intervals(ci_site):
    site, summary, _ = ci_site
    tables = _md(site)
    pose = _titled(tables, "TartanAir: relative pose")
    for run_id in ("strong", "weak", "other-set"):
        for th in ("5", "10", "20"):
            assert pose[run_id][f"AUC@{th}°"] == _expected_cell(summary, run_id, f"pose_auc@{th}deg")
        assert "[" not in pose[run_id]["Time per pair (ms)"]  # timings have no interval
    prec = _titled(tables, "TartanAir: epipolar precision")
    assert prec["strong"]["P@1e-3"] == _expected_cell(summary, "strong", "epi_prec@1e-3")
    # the paper's rows carry no interval
    reported = tables["TartanAir: relative pose (paper, protocol tartanair-forest-test v1)"]
    assert reported and not any("[" in r["AUC@10°"] for r in reported)
    # HTML shows the same text, escaped, and sorts on the value
    parsed = parse_html((site / "index.html").read_text(encoding="utf-8"))
    rows = {r["_run"]: r for r in html_rows(parsed, "pose-tartanair") if r["_class"] == "measured"}
    auc = summary[
        (summary["run_id"] == "strong")
        & (summary["group"] == "all")
        & (summary["metric"] == "pose_auc@10deg")
    ].iloc[0]
    expected = _expected_cell(summary, "strong", "pose_auc@10deg")
    assert rows["strong"]["AUC@10°"] == (repr(float(auc["value"])), expected)
    # the CSV of the table holds the full-precision value and its interval
    with open(site / "data" / "pose-tartanair.csv", newline="", encoding="utf-8") as f:
        csv_rows = {r["Run"]: r for r in csv.DictReader(f)}
    assert float(csv_rows["strong"]["AUC@10°"]) == auc["value"]
    assert (float(csv_rows["strong"]["AUC@10° low"]), float(csv_rows["strong"]["AUC@10° high"])) == (
        auc["ci_low"],
        auc["ci_high"],
    )


def test_paired_comparison_marks_ties_with_the_best(ci_site):
    site, summary, _ = ci_site
    md = (site / "leaderboard.md").read_text(encoding="utf-8")
    tables = parse_md_tables(md)
    rows = _titled(tables, "TartanAir: relative pose")
    vs = {run_id: r["vs best (AUC@10°)"] for run_id, r in rows.items()}
    # strong and strong-again have equal values; the first in table order is the best, the other tied at 0
    assert sorted([vs["strong"], vs["strong-again"]]) == ["best", "≈ +0.000 [+0.000, +0.000]"]
    weak = re.fullmatch(r"([+-]\d\.\d{3}) \[([+-]\d\.\d{3}), ([+-]\d\.\d{3})\]", vs["weak"])
    assert weak, vs["weak"]  # no tie mark: clearly worse
    diff, lo, hi = map(float, weak.groups())
    auc = summary[(summary["group"] == "all") & (summary["metric"] == "pose_auc@10deg")].set_index("run_id")[
        "value"
    ]
    assert diff == pytest.approx(auc["weak"] - auc["strong"], abs=6e-4) and lo <= diff <= hi < 0
    # the only run of its pair set: in a table of its own, compared with none
    assert vs["other-set"] == "not compared (only run on its pairs)"
    other = [
        t
        for t, rs in tables.items()
        if t.startswith("TartanAir: relative pose (tartanair") and [r["Run"] for r in rs] == ["other-set"]
    ]
    assert len(other) == 1 and "300 pairs" in other[0]
    # the sentence under the table says what the mark means and which runs were compared
    from forestbench.leaderboard.markdown import md_escape
    from forestbench.leaderboard.tables import VS_BEST_NOTE

    assert md_escape(VS_BEST_NOTE) in md
    html_text = (site / "index.html").read_text(encoding="utf-8")
    assert html.escape(VS_BEST_NOTE) in html_text and EVIL not in html_text
    assert "compared on the same 300 pairs: m-strong (1024 kp) (best), m-strong-again (1024 kp)" in html_text


def test_smoke_run_is_not_the_best_of_full_runs(tmp_path):
    """A 50-pair smoke run (--max-pairs 50) scoring higher than two full runs: the full runs are
    compared with each other, the smoke run with none, and the page says who was compared."""
    from forestbench.leaderboard import build_site, load_results
    from forestbench.leaderboard.compare import ALONE, BEST, WORSE, compare_to_best
    from forestbench.run.results import _summary_columns, summarise

    rng = np.random.default_rng(7)
    n, per_group = 300, 25
    base = pd.DataFrame({c: rng.random(n) for c in _summary_columns()})
    base["pair_idx"] = np.arange(n)
    base["group"] = [f"env{i // per_group}/Easy/P000" for i in range(n)]
    good = rng.exponential(6.0, n)
    runs = {"full-good": good, "full-bad": good * 2.0 + 3.0, "smoke": good[:50] * 0.2}
    per_pair, summary = [], []
    for run_id, e in runs.items():
        df = base.iloc[: len(e)].assign(run_id=run_id, pose_err_deg=e)
        per_pair.append(df)
        summary.append(summarise(df, run_id, "tartanair"))
    runs_df = _runs_frame([(r, "sift-nn", "tartanair", 1024, "poselib", 0.5, "cpu", 2) for r in runs])
    runs_df.loc[runs_df["run_id"] == "full-bad", "config_json"] = json.dumps(
        {"max_keypoints": 1024, "ratio_th": 0.9, "root_sift": True}
    )
    runs_df.loc[runs_df["run_id"] == "smoke", "config_json"] = json.dumps(
        {"max_keypoints": 1024, "sigma": 2.0}
    )
    res = tmp_path / "res"
    res.mkdir()
    runs_df.to_parquet(res / "runs.parquet", index=False)
    pd.concat(per_pair, ignore_index=True).to_parquet(res / "per_pair.parquet", index=False)
    summary = pd.concat(summary, ignore_index=True)
    summary.to_parquet(res / "summary.parquet", index=False)
    auc = summary[(summary["group"] == "all") & (summary["metric"] == "pose_auc@10deg")].set_index("run_id")[
        "value"
    ]
    assert auc["smoke"] > auc["full-good"] > auc["full-bad"]  # the situation of the issue

    comps, groups = compare_to_best(load_results([res]), auc.to_dict())
    assert (comps["full-good"].status, comps["full-bad"].status, comps["smoke"].status) == (
        BEST,
        WORSE,
        ALONE,
    )
    assert sorted((g.n_pairs, g.runs) for g in groups) == [(50, ["smoke"]), (300, ["full-good", "full-bad"])]

    site = build_site([res], tmp_path / "site", plots=False).parent
    md = (site / "leaderboard.md").read_text(encoding="utf-8")
    tables = parse_md_tables(md)
    full = tables["TartanAir: relative pose (tartanair-demo.h5, 300 pairs)"]
    smoke = tables["TartanAir: relative pose (tartanair-demo.h5, 50 pairs)"]
    assert [r["Run"] for r in full] == ["full-good", "full-bad"] and [r["Rank"] for r in full] == ["1", "2"]
    assert full[0]["vs best (AUC@10°)"] == "best" and full[1]["vs best (AUC@10°)"].startswith("-")
    assert [r["Method"] for r in full] == ["sift-nn", "sift-nn (ratio_th=0.9, root_sift)"]
    assert smoke[0]["vs best (AUC@10°)"] == "not compared (only run on its pairs)"
    assert smoke[0]["Method"] == "sift-nn (sigma=2)"
    plain = md.replace("\\", "")
    assert (
        "compared on the same 300 pairs: sift-nn (1024 kp) (best), "
        "sift-nn (ratio_th=0.9, root_sift) (1024 kp)" in plain
    )
    assert "sift-nn (sigma=2) (1024 kp) alone on its 50 pairs (not compared)" in plain
    # each row's details reproduce it: the smoke run's command selects its 50 pairs
    html_text = (site / "index.html").read_text(encoding="utf-8")
    assert "--max-pairs 50" in html_text and html_text.count("--max-pairs") == html_text.count(
        "--max-pairs 50"
    )
    assert html.escape("--set ratio_th=0.9") in html_text and html.escape("--set root_sift=true") in html_text


def _stored_sift_runs() -> pd.DataFrame:
    """Two sift-nn runs as the runner stores them: the whole merged config in config_json (the
    defaults of today's code), one with ratio_th 0.9 and root_sift on, and an ORB run alone."""
    from forestbench.baselines import REGISTRY
    from forestbench.baselines.base import COMMON_CONF

    rows = [
        ("s-def", "sift-nn", {}),
        ("s-var", "sift-nn", {"ratio_th": 0.9, "root_sift": True}),
        ("o", "orb-nn", {}),
    ]
    runs = _runs_frame([(r, b, "tartanair", 1024, "poselib", 0.5, "cpu", 1) for r, b, _ in rows])
    runs["config_json"] = [
        json.dumps({**COMMON_CONF, **REGISTRY.get(b).default_conf, "max_keypoints": 1024, **over})
        for _, b, over in rows
    ]
    return runs


def test_variant_labels_come_from_the_stored_configs_only(monkeypatch):
    """A label names the keys whose stored values differ between the runs of one baseline; a
    changed default of the baseline's code changes no stored run's label, nor its command."""
    from forestbench.baselines import REGISTRY
    from forestbench.leaderboard.results import Results
    from forestbench.leaderboard.runinfo import run_command, variant_labels

    runs = _stored_sift_runs()
    expected = {
        "s-def": "sift-nn (ratio_th=0.8, root_sift=false)",
        "s-var": "sift-nn (ratio_th=0.9, root_sift)",
    }
    assert variant_labels(runs) == {**expected, "o": "orb-nn"}
    empty = pd.DataFrame()
    command = run_command(Results(runs, empty, empty), "s-def")
    # every stored key (today's defaults may differ), the budget and device by their own flags
    assert "--set ratio_th=0.8" in command and "--set root_sift=false" in command
    assert "--set sigma=1.6" in command and "max_keypoints=" not in command and "device=" not in command
    sift = REGISTRY.get("sift-nn")
    monkeypatch.setattr(sift, "default_conf", {**sift.default_conf, "ratio_th": 0.9, "root_sift": True})
    assert variant_labels(runs) == {**expected, "o": "orb-nn"}
    assert run_command(Results(runs, empty, empty), "s-def") == command


def test_variant_labels_of_lone_equal_and_partial_configs():
    """A run alone on its baseline, or runs with equal configs, carry the baseline's name; a key
    stored for some runs only is named where it is stored; a run without a baseline is its id."""
    from forestbench.leaderboard.runinfo import variant_labels

    runs = pd.DataFrame(
        {
            "run_id": ["a1", "a2", "b1", "b2", "c", "x"],
            "baseline": ["a", "a", "b", "b", "c", None],
            "config_json": [
                json.dumps({"k": 1, "max_keypoints": 512, "device": "cpu"}),
                json.dumps({"k": 1.0, "max_keypoints": 1024, "device": "cuda"}),  # budget, device: not labels
                json.dumps({"k": 1, "nested": {"m": "x"}}),
                json.dumps({"k": 1}),
                json.dumps({"k": 3}),
                "not json",
            ],
        }
    )
    assert variant_labels(runs) == {
        "a1": "a",
        "a2": "a",
        "b1": "b (nested.m=x)",
        "b2": "b",
        "c": "c",
        "x": "x",
    }


def test_runs_on_other_pair_indices_are_not_compared(tmp_path):
    """Equal pair counts but other pairs (--pair-stride 2 vs --max-pairs): never compared."""
    from forestbench.leaderboard import load_results
    from forestbench.leaderboard.compare import ALONE, compare_to_best

    res = tmp_path / "res"
    res.mkdir()
    _runs_frame([(r, "sift-nn", "tartanair", 1024, "poselib", 0.5, "cpu", 2) for r in ("a", "b")]).to_parquet(
        res / "runs.parquet", index=False
    )
    pp = pd.DataFrame(
        {
            "run_id": ["a"] * 20 + ["b"] * 20,
            "pair_idx": list(range(0, 40, 2)) + list(range(20)),
            "group": "g/Easy/P000",
            "pose_err_deg": np.linspace(0.5, 20.0, 40),
        }
    )
    pp.to_parquet(res / "per_pair.parquet", index=False)
    results = load_results([res])
    comps, groups = compare_to_best(results, {"a": 0.5, "b": 0.4})
    assert comps["a"].status == comps["b"].status == ALONE and len(groups) == 2
    # the reproducing commands select those pairs: every 2nd of the set's (at least 39) pairs, the first 20
    from forestbench.leaderboard.runinfo import run_command

    assert "--pair-stride 2" in run_command(results, "a") and "--max-pairs" not in run_command(results, "a")
    assert "--pair-stride" not in run_command(results, "b") and "--max-pairs 20" in run_command(results, "b")


def test_paper_rows_share_a_table_only_on_the_papers_protocol(tmp_path):
    """A run on a full pair set of tartanair-forest-test at its installed version sits beside the paper's
    Table I rows; the same run on the paper's forest scenes without a protocol, on a partial pair set or
    on another version of the protocol does not, and its pair-set line names what it is on."""
    from forestbench.leaderboard import build_site
    from forestbench.protocols import get_protocol

    p = get_protocol("tartanair-forest-test")
    groups = ["seasonsforest/Easy/P007/left", "seasonsforest_winter/Hard/P014/right"]

    def build(name: str, **protocol) -> tuple[dict, str]:
        res = tmp_path / name
        write_results(
            res,
            runs=RUNS[:1],
            summary={"r-sift-1024": SUMMARY["r-sift-1024"]},
            per_sequence=(),
            trajectories=False,
        )
        s = pd.read_parquet(res / "summary.parquet")
        s = pd.concat([s[s["group"] == "all"]] + [s[s["group"] == GROUP].assign(group=g) for g in groups])
        s.to_parquet(res / "summary.parquet", index=False)
        if protocol:
            runs = pd.read_parquet(res / "runs.parquet")
            runs.assign(**protocol).to_parquet(res / "runs.parquet", index=False)
        text = (
            build_site([res], tmp_path / f"site-{name}", plots=False).parent / "leaderboard.md"
        ).read_text()
        return parse_md_tables(text), text

    full = dict(protocol=p.name, protocol_version=p.version, protocol_hash=p.protocol_hash())
    on, text = build("full", **full, protocol_coverage=1.0)
    pose = on["TartanAir: relative pose"]
    assert {r["Source"] for r in pose} == {
        "measured",
        "reported in the paper (Table I)",
        "reported in the paper (Table IV)",
    }
    assert pose[0]["Source"] == "measured" and pose[0]["Rank"] == "1"
    assert not any(t.startswith("TartanAir: relative pose (paper") for t in on)
    assert f"protocol tartanair-forest-test v{p.version}; pair-set hash" in text
    for name, protocol, label in (
        ("none", {}, "no protocol"),
        ("partial", {**full, "protocol_coverage": 0.5}, "partial: 50.0 % of its pairs"),
        ("old", {**full, "protocol_version": "0", "protocol_coverage": 1.0}, "tartanair-forest-test v0"),
    ):
        off, text = build(name, **protocol)
        assert [r["Run"] for r in off["TartanAir: relative pose"]] == ["r-sift-1024"], name
        assert "Source" not in off["TartanAir: relative pose"][0], name
        assert off[f"TartanAir: relative pose (paper, protocol tartanair-forest-test v{p.version})"], name
        assert label in text, name


def test_vo_mean_over_sequences(ci_site):
    from forestbench.metrics.bootstrap import mean_interval

    site, _, ate = ci_site
    rows = {r["Run"]: r for r in _md(site)["Visual odometry: mean over tartanair sequences (measured)"]}
    mean, iv = mean_interval(ate["vo-six"], "vo-six/ate_m")
    assert rows["vo-six"]["ATE (m)"] == f"{mean:.3f} [{iv.low:.3f}, {iv.high:.3f}]"
    assert mean == pytest.approx(np.mean(ate["vo-six"])) and iv.low < mean < iv.high
    assert rows["vo-six"]["Interval"] == "bootstrap over 6 sequences" and rows["vo-six"]["Sequences"] == "6"
    assert rows["vo-three"]["ATE (m)"] == f"{np.mean(ate['vo-three']):.3f}"  # no interval with 3 sequences
    assert rows["vo-three"]["Interval"] == "none: 3 sequences, fewer than 5"


def test_vo_mean_stays_within_one_dataset(tmp_path):
    """A VO run over TartanAir and FinnForest sequences gets one mean per dataset, never one over both."""
    from forestbench.leaderboard import build_site

    res = tmp_path / "res"
    res.mkdir()
    _runs_frame(
        [
            ("vo-x", "forestvo", "finnforest,tartanair", None, None, None, "cpu", 2),
            ("vo-y", "geometric", "tartanair", None, None, None, "cpu", 2),
        ]
    ).to_parquet(res / "runs.parquet")
    rows = [
        ("vo-x", "forestvo", f"ta{k}", 100, 1.0 + k, 0.1, 1.0, 0.01, 0.1, 1.0, 0.01, 5.0, 1.0)
        for k in range(3)
    ]
    rows += [
        ("vo-x", "forestvo", f"ff{k}", 100, 10.0 + k, 0.1, 1.0, 0.01, 0.1, 1.0, 0.01, 5.0, 1.0)
        for k in range(2)
    ]
    rows += [("vo-y", "geometric", "ta0", 100, 0.5, 0.1, 1.0, 0.01, 0.1, 1.0, 0.01, 5.0, 1.0)]
    df = _per_sequence_frame(rows)
    df["dataset"] = ["tartanair"] * 3 + ["finnforest"] * 2 + ["tartanair"]  # the sequence's own dataset
    df.to_parquet(res / "per_sequence.parquet", index=False)
    tables = parse_md_tables(
        (build_site([res], tmp_path / "site", plots=False).parent / "leaderboard.md").read_text()
    )
    ta = {r["Run"]: r for r in tables["Visual odometry: mean over tartanair sequences (measured)"]}
    ff = {r["Run"]: r for r in tables["Visual odometry: mean over finnforest sequences (measured)"]}
    assert ta["vo-x"]["ATE (m)"] == "2.000" and ta["vo-x"]["Sequences"] == "3"
    assert ff["vo-x"]["ATE (m)"] == "10.500" and set(ff) == {"vo-x"}
    assert [r["Run"] for r in tables["Visual odometry: mean over tartanair sequences (measured)"]] == [
        "vo-y",
        "vo-x",
    ]
    # without the per-sequence column, a run over two datasets gets no mean
    df.drop(columns=["dataset"]).to_parquet(res / "per_sequence.parquet", index=False)
    tables = parse_md_tables(
        (build_site([res], tmp_path / "site", plots=False).parent / "leaderboard.md").read_text()
    )
    mixed = {
        r["Run"]: r for r in tables["Visual odometry: mean over finnforest,tartanair sequences (measured)"]
    }
    assert (
        mixed["vo-x"]["ATE (m)"] == "—" and mixed["vo-x"]["Interval"] == "none: sequences of several datasets"
    )


def test_old_summary_schema_and_no_per_pair(site):
    """The module fixture is written in the schema before intervals, without per_pair.parquet."""
    rows = {
        r["Run"]: r
        for r in _md(site)["TartanAir: relative pose"]
        if r.get("Source", "measured") == "measured"
    }
    assert not any("[" in r["AUC@10°"] for r in rows.values())
    assert {r["vs best (AUC@10°)"] for r in rows.values()} == {"not compared (no per-pair table)"}


def test_plots_draw_the_intervals(ci_site, tmp_path):
    """The same results without interval columns give different AUC plots (the bars and bands)."""
    from forestbench.leaderboard import build_site

    site, summary, _ = ci_site
    res = tmp_path / "res"
    res.mkdir()
    for name in ("runs", "per_pair", "per_sequence"):
        pd.read_parquet(site.parent / "results" / f"{name}.parquet").to_parquet(res / f"{name}.parquet")
    summary.drop(columns=["ci_low", "ci_high", "ci_method"]).to_parquet(res / "summary.parquet")
    bare = build_site([res], tmp_path / "site").parent
    for name in (
        "auc_vs_keypoints_tartanair.png",
        "auc_vs_threshold_tartanair.png",
        "precision_vs_threshold_tartanair.png",
    ):
        assert (site / "plots" / name).read_bytes() != (bare / "plots" / name).read_bytes(), name


def test_plot_style_one_colour_per_method_one_line_style_per_budget():
    from forestbench.leaderboard.plots import Style, device_class, method_key

    style = Style()
    assert (
        method_key("SuperPoint + LightGlue") == method_key("superpoint-lightglue") == "superpoint-lightglue"
    )
    first = style.colour("sift-nn")
    assert (
        style.colour("orb-nn") != first and style.colour("SIFT-NN") == first
    )  # one colour, whatever the plot
    assert style.linestyle(512) == style.linestyle(512.0) != style.linestyle(1024)
    assert style.linestyle(-1) == "-" and style.linestyle(None) == "-"  # no cap: solid
    assert [
        device_class(d)
        for d in ("cpu", "cuda:0 (NVIDIA H100)", "GTX 1080", "RTX 3080 laptop", "", None, "not stated")
    ] == ["CPU", "GPU", "GPU", "GPU", "unknown", "unknown", "unknown"]


def test_numbers_fractions_times_and_counts():
    from forestbench.leaderboard.tables import fmt_interval, fmt_metric, plain

    assert fmt_metric("pose_auc@10deg", 0.73314).text == "0.733"
    assert fmt_interval("pose_auc@10deg", 0.612, 0.55, 0.6666).text == "0.612 [0.550, 0.667]"
    assert [fmt_metric("median_time_per_pair_ms", v).text for v in (5.254, 88.04, 11234.4)] == [
        "5.25",
        "88.0",
        "11234",
    ]
    assert fmt_metric("mean_n_matches", 321.6).text == "322"
    assert (plain(68.0), plain(0.0), plain(0.5), plain("x"), plain(float("nan"))) == (
        "68",
        "0",
        "0.5",
        "x",
        "—",
    )


def test_run_summary_prints_the_page_formats(capsys):
    """`forestbench run`'s summary table: fractions with 3 decimals, counts as integers, plain times."""
    from types import SimpleNamespace

    from forestbench.cli.run import _print_summary

    values = {
        "pose_auc@5deg": 0.6121,
        "pose_auc@10deg": 0.73314,
        "pose_auc@20deg": 0.8,
        "mean_n_kpts": 1011.4,
        "mean_n_matches": 321.6,
        "inlier_pct": 44.44,
        "median_time_per_pair_ms": 11234.4,
    }
    summary = pd.DataFrame(
        {"run_id": "r", "group": "all", "metric": list(values), "value": list(values.values()), "n": 68}
    )
    plan = SimpleNamespace(
        baseline="sift-nn",
        pairset_path=Path("ps.h5"),
        pair_indices=range(68),
        out_dir="out",
        conf={"max_keypoints": 1024},
        estimator="poselib",
    )
    export = SimpleNamespace(frames_computed=1, pairs_computed=2, frames_cached=3, pairs_cached=4)
    _print_summary(SimpleNamespace(summary=summary, run_id="r", plan=plan, export=export, reused=False))
    header, row = capsys.readouterr().out.splitlines()[1:3]
    assert dict(zip(header.split()[-7:], row.split()[-7:])) == {
        "pose_auc@5deg": "0.612",
        "pose_auc@10deg": "0.733",
        "pose_auc@20deg": "0.800",
        "mean_n_kpts": "1011",
        "mean_n_matches": "322",
        "inlier_pct": "44.4",
        "median_time_per_pair_ms": "11234",
    }
    assert row.split()[:6] == ["r", "sift-nn", "ps.h5", "1024", "poselib", "68"]


def test_pair_set_lines_notes_and_commands_are_escaped(tmp_path):
    """Trajectory names, pair-set paths and variant values reach the pair-set line, the note and the
    command: all of them stay text."""
    from forestbench.leaderboard import build_site

    res = write_results(
        tmp_path / "res",
        runs=RUNS[:2],
        summary={k: SUMMARY[k] for k in ("r-sift-1024", "r-aliked-512")},
        per_sequence=(),
        trajectories=False,
    )
    runs = pd.read_parquet(res / "runs.parquet")
    runs["pairset"] = f"/data/{EVIL}.h5"
    runs.loc[runs["run_id"] == "r-sift-1024", "config_json"] = json.dumps(
        {"max_keypoints": 1024, "contrast_threshold": EVIL}
    )
    # a second sift-nn run without that value: a label names what differs between runs of a baseline
    runs.loc[runs["run_id"] == "r-aliked-512", "baseline"] = "sift-nn"
    runs.to_parquet(res / "runs.parquet", index=False)
    s = pd.read_parquet(res / "summary.parquet")
    s.loc[s["group"] == GROUP, "group"] = f"{EVIL}/Easy/P000"
    s.to_parquet(res / "summary.parquet", index=False)
    site = build_site([res], tmp_path / "site").parent
    text = (site / "index.html").read_text(encoding="utf-8")
    assert EVIL not in text and text.count("<script>") == 1
    assert html.escape(f"{EVIL}/Easy/P000") in text  # the trajectory, named in the pair-set line
    assert html.escape(f"sift-nn (contrast_threshold={EVIL})") in text  # the variant label
    assert html.escape(f"--set 'contrast_threshold={EVIL}'") in text  # shell-quoted, then escaped
    md = (site / "leaderboard.md").read_text(encoding="utf-8")
    assert EVIL not in md
