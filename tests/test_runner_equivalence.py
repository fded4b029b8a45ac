"""The optimised evaluation (per-frame caches, low-level HDF5, vectorised summary) gives exactly the
numbers of the plain per-pair computation: every public metric function called on freshly read
inputs, one pair at a time, with no cache shared between pairs."""

import h5py
import numpy as np
import pandas as pd
import pytest

from forestbench.loaders import label_depth, pairset, project_with_depth
from forestbench.metrics.matching import (
    EPI_THRESHOLDS,
    REPROJ_THRESHOLDS_PX,
    epi_metric_name,
    label_precision_recall,
    precision_at,
    reprojection_precision,
    sym_epipolar_error,
)
from forestbench.metrics.pose import AUC_THRESHOLDS_PLOT_DEG, pose_auc, pose_error
from forestbench.run import run_benchmark_detailed
from forestbench.run.pairs import PER_PAIR_COLUMNS

from helpers import build_synth_pairset

SIFT = {"max_keypoints": 512}


@pytest.fixture(scope="module")
def synth_pairset(tmp_path_factory):
    # Gaps 1 and 2: most frames are in several pairs, so the per-frame caches are exercised.
    return build_synth_pairset(tmp_path_factory.mktemp("synth_eq"), frames=5, max_gap=2)


def _reference_per_pair(res) -> tuple[pd.DataFrame, dict]:
    """Stage 2 without any reuse: every input read again and every metric recomputed per pair;
    (the per-pair table, {pair: the estimator's inlier mask})."""
    from forestbench.metrics.estimation import estimate_relative_pose

    plan, ps = res.plan, res.plan.pairset
    rows, masks = [], {}
    with h5py.File(plan.cache_path, "r") as h5, h5py.File(plan.features_path, "r") as fh5:
        for p in plan.pair_indices.tolist():
            pair, g = ps[p], h5[f"matches/{p}"]
            k0m, k1m, idx0, idx1 = (g[k][()] for k in ("kpts0", "kpts1", "idx0", "idx1"))
            k0, k1 = (fh5[f"features/{i}/keypoints"][()] for i in (pair.idx0, pair.idx1))
            w1, h1 = (int(x) for x in ps.size_wh[pair.idx1])
            gt0, _ = label_depth(
                k0,
                k1,
                ps.depth(pair.idx0),
                ps.depth(pair.idx1),
                pair.K0,
                pair.K1,
                pair.T_0to1,
                image0=ps.image(pair.idx0),
                image1=ps.image(pair.idx1),
                **pairset.default_conf,
            )
            row = {
                "run_id": plan.run_id,
                "pair_idx": p,
                "name0": pair.name0,
                "name1": pair.name1,
                "group": pair.group,
                "n_kpts0": len(k0),
                "n_kpts1": len(k1),
                "n_matches": len(k0m),
            }
            row.update(
                precision_at(
                    sym_epipolar_error(k0m, k1m, pair.K0, pair.K1, pair.T_0to1),
                    EPI_THRESHOLDS,
                    epi_metric_name,
                )
            )
            proj = project_with_depth(
                k0m, ps.depth(pair.idx0), pair.K0, pair.K1, pair.T_0to1, size1_wh=(w1, h1), occlusion=False
            )
            row.update(reprojection_precision(k1m, proj, REPROJ_THRESHOLDS_PX))
            row["label_precision"], row["label_recall"] = label_precision_recall(idx0, idx1, gt0)
            est = estimate_relative_pose(
                k0m,
                k1m,
                pair.K0,
                pair.K1,
                method=plan.estimator,
                th_px=plan.ransac_th_px,
                seed=plan.seed,
                image_size0_wh=tuple(int(x) for x in ps.size_wh[pair.idx0]),
                image_size1_wh=(w1, h1),
            )
            row["R_err_deg"], row["t_err_deg"], row["pose_err_deg"] = pose_error(
                est.R, est.t, pair.T_0to1, est.success
            )
            row["n_inliers"], row["inlier_ratio"] = est.n_inliers, est.inlier_ratio
            masks[p] = est.inliers

            def ms(grp, key):
                return float("nan") if grp.attrs["warmup"] else float(grp.attrs[key])

            row["extract_ms"] = ms(fh5[f"features/{pair.idx0}"], "extract_ms") + ms(
                fh5[f"features/{pair.idx1}"], "extract_ms"
            )
            row["match_ms"] = ms(g, "match_ms")
            row["estimate_ms"] = np.nan
            rows.append(row)
    df = pd.DataFrame(rows, columns=PER_PAIR_COLUMNS)
    for c in ("pair_idx", "n_kpts0", "n_kpts1", "n_matches", "n_inliers"):
        df[c] = df[c].astype("int64")
    return df, masks


def test_per_pair_table_equals_plain_recomputation(synth_pairset, tmp_path, monkeypatch):
    from forestbench.loaders import labels

    made = []
    orig_init = labels.DepthFrame.__init__

    def counting_init(self, kpts, depth, K, **kw):
        made.append(len(kpts))
        orig_init(self, kpts, depth, K, **kw)

    reprojected = []
    orig_reproject = labels.reproject_frame

    def counting_reproject(*args, **kw):
        reprojected.append(1)
        return orig_reproject(*args, **kw)

    monkeypatch.setattr(labels.DepthFrame, "__init__", counting_init)
    monkeypatch.setattr(labels, "reproject_frame", counting_reproject)
    res = run_benchmark_detailed(synth_pairset, "sift-nn", SIFT, out_dir=tmp_path, progress=False)
    n_frames = len(res.plan.frame_indices)
    # Each frame's keypoints are unprojected once for all its pairs, not twice per pair.
    assert len(made) == n_frames < 2 * len(res.plan.pair_indices)
    # Per pair: frame 0 into image 1 once (labels and reprojection metric share it),
    # frame 1 into image 0 once.
    assert len(reprojected) == 2 * len(res.plan.pair_indices)
    monkeypatch.setattr(labels.DepthFrame, "__init__", orig_init)
    monkeypatch.setattr(labels, "reproject_frame", orig_reproject)

    ref, ref_masks = _reference_per_pair(res)
    got = res.per_pair.reset_index(drop=True)
    assert (got["label_precision"].notna()).all() and (got["n_matches"] > 20).all()  # a real, textured run
    assert got["reproj_prec@3px"].between(0, 1).all() and (got["reproj_prec@3px"] > 0).any()
    # Estimation time is measured anew in each run; every other column must be bit-identical.
    pd.testing.assert_frame_equal(
        got.drop(columns="estimate_ms"), ref.drop(columns="estimate_ms"), check_exact=True
    )
    # The inlier masks stage 2 stores for the drawings are the estimator's, match for match.
    from forestbench.run.inliers import inliers_config, inliers_path, read_inlier_mask

    with h5py.File(res.plan.cache_path, "r") as h5:
        config = inliers_config(res.run_id, h5.attrs["config_hash"])
    path = inliers_path(tmp_path, res.run_id)
    assert any(m.any() and not m.all() for m in ref_masks.values())  # inliers and outliers both
    for p, mask in ref_masks.items():
        assert np.array_equal(read_inlier_mask(path, config, p, len(mask)), mask), p

    # The summary from the stored table equals the definitions computed directly with pandas.
    s = res.summary
    for group, sel in (
        ("all", np.ones(len(got), bool)),
        ("Hard", got["group"].str.contains("/Hard/").to_numpy()),
    ):
        v = s[s["group"] == group].set_index("metric")
        sub = got[sel]
        for k, auc in pose_auc(sub["pose_err_deg"].to_numpy(), AUC_THRESHOLDS_PLOT_DEG).items():
            assert v.loc[k, "value"] == auc
        assert v.loc["epi_prec@1e-3", "value"] == sub["epi_prec@1e-3"].dropna().mean()
        assert v.loc["median_extract_ms", "value"] == sub["extract_ms"].dropna().median()
        assert v.loc["median_extract_ms", "n"] == sub["extract_ms"].notna().sum()
        assert v.loc["inlier_pct", "value"] == (100.0 * sub["inlier_ratio"]).dropna().mean()


def test_stage2_decodes_no_image_and_reads_each_match_table_once(synth_pairset, tmp_path, monkeypatch):
    """Stage 2 in one process takes the colours for the labels from the features cache (no image is
    decoded) and reads each pair's match table once for both passes; its table is the stored one."""
    import importlib

    from forestbench.loaders import PairSet
    from forestbench.run import predictions

    evaluate_module = importlib.import_module(
        "forestbench.run.evaluate"
    )  # the package re-exports the function
    res = run_benchmark_detailed(synth_pairset, "sift-nn", SIFT, out_dir=tmp_path, progress=False)

    def no_image(self, frame_idx):
        raise AssertionError(f"stage 2 decoded the image of frame {frame_idx}")

    reads = []

    def counted(dset):
        reads.append(dset.name)
        return predictions.read_matches(dset)

    monkeypatch.setattr(PairSet, "image", no_image)
    monkeypatch.setattr(evaluate_module, "read_matches", counted)
    again = evaluate_module.evaluate(res.plan, progress=False)
    pairs = res.plan.pair_indices.tolist()
    assert sorted(reads) == sorted(f"/matches/{p}" for p in pairs) and len(reads) == len(set(reads))
    pd.testing.assert_frame_equal(
        again.drop(columns="estimate_ms"), res.per_pair.drop(columns="estimate_ms"), check_exact=True
    )
    assert (again["label_precision"].notna()).all()


def test_frame_reuse_helpers_equal_the_one_pair_functions():
    from forestbench.loaders.labels import (
        DepthFrame,
        clean_depth,
        label_depth_frames,
        project_frame,
        reproject_frame,
    )

    rng = np.random.default_rng(3)
    K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
    yy, xx = np.mgrid[0:120, 0:160]
    depth0 = (5.0 + 0.01 * xx + 0.2 * np.sin(yy / 9.0)).astype(np.float32)
    depth0[:15] = np.nan  # sky
    depth1 = depth0  # a 2 px sideways move of a gently sloped scene: the occlusion check passes
    raw = depth0.copy()
    raw[15:18] = 0.0  # zero-filled holes must still be cleaned
    assert np.array_equal(clean_depth(raw), np.where(raw > 0, raw, np.nan), equal_nan=True)
    assert clean_depth(depth0) is depth0  # already NaN-masked: returned as is
    T = np.eye(4)
    T[:3, 3] = [-0.05, 0.0, 0.0]
    k0 = rng.uniform(0, [159, 119], (300, 2)).astype(np.float32)
    proj = project_with_depth(k0[:200], depth0, K, K, T, occlusion=False)
    ok = np.isfinite(proj).all(1)
    k1 = np.concatenate(
        [proj[ok] + rng.normal(0, 0.3, (ok.sum(), 2)), rng.uniform(0, [159, 119], (100, 2))]
    ).astype(np.float32)
    img0 = np.stack([xx * 0.5, yy * 0.5, np.full_like(xx, 100)], -1).astype(np.uint8)
    img1 = img0.copy()
    img1[60:] = 255 - img1[60:]  # the colour filter must fire on the lower half
    f0, f1 = DepthFrame(k0, depth0, K), DepthFrame(k1, depth1, K)
    m0, m1 = label_depth(k0, k1, depth0, depth1, K, K, T, image0=img0, image1=img1)
    assert (m0 >= 0).sum() > 20 and (m0 == -1).any() and (m0 == -2).sum() > 20
    assert (m0[(k0[:, 1] > 62) & (k0[:, 1] < 119)] < 0).all()  # removed by the colour filter
    a0, a1 = label_depth_frames(f0, f1, T, image0=img0, image1=img1)
    np.testing.assert_array_equal(a0, m0)
    np.testing.assert_array_equal(a1, m1)
    b0, b1 = label_depth_frames(f0, f1, T, image0=img0, image1=img1, matches1=False)
    np.testing.assert_array_equal(b0, m0)
    assert b1 is None
    idx = rng.choice(len(k0), 120, replace=False)
    ref = project_with_depth(k0[idx], depth0, K, K, T, size1_wh=(160, 120), occlusion=False)
    got = project_frame(f0, K, T, index=idx, size1_wh=(160, 120))
    assert np.isnan(ref).any()
    np.testing.assert_array_equal(got, ref)
    # One reprojection shared by the labels and the reprojection metric: the same numbers.
    r0 = reproject_frame(f0, K, T, (160, 120))
    c0, _ = label_depth_frames(f0, f1, T, image0=img0, image1=img1, matches1=False, reprojection0=r0)
    np.testing.assert_array_equal(c0, m0)
    np.testing.assert_array_equal(
        project_frame(f0, K, T, index=idx, size1_wh=(160, 120), reprojection=r0), ref
    )
    # A reprojection made for another pose, camera or size is not reused.
    T2 = T.copy()
    T2[0, 3] = -0.5
    ref2 = project_with_depth(k0[idx], depth0, K, K, T2, size1_wh=(160, 120), occlusion=False)
    np.testing.assert_array_equal(
        project_frame(f0, K, T2, index=idx, size1_wh=(160, 120), reprojection=r0), ref2
    )
    assert not np.array_equal(ref2, ref, equal_nan=True)
    assert r0.is_for(f0, K, T, (160, 120)) and not r0.is_for(f1, K, T, (160, 120))
    assert not r0.is_for(f0, K * 2, T, (160, 120)) and not r0.is_for(f0, K, T, (160, 121))
    np.testing.assert_array_equal(
        project_frame(f1, K, T, size1_wh=(160, 120), reprojection=r0),
        project_frame(f1, K, T, size1_wh=(160, 120)),
    )  # another frame's: not used
    d0, _ = label_depth_frames(f0, f1, T2, image0=img0, image1=img1, matches1=False, reprojection0=r0)
    np.testing.assert_array_equal(
        d0, label_depth_frames(f0, f1, T2, image0=img0, image1=img1, matches1=False)[0]
    )
