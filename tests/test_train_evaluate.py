"""forestbench.run.heldout: every metric against hand-computed values, the controls, the bootstrap
over source frames, and `forestbench train forestglue --eval` end to end."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from forestbench.run import heldout as ev

REPO = Path(__file__).resolve().parents[1]


# -- matching ---------------------------------------------------------------------------------------
def test_mutual_best_by_hand():
    S = np.array([[0.9, 0.1, 0.0], [0.8, 0.2, 0.7], [0.0, 0.3, 0.1]])
    i0, i1, s = ev.mutual_best(S)
    # row 0 -> col 0 (col 0's best is row 0); row 1 -> col 0 (taken by row 0); row 2 -> col 1 (col 1's best)
    assert i0.tolist() == [0, 2] and i1.tolist() == [0, 1]
    np.testing.assert_allclose(s, [0.9, 0.3])
    assert [len(x) for x in ev.mutual_best(np.zeros((0, 3)))] == [0, 0, 0]


def test_mnn_ratio_by_hand():
    d0 = np.array([[1.0, 0.0], [0.0, 1.0]])
    d1 = np.array([[1.0, 0.0], [0.6, 0.8]])
    i0, i1, s = ev.mnn_ratio(d0, d1)
    assert i0.tolist() == [0, 1] and i1.tolist() == [0, 1]
    # pair 0: nearest distance 0 both ways -> ratio 0. pair 1: row ratio sqrt(.4)/sqrt(2) = 0.4472,
    # column ratio sqrt(.4)/sqrt(.8) = 0.7071; the larger counts
    np.testing.assert_allclose(-s, [0.0, math.sqrt(0.4 / 0.8)], atol=1e-12)
    _, _, sim = ev.mnn_similarity(d0, d1)
    np.testing.assert_allclose(sim, [1.0, 0.8])


def test_judge_by_hand():
    gt0 = np.array([1, -1, -2, 0])
    c, j = ev.judge(gt0, [0, 1, 2, 3], [1, 0, 0, 1])
    assert c.tolist() == [True, False, False, False]
    assert j.tolist() == [True, True, False, True]


# -- ranking --------------------------------------------------------------------------------------
CORRECT = np.array([True, False, True, True, False])
JUDGED = np.array([True, True, True, True, False])
SCORES = np.array([0.9, 0.8, 0.7, 0.1, 0.05])


def test_ranking_metrics_by_hand():
    m = ev.ranking_metrics(SCORES, CORRECT, JUDGED, 4, recalls=(0.25, 0.5, 0.75, 0.8))
    # (P, R) after each match: (1, .25) (.5, .25) (2/3, .5) (.75, .75) (.75, .75); the 5th is unjudged
    assert m["ap"] == pytest.approx(0.25 * 1 + 0.25 * 2 / 3 + 0.25 * 0.75)
    assert m["max_recall"] == pytest.approx(0.75)
    assert m["precision@recall0.25"] == pytest.approx(1.0)
    assert m["precision@recall0.5"] == pytest.approx(2 / 3)
    assert m["precision@recall0.75"] == pytest.approx(0.75)
    assert math.isnan(m["precision@recall0.8"])  # never reached
    # the ranking, not the input order, decides
    perm = np.array([3, 0, 4, 2, 1])
    assert ev.ranking_metrics(SCORES[perm], CORRECT[perm], JUDGED[perm], 4)["ap"] == pytest.approx(m["ap"])


def test_tied_scores_enter_together():
    c = np.array([False, True, True])
    m = ev.ranking_metrics([0.9, 0.9, 0.5], c, np.ones(3, bool), 2)
    # one cut after both 0.9 matches: (P, R) = (1/2, 1/2), then (2/3, 1)
    assert m["ap"] == pytest.approx(0.5 * 0.5 + 0.5 * 2 / 3)
    swapped = ev.ranking_metrics([0.9, 0.9, 0.5], c[[1, 0, 2]], np.ones(3, bool), 2)
    assert swapped["ap"] == pytest.approx(m["ap"])


def test_ranking_without_matches_or_positives():
    m = ev.ranking_metrics([], np.zeros(0, bool), np.zeros(0, bool), 5)
    assert m["ap"] == 0.0 and m["max_recall"] == 0.0 and math.isnan(m["precision@recall0.6"])
    m = ev.ranking_metrics(SCORES, np.zeros(5, bool), JUDGED, 0)
    assert math.isnan(m["ap"]) and math.isnan(m["max_recall"])


def test_weighted_ranking_equals_repeating_matches():
    w = np.array([[2.0, 1.0, 1.0, 0.0, 1.0], [1.0, 1.0, 1.0, 1.0, 1.0]])
    got = ev.ranking_metrics(SCORES, CORRECT, JUDGED, None, weights=w, weight_pos=np.array([3.0, 4.0]))
    rep = np.repeat(np.arange(5), w[0].astype(int))
    want = ev.ranking_metrics(SCORES[rep], CORRECT[rep], JUDGED[rep], 3)
    plain = ev.ranking_metrics(SCORES, CORRECT, JUDGED, 4)
    for k in want:
        assert got[k][0] == pytest.approx(want[k], nan_ok=True)
        assert got[k][1] == pytest.approx(plain[k], nan_ok=True)


# -- homography -----------------------------------------------------------------------------------------
def test_corner_error_by_hand():
    T = np.array([[1.0, 0, 3], [0, 1, 4], [0, 0, 1]])
    assert ev.corner_error(T, np.eye(3), (101, 51)) == pytest.approx(5.0)
    S = np.diag([2.0, 2.0, 1.0])  # corners (0,0) (100,0) (100,50) (0,50) move by 0, 100, 111.80, 50
    assert ev.corner_error(S, np.eye(3), (101, 51)) == pytest.approx((100 + math.hypot(100, 50) + 50) / 4)
    assert ev.corner_error(None, np.eye(3), (101, 51)) == math.inf


def test_homography_metrics_by_hand():
    m = ev.homography_metrics([1.0, 2.0, 4.0, math.inf, 20.0], failure_px=10.0, auc_thresholds_px=(3.0, 5.0))
    assert m["failure_rate"] == pytest.approx(0.4)
    assert m["corner_error_mean_px"] == pytest.approx(7.0 / 3.0)
    # recall .2/.4/.6 at errors 1/2/4, (0, 0) prefix, flat continuation to the threshold
    assert m["homography_auc@3px"] == pytest.approx((0.1 + 0.3 + 0.4) / 3.0)
    assert m["homography_auc@5px"] == pytest.approx((0.1 + 0.3 + 1.0 + 0.6) / 5.0)


def test_magsac_recovers_homography_with_outliers():
    rng = np.random.default_rng(0)
    H = np.array([[0.9, -0.2, 30.0], [0.25, 1.1, -12.0], [1e-4, -2e-4, 1.0]])
    p0 = rng.uniform(0, 300, size=(120, 2))
    from forestbench.core.geometry import warp_homography as warp_points

    p1 = warp_points(H, p0)
    p1[:40] = rng.uniform(0, 300, size=(40, 2))  # a third are outliers
    conf = dict(ev.default_conf)
    est = ev.estimate_homography(p0, p1, conf)
    assert ev.corner_error(est, H, (320, 240)) < 1e-3
    assert ev.estimate_homography(p0[:3], p1[:3], conf) is None


# -- evaluation table + bootstrap over source frames ------------------------------------------------------
def _item(gt0, n1, rng):
    n0 = len(gt0)
    return {
        "kpts0": rng.uniform(0, 100, (n0, 2)),
        "kpts1": rng.uniform(0, 100, (n1, 2)),
        "gt_matches0": np.asarray(gt0),
        "H_0to1": np.eye(3),
        "size0": np.array([100.0, 100.0]),
    }


def _method(items, rng, p_correct):
    mm = ev.MethodMatches()
    for it in items:
        gt = it["gt_matches0"]
        i0 = np.flatnonzero(gt >= 0)
        ok = rng.random(len(i0)) < p_correct
        i1 = np.where(ok, gt[i0], (gt[i0] + 1) % len(it["kpts1"]))
        mm.idx0.append(i0), mm.idx1.append(i1), mm.score.append(rng.random(len(i0))), mm.keep.append(ok)
    return mm


def test_evaluation_table_gains_and_frame_bootstrap():
    rng = np.random.default_rng(1)
    items = [_item(np.r_[np.arange(8), [-1, -1]], 8, rng) for _ in range(6)]
    methods = {"forestglue": _method(items, rng, 0.9), "mnn_similarity": _method(items, rng, 0.5)}
    conf = {"bootstrap": 200}
    # all pairs from one frame: every resample is that frame, so the interval collapses to the value
    t1 = ev.evaluate_matches(methods, items, ["f"] * 6, conf, split="one")
    ap = t1[(t1.method == "forestglue") & (t1.metric == "ap")].iloc[0]
    assert ap.ci_low == pytest.approx(ap.value) and ap.ci_high == pytest.approx(ap.value)
    assert t1.n_frames.iloc[0] == 1
    # one frame per pair: the interval opens up and contains the value
    t6 = ev.evaluate_matches(methods, items, [f"f{i}" for i in range(6)], conf)
    ap = t6[(t6.method == "forestglue") & (t6.metric == "ap")].iloc[0]
    assert ap.ci_low < ap.value < ap.ci_high
    gain = ev.metric(t6, "forestglue", "gain_vs_mnn_similarity:ap")
    assert gain == pytest.approx(ev.metric(t6, "forestglue", "ap") - ev.metric(t6, "mnn_similarity", "ap"))
    # the point value is the pooled ranking of all matches
    scores, correct, judged, _ = ev._ranking_inputs(methods["forestglue"], items)
    assert ev.metric(t6, "forestglue", "ap") == pytest.approx(
        ev.ranking_metrics(scores, correct, judged, 48)["ap"]
    )
    # random keypoints do not follow the identity GT homography: every estimate is far off
    assert ev.metric(t6, "forestglue", "failure_rate") == 1.0
    with pytest.raises(KeyError, match="nothing"):
        ev.metric(t6, "forestglue", "nothing")


def test_pair_resamples_draw_whole_frames():
    """The pairs cut from one frame are resampled together (metrics/bootstrap.py's cluster bootstrap)."""
    frame_of_pair = np.array([0, 0, 1, 2, 2, 2, 3, 4])
    r = ev.pair_resamples(frame_of_pair, 100, 0)
    assert r.shape == (100, 8)
    for f in range(5):  # every pair of a frame has its frame's multiplicity
        same = r[:, frame_of_pair == f]
        assert (same == same[:, :1]).all()
    frames = np.stack([r[:, np.flatnonzero(frame_of_pair == f)[0]] for f in range(5)], 1)
    assert np.all(frames.sum(1) == 5) and frames.std() > 0  # 5 frames drawn with replacement
    np.testing.assert_array_equal(r, ev.pair_resamples(frame_of_pair, 100, 0))
    assert not np.array_equal(r, ev.pair_resamples(frame_of_pair, 100, 1))


# -- end to end: --eval on a run whose training changed nothing ----------------------------------------------
@pytest.fixture(scope="module")
def two_forests(tmp_path_factory):
    from forestbench.loaders.synthetic import generate

    root = tmp_path_factory.mktemp("forests")
    generate(root / "train", sequences=2, frames=3, width=320, height=240, seed=0, progress=False)
    generate(root / "test", sequences=1, frames=3, width=320, height=240, seed=1, progress=False)
    return root


def test_cli_eval_writes_table_and_step0_equals_untrained_run(tmp_path, two_forests):
    """lr = 0: the trained checkpoint is the step-0 model, so every forestglue metric equals step0's
    (which checks that evaluate rebuilds the training's initial weights) and the gain is exactly 0."""
    import pandas as pd
    import torch

    from forestbench.baselines.weights import safe_torch_load
    from forestbench.cli import main as cli

    torch.set_num_threads(1)
    out = tmp_path / "run"
    common = [
        "--set",
        "data.homography.patch_wh=[160,120]",
        "--set",
        "evaluation.homography.patch_wh=[160,120]",
        "--set",
        "extractor.name=superpoint",
        "--set",
        "extractor.weights=random",
        "--set",
        "extractor.random_init=kaiming",
        "--set",
        "extractor.max_keypoints=64",
        "--set",
        "extractor.nms_radius=3",
        "--set",
        "lightglue.input_dim=256",
        "--set",
        "lightglue.n_layers=2",
        "--set",
        "lightglue.descriptor_dim=32",
        "--set",
        "lightglue.num_heads=2",
        "--set",
        "train.matcher_init=kornia",
    ]
    rc = cli(
        [
            "train",
            "forestglue",
            "--config",
            str(REPO / "configs/train/forestglue_accept.toml"),
            "--out",
            str(out),
            "--set",
            f"data.images={two_forests / 'train'}",
            "--set",
            'data.val_sequences=["P001"]',
            "--set",
            "data.n_train=4",
            "--set",
            "data.n_val=2",
            "--set",
            "train.epochs=1",
            "--set",
            "train.lr=0",
            "--set",
            "train.progress=false",
            "--set",
            "train.num_threads=1",
            "--set",
            f"evaluation.images={two_forests / 'test'}",
            "--set",
            "evaluation.n_pairs=4",
            "--set",
            "evaluation.bootstrap=20",
            "--eval",
            *common,
        ]
    )
    assert rc == 0
    table = pd.read_parquet(out / "best.eval.parquet")
    assert set(table.method) == set(ev.METHODS)
    fg = table[table.method == "forestglue"].set_index("metric")["value"]
    s0 = table[table.method == "step0"].set_index("metric")["value"]
    for k in s0.index:
        assert fg[k] == pytest.approx(s0[k], nan_ok=True), k
    assert ev.metric(table, "forestglue", "gain_vs_step0:ap") == 0.0
    # the rebuilt step-0 weights are the training's start (kornia's random init, seeded)
    ck = safe_torch_load(out / "best.pt")
    rebuilt = ev.step0_model(ck["train"]["config"]).state_dict()
    for k, v in ck["matcher"]["state_dict"].items():
        if k in rebuilt:
            torch.testing.assert_close(rebuilt[k], v, msg=k)


def test_eval_without_heldout_images_is_a_config_error(two_forests):
    from forestbench.core.errors import ConfigError
    from forestbench.train.forestglue.config import load_config

    conf = load_config(REPO / "configs/train/forestglue_accept.toml")
    with pytest.raises(ConfigError, match="evaluation.images"):
        ev.evaluate_from_config(conf, two_forests / "missing.pt")


def test_the_cli_checks_the_evaluation_table_before_training(tmp_path, capsys):
    """A typo in [evaluation] (which training does not read) is one line before any data is prepared."""
    from forestbench.cli import main as cli

    args = ["train", "forestglue", "--config", str(REPO / "configs/train/forestglue_accept.toml")]
    rc = cli([*args, "--out", str(tmp_path / "run"), "--set", "evaluation.n_pair=8"])
    err = capsys.readouterr().err
    assert rc == 1 and "evaluation: unknown config key 'n_pair'" in err and "n_pairs" in err
    assert not (tmp_path / "run").exists()
