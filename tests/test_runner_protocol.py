"""Runs follow the protocol of their pair set: its threshold and budget are the defaults, an explicit value
wins and is recorded, and runs.parquet carries the pair set's protocol columns."""

from __future__ import annotations

import logging
import math

import pytest

from forestbench.cli import main
from forestbench.loaders.protocol_pairsets import build_protocol_pairset
from forestbench.protocols import RUN_COLUMNS, TEST_FRAMES_ENV, load_protocol
from forestbench.run import plan_run, run_benchmark
from forestbench.run.results import read_results

from protocol_trees import write_tartanair_tree

#: A protocol whose threshold and budgets differ from every built-in default (0.5 px on TartanAir,
#: 2048 keypoints, ForestGlue 512), so a run can only have them from the protocol.
MINI = """\
name = "mini"
version = "3"
dataset = "tartanair"
task = "matching"
title = "two trajectories, both cameras"
source = "tests/test_runner_protocol.py"
cameras = ["left", "right"]
pairing = "consecutive"
ransac_th_px = 0.75
max_keypoints = 300
[max_keypoints_by_baseline]
orb-nn = 150
[trajectories]
"forest/Easy/P000" = 3
"forest/Hard/P001" = 3
"""


@pytest.fixture(scope="module")
def mini_pairset(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("mini")
    (tmp / "mini.toml").write_text(MINI)
    protocol = load_protocol(tmp / "mini.toml")
    root = write_tartanair_tree(tmp / "data", protocol, images="forest", size_wh=(96, 72))
    return build_protocol_pairset(root, tmp / "mini.h5", protocol, progress=False), protocol


@pytest.fixture(autouse=True)
def _no_test_cut(monkeypatch):
    monkeypatch.delenv(TEST_FRAMES_ENV, raising=False)


def test_the_protocol_gives_the_defaults_and_explicit_values_win(mini_pairset, tmp_path, caplog):
    path, _ = mini_pairset
    plan = plan_run(path, "sift-nn", out_dir=tmp_path)
    assert plan.ransac_th_px == 0.75 and plan.conf["max_keypoints"] == 300
    assert plan_run(path, "orb-nn", out_dir=tmp_path).conf["max_keypoints"] == 150
    with caplog.at_level(logging.WARNING, logger="forestbench.run.plan"):
        plan = plan_run(path, "sift-nn", {"max_keypoints": 64}, ransac_th=2.0, out_dir=tmp_path)
    assert plan.ransac_th_px == 2.0 and plan.conf["max_keypoints"] == 64
    text = " ".join(r.getMessage() for r in caplog.records)
    assert "keypoint budget 64 instead of protocol mini's 300" in text
    assert "RANSAC threshold 2.0 instead of protocol mini's 0.75" in text


def test_a_matrix_takes_the_protocol_defaults_where_it_sets_none(mini_pairset, tmp_path):
    """A matrix without max_keypoints / ransac_th_px runs each baseline at its protocol budget and
    threshold; a [conf.<baseline>] budget or a matrix threshold wins (configs/paper.toml sets budgets)."""
    from forestbench.run.matrix import plan_cells, validate_matrix

    path, _ = mini_pairset
    table = {"pairsets": [str(path)], "baselines": ["sift-nn", "orb-nn"], "estimators": ["poselib"]}
    plans = plan_cells(validate_matrix({"matrix": table}, tmp_path / "m.toml"), tmp_path / "out")
    assert [(p.baseline, p.conf["max_keypoints"], p.ransac_th_px) for p in plans] == [
        ("sift-nn", 300, 0.75),
        ("orb-nn", 150, 0.75),
    ]
    given = {"matrix": {**table, "ransac_th_px": 1.25}, "conf": {"orb-nn": {"max_keypoints": [64, 150]}}}
    plans = plan_cells(validate_matrix(given, tmp_path / "m.toml"), tmp_path / "out")
    assert [(p.baseline, p.conf["max_keypoints"], p.ransac_th_px) for p in plans] == [
        ("sift-nn", 300, 1.25),
        ("orb-nn", 64, 1.25),
        ("orb-nn", 150, 1.25),
    ]


def test_runs_record_the_protocol_columns(mini_pairset, tmp_path, capsys):
    path, protocol = mini_pairset
    out = tmp_path / "res"
    run_benchmark(path, "sift-nn", out_dir=out, progress=False)
    args = ["-q", "run", "--pairset", str(path), "--baseline", "orb-nn", "--out", str(out), "--no-progress"]
    assert main([*args, "--ransac-th", "1.5", "--max-keypoints", "100"]) == 0
    capsys.readouterr()
    runs = read_results(out)["runs"].set_index("baseline")
    assert runs.loc["sift-nn", "ransac_th_px"] == 0.75 and runs.loc["sift-nn", "max_keypoints"] == 300
    assert runs.loc["orb-nn", "ransac_th_px"] == 1.5 and runs.loc["orb-nn", "max_keypoints"] == 100
    for baseline in ("sift-nn", "orb-nn"):
        row = runs.loc[baseline]
        assert row["protocol"] == "mini" and row["protocol_version"] == "3"
        assert row["protocol_hash"] == protocol.protocol_hash() and row["protocol_coverage"] == 1.0
    per_pair = read_results(out)["per_pair"]
    assert set(per_pair["group"]) == set(protocol.camera_trajectories())


def test_a_pair_set_without_a_protocol_gives_empty_columns(tmp_path):
    from helpers import build_synth_pairset

    path = build_synth_pairset(tmp_path, frames=3, dynamic=False)
    plan = plan_run(path, "orb-nn", out_dir=tmp_path)
    assert plan.ransac_th_px == 0.5 and plan.conf["max_keypoints"] == 2048  # the dataset's and the default
    run_benchmark(path, "orb-nn", {"max_keypoints": 64}, out_dir=tmp_path / "res", progress=False)
    row = read_results(tmp_path / "res")["runs"].iloc[0]
    assert [row[c] for c in RUN_COLUMNS[:3]] == ["", "", ""] and math.isnan(row["protocol_coverage"])
