"""End to end on the real TartanAir sample: tables agree with an independent recomputation from the cache."""

import json

import h5py
import numpy as np
import pytest

from forestbench.run import run_benchmark_detailed
from forestbench.run.results import read_results


@pytest.fixture(scope="module")
def sample_pairset(tartanair_sample, tmp_path_factory):
    from forestbench.loaders import build_tartanair_pairset

    return build_tartanair_pairset(
        tartanair_sample, tmp_path_factory.mktemp("ta") / "p000.h5", stride=2, progress=False
    )


def _independent_pose_errors(cache_path, pairset_path, pair_indices, th_px):
    """Pose error per pair straight from the cache with a direct PoseLib call (no forestbench code)."""
    import poselib

    errs = {}
    with h5py.File(pairset_path, "r") as ps, h5py.File(cache_path, "r") as c:
        K = ps["frames/K"][()]
        idx = ps["pairs/idx"][()]
        T = ps["pairs/T_0to1"][()]
        for p in pair_indices:
            g = c[f"matches/{p}"]
            k0, k1 = g["kpts0"][()].astype(np.float64), g["kpts1"][()].astype(np.float64)
            if len(k0) < 5:
                errs[p] = np.inf
                continue
            cams = [
                {
                    "model": "PINHOLE",
                    "width": 640,
                    "height": 480,
                    "params": [K[i][0, 0], K[i][1, 1], K[i][0, 2], K[i][1, 2]],
                }
                for i in idx[p]
            ]
            pose, info = poselib.estimate_relative_pose(
                k0,
                k1,
                cams[0],
                cams[1],
                {
                    "max_epipolar_error": th_px,
                    "seed": 0,
                    "max_iterations": 100000,
                    "min_iterations": 1000,
                    "success_prob": 0.9999,
                },
                {},
            )
            R_gt, t_gt = T[p][:3, :3], T[p][:3, 3]
            r = np.degrees(np.arccos(np.clip((np.trace(pose.R.T @ R_gt) - 1) / 2, -1, 1)))
            c_t = np.dot(pose.t, t_gt) / (np.linalg.norm(pose.t) * np.linalg.norm(t_gt))
            a = np.degrees(np.arccos(np.clip(c_t, -1, 1)))
            errs[p] = max(r, min(a, 180 - a))
    return errs


@pytest.mark.parametrize(
    "baseline,conf,kw",
    [
        ("sift-nn", {"max_keypoints": 512}, {"max_pairs": 6}),
        ("aliked-nn", {"model_name": "aliked-t16", "max_keypoints": 256}, {"max_pairs": 2, "pair_stride": 2}),
    ],
)
def test_table_matches_independent_poselib(baseline, conf, kw, sample_pairset, aliked_weights_dir, tmp_path):
    import torch

    torch.set_num_threads(1)
    out = tmp_path / "res"
    conf = dict(conf)
    if baseline == "aliked-nn":
        conf["weights_dir"] = str(aliked_weights_dir)
    res = run_benchmark_detailed(sample_pairset, baseline, conf, out_dir=out, progress=False, **kw)
    pp = read_results(out)["per_pair"].set_index("pair_idx")
    assert len(pp) == kw["max_pairs"]
    ref = _independent_pose_errors(res.plan.cache_path, sample_pairset, pp.index.tolist(), 0.5)
    for p, err in ref.items():
        assert pp.loc[p, "pose_err_deg"] == pytest.approx(err, rel=1e-9, abs=1e-9), p
    # A real matcher on consecutive TartanAir frames gets most poses right.
    assert (pp["pose_err_deg"] < 10).mean() >= 0.5
    with h5py.File(res.plan.cache_path, "r") as h5:
        for p in pp.index:
            assert pp.loc[p, "n_matches"] == len(h5[f"matches/{p}"])
    run = read_results(out)["runs"].iloc[0]
    digests = json.loads(run["weights_sha256"])
    if baseline == "aliked-nn":
        # the official file's sha256 (the SHA256SUMS of the ALIKED release)
        assert digests["aliked-t16.pth"] == "56782336919db220144a884e710e2b6af13b3b8f8da15b915a239078ab471085"
    else:
        assert digests == {}
