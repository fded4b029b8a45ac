"""Refining the official ALIKED LightGlue on forest pose pairs (forestbench/train/forestglue/refine.py,
pose_pairs.py, forestbench/run/refine_eval.py). Tiny data: one synthetic trajectory of 4 frames at
160x120, 64 keypoints; the matcher file is random weights in the official layout (aliked_lightglue.pth
is not obtainable in CI), ALIKED-n16 the bundled real one."""

from __future__ import annotations

import shutil

import numpy as np
import pandas as pd
import pytest
import torch

from forestbench.core.errors import CacheExistsError, ConfigError

CONFIG = (
    __import__("pathlib").Path(__file__).resolve().parents[1] / "configs" / "train" / "forestglue_refine.toml"
)
KPTS = 64
#: Inference options of both methods of the lr-0 test: full depth/width and every mutual match, so
#: that random weights still give matches to compare.
OPTIONS = {"depth_confidence": -1.0, "width_confidence": -1.0, "filter_threshold": 0.0}


@pytest.fixture(scope="module")
def weights(tmp_path_factory, aliked_weights_dir):
    from forestbench.baselines import lightglue

    d = tmp_path_factory.mktemp("weights")
    shutil.copy(aliked_weights_dir / "aliked-n16.pth", d / "aliked-n16.pth")
    lightglue.save_random_weights(d / "aliked_lightglue.pth", "aliked", seed=3)
    return d


@pytest.fixture(scope="module")
def pairset(tmp_path_factory):
    from forestbench.loaders.synthetic import generate
    from forestbench.loaders.tartanair import build_tartanair_pairset

    root = tmp_path_factory.mktemp("refine_data")
    generate(
        root / "frames", sequences=1, frames=4, width=160, height=120, seed=5, env="synth_s5", progress=False
    )
    return build_tartanair_pairset(root / "frames", root / "train.h5", max_gap=2, progress=False)


def _conf(weights, pairset, steps=4, eval_every=2, warmup_steps=2, **refine):
    from forestbench.train.forestglue import refine as rf

    over = {
        "train": {
            "weights_dir": str(weights),
            "progress": False,
            "batch_size": 2,
            "lr": 1e-4,
            "num_threads": 1,
            "steps": steps,
            "eval_every": eval_every,
            "warmup_steps": warmup_steps,
        },
        "data": {
            "pairset": str(pairset),
            "val_pairset": str(pairset),
            "max_val_pairs": 2,
            "homography": {"patch_wh": [128, 96]},
        },
        "extractor": {"max_keypoints": KPTS},
        "refine": {
            "train_layers": 2,
            "n_homography": 2,
            **refine,
        },
    }
    return rf.load_config(CONFIG, over)


def _steps(res) -> int:
    return int(res["metrics"]["step"].iloc[-1])


def test_resume_is_bit_identical(weights, pairset, tmp_path):
    """4 steps in one go == 2 steps, stop, resume for 2 more: every weight and metric equal (same
    process and machine). Covers the L2-SP penalty, homography mixing, the frozen-layer cache and the
    per-step warm-up."""
    from forestbench.baselines.lightglue import v01_to_kornia
    from forestbench.baselines.weights import safe_torch_load
    from forestbench.train.forestglue import refine as rf

    kw = dict(l2_init=1e-2, mix_homography=0.5)
    conf = _conf(weights, pairset, **kw)
    conf["data"]["cache_dir"] = str(tmp_path / "cache")
    whole = rf.train(conf, tmp_path / "whole")
    conf2 = _conf(weights, pairset, **{**kw, "steps": 2})
    conf2["data"]["cache_dir"] = str(tmp_path / "cache")
    first = rf.train(conf2, tmp_path / "split")
    assert _steps(first) == 2
    # the warm-up is applied per step: step 1 of a 2-step warm-up runs at the full lr (epoch-level: lr / 2)
    opt = safe_torch_load(tmp_path / "split" / "resume.pt")["optimizer"]
    assert opt["param_groups"][0]["lr"] == pytest.approx(1e-4)
    with pytest.raises(CacheExistsError, match="--resume"):
        rf.train(conf, tmp_path / "split")
    resumed = rf.train(conf, tmp_path / "split", resume=True)
    assert _steps(resumed) == _steps(whole) == 4
    a = safe_torch_load(tmp_path / "whole" / "last.pt")["matcher"]["state_dict"]
    b = safe_torch_load(tmp_path / "split" / "last.pt")["matcher"]["state_dict"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    init = v01_to_kornia(safe_torch_load(weights / "aliked_lightglue.pth"))
    assert [k for k in init if not torch.equal(init[k], a[k])], (
        "training must change weights (else this cannot fail)"
    )
    ck = safe_torch_load(tmp_path / "whole" / "last.pt")
    assert ck["train"]["data"]["depth"]["trajectories"] == ["synth_s5/Easy/P000"]
    assert ck["train"]["data"]["homography"]["n_pairs"] == 2 and ck["train"]["recipe"]["l2_init"] == 1e-2
    assert ck["train"]["init"] == "official:aliked_lightglue.pth"
    assert len(ck["train"]["init_record"]["init_sha256"]) == 64
    cols = ["step", "train_total", "train_main", "train_l2", "val_loss", "drift"]
    pd.testing.assert_frame_equal(whole["metrics"][cols], resumed["metrics"][cols])
    assert (whole["metrics"]["train_l2"] > 0).all() and (whole["metrics"]["drift"] > 0).all()
    assert (tmp_path / "whole" / "initial_validation.json").exists()
    with pytest.raises(ConfigError, match="another config"):
        rf.train(_conf(weights, pairset, l2_init=0.5, mix_homography=0.5), tmp_path / "split", resume=True)


def test_frozen_layers_keep_the_official_weights(weights, pairset, tmp_path):
    """train_layers = 2 of 9: the first 7 layers (and input projection, encoding) are bit-identical after
    training."""
    from forestbench.baselines.lightglue import v01_to_kornia
    from forestbench.baselines.weights import safe_torch_load
    from forestbench.train.forestglue import refine as rf

    res = rf.train(_conf(weights, pairset, steps=2), tmp_path / "run")
    st = safe_torch_load(tmp_path / "run" / "last.pt")["matcher"]["state_dict"]
    off = v01_to_kornia(safe_torch_load(weights / "aliked_lightglue.pth"))
    same = [k for k in off if torch.equal(off[k], st[k])]
    changed = [k for k in off if not torch.equal(off[k], st[k])]
    assert (
        all(
            k.startswith(
                (
                    "transformers.7",
                    "transformers.8",
                    "log_assignment.7",
                    "log_assignment.8",
                    "token_confidence.7",
                )
            )
            for k in changed
        )
        and changed
    )
    assert any(k.startswith("transformers.0.") for k in same) and _steps(res) == 2


def test_time_limit_counts_training_only(weights, pairset, tmp_path, monkeypatch, training_clock):
    """The loop's training clock (what time_limit_s compares with) leaves out the extraction in prepare:
    each extraction advances the clock by 1000 s (conftest.TrainingClock) instead of taking time."""
    from forestbench.train.forestglue import extractor
    from forestbench.train.forestglue import refine as rf

    real_call = extractor.FrozenExtractor.__call__
    calls = []

    def slow_call(self, view):
        calls.append(view.name)
        training_clock.advance(1000)
        return real_call(self, view)

    monkeypatch.setattr(extractor.FrozenExtractor, "__call__", slow_call)
    conf = _conf(weights, pairset, steps=2, eval_every=1, train_layers=1)
    res = rf.train(conf, tmp_path / "run")
    assert _steps(res) == 2 and len(calls) == 4  # 4 frames, each extracted once
    # counted, time_s would be >= 4000 s; training itself takes seconds
    assert res["metrics"]["time_s"].iloc[-1] < 1000


def test_time_limit_stops_training(weights, pairset, tmp_path):
    from forestbench.train.forestglue import refine as rf

    conf = _conf(weights, pairset, steps=50, eval_every=1, train_layers=1)
    conf["train"]["time_limit_s"] = 1e-6
    res = rf.train(conf, tmp_path / "run")
    assert _steps(res) == 1 and (tmp_path / "run" / "last.pt").exists()


def test_config_errors(weights, pairset, tmp_path):
    from forestbench.train.forestglue import refine as rf

    with pytest.raises(ConfigError, match="mix_homography must be in"):
        _conf(weights, pairset, mix_homography=1.5)
    with pytest.raises(ConfigError, match="unknown|refine.warmup"):
        _conf(weights, pairset, warmup=3)
    conf = _conf(weights, pairset, train_layers=12)
    with pytest.raises(ConfigError, match="train_layers must be in 1..9"):
        rf.train(conf, tmp_path / "run")
    from forestbench.train.ddp import Dist

    with pytest.raises(ConfigError, match="one process"):  # the frozen layers' outputs live in its memory
        rf.RefineTask(_conf(weights, pairset)).build(Dist(rank=0, world_size=2))


def test_lr0_refinement_reproduces_the_official_per_pair_table(weights, pairset, tmp_path, monkeypatch):
    """A refinement with lr 0, benchmarked as the forestglue baseline, gives exactly aliked-lightglue's
    per-pair table (same machine, same process): the pipeline adds nothing of its own."""
    from forestbench.run import refine_eval as ev
    from forestbench.train.forestglue import refine as rf

    monkeypatch.setenv("FORESTBENCH_WEIGHTS", str(weights))
    conf = _conf(weights, pairset, steps=2)
    conf["train"]["lr"] = 0.0
    res = rf.train(conf, tmp_path / "run")
    runs = {
        k: (b, {**c, **OPTIONS})
        for k, (b, c) in ev.methods(res["best"], refined_kpts=KPTS, official_kpts=(KPTS,)).items()
    }
    pp = ev.run_methods(pairset, runs, tmp_path / "results")
    a, b = (
        pp[k].sort_values("pair_idx").reset_index(drop=True) for k in (f"refined@{KPTS}", f"official@{KPTS}")
    )
    timing = ["run_id", "extract_ms", "match_ms", "estimate_ms"]
    assert (a["n_matches"] > 0).any(), "no matches: the comparison would be empty"
    pd.testing.assert_frame_equal(a.drop(columns=timing), b.drop(columns=timing))
    t = ev.paired_table(pp, f"refined@{KPTS}", f"official@{KPTS}", "all")
    assert (t["diff"].fillna(0) == 0).all()
    # the leaderboard shows both runs on the same pairs, with the paired "vs best" comparison
    from forestbench.leaderboard.markdown import render_table
    from forestbench.leaderboard.results import load_results
    from forestbench.leaderboard.tables import build_tables

    tables = build_tables(load_results([tmp_path / "results"]), [])
    pose = next(t for t in tables if any(c.key == "vs_best" for c in t.columns))
    text = render_table(pose)
    assert "forestglue" in text and "aliked-lightglue" in text
    cells = [r.cells["vs_best"].text for r in pose.rows if "vs_best" in r.cells]
    assert len(cells) == 2 and "best" in cells and any(c.startswith("≈ +0.000") for c in cells), cells


def test_pose_pairs_refuse_shared_forests():
    from forestbench.loaders import pose_pairs

    with pytest.raises(ConfigError, match="heldout_seed = 10 is also a training seed"):
        pose_pairs.load_conf({"train_seeds": [10], "heldout_seed": 10})
    with pytest.raises(ConfigError, match="both 7"):
        pose_pairs.load_conf({"train_seeds": [1], "val_seed": 7, "heldout_seed": 7})
    with pytest.raises(ConfigError, match="unknown"):
        pose_pairs.render("/nonexistent", pose_pairs.load_conf({"presets": ["medium"]}), "train")


def test_lr_warmup_and_moved_keys(weights, pairset):
    from forestbench.train import loop
    from forestbench.train.forestglue import refine as rf

    plan = loop.step_schedule(_conf(weights, pairset, warmup_steps=4)["train"])
    assert [1e-4 * plan.lr_factor(s) for s in range(6)] == pytest.approx(
        [2.5e-5, 5e-5, 7.5e-5, 1e-4, 1e-4, 1e-4]
    )
    assert loop.step_schedule(_conf(weights, pairset, warmup_steps=0)["train"]).lr_factor(0) == 1.0
    with pytest.raises(ConfigError, match=r"key 'refine.steps' moved to \[train\] steps"):
        rf.load_config(CONFIG, {"refine": {"steps": 4}})
    with pytest.raises(ConfigError, match="'train.epochs' is not a refinement key"):
        rf.load_config(CONFIG, {"train": {"epochs": 3}})


def _per_pair(values: dict, groups, errors=None):
    n = len(groups)
    df = pd.DataFrame({"pair_idx": np.arange(n), "group": groups})
    for name, col, _ in __import__("forestbench.run.refine_eval", fromlist=["METRICS"]).METRICS:
        df[col] = values.get(col, np.zeros(n))
    return df


def test_paired_table_against_hand_values():
    """Differences of means / AUCs computed by hand; identical runs tie with interval [0, 0]."""
    from forestbench.run import refine_eval as ev

    g = np.array(["synth_s1/Easy/P000"] * 10 + ["synth_s1/Hard/P000"] * 10)
    err_a = np.r_[np.full(10, 1.0), np.full(10, 4.0)]
    err_b = np.r_[np.full(10, 2.0), np.full(10, np.inf)]
    prec_a = np.r_[np.full(10, 0.5), np.full(10, np.nan)]  # NaN: pairs without matches are left out
    a = _per_pair({"pose_err_deg": err_a, "epi_prec@1e-4": prec_a, "inlier_ratio": np.full(20, 0.6)}, g)
    b = _per_pair(
        {"pose_err_deg": err_b, "epi_prec@1e-4": np.full(20, 0.25), "inlier_ratio": np.full(20, 0.5)}, g
    )
    t = ev.paired_table({"A": a, "B": b}, "A", "B", "all")
    r = t.set_index("metric")
    assert r.loc["epi_prec@1e-4", "diff"] == pytest.approx(0.25)
    assert r.loc["inlier_pct", "diff"] == pytest.approx(10.0)
    # the AUC difference against the summary's own pose_auc (metrics/pose.py, tested against hand values)
    from forestbench.metrics.pose import pose_auc

    want = pose_auc(err_a, [10.0])["pose_auc@10deg"] - pose_auc(err_b, [10.0])["pose_auc@10deg"]
    assert r.loc["pose_auc@10deg", "diff"] == pytest.approx(want)
    assert r.loc["pose_auc@10deg", "ci_low"] - 1e-12 <= want <= r.loc["pose_auc@10deg", "ci_high"] + 1e-12
    same = ev.paired_table({"A": a, "B": a}, "A", "B", "all")
    assert (same["diff"] == 0).all() and (same["ci_low"].fillna(0) == 0).all()
    levels = ev.split_by_level({"A": a, "B": b})
    assert sorted(levels) == ["Easy", "Hard", "all"] and len(levels["Hard"]["A"]) == 10


def test_verdict_rule():
    from forestbench.run import refine_eval as ev

    def table(prec, prec_low, inl, auc2048_high):
        rows = []
        for a, b, m, d, lo, hi in (
            (ev.REFINED, ev.OFFICIAL_512, "epi_prec@1e-4", prec, prec_low, 1.0),
            (ev.REFINED, ev.OFFICIAL_512, "inlier_pct", inl, 0.0, 20.0),
            (ev.REFINED, ev.OFFICIAL_2048, "pose_auc@10deg", -0.05, -0.1, auc2048_high),
            (ev.REFINED, ev.OFFICIAL_512, "pose_auc@10deg", 0.01, -0.1, 0.1),
        ):
            rows.append({"split": "all", "a": a, "b": b, "metric": m, "diff": d, "ci_low": lo, "ci_high": hi})
        return pd.DataFrame(rows)

    real = pd.DataFrame(
        [
            {
                "split": "real:all",
                "a": ev.REFINED,
                "b": ev.OFFICIAL_512,
                "metric": "pose_auc@10deg",
                "diff": -0.01,
                "ci_low": -0.05,
                "ci_high": 0.03,
            }
        ]
    )
    assert ev.verdict(table(0.02, 0.001, 10.0, 0.01), real)["passed"]
    assert not ev.verdict(table(0.02, -0.001, 10.0, 0.01), real)["passed"]  # interval touches 0
    assert not ev.verdict(table(0.02, 0.001, 9.9, 0.01), real)["passed"]
    assert not ev.verdict(table(0.02, 0.001, 10.0, -0.001), real)["passed"]
    real.loc[0, "diff"] = -0.03
    v = ev.verdict(table(0.02, 0.001, 10.0, 0.01), real)
    assert not v["passed"] and v["checks"] == {
        "precision": True,
        "inliers": True,
        "auc_vs_2048": True,
        "real": False,
    }
    line = ev.verdict_line(v)
    assert line.startswith("precision_gain_1e-4=+0.0200 inlier_gain_pct=+10.00 ") and line.endswith(
        "verdict=FAIL"
    )


def test_cli_routes_to_the_refinement(tmp_path, capsys):
    """`forestbench train forestglue-refine` loads the refinement config (its [refine] checks run), trains."""
    from forestbench.cli import main as cli

    rc = cli(
        [
            "train",
            "forestglue-refine",
            "--config",
            str(CONFIG),
            "--out",
            str(tmp_path / "run"),
            "--set",
            "refine.mix_homography=2",
            "--set",
            "data.val_pairset=x.h5",
        ]
    )
    assert rc == 1 and "refine.mix_homography must be in [0, 1]" in capsys.readouterr().err
    assert cli(["train", "forestglue-refine", "--config", str(CONFIG), "--set", "data.pairset=x.h5"]) == 1
    assert "needs data.val_pairset" in capsys.readouterr().err


def test_pose_pairs_build_all_splits_forests(tmp_path):
    """Three splits from three forests, Easy and Hard each; a rerun keeps what is there; shared trajectories
    are refused."""
    from forestbench.loaders import PairSet, pose_pairs

    conf = {
        "train_seeds": [1],
        "val_seed": 2,
        "heldout_seed": 3,
        "frames": 3,
        "width": 96,
        "height": 72,
        "max_gap": 1,
    }
    paths = pose_pairs.build_all(tmp_path, conf)
    with PairSet.open(paths["heldout"]) as ps:
        assert ps.groups == ["synth_s3/Easy/P000", "synth_s3/Hard/P000"] and len(ps) == 4
    with PairSet.open(paths["train"]) as ps:
        assert ps.groups == ["synth_s1/Easy/P000", "synth_s1/Hard/P000"]
    stamp = paths["train"].stat().st_mtime_ns
    assert pose_pairs.build_all(tmp_path, conf) == paths and paths["train"].stat().st_mtime_ns == stamp
    with pytest.raises(ConfigError, match="share trajectories"):
        pose_pairs.check_disjoint({"train": paths["train"], "heldout": paths["train"]})
