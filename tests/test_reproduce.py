"""`forestbench reproduce paper` end to end at tiny size: the protocols' trees (3 frames per camera-trajectory
by the test-only cut, 64x48 synthetic forest), ALIKED + NN as the matrix (the paper's cheapest row whose
weights ship with forestbench), a 10-step ForestVO; the paper's tables with measured | reported |
difference, what could not run listed once, a rerun that computes nothing, and --plan."""

from __future__ import annotations

import csv
import io
import statistics
from pathlib import Path

import pandas as pd
import pytest

from forestbench.cli import main
from forestbench.core.errors import ConfigError, InputError
from forestbench.protocols import TEST_FRAMES_ENV, get_protocol
from forestbench.reproduce import PaperOptions, reproduce_paper
from forestbench.reproduce import paper as paper_mod

from protocol_trees import write_finnforest_tree, write_tartanair_tree

FRAMES = 3  # per camera-trajectory: 2 pairs each
pytestmark = pytest.mark.slow  # renders trees, trains a tiny ForestVO, runs the whole command


@pytest.fixture(scope="module")
def cut():
    mp = pytest.MonkeyPatch()
    mp.setenv(TEST_FRAMES_ENV, str(FRAMES))
    yield
    mp.undo()


def _forestvo_checkpoint(out: Path) -> Path:
    import torch

    from forestbench.train.forestvo import config as vo_config
    from forestbench.train.forestvo import task as vo_task

    torch.set_num_threads(1)
    conf = vo_config.load_config(
        None,
        {
            "model": {"d_model": 16, "num_heads": 2, "num_layers": 1, "ff_dim": 32, "coord_norm": "image"},
            "data": {"max_matches": 64, "synthetic": {"n_train": 64, "n_val": 16, "max_points": 96}},
            "train": {"steps": 4, "batch_size": 16, "eval_every": 4, "progress": False},
        },
    )
    vo_task.train(conf, out)
    return out / "last.pt"


@pytest.fixture(scope="module")
def data(tmp_path_factory, cut, aliked_weights_dir):
    root = tmp_path_factory.mktemp("reproduce")
    ta = write_tartanair_tree(root / "ta", "tartanair-forest-test", size_wh=(64, 48), images="forest")
    # the VO sequences (seasonsforest/Easy/P011 is in both protocols)
    write_tartanair_tree(
        ta,
        "tartanair-forest-vo",
        frames=FRAMES,
        size_wh=(64, 48),
        images="forest",
        omit=["seasonsforest/Easy/P011"],
    )
    write_finnforest_tree(root / "ff", size_wh=(64, 48))
    (root / "no-weights").mkdir()
    return {
        "root": root,
        "tartanair": ta,
        "finnforest": root / "ff",
        "weights": root / "no-weights",  # the package's ALIKED files only: SuperPoint and LoFTR are missing
        "forestvo": _forestvo_checkpoint(root / "fvo"),
    }


def _options(data, out: Path, **kw) -> PaperOptions:
    return PaperOptions(
        out=out,
        tartanair=data["tartanair"],
        finnforest=data["finnforest"],
        weights_dir=str(data["weights"]),
        forestvo=data["forestvo"],
        vo_matcher="sift-nn",
        baselines=("aliked-nn", "superpoint-lightglue"),
        progress=False,
        **kw,
    )


@pytest.fixture(scope="module")
def run(data, tmp_path_factory):
    out = tmp_path_factory.mktemp("paper") / "out"
    return out, reproduce_paper(_options(data, out))


def _csv(out: Path, stem: str) -> list[dict]:
    return list(csv.DictReader(io.StringIO((out / "tables" / f"{stem}.csv").read_text())))


def test_every_table_is_written_in_the_papers_shape(run):
    out, report = run
    assert sorted(p.name for p in report.tables) == sorted(
        f"table-{n}{s}" for n in ("I", "II", "III", "IV", "V", "VI", "VII") for s in (".md", ".csv")
    )
    rows = _csv(out, "table-I")
    assert [(r["Extractor"], r["Matcher"]) for r in rows] == [
        ("SuperPoint", "LightGlue"),
        ("SuperPoint", "SuperGlue"),
        ("SuperPoint", "LoFTR"),
        ("ALIKED", "NN"),
        ("SIFT", "LoFTR"),
        ("DISK", "NN"),
    ]
    assert (out / "site" / "paper.html").is_file() and (out / "site" / "index.html").is_file()


def test_measured_reported_and_difference(run):
    out, _ = run
    summary = pd.read_parquet(out / "results" / "summary.parquet")
    runs = pd.read_parquet(out / "results" / "runs.parquet")
    aliked = next(r for r in _csv(out, "table-I") if r["Extractor"] == "ALIKED")
    run_id = aliked["runs"]
    info = runs.set_index("run_id").loc[run_id]
    assert info["baseline"] == "aliked-nn" and info["protocol"] == "tartanair-forest-test"
    assert int(info["max_keypoints"]) == 2048 and float(info["ransac_th_px"]) == 0.5
    want = summary.query("run_id == @run_id and group == 'all'").set_index("metric")["value"]
    for label, metric, reported in (
        ("AUC@10°", "pose_auc@10deg", "0.865"),
        ("Time (ms)", "median_time_per_pair_ms", "411"),
    ):
        assert float(aliked[f"{label} measured"]) == pytest.approx(float(want[metric]), abs=1e-12)
        assert aliked[f"{label} reported"] == reported
        assert float(aliked[f"{label} difference"]) == pytest.approx(float(want[metric]) - float(reported))
    md = (out / "tables" / "table-I.md").read_text()
    p = get_protocol("tartanair-forest-test")
    assert f"protocol tartanair-forest-test v{p.version} (hash {p.protocol_hash()[:12]}; coverage full" in md
    assert "| SuperPoint | LightGlue | — \\| 1106 \\| — |" in md


def test_what_cannot_run_is_listed_once_with_its_files(run):
    out, report = run
    sp = [line for line in report.not_run if line.startswith("superpoint-lightglue")]
    assert len(sp) == 1 and "superpoint_v1.pth" in sp[0] and "superpoint_lightglue.pth" in sp[0]
    readme = (out / "tables" / "README.md").read_text()
    assert readme.count("superpoint-lightglue: not run") == 1
    assert "--forestglue ROW=CKPT" in readme


def test_vo_tables_from_the_vo_protocols(run):
    out, _ = run
    per_seq = pd.read_parquet(out / "results" / "per_sequence.parquet")
    runs = pd.read_parquet(out / "results" / "runs.parquet").set_index("run_id")
    fvo = [
        r
        for r in runs.index
        if runs.loc[r, "method"] == "forestvo" and runs.loc[r, "protocol"] == "tartanair-forest-vo"
    ]
    assert len(fvo) == 1
    for protocol in ("tartanair-forest-vo", "tartanair-forest-vo200"):  # geometric VO beside ForestVO
        (geo,) = [
            r
            for r in runs.index
            if (runs.loc[r, "method"], runs.loc[r, "protocol"]) == ("geometric", protocol)
        ]
        assert len(per_seq[per_seq["run_id"] == geo]) == 6, protocol
    ate = per_seq[per_seq["run_id"] == fvo[0]]["ate_m"]
    assert len(ate) == 6
    (row,) = _csv(out, "table-VII")
    assert float(row["Ours (ForestVO) measured"]) == pytest.approx(statistics.mean(ate))
    assert row["ORB-SLAM measured"] == "" and row["ORB-SLAM reported"] == "5.06"
    six = _csv(out, "table-VI")
    assert all(r["ForestVO ATE (m) measured"] for r in six) and not any(
        r["DSO ATE (m) measured"] for r in six
    )
    assert all(r["rpe_score Δt (m) measured"] for r in _csv(out, "table-V"))


def test_a_rerun_computes_nothing(run, data):
    out, _ = run
    watched = [out / "results" / "per_pair.parquet", *sorted((out / "results" / "vo").rglob("*.txt"))]
    watched += sorted((out / "results" / "cache").rglob("*.h5")) + sorted((out / "pairsets").glob("*.h5"))
    before = {p: p.stat().st_mtime_ns for p in watched}
    tables = {p.name: p.read_text() for p in (out / "tables").glob("*.csv")}
    report = reproduce_paper(_options(data, out))
    assert {p: p.stat().st_mtime_ns for p in watched} == before
    assert {p.name: p.read_text() for p in (out / "tables").glob("*.csv")} == tables
    assert len(report.run_ids) >= 4


def test_plan_counts_and_estimates_from_stored_runs(run, data, capsys):
    out, _ = run
    argv = [
        "reproduce",
        "paper",
        "--tartanair",
        str(data["tartanair"]),
        "--finnforest",
        str(data["finnforest"]),
    ]
    assert (
        main(
            [
                *argv,
                "--out",
                str(out),
                "--forestvo",
                str(data["forestvo"]),
                "--vo-matcher",
                "sift-nn",
                "--plan",
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    v = get_protocol("tartanair-forest-test").version
    line = f"tartanair-forest-test v{v}: 14 camera-trajectories, 42 frames, 28 of 28 pairs (100.0%)"
    assert f"{line} (pair set built)" in text
    assert "finnforest-paper" in text and "9 frames, 6 of 6 pairs" in text
    aliked = next(
        line for line in text.splitlines() if "aliked-nn" in line and "tartanair-forest-test" in line
    )
    assert "ms per pair, from run" in aliked
    assert "superpoint-lightglue" in text and "time unknown" in text
    assert "frames/s, from run" in text  # the VO runs' speed
    assert "Estimated CPU time" in text


def test_plan_names_what_the_download_lacks(data, tmp_path, capsys, cut):
    ta = write_tartanair_tree(
        tmp_path / "ta",
        "tartanair-forest-test",
        omit=["seasonsforest/Hard/P004", "seasonsforest/Easy/P007/right"],
    )
    assert main(["reproduce", "paper", "--tartanair", str(ta), "--out", str(tmp_path / "o"), "--plan"]) == 0
    text = capsys.readouterr().out
    assert (
        "seasonsforest/Hard/P004 (the whole trajectory)" in text and "seasonsforest/Easy/P007/right" in text
    )
    assert "refused without --allow-partial" in text
    assert not (tmp_path / "o").exists()  # --plan computes and writes nothing


def test_bad_options_are_refused_before_any_work(tmp_path):
    with pytest.raises(ConfigError, match="needs --tartanair ROOT and/or --finnforest ROOT"):
        reproduce_paper(PaperOptions(out=tmp_path / "o"))
    with pytest.raises(ConfigError, match=r"unknown paper rows \['lightglue-fine'\]"):
        reproduce_paper(
            PaperOptions(out=tmp_path / "o", tartanair=tmp_path, forestglue={"lightglue-fine": tmp_path})
        )
    with pytest.raises(InputError, match="--forestvo: checkpoint not found"):
        reproduce_paper(PaperOptions(out=tmp_path / "o", tartanair=tmp_path, forestvo=tmp_path / "x.pt"))
    assert main(["reproduce", "paper", "--out", str(tmp_path / "o"), "--forestglue", "nope"]) == 1
    assert not (tmp_path / "o").exists()


def test_engine_ray_passes_through(monkeypatch, tmp_path):
    seen = {}

    class Report:
        run_ids = ["r1"]

    def fake(matrix, out_dir, **kw):
        seen.update(matrix=matrix, out_dir=out_dir, **kw)
        return Report()

    monkeypatch.setattr(paper_mod, "run_matrix_ray", fake)
    args = main.__globals__["build_parser"]().parse_args(
        [
            "reproduce",
            "paper",
            "--tartanair",
            str(tmp_path),
            "--out",
            str(tmp_path / "o"),
            "--engine",
            "ray",
            "--address",
            "auto",
            "--cpus-per-task",
            "2",
        ]
    )
    from forestbench.cli.reproduce import options

    opts = options(args)
    assert opts.plots is True
    no_plots = main.__globals__["build_parser"]().parse_args(
        ["reproduce", "paper", "--tartanair", str(tmp_path), "--out", str(tmp_path / "o"), "--no-plots"]
    )
    assert options(no_plots).plots is False
    cell = paper_mod.MatchingCell({"pairsets": [], "baselines": ["sift-nn"]})
    assert paper_mod.run_cell(opts, cell) == ["r1"]
    assert seen["options"].address == "auto" and seen["options"].cpus_per_task == 2
    assert seen["out_dir"] == tmp_path / "o" / "results"


def test_a_bundle_of_the_reproduction_rebuilds_its_page(run, tmp_path):
    out, _ = run
    bundle = tmp_path / "paper.zip"
    assert (
        main(["bundle", str(out / "results"), "--protocol", "tartanair-forest-test", "--out", str(bundle)])
        == 0
    )
    assert main(["leaderboard", "build", str(bundle), "--out", str(tmp_path / "site"), "--no-plots"]) == 0
    mine = (out / "site" / "data" / "table-I.csv").read_text()
    assert (tmp_path / "site" / "data" / "table-I.csv").read_text() == mine
    aliked = next(r for r in _csv(out, "table-I") if r["Extractor"] == "ALIKED")
    assert aliked["AUC@10° measured"]


def test_a_partial_download_is_refused_or_labelled_and_rebuilt_once_complete(
    cut, aliked_weights_dir, tmp_path
):
    missing = "seasonsforest/Hard/P004"
    ta = write_tartanair_tree(tmp_path / "ta", "tartanair-forest-test", size_wh=(32, 24), omit=[missing])
    # three site builds, none of them looked at: without plots (the module's `run` draws them)
    opts = PaperOptions(
        out=tmp_path / "out", tartanair=ta, baselines=("aliked-nn",), progress=False, plots=False
    )
    with pytest.raises(InputError, match=rf"lacks part of protocol tartanair-forest-test .*{missing}"):
        reproduce_paper(opts)
    opts.allow_partial = True
    reproduce_paper(opts)
    aliked = next(r for r in _csv(opts.out, "table-I") if r["Extractor"] == "ALIKED")
    assert aliked["AUC@10° measured"] and aliked["AUC@10° reported"] == "0.865"
    assert aliked["AUC@10° difference"] == ""  # 24 of the protocol's 28 pairs: not the paper's pairs
    md = (opts.out / "tables" / "table-I.md").read_text()
    assert "coverage partial, 85.7 % of its pairs" in md and "— (partial pair set)" in md
    # the download completed: the pair set is built again, and the full run fills the table
    write_tartanair_tree(tmp_path / "rest", "tartanair-forest-test", size_wh=(32, 24))
    (tmp_path / "rest" / missing).rename(ta / missing)
    reproduce_paper(opts)
    aliked = next(r for r in _csv(opts.out, "table-I") if r["Extractor"] == "ALIKED")
    assert float(aliked["AUC@10° difference"]) == pytest.approx(float(aliked["AUC@10° measured"]) - 0.865)
    assert "--no-plots" in (opts.out / "site" / "index.html").read_text()
    assert not (opts.out / "site" / "plots").exists() or not any((opts.out / "site" / "plots").rglob("*"))


def test_the_site_sets_the_papers_rows_beside_the_protocol_runs(run):
    from test_leaderboard import parse_md_tables

    out, _ = run
    tables = parse_md_tables((out / "site" / "leaderboard.md").read_text())
    for title, paper in (("TartanAir: relative pose", "Table I"), ("FinnForest: relative pose", "Table III")):
        sources = {r["Source"] for r in tables[title]}
        assert "measured" in sources and f"reported in the paper ({paper})" in sources, title
    assert not any("(paper, protocol" in t for t in tables)  # no reported-only matching table left
    rpe = tables["Visual odometry: per-sequence RPE and kitti_score"]
    assert "reported in the paper (Table V)" in {r["Source"] for r in rpe}
