"""Trajectory metrics: evaluator sample values, analytic trajectories, evo agreement, errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from forestbench.core.conventions import R_to_quat_xyzw, T_to_pose7, pose7_to_T
from forestbench.core.errors import ConfigError, InputError
from forestbench.metrics.trajectory import (
    evaluate_files,
    evaluate_trajectory,
    parse_lengths,
    read_pose_file,
    rpe_pairs,
)


def _rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _curvy(n=150, seed=0):
    """A smooth 3D trajectory with turning heading: (N, 4, 4) camera-to-world."""
    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    yaw = np.cumsum(rng.normal(0, 0.03, n))
    for i in range(1, n):
        T[i, :3, :3] = _rot_z(yaw[i])
        T[i, :3, 3] = T[i - 1, :3, 3] + T[i, :3, :3] @ np.array([0.5, 0.05 * np.sin(i / 7), 0.02])
    return T


def _noisy(T, seed=1, sig_t=0.02, sig_r=0.003):
    rng = np.random.default_rng(seed)
    out = T.copy()
    for i in range(1, len(T)):
        rel = np.linalg.inv(T[i - 1]) @ T[i]
        rel[:3, :3] = rel[:3, :3] @ _rot_z(rng.normal(0, sig_r))
        rel[:3, 3] += rng.normal(0, sig_t, 3)
        out[i] = out[i - 1] @ rel
    return out


# -- the TartanAir evaluator's own sample ------------------------------------------------------
def test_evaluator_sample_no_scale(eval_sample):
    m = evaluate_files(eval_sample / "pose_gt.txt", eval_sample / "pose_est.txt", scale=False)
    assert m.ate_m == pytest.approx(1.204507, abs=1e-6)
    assert m.kitti_rot_deg_per_m == pytest.approx(0.0798719, abs=1e-7)
    assert m.kitti_trans_frac == pytest.approx(0.0749175, abs=1e-7)
    assert m.kitti_trans_pct == pytest.approx(7.49175, abs=1e-5)
    assert m.scale == 1.0 and m.rpe_scale == 1.0


def test_evaluator_sample_scale(eval_sample):
    m = evaluate_files(eval_sample / "pose_gt.txt", eval_sample / "pose_est.txt", scale=True)
    assert m.ate_m == pytest.approx(0.834498, abs=1e-6)
    assert m.scale == pytest.approx(1.07825, abs=1e-5)
    assert m.kitti_rot_deg_per_m == pytest.approx(0.0798719, abs=1e-7)
    assert m.kitti_trans_frac == pytest.approx(0.0571032, abs=1e-7)
    # The evaluator's RPE varies with its unseeded pairs; REFERENCE.md gives about (0.0302 rad, 1.24 m).
    assert m.rpe_rot_rad == pytest.approx(0.0302, abs=0.002)
    assert m.rpe_trans_m == pytest.approx(1.24, abs=0.05)


def test_rpe_is_deterministic_and_seeded(eval_sample):
    gt = read_pose_file(eval_sample / "pose_gt.txt")
    est = read_pose_file(eval_sample / "pose_est.txt")
    a = evaluate_trajectory(gt, est, scale=True, seed=3)
    b = evaluate_trajectory(gt, est, scale=True, seed=3)
    c = evaluate_trajectory(gt, est, scale=True, seed=4)
    assert a.rpe_trans_m == b.rpe_trans_m and a.rpe_rot_rad == b.rpe_rot_rad
    assert a.rpe_trans_m != c.rpe_trans_m  # the seed really picks the pairs
    assert a.n_rpe_pairs == 10_000


def test_rpe_all_pairs_below_100_frames():
    i, j = rpe_pairs(99)
    assert len(i) == 99 * 99 and set(zip(i[:3], j[:3])) == {(0, 0), (0, 1), (0, 2)}
    i, j = rpe_pairs(100, seed=0)
    assert len(i) == 10_000


# -- analytic trajectories -----------------------------------------------------------------------
def test_identity_gives_zero():
    T = _curvy()
    m = evaluate_trajectory(T_to_pose7(T), T_to_pose7(T), scale=False)
    for k in (
        "ate_m",
        "rpe_trans_m",
        "rpe_rot_deg",
        "rpe1_trans_m",
        "rpe1_rot_deg",
        "kitti_trans_pct",
        "kitti_rot_deg_per_m",
    ):
        assert getattr(m, k) == pytest.approx(0.0, abs=1e-6), k


def test_rigid_offset_is_invisible():
    """A constant rigid transform of the whole estimate: ATE aligns it away, RPE/kitti shift it away."""
    T = _curvy()
    G = np.eye(4)
    G[:3, :3] = _rot_z(0.7)
    G[:3, 3] = [5.0, -3.0, 2.0]
    m = evaluate_trajectory(T_to_pose7(T), T_to_pose7(G @ T), scale=False)
    assert m.ate_m == pytest.approx(0.0, abs=1e-6)
    assert m.rpe_trans_m == pytest.approx(0.0, abs=1e-6)
    assert m.kitti_trans_pct == pytest.approx(0.0, abs=1e-6)


def test_constant_world_offset_gives_zero():
    """Shifting every position by the same world vector: ATE, RPE and kitti are all 0."""
    T = _curvy()
    est = T.copy()
    est[:, :3, 3] += [1.0, 2.0, 0.0]
    m = evaluate_trajectory(T_to_pose7(T), T_to_pose7(est))
    assert m.ate_m == pytest.approx(0.0, abs=1e-6)
    assert m.rpe_trans_m == pytest.approx(0.0, abs=1e-6)
    assert m.kitti_trans_pct == pytest.approx(0.0, abs=1e-6)


def test_constant_step_offset_rpe1_is_its_norm():
    """Each relative step's translation off by d (rotations exact): consecutive RPE = |d| exactly."""
    gt = _curvy(50)
    d = np.array([0.03, -0.04, 0.0])
    est = gt.copy()
    for i in range(1, len(gt)):
        rel = np.linalg.inv(gt[i - 1]) @ gt[i]
        rel[:3, 3] += d
        est[i] = est[i - 1] @ rel
    m = evaluate_trajectory(T_to_pose7(gt), T_to_pose7(est))
    assert m.rpe1_trans_m == pytest.approx(0.05, rel=1e-6)
    assert m.rpe1_rot_deg == pytest.approx(0.0, abs=1e-5)
    assert m.ate_m > 0.05


def test_pure_scale_error():
    T = _curvy()
    est = T.copy()
    est[:, :3, 3] *= 0.5
    no = evaluate_trajectory(T_to_pose7(T), T_to_pose7(est), scale=False)
    yes = evaluate_trajectory(T_to_pose7(T), T_to_pose7(est), scale=True)
    assert no.ate_m > 1.0
    # Each segment's chord is halved; the chord is a bit shorter than the path length on a curve.
    assert 0.45 < no.kitti_trans_frac < 0.5
    assert no.kitti_rot_deg_per_m == pytest.approx(0.0, abs=1e-6)  # arccos near 1 resolves ~1e-8 rad
    assert yes.ate_m == pytest.approx(0.0, abs=1e-6)
    assert yes.scale == pytest.approx(2.0, rel=1e-9)
    assert yes.rpe_scale == pytest.approx(2.0, rel=1e-9)
    assert yes.kitti_trans_pct == pytest.approx(0.0, abs=1e-6)
    assert yes.rpe1_trans_m == pytest.approx(0.0, abs=1e-9)


def test_half_scale_straight_line_kitti_is_half():
    T = np.tile(np.eye(4), (200, 1, 1))
    T[:, 0, 3] = np.arange(200) * 0.5  # straight along x: chord == path length
    est = T.copy()
    est[:, :3, 3] *= 0.5
    m = evaluate_trajectory(T_to_pose7(T), T_to_pose7(est))
    # A segment ends at the first frame *beyond* the length: L + 0.5 m long, half of it missing.
    expected = np.mean([0.5 * (L + 0.5) / L for L in range(5, 45, 5)])
    assert m.kitti_trans_frac == pytest.approx(expected, rel=1e-9)
    assert m.rpe1_trans_m == pytest.approx(0.25, rel=1e-9)


def test_ate_scale_is_evaluators_not_umeyamas():
    """With noise, s = sum|gt_c|^2 / sum est_c.(R gt_c) -- checked against a direct computation."""
    gt = _curvy(60)
    est = _noisy(gt, seed=5, sig_t=0.1)
    est[:, :3, 3] *= 0.8
    m = evaluate_trajectory(T_to_pose7(gt), T_to_pose7(est), scale=True)
    g = gt[:, :3, 3] - gt[:, :3, 3].mean(0)
    e = est[:, :3, 3] - est[:, :3, 3].mean(0)
    U, _, Vt = np.linalg.svd(e.T @ g)
    D = np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt  # rotation taking gt_c onto est_c (Kabsch)
    s = np.sum(g * g) / np.sum(e * (g @ R.T))
    ate = np.sqrt(np.mean(np.sum((g @ R.T - s * e) ** 2, axis=1)))
    assert m.scale == pytest.approx(s, rel=1e-9)
    assert m.ate_m == pytest.approx(ate, rel=1e-9)
    umeyama = np.sum(e * (g @ R.T)) / np.sum(e * e)  # least-squares scale of est onto gt
    assert abs(m.scale - umeyama) > 1e-4


def test_kitti_lengths_variant():
    T = _curvy(2000)  # ~1 km path
    est = _noisy(T, seed=2)
    short = evaluate_trajectory(T_to_pose7(T), T_to_pose7(est))
    long = evaluate_trajectory(T_to_pose7(T), T_to_pose7(est), kitti_lengths="100..800")
    assert long.kitti_lengths_m == [100.0 * k for k in range(1, 9)]
    assert short.kitti_lengths_m == [5.0 * k for k in range(1, 9)]
    assert long.kitti_trans_pct != short.kitti_trans_pct
    tiny = evaluate_trajectory(T_to_pose7(T[:10]), T_to_pose7(est[:10]), kitti_lengths="100..800")
    assert np.isnan(tiny.kitti_trans_pct)  # path shorter than every segment


def test_parse_lengths():
    assert parse_lengths("5..40") == (5, 10, 15, 20, 25, 30, 35, 40)
    assert parse_lengths("10..30:10") == (10, 20, 30)
    assert parse_lengths("1,2.5") == (1.0, 2.5)
    with pytest.raises(ConfigError):
        parse_lengths("a..b")


# -- evo, where the definitions coincide --------------------------------------------------------
def _evo_traj(T):
    from evo.core.trajectory import PoseTrajectory3D

    return PoseTrajectory3D(poses_se3=list(T), timestamps=np.arange(len(T)) * 0.1)


def test_ate_equals_evo_se3_ape():
    from evo.core import metrics

    gt = _curvy(120)
    est = _noisy(gt, seed=3, sig_t=0.05)
    G = np.eye(4)
    G[:3, :3] = _rot_z(0.4)
    G[:3, 3] = [3, 1, -2]
    est = G @ est
    ref, e = _evo_traj(gt), _evo_traj(est)
    e.align(ref, correct_scale=False)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, e))
    ours = evaluate_trajectory(T_to_pose7(gt), T_to_pose7(est), scale=False)
    assert ours.ate_m == pytest.approx(ape.get_statistic(metrics.StatisticsType.rmse), rel=1e-9)


def test_exact_similarity_gives_zero_like_evo_sim3():
    from evo.core import metrics

    gt = _curvy(80)
    G = np.eye(4)
    G[:3, :3] = _rot_z(-1.1)
    G[:3, 3] = [1, 2, 3]
    est = G @ gt
    est[:, :3, 3] *= 3.0
    ref, e = _evo_traj(gt), _evo_traj(est)
    e.align(ref, correct_scale=True)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, e))
    ours = evaluate_trajectory(T_to_pose7(gt), T_to_pose7(est), scale=True)
    assert ape.get_statistic(metrics.StatisticsType.rmse) == pytest.approx(0.0, abs=1e-6)
    assert ours.ate_m == pytest.approx(0.0, abs=1e-6)
    assert ours.scale == pytest.approx(1 / 3.0, rel=1e-9)


def test_rpe1_equals_evo_rpe_delta1():
    """The evaluator (TUM) error for pair (i, j=i+1) is inv(inv(est_j) est_i) @ inv(gt_j) gt_i; evo's is
    inv(inv(gt_i) gt_j) @ inv(est_i) est_j. Rotation angles agree directly; evo on the time-reversed
    trajectories computes exactly the evaluator's error, so translations agree there."""
    from evo.core import metrics

    gt = _curvy(90)
    est = _noisy(gt, seed=4)
    ours = evaluate_trajectory(T_to_pose7(gt), T_to_pose7(est))

    def evo_mean(rel, a, b):
        rpe = metrics.RPE(rel, delta=1, delta_unit=metrics.Unit.frames, all_pairs=False)
        rpe.process_data((_evo_traj(a), _evo_traj(b)))
        return rpe.get_statistic(metrics.StatisticsType.mean)

    assert ours.rpe1_rot_deg == pytest.approx(
        evo_mean(metrics.PoseRelation.rotation_angle_deg, gt, est), rel=1e-6
    )
    assert ours.rpe1_trans_m == pytest.approx(
        evo_mean(metrics.PoseRelation.translation_part, gt[::-1], est[::-1]), rel=1e-9
    )


# -- input errors ----------------------------------------------------------------------------------
def _write(path, rows):
    path.write_text("\n".join(" ".join(f"{v:.9g}" for v in r) for r in rows) + "\n")
    return path


def test_errors_name_file_and_line(tmp_path):
    T = _curvy(10)
    rows = T_to_pose7(T)
    gt = _write(tmp_path / "gt.txt", rows)
    short = _write(tmp_path / "short.txt", rows[:9])
    with pytest.raises(InputError, match=r"short\.txt.*9 poses.*10"):
        evaluate_files(gt, short)
    bad_cols = tmp_path / "cols.txt"
    bad_cols.write_text("1 2 3 0 0 0 1\n1 2 3 0 0 1\n")
    with pytest.raises(InputError, match=r"cols\.txt, line 2: expected 7 columns.*found 6"):
        read_pose_file(bad_cols)
    nan = tmp_path / "nan.txt"
    nan.write_text("1 2 3 0 0 0 1\n\n1 nan 3 0 0 0 1\n")
    with pytest.raises(InputError, match=r"nan\.txt, line 3: NaN"):
        read_pose_file(nan)
    quat = tmp_path / "quat.txt"
    quat.write_text("1 2 3 0 0 0 1\n1 2 3 0 0 0 2\n")
    with pytest.raises(InputError, match=r"quat\.txt, line 2: quaternion.*norm 2"):
        read_pose_file(quat)
    with pytest.raises(InputError, match="not found"):
        read_pose_file(tmp_path / "missing.txt")


def test_cli_eval_json(eval_sample, capsys):
    from forestbench.cli import main

    rc = main(
        [
            "vo",
            "eval",
            str(eval_sample / "pose_gt.txt"),
            str(eval_sample / "pose_est.txt"),
            "--scale",
            "--json",
        ]
    )
    assert rc == 0
    d = json.loads(capsys.readouterr().out)
    for k in (
        "ate_m",
        "rpe_trans_m",
        "rpe_rot_deg",
        "rpe1_trans_m",
        "rpe1_rot_deg",
        "kitti_trans_pct",
        "kitti_rot_deg_per_m",
        "scale",
    ):
        assert k in d
    assert d["ate_m"] == pytest.approx(0.834498, abs=1e-6)
    assert d["kitti_trans_pct"] == pytest.approx(5.71032, abs=1e-5)


def test_cli_eval_error_is_one_line(tmp_path, capsys):
    from forestbench.cli import main

    a = _write(tmp_path / "a.txt", T_to_pose7(_curvy(5)))
    b = _write(tmp_path / "b.txt", T_to_pose7(_curvy(4)))
    assert main(["vo", "eval", str(a), str(b)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "b.txt" in err[0]


def test_quaternion_roundtrip_sanity():
    T = _curvy(5)
    assert np.allclose(pose7_to_T(T_to_pose7(T)), T)
    assert np.allclose(np.linalg.norm(R_to_quat_xyzw(T[:, :3, :3]), axis=1), 1)
