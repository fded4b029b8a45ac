"""`vo eval` on real-world TUM files: repeated timestamps (TUM RGB-D fr2_desk's ground truth has two
rows at 1311868229.5760), evo's own API as the reference, and JSON output without NaN."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest

from forestbench.cli import main
from forestbench.core.conventions import R_to_quat_xyzw
from forestbench.metrics.trajectory import drop_repeated_times, evaluate_files, read_timed_pose_file

T0 = 1311868216.0  # fr2_desk's clock: 10 digits before the point, 4 after in the files


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _tum_rows(t: np.ndarray, xyz: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    q = R_to_quat_xyzw(np.stack([_rot_z(a) for a in yaw]))
    return np.column_stack([t, xyz, q])


def _write(path, rows) -> None:
    np.savetxt(path, rows, fmt=["%.4f"] + ["%.7f"] * 7)


@pytest.fixture
def files(tmp_path):
    """GT at 100 Hz with one time written twice (the second row 5 cm away, as a re-sent mocap
    sample), an estimate at 30 Hz in another frame with noise; an estimate time lands exactly on
    the repeated one. Returns (gt, est, gt without the second repeated row)."""
    rng = np.random.default_rng(3)
    n = 300
    t = T0 + 0.01 * np.arange(n)
    s = np.linspace(0, 3, n)
    xyz = np.column_stack([np.cos(s), np.sin(s), 0.1 * s])
    yaw = s + np.pi / 2
    gt = _tum_rows(t, xyz, yaw)
    k = 150  # the repeated time
    twin = gt[k].copy()
    twin[1:4] += [0.05, -0.03, 0.02]
    gt_rep = np.insert(gt, k + 1, twin, axis=0)
    est_idx = np.arange(0, n, 3)
    assert k in est_idx
    R, shift = _rot_z(0.7), np.array([2.0, -1.0, 0.5])
    est_xyz = xyz[est_idx] @ R.T + shift + rng.normal(0, 0.01, (len(est_idx), 3))
    est = _tum_rows(t[est_idx], est_xyz, yaw[est_idx] + 0.7)
    paths = tmp_path / "gt.txt", tmp_path / "est.txt", tmp_path / "gt_first.txt"
    _write(paths[0], gt_rep)
    _write(paths[1], est)
    _write(paths[2], np.delete(gt_rep, k + 1, axis=0))
    return paths


def _evo_ape_rmse(gt, est) -> float:
    """What `evo_ape tum GT EST -a` prints as rmse: nearest-time association, SE(3) Umeyama
    alignment of the estimate onto the reference, RMSE of the translation errors."""
    from evo.core import metrics, sync
    from evo.tools import file_interface

    ref, e = (
        file_interface.read_tum_trajectory_file(str(gt)),
        file_interface.read_tum_trajectory_file(str(est)),
    )
    ref, e = sync.associate_trajectories(ref, e, max_diff=0.01)
    e.align(ref, correct_scale=False)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, e))
    return float(ape.get_statistic(metrics.StatisticsType.rmse))


def test_repeated_time_keeps_the_row_evo_pairs_and_equals_evo_ape(files, caplog):
    gt, est, gt_first = files
    with caplog.at_level(logging.WARNING, logger="forestbench.metrics.trajectory"):
        pose7, times = read_timed_pose_file(gt)
    assert len(pose7) == 300 and np.all(np.diff(times) > 0)
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 1 and "gt.txt: 1 rows repeat the timestamp" in lines[0] and "line 151" in lines[0]
    ours = evaluate_files(gt, est).ate_m
    reference = _evo_ape_rmse(gt, est)
    assert ours == pytest.approx(reference, rel=1e-6)
    # The twin rows differ enough that keeping the other one is caught.
    assert abs(_evo_ape_rmse(gt_first, est) - reference) > 1e-4 * reference


def test_drop_repeated_times_keeps_the_last_of_each():
    assert drop_repeated_times(np.array([0.0, 1.0, 1.0, 1.0, 2.0, 3.0, 3.0])).tolist() == [0, 3, 4, 6]
    assert drop_repeated_times(np.array([5.0])).tolist() == [0]


def test_cli_json_has_null_not_nan_and_one_warning_line(files, capsys):
    """A 3 m trajectory has no 5..40 m kitti segment: kitti_* are NaN, printed as null."""
    gt, est, _ = files
    assert main(["vo", "eval", str(gt), str(est), "--json"]) == 0
    out = capsys.readouterr().out

    def no_nan(token):
        raise AssertionError(f"{token} in the JSON output")

    d = json.loads(out, parse_constant=no_nan)
    assert d["kitti_trans_pct"] is None and d["kitti_rot_deg_per_m"] is None
    assert d["ate_m"] == pytest.approx(_evo_ape_rmse(gt, est), rel=1e-6) and d["n_poses"] == 100


def test_cli_warns_once_on_stderr(files, tmp_path):
    import subprocess
    import sys

    from helpers import REPO

    gt, est, _ = files
    out = subprocess.run(
        [sys.executable, "-m", "forestbench", "vo", "eval", str(gt), str(est), "--json"],
        cwd=REPO,
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stderr
    assert [line for line in out.stderr.splitlines() if "repeat" in line] == [out.stderr.strip()]
    json.loads(out.stdout)
