"""VO figures as evo_traj / evo_ape users expect them, and TUM exports that evo reads directly.

* :func:`plot_trajectory`: left, the top view of the ground truth and of the estimate aligned
  onto it (the ATE's alignment, scale included with ``scale=True``), the estimate coloured by
  its position error; right, that error (APE, m) along the ground-truth path with its RMSE
  (= ATE), mean and median, as ``evo_ape --plot`` draws it.
* :func:`export_tum`: the associated pose pairs of an evaluation as two TUM files with the
  same timestamps, so ``evo_ape tum GT EST -a`` pairs them one to one.

The top view of a file's poses is the plane of the two axes along which the ground truth
moves most (north and east for TartanAir's NED; x and z for FinnForest's camera axes);
``vo bench`` draws its NED poses with east to the right and north up.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from forestbench.core.conventions import pose7_to_T

from ..metrics.trajectory import associate_by_time, check_pair, horn_align
from .files import DEFAULT_RATE_HZ, write_tum

AXIS_NAMES = ("x", "y", "z")


@dataclass
class AlignedPair:
    """Associated ground-truth and estimated positions, the estimate aligned onto the ground truth."""

    gt_xyz: np.ndarray  # (N, 3) ground-truth positions (m)
    est_xyz: np.ndarray  # (N, 3) estimate positions aligned onto them
    ape_m: np.ndarray  # (N,) position error after alignment: its RMSE is the ATE
    dist_m: np.ndarray  # (N,) distance travelled along the ground truth
    scale: float  # scale applied to the estimate (1.0 without scale=True)


def paired_poses(
    gt7: np.ndarray,
    gt_t: np.ndarray | None,
    est7: np.ndarray,
    est_t: np.ndarray | None,
    max_diff_s: float,
    gt_name: str = "ground truth",
    est_name: str = "estimate",
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(gt (N, 7), est (N, 7), times (N,)) of the pose pairs an evaluation scores.

    Both timed: evo's time association (the ground truth's times are kept); otherwise row by
    row, at ``i / 10 Hz``. InputError for unequal untimed files or fewer than 2 pairs.
    """
    if gt_t is not None and est_t is not None:
        i_gt, i_est = associate_by_time(gt_t, est_t, max_diff_s)
        gt7, est7, times = np.asarray(gt7)[i_gt], np.asarray(est7)[i_est], np.asarray(gt_t)[i_gt]
    else:
        times = np.asarray(gt_t) if gt_t is not None and len(gt_t) == len(gt7) else None
        times = np.arange(len(gt7)) / DEFAULT_RATE_HZ if times is None else times
    gt7, est7 = check_pair(gt7, est7, gt_name, est_name)
    return gt7, est7, np.asarray(times, dtype=np.float64)


def align_onto_ground_truth(gt7: np.ndarray, est7: np.ndarray, scale: bool = False) -> AlignedPair:
    """The ATE's alignment (metrics.trajectory.horn_align), applied to the estimate instead of the ground truth.

    horn_align gives R, t, s with residual |R gt + t - s est|; the estimate in the ground
    truth's frame is R^T (s est - t), with the same residuals.
    """
    gt_xyz, est_raw = np.asarray(gt7)[:, :3], np.asarray(est7)[:, :3]
    R, t, s, residuals = horn_align(gt_xyz, est_raw, scale)
    est_xyz = (s * est_raw - t) @ R
    dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(gt_xyz, axis=0), axis=1))])
    return AlignedPair(gt_xyz, est_xyz, residuals, dist, float(s))


def top_view_axes(gt_xyz: np.ndarray) -> tuple[int, int]:
    """The two axes along which the ground truth spreads most, in axis order."""
    spread = np.ptp(np.asarray(gt_xyz), axis=0)
    a, b = sorted(np.argsort(spread)[-2:].tolist())
    return a, b


def plot_trajectory(
    path: str | Path,
    gt7: np.ndarray,
    est7: np.ndarray,
    scale: bool = False,
    title: str = "",
    axis_names: tuple[str, str, str] = AXIS_NAMES,
    axes: tuple[int, int] | None = None,
) -> Path:
    """Write the two-panel figure of the module docstring (PNG, or SVG/PDF by the file's suffix).

    gt7, est7: (N, 7) associated pose rows (:func:`paired_poses`); axes: (horizontal,
    vertical) axis indices of the top view (None: :func:`top_view_axes`).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    pair = align_onto_ground_truth(gt7, est7, scale)
    a, b = top_view_axes(pair.gt_xyz) if axes is None else axes
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, (top, err) = plt.subplots(1, 2, figsize=(11, 4.8), gridspec_kw={"width_ratios": [1, 1.25]})
    top.plot(pair.gt_xyz[:, a], pair.gt_xyz[:, b], "--", color="0.35", lw=1.2, label="ground truth")
    top.plot(pair.gt_xyz[0, a], pair.gt_xyz[0, b], "o", color="0.35", ms=4)
    pts = pair.est_xyz[:, [a, b]]
    seg_err = (pair.ape_m[:-1] + pair.ape_m[1:]) / 2.0
    lines = LineCollection(np.stack([pts[:-1], pts[1:]], axis=1), cmap="viridis", linewidths=2.0)
    lines.set_array(seg_err)
    top.add_collection(lines)
    top.plot(
        [],
        [],
        color=plt.get_cmap("viridis")(0.7),
        lw=2.0,
        label="estimate, aligned" + (f" (scale {pair.scale:.3g})" if scale else ""),
    )
    fig.colorbar(lines, ax=top, label="APE [m]", fraction=0.046, pad=0.04)
    top.set_xlabel(f"{axis_names[a]} [m]")
    top.set_ylabel(f"{axis_names[b]} [m]")
    top.set_aspect("equal", adjustable="datalim")
    top.autoscale_view()
    top.grid(alpha=0.3)
    top.legend(loc="best", fontsize=8)
    top.set_title("top view", fontsize=9)

    rmse = float(np.sqrt(np.mean(pair.ape_m**2)))
    err.plot(pair.dist_m, pair.ape_m, color="0.2", lw=1.0, label="APE")
    for value, name, style in (
        (rmse, "rmse (ATE)", "-"),
        (float(np.mean(pair.ape_m)), "mean", "--"),
        (float(np.median(pair.ape_m)), "median", ":"),
    ):
        err.axhline(
            value,
            ls=style,
            color="tab:red" if name.startswith("rmse") else "tab:blue",
            lw=1.0,
            label=f"{name} {value:.3f} m",
        )
    err.set_xlabel("distance along the ground truth [m]")
    err.set_ylabel("APE, translation [m]")
    err.set_ylim(bottom=0.0)
    err.grid(alpha=0.3)
    err.legend(loc="upper left", fontsize=8)
    err.set_title("error along the path", fontsize=9)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def export_tum(
    out_dir: str | Path, gt7: np.ndarray, est7: np.ndarray, times: np.ndarray
) -> tuple[Path, Path]:
    """Write DIR/groundtruth.txt and DIR/estimate.txt: the pose pairs as TUM rows on one clock.

    Poses stay in the axes they were read in (the estimate is not aligned: evo aligns it).
    """
    out = Path(out_dir)
    gt_path = write_tum(out / "groundtruth.txt", pose7_to_T(gt7), timestamps=times)
    est_path = write_tum(out / "estimate.txt", pose7_to_T(est7), timestamps=times)
    return gt_path, est_path
