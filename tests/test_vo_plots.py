"""VO figures and TUM exports (forestbench.vo.plots, `vo eval --plot/--export-tum`), checked with evo."""

from __future__ import annotations

import json

import numpy as np
import pytest

from forestbench.core.conventions import T_to_pose7, pose7_to_T
from forestbench.core.palette import method_colour
from forestbench.metrics.trajectory import evaluate_trajectory
from forestbench.vo import plots


def _curve(n=90, seed=0):
    """A planar-ish curvy path (NED: x north, y east, z small) as (N, 7) pose rows."""
    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    yaw = np.cumsum(rng.normal(0.0, 0.05, n))
    for i in range(1, n):
        c, s = np.cos(yaw[i]), np.sin(yaw[i])
        T[i, :3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
        T[i, :3, 3] = T[i - 1, :3, 3] + T[i, :3, :3] @ np.array([0.4, 0.0, 0.01 * np.sin(i / 5)])
    return T_to_pose7(T)


def _moved(pose7, scale=1.0, seed=1):
    """The path seen in another frame (rotated, shifted, scaled), with noise: what a VO estimate
    looks like."""
    rng = np.random.default_rng(seed)
    T = pose7_to_T(pose7)
    G = np.eye(4)
    a = 0.7
    G[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    G[:3, 3] = [5.0, -3.0, 1.0]
    out = G @ T
    out[:, :3, 3] = scale * out[:, :3, 3] + rng.normal(0.0, 0.05, (len(T), 3))
    return T_to_pose7(out)


@pytest.mark.parametrize("scale", [False, True])
def test_aligned_estimate_lies_on_the_ground_truth_and_its_rmse_is_the_ate(scale):
    gt = _curve()
    est = _moved(gt, scale=0.5 if scale else 1.0)
    pair = plots.align_onto_ground_truth(gt, est, scale)
    m = evaluate_trajectory(gt, est, scale=scale)
    assert float(np.sqrt(np.mean(pair.ape_m**2))) == pytest.approx(m.ate_m, rel=1e-9)
    np.testing.assert_allclose(np.linalg.norm(pair.est_xyz - pair.gt_xyz, axis=1), pair.ape_m, atol=1e-9)
    assert pair.ape_m.max() < 0.5  # noise of 0.05 m per axis; unaligned it is metres off
    assert np.linalg.norm(est[:, :3] - gt[:, :3], axis=1).mean() > 5.0
    assert pair.dist_m[0] == 0.0 and pair.dist_m[-1] == pytest.approx(0.4 * 89, rel=0.01)
    assert pair.scale == pytest.approx(m.scale)


def test_top_view_of_unknown_axes_is_the_plane_of_largest_motion():
    gt = _curve()
    assert plots.top_view_axes(gt[:, :3], None) == ((0, 1), ("x", "y"))  # not the small third axis
    assert plots.top_view_axes(gt[:, [0, 2, 1]], None) == ((0, 2), ("x", "z"))


def test_ned_and_camera_axes_give_the_same_top_view():
    """Seen from above: NED east right, north up; OpenCV camera axes x right, z up: the same picture."""
    from forestbench.core.conventions import ned_to_cv

    gt = _curve()
    T = pose7_to_T(gt)
    (a, b), names = plots.top_view_axes(gt[:, :3], "ned")
    assert names == ("east y", "north x")
    np.testing.assert_array_equal(gt[:, a], gt[:, 1])  # east to the right
    cv = ned_to_cv(T)[:, :3, 3]
    (c, d), _ = plots.top_view_axes(cv, "opencv")
    np.testing.assert_allclose(np.c_[cv[:, c], cv[:, d]], np.c_[gt[:, a], gt[:, b]], atol=1e-12)
    with pytest.raises(ValueError, match="axes must be one of"):
        plots.top_view_axes(gt[:, :3], "enu")


def _capture_top_views(monkeypatch) -> tuple[list, list]:
    """(x label, y label, x data, y data) of the ground-truth line of every figure saved from now on,
    and the colour of its estimate."""
    from matplotlib.colors import to_hex
    from matplotlib.figure import Figure

    seen, colours, save = [], [], Figure.savefig

    def spy(fig, *args, **kwargs):
        top = fig.axes[0]
        gt = top.lines[0]
        seen.append(
            (top.get_xlabel(), top.get_ylabel(), np.asarray(gt.get_xdata()), np.asarray(gt.get_ydata()))
        )
        colours.append(to_hex(top.lines[1].get_color()))
        return save(fig, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", spy)
    return seen, colours


class _Seq:
    """What the VO bench's scoring reads of a sequence."""

    def __init__(self, T_c2w_ned, dataset="tartanair"):
        self.T_c2w_ned, self.dataset = T_c2w_ned, dataset

    def __len__(self):
        return len(self.T_c2w_ned)


def test_vo_eval_plot_and_vo_bench_draw_a_trajectory_the_same_way(tmp_path, monkeypatch):
    """One TartanAir trajectory (NED) drawn by `vo eval --plot` and by the VO bench: the same top
    view, east to the right and north up."""
    from forestbench.cli import main
    from forestbench.vo import bench

    gt, est = _curve(40), _moved(_curve(40))
    np.savetxt(tmp_path / "pose_left.txt", gt)
    np.savetxt(tmp_path / "est.txt", est)
    seen, colours = _capture_top_views(monkeypatch)
    assert (
        main(
            [
                "vo",
                "eval",
                str(tmp_path / "pose_left.txt"),
                str(tmp_path / "est.txt"),
                "--plot",
                str(tmp_path / "eval.png"),
            ]
        )
        == 0
    )
    conf = {"scale": False, "seed": 0, "kitti_lengths": "5..40"}
    bench._sequence_row(
        "r0", "geometric-sift", "s", _Seq(pose7_to_T(gt)), pose7_to_T(est), 5.0, conf, tmp_path
    )
    assert len(seen) == 2
    for xlabel, ylabel, xs, ys in seen:
        assert (xlabel, ylabel) == ("east y [m]", "north x [m]")
        np.testing.assert_allclose(xs, gt[:, 1], atol=1e-9)
        np.testing.assert_allclose(ys, gt[:, 0], atol=1e-9)
    # the bench's estimate in its method's colour, as on the leaderboard; vo eval names no method
    assert colours == [plots.ESTIMATE_COLOUR, method_colour("geometric-sift")]


def _tum(path, times, pose7):
    np.savetxt(path, np.column_stack([times, pose7]), fmt="%.9f")
    return path


def test_vo_eval_plot_and_export_tum_are_read_by_evo_with_the_same_ape(tmp_path, capsys):
    """Timed files on two clocks (estimate 4 ms late, one extra pose): the export puts the scored
    pairs on one clock; evo's reader reads both files, and evo's APE on them equals our ATE."""
    from evo.core import metrics, sync
    from evo.tools import file_interface

    from forestbench.cli import main

    gt = _curve(120)
    est = _moved(gt)
    t = 1000.0 + np.arange(120) * 0.1
    gt_file = _tum(tmp_path / "gt.txt", t, gt)
    est_file = _tum(tmp_path / "est.txt", np.r_[t + 0.004, t[-1] + 0.1], np.vstack([est, est[-1:]]))
    fig = tmp_path / "figs" / "traj.png"
    out = tmp_path / "tum"
    assert (
        main(
            [
                "vo",
                "eval",
                str(gt_file),
                str(est_file),
                "--json",
                "--plot",
                str(fig),
                "--export-tum",
                str(out),
            ]
        )
        == 0
    )
    captured = capsys.readouterr()
    ours = json.loads(captured.out)  # --json keeps stdout one object; the file messages go to stderr
    assert "groundtruth.txt" in captured.err and str(fig) in captured.err
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and fig.stat().st_size > 20_000
    ref = file_interface.read_tum_trajectory_file(str(out / "groundtruth.txt"))
    traj = file_interface.read_tum_trajectory_file(str(out / "estimate.txt"))
    assert ref.num_poses == traj.num_poses == ours["n_poses"] == 120
    np.testing.assert_array_equal(ref.timestamps, traj.timestamps)  # one clock
    ref, traj = sync.associate_trajectories(ref, traj)
    traj.align(ref, correct_scale=False)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, traj))
    assert ape.get_statistic(metrics.StatisticsType.rmse) == pytest.approx(ours["ate_m"], rel=1e-6)


def test_vo_eval_export_of_untimed_files_uses_ten_hertz(tmp_path):
    from evo.tools import file_interface

    from forestbench.cli import main

    gt = _curve(40)
    np.savetxt(tmp_path / "gt.txt", gt)
    np.savetxt(tmp_path / "est.txt", _moved(gt))
    svg = tmp_path / "traj.svg"
    assert (
        main(
            [
                "vo",
                "eval",
                str(tmp_path / "gt.txt"),
                str(tmp_path / "est.txt"),
                "--export-tum",
                str(tmp_path / "x"),
                "--plot",
                str(svg),
            ]
        )
        == 0
    )
    est = file_interface.read_tum_trajectory_file(str(tmp_path / "x" / "estimate.txt"))
    np.testing.assert_allclose(est.timestamps, np.arange(40) / 10.0)
    assert svg.read_text().count('<g id="axes_') == 2  # the top view and the error along the path
