"""VO figures as evo_traj / evo_ape users expect them, and TUM exports that evo reads directly.

* :func:`plot_trajectory`: left, the top view of the ground truth and of the estimate aligned
  onto it (the ATE's alignment, scale included with ``scale=True``), the estimate in its
  method's colour (``forestbench.core.palette``, as on the leaderboard); right, its position
  error (APE, m) along the ground-truth path with its RMSE (= ATE), mean and median, as
  ``evo_ape --plot`` draws it.
* :func:`export_tum`: the associated pose pairs of an evaluation as two TUM files with the
  same timestamps, so ``evo_ape tum GT EST -a`` pairs them one to one.

One top view for every figure (:data:`TOP_VIEWS`), seen from above: NED poses (TartanAir, the
synthetic forest, every ``vo bench`` figure) with east to the right and north up; OpenCV camera
axes (FinnForest's ground truth in ``vo eval``) with x to the right and z (forward) up, which is
the same picture (camera x is east, camera z north). Poses whose axes are unknown (a TUM file of
unknown origin) are drawn in the plane of the two axes along which the ground truth moves most.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from forestbench.core.conventions import pose7_to_T
from forestbench.core.palette import method_colour

from ..metrics.trajectory import associate_by_time, check_pair, horn_align
from .files import DEFAULT_RATE_HZ, write_tum

AXIS_NAMES = ("x", "y", "z")
#: axes of the poses -> ((horizontal, vertical) axis indices, their labels) of the top view
TOP_VIEWS = {
    "ned": ((1, 0), ("east y", "north x")),
    "opencv": ((0, 2), ("x (right)", "z (forward)")),
}
#: The estimate's colour where no method is named (``vo eval``).
ESTIMATE_COLOUR = "#1b4f72"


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
    """The ATE's alignment (metrics.trajectory.horn_align), applied to the estimate instead of the
    ground truth.

    horn_align gives R, t, s with residual |R gt + t - s est|; the estimate in the ground
    truth's frame is R^T (s est - t), with the same residuals.
    """
    gt_xyz, est_raw = np.asarray(gt7)[:, :3], np.asarray(est7)[:, :3]
    R, t, s, residuals = horn_align(gt_xyz, est_raw, scale)
    est_xyz = (s * est_raw - t) @ R
    dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(gt_xyz, axis=0), axis=1))])
    return AlignedPair(gt_xyz, est_xyz, residuals, dist, float(s))


def top_view_axes(gt_xyz: np.ndarray, axes: str | None = None) -> tuple[tuple[int, int], tuple[str, str]]:
    """((horizontal, vertical) axis indices, their labels) of the top view of ``gt_xyz`` (N, 3).

    axes: "ned" or "opencv" (:data:`TOP_VIEWS`); None (unknown axes): the two axes along which
    the ground truth spreads most, in axis order.
    """
    if axes is not None:
        if axes not in TOP_VIEWS:
            raise ValueError(f"axes must be one of {sorted(TOP_VIEWS)} or None, got {axes!r}")
        return TOP_VIEWS[axes]
    spread = np.ptp(np.asarray(gt_xyz), axis=0)
    a, b = sorted(np.argsort(spread)[-2:].tolist())
    return (a, b), (AXIS_NAMES[a], AXIS_NAMES[b])


def plot_trajectory(
    path: str | Path,
    gt7: np.ndarray,
    est7: np.ndarray,
    scale: bool = False,
    title: str = "",
    axes: str | None = "ned",
    method: str | None = None,
) -> Path:
    """Write the two-panel figure of the module docstring (PNG, or SVG/PDF by the file's suffix).

    gt7, est7: (N, 7) associated pose rows (:func:`paired_poses`); axes: the axes they are in
    ("ned", "opencv" or None when unknown: :func:`top_view_axes`); method: the estimate's method
    (its colour; None: :data:`ESTIMATE_COLOUR`).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pair = align_onto_ground_truth(gt7, est7, scale)
    (a, b), names = top_view_axes(pair.gt_xyz, axes)
    colour = ESTIMATE_COLOUR if method is None else method_colour(method)
    label = method or "estimate"
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, (top, err) = plt.subplots(1, 2, figsize=(11, 4.8), gridspec_kw={"width_ratios": [1, 1.25]})
    top.plot(pair.gt_xyz[:, a], pair.gt_xyz[:, b], "--", color="0.35", lw=1.4, label="ground truth")
    top.plot(
        pair.est_xyz[:, a],
        pair.est_xyz[:, b],
        "-",
        color=colour,
        lw=2.0,
        label=f"{label}, aligned" + (f" (scale {pair.scale:.3g})" if scale else ""),
    )
    top.plot(pair.gt_xyz[0, a], pair.gt_xyz[0, b], "o", color="0.2", ms=6, label="start")
    top.set_xlabel(f"{names[0]} [m]")
    top.set_ylabel(f"{names[1]} [m]")
    top.set_aspect("equal", adjustable="datalim")
    top.autoscale_view()
    top.grid(alpha=0.3)
    top.legend(loc="best", fontsize=9)
    top.set_title("top view, seen from above", fontsize=10)

    rmse = float(np.sqrt(np.mean(pair.ape_m**2)))
    err.plot(pair.dist_m, pair.ape_m, color=colour, lw=1.4, label=f"APE of {label}")
    for value, name, style in (
        (rmse, "rmse (ATE)", "-"),
        (float(np.mean(pair.ape_m)), "mean", "--"),
        (float(np.median(pair.ape_m)), "median", ":"),
    ):
        err.axhline(
            value,
            ls=style,
            color="0.15" if name.startswith("rmse") else "0.45",
            lw=1.0,
            label=f"{name} {value:.3f} m",
        )
    err.set_xlabel("distance along the ground truth [m]")
    err.set_ylabel("APE, translation [m]")
    err.set_ylim(bottom=0.0)
    err.grid(alpha=0.3)
    err.legend(loc="upper left", fontsize=9)
    err.set_title("error along the path", fontsize=10)
    if title:
        fig.suptitle(title, fontsize=11)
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
