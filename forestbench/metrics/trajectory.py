"""Trajectory metrics with the TartanAir evaluator's semantics: ATE, RPE and kitti_score.

Pure numpy: this module never imports the CLI, a plotting library or a model.

Inputs are TartanAir pose rows ``tx ty tz qx qy qz qw`` (camera-to-world, NED
axes for TartanAir), one row per frame, ground truth and estimate of equal
length. What each number means (see docs/vo.md; the evaluator is
github.com/castacks/tartanair_tools, ``evaluation/tartanair_evaluator.py``):

* ATE (``ate_m``): positions only. Ground truth is aligned onto the estimate
  with Horn's closed form (SVD, reflection-corrected). With ``scale=True`` the
  evaluator's scale ``s = sum|gt_c|^2 / sum est_c . (R gt_c)`` (centred; not
  Umeyama's least-squares scale) multiplies the estimate. ATE is the RMSE of
  ``|R gt_i + t - s est_i|``. Without scale this equals evo's SE(3) APE RMSE.
* RPE and kitti_score work on trajectories re-expressed relative to their own
  first pose (``inv(T_0) @ T_i``); no axis change is applied, so estimates must
  use the ground truth's axes. With ``scale=True`` the estimate's positions are
  multiplied by ``1 / mean(|dp_est| / |dp_gt|)`` over consecutive steps with
  ``|dp_gt| > 1e-4`` (the evaluator's monocular rescale, ``rpe_scale``).
* RPE (``rpe_*``): the evaluator draws 10,000 random frame pairs (all N^2 pairs
  when N < 100) from an unseeded RNG; here the RNG is seeded, so the value is
  reproducible. Error ``E = inv(inv(est_j) est_i) @ (inv(gt_j) gt_i)``; the
  mean rotation angle and mean translation norm are reported.
  ``rpe1_*`` is the same error over consecutive frames (i, i+1) only.
* kitti_score: segments of 5, 10, ..., 40 m along the ground-truth path, every
  frame a start; per segment rotation and translation error divided by the
  length, averaged per length and then over lengths (rotation deg/m,
  translation as a fraction, x100 for ``kitti_trans_pct``).
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from forestbench.core.conventions import inv_T, pose7_to_T
from forestbench.core.errors import ConfigError, InputError
from forestbench.core.textio import (
    QUAT_NORM_TOL,  # the loaders' tolerance too: one rule for every pose file
    check_quaternions,
    read_number_rows,
    read_pose7_file,
)

log = logging.getLogger(__name__)

#: The evaluator's kitti_score segment lengths in metres.
TARTANAIR_KITTI_LENGTHS_M = (5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0, 40.0)
#: The KITTI benchmark's lengths, for long trajectories.
KITTI_LENGTHS_M = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
#: The evaluator samples this many random pairs for RPE (all pairs below sqrt of it).
RPE_MAX_PAIRS = 10_000
#: Consecutive ground-truth steps shorter than this are left out of the monocular rescale.
RESCALE_MIN_STEP_M = 1e-4
#: Largest time difference (s) of an associated ground-truth / estimate pair (evo's default).
ASSOCIATION_MAX_DIFF_S = 0.01


@dataclass
class TrajectoryMetrics:
    """Every number the evaluator reports, plus consecutive-frame RPE. Units in the names."""

    ate_m: float
    rpe_trans_m: float
    rpe_rot_rad: float
    rpe_rot_deg: float
    rpe1_trans_m: float
    rpe1_rot_rad: float
    rpe1_rot_deg: float
    kitti_trans_frac: float
    kitti_trans_pct: float
    kitti_rot_deg_per_m: float
    scale: float  # ATE scale s applied to the estimate (1.0 without scale=True)
    rpe_scale: float  # monocular rescale applied to the estimate for RPE/kitti (1.0 without scale=True)
    n_poses: int
    n_rpe_pairs: int
    seed: int
    kitti_lengths_m: list = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)


# --------------------------------------------------------------------------------------------
# reading pose files
# --------------------------------------------------------------------------------------------
def read_pose_file(path: str | Path, quat_tol: float = QUAT_NORM_TOL) -> np.ndarray:
    """Read a TartanAir 7-column pose file as (N, 7) float64 (see forestbench.core.textio.read_pose7_file)."""
    return read_pose7_file(path, quat_tol)


def read_timed_pose_file(
    path: str | Path, quat_tol: float = QUAT_NORM_TOL
) -> tuple[np.ndarray, np.ndarray | None]:
    """A pose file as ((N, 7) rows ``tx ty tz qx qy qz qw``, (N,) seconds or None).

    7 columns: TartanAir rows, no timestamps. 8 columns: TUM rows ``t tx ty tz qx qy qz qw`` whose
    times must not decrease; of rows sharing a time (TUM RGB-D's fr2_desk ground truth has two) the
    last is kept, as :func:`drop_repeated_times` says, and one warning line counts the dropped ones.
    InputError naming the file and line otherwise.
    """
    arr, lines = read_number_rows(path, (7, 8), "tx ty tz qx qy qz qw, or TUM t tx ty tz qx qy qz qw")
    if arr.shape[1] == 7:
        return check_quaternions(arr, lines, path, quat_tol), None
    t, pose7 = arr[:, 0], arr[:, 1:]
    back = np.flatnonzero(np.diff(t) < 0)
    if len(back):
        k = int(back[0]) + 1
        raise InputError(
            f"timestamp {t[k]:.9f} is before the previous row's {t[k - 1]:.9f}; expected "
            f"non-decreasing times",
            path,
            lines[k],
        )
    check_quaternions(pose7, lines, path, quat_tol)
    keep = drop_repeated_times(t)
    if len(keep) < len(t):
        first = lines[int(np.flatnonzero(np.diff(t) == 0)[0])]
        log.warning(
            "%s: %d rows repeat the timestamp of the next row (first at line %d) and were dropped; the last "
            "row of each time is kept, the one evo's association pairs",
            path,
            len(t) - len(keep),
            first,
        )
    return pose7[keep], t[keep]


def drop_repeated_times(times: np.ndarray) -> np.ndarray:
    """Indices of the rows to keep of non-decreasing ``times``: the last row of each time.

    evo's nearest-time association (``matching_time_indices``, a ``searchsorted(side="right")``)
    pairs an estimate time at or after a repeated ground-truth time with the last of its rows, so
    that row is the one kept (an estimate time just before it would get the first row in evo).
    """
    t = np.asarray(times)
    return np.flatnonzero(np.append(np.diff(t) != 0, True))


def associate_by_time(
    gt_times: np.ndarray, est_times: np.ndarray, max_diff_s: float = ASSOCIATION_MAX_DIFF_S
) -> tuple[np.ndarray, np.ndarray]:
    """(gt indices, est indices) of the pose pairs whose times differ by at most ``max_diff_s``.

    evo's nearest-time association (``evo.core.sync.matching_time_indices``), called as
    ``associate_trajectories`` calls it: the shorter trajectory's poses look for partners in the
    longer one, so no pose of the sparser clock is paired twice.
    """
    from evo.core.sync import matching_time_indices

    gt_t, est_t = np.asarray(gt_times, dtype=np.float64), np.asarray(est_times, dtype=np.float64)
    if len(est_t) < len(gt_t):
        i_est, i_gt = matching_time_indices(est_t, gt_t, max_diff=float(max_diff_s))
    else:
        i_gt, i_est = matching_time_indices(gt_t, est_t, max_diff=float(max_diff_s))
    return np.asarray(i_gt, dtype=np.int64), np.asarray(i_est, dtype=np.int64)


def check_pair(
    gt_pose7: np.ndarray, est_pose7: np.ndarray, gt_name: str = "ground truth", est_name: str = "estimate"
) -> tuple[np.ndarray, np.ndarray]:
    """Validate two pose arrays for evaluation; returns them as float64 (N, 7)."""
    gt = np.asarray(gt_pose7, dtype=np.float64)
    est = np.asarray(est_pose7, dtype=np.float64)
    for a, name in ((gt, gt_name), (est, est_name)):
        if a.ndim != 2 or a.shape[1] != 7:
            raise InputError(f"expected an (N, 7) array of poses, got shape {a.shape}", name)
        if not np.isfinite(a).all():
            raise InputError(f"NaN or inf in pose row {int(np.argmax(~np.isfinite(a).all(1)))}", name)
    if len(gt) != len(est):
        raise InputError(
            f"{len(est)} poses but the ground truth {gt_name} has {len(gt)}; "
            f"files must have one row per frame",
            est_name,
        )
    if len(gt) < 2:
        raise InputError(f"need at least 2 poses, got {len(gt)}", gt_name)
    return gt, est


# --------------------------------------------------------------------------------------------
# ATE
# --------------------------------------------------------------------------------------------
def horn_align(gt_xyz: np.ndarray, est_xyz: np.ndarray, scale: bool = False):
    """Align ground-truth positions (N, 3) onto estimated positions (N, 3), the evaluator's way.

    Returns (R (3,3), t (3,), s, residuals (N,)) with residual_i = |R gt_i + t - s est_i|.
    """
    gt_mean = gt_xyz.mean(axis=0)
    est_mean = est_xyz.mean(axis=0)
    gt_c = gt_xyz - gt_mean
    est_c = est_xyz - est_mean
    W = gt_c.T @ est_c  # sum of outer(gt_c_i, est_c_i)
    U, _, Vh = np.linalg.svd(W.T)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vh) < 0:  # a reflection is not a rotation
        S[2, 2] = -1.0
    R = U @ S @ Vh
    if scale:
        dots = float(np.sum(est_c * (gt_c @ R.T)))
        s = float(np.sum(gt_c * gt_c)) / dots
    else:
        s = 1.0
    # The estimate is scaled towards the ground truth (not the reverse): a tiny estimate cannot shrink ATE.
    t = s * est_mean - R @ gt_mean
    residuals = np.linalg.norm(gt_xyz @ R.T + t - s * est_xyz, axis=1)
    return R, t, s, residuals


def ate(gt_pose7: np.ndarray, est_pose7: np.ndarray, scale: bool = False) -> tuple[float, float]:
    """(ATE in metres, scale applied to the estimate) on raw positions."""
    _, _, s, res = horn_align(np.asarray(gt_pose7)[:, :3], np.asarray(est_pose7)[:, :3], scale)
    return float(np.sqrt(np.mean(res * res))), s


# --------------------------------------------------------------------------------------------
# RPE / kitti preprocessing
# --------------------------------------------------------------------------------------------
def shift_to_first(T: np.ndarray) -> np.ndarray:
    """``inv(T_0) @ T_i`` for poses (N, 4, 4): the trajectory seen from its own first pose."""
    return inv_T(T[0])[None] @ T


def monocular_rescale(gt_T: np.ndarray, est_T: np.ndarray) -> float:
    """The evaluator's factor ``1 / mean(|dp_est| / |dp_gt|)`` over steps with ``|dp_gt| > 1e-4``."""
    step_gt = np.linalg.norm(np.diff(gt_T[:, :3, 3], axis=0), axis=1)
    step_est = np.linalg.norm(np.diff(est_T[:, :3, 3], axis=0), axis=1)
    keep = step_gt > RESCALE_MIN_STEP_M
    if not keep.any():
        raise InputError(
            "ground truth never moves more than 1e-4 m between frames; scale=True cannot be computed",
            "ground truth",
        )
    ratio = float(np.mean(step_est[keep] / step_gt[keep]))
    if not ratio > 0 or not math.isfinite(ratio):
        raise InputError("the estimate does not move; scale=True cannot be computed", "estimate")
    return 1.0 / ratio


def _rotation_angle(R: np.ndarray) -> np.ndarray:
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(cos, -1.0, 1.0))


def relative_errors(gt_T: np.ndarray, est_T: np.ndarray, i: np.ndarray, j: np.ndarray):
    """Per pair (i, j): (translation norm m, rotation angle rad) of the evaluator's RPE error."""
    est_rel = inv_T(inv_T(est_T[j]) @ est_T[i])
    gt_rel = inv_T(gt_T[j]) @ gt_T[i]
    E = est_rel @ gt_rel
    return np.linalg.norm(E[:, :3, 3], axis=1), _rotation_angle(E[:, :3, :3])


def rpe_pairs(n: int, seed: int = 0, max_pairs: int = RPE_MAX_PAIRS) -> tuple[np.ndarray, np.ndarray]:
    """Frame pairs of the evaluator's RPE: all n^2 ordered pairs (i == j included) when
    n < sqrt(max_pairs), else ``max_pairs`` pairs drawn with replacement from a seeded RNG."""
    if max_pairs == 0 or n < math.sqrt(max_pairs):
        i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
        return i.ravel(), j.ravel()
    rng = np.random.default_rng(seed)
    ij = rng.integers(0, n, size=(max_pairs, 2))
    return ij[:, 0], ij[:, 1]


def kitti_score(
    gt_T: np.ndarray, est_T: np.ndarray, lengths_m: Sequence[float] = TARTANAIR_KITTI_LENGTHS_M
) -> tuple[float, float]:
    """(rotation deg/m, translation fraction) averaged per segment length, then over lengths.

    A segment starts at every frame and ends at the first frame whose ground-truth path
    distance exceeds the start's by more than the length; lengths without any segment are
    left out; NaN when no length has one.
    """
    steps = np.linalg.norm(np.diff(gt_T[:, :3, 3], axis=0), axis=1)
    dist = np.concatenate([[0.0], np.cumsum(steps)])
    n = len(dist)
    rot_means, tra_means = [], []
    for length in lengths_m:
        first = np.arange(n)
        last = np.searchsorted(dist, dist + length, side="right")  # first index with dist > start + length
        ok = last < n
        if not ok.any():
            continue
        first, last = first[ok], last[ok]
        d_gt = inv_T(gt_T[first]) @ gt_T[last]
        d_est = inv_T(est_T[first]) @ est_T[last]
        E = inv_T(d_est) @ d_gt
        rot_means.append(float(np.mean(_rotation_angle(E[:, :3, :3]) / length)))
        tra_means.append(float(np.mean(np.linalg.norm(E[:, :3, 3], axis=1) / length)))
    if not rot_means:
        return float("nan"), float("nan")
    return float(np.degrees(np.mean(rot_means))), float(np.mean(tra_means))


def parse_lengths(text: str | Sequence[float] | None) -> tuple[float, ...]:
    """``"5..40"`` (step = start), ``"100..800:100"``, ``"5,10,20"`` or a sequence -> lengths in metres."""
    if text is None:
        return TARTANAIR_KITTI_LENGTHS_M
    if not isinstance(text, str):
        return tuple(float(x) for x in text)
    try:
        if ".." in text:
            rng, _, step = text.partition(":")
            a, b = (float(x) for x in rng.split(".."))
            st = float(step) if step else a
            if a <= 0 or st <= 0 or b < a:
                raise ValueError
            k = int(round((b - a) / st))
            return tuple(a + st * i for i in range(k + 1))
        out = tuple(float(x) for x in text.split(","))
        if not out or min(out) <= 0:
            raise ValueError
        return out
    except ValueError:
        raise ConfigError(
            f"kitti lengths: expected 'A..B', 'A..B:STEP' or 'a,b,c' (metres > 0), got {text!r}"
        ) from None


# --------------------------------------------------------------------------------------------
# all together
# --------------------------------------------------------------------------------------------
def evaluate_trajectory(
    gt_pose7: np.ndarray,
    est_pose7: np.ndarray,
    scale: bool = False,
    seed: int = 0,
    kitti_lengths: Sequence[float] | str | None = None,
    max_pairs: int = RPE_MAX_PAIRS,
) -> TrajectoryMetrics:
    """Evaluate an estimated trajectory against ground truth, both (N, 7) TartanAir rows.

    ``scale=True`` is the monocular protocol (ATE scale and RPE/kitti rescale);
    ``seed`` fixes RPE's random pairs; ``kitti_lengths`` e.g. ``"100..800"``.
    """
    gt, est = check_pair(gt_pose7, est_pose7)
    lengths = parse_lengths(kitti_lengths)
    ate_m, s = ate(gt, est, scale)

    gt_T = shift_to_first(pose7_to_T(gt))
    est_T = shift_to_first(pose7_to_T(est))
    rpe_scale = monocular_rescale(gt_T, est_T) if scale else 1.0
    est_T[:, :3, 3] *= rpe_scale

    i, j = rpe_pairs(len(gt), seed, max_pairs)
    t_err, r_err = relative_errors(gt_T, est_T, i, j)
    k = np.arange(len(gt) - 1)
    t1_err, r1_err = relative_errors(gt_T, est_T, k, k + 1)
    kitti_rot, kitti_tra = kitti_score(gt_T, est_T, lengths)
    return TrajectoryMetrics(
        ate_m=ate_m,
        rpe_trans_m=float(t_err.mean()),
        rpe_rot_rad=float(r_err.mean()),
        rpe_rot_deg=float(np.degrees(r_err.mean())),
        rpe1_trans_m=float(t1_err.mean()),
        rpe1_rot_rad=float(r1_err.mean()),
        rpe1_rot_deg=float(np.degrees(r1_err.mean())),
        kitti_trans_frac=kitti_tra,
        kitti_trans_pct=100.0 * kitti_tra,
        kitti_rot_deg_per_m=kitti_rot,
        scale=float(s),
        rpe_scale=float(rpe_scale),
        n_poses=int(len(gt)),
        n_rpe_pairs=int(len(i)),
        seed=int(seed),
        kitti_lengths_m=[float(x) for x in lengths],
    )


def evaluate_files(
    gt_path: str | Path,
    est_path: str | Path,
    scale: bool = False,
    seed: int = 0,
    kitti_lengths: Sequence[float] | str | None = None,
    max_diff_s: float = ASSOCIATION_MAX_DIFF_S,
) -> TrajectoryMetrics:
    """:func:`evaluate_trajectory` on two pose files (:func:`read_timed_pose_file`); errors name the file."""
    gt, gt_t = read_timed_pose_file(gt_path)
    est, est_t = read_timed_pose_file(est_path)
    return evaluate_timed(
        gt,
        gt_t,
        est,
        est_t,
        gt_name=str(gt_path),
        est_name=str(est_path),
        scale=scale,
        seed=seed,
        kitti_lengths=kitti_lengths,
        max_diff_s=max_diff_s,
    )


def evaluate_timed(
    gt_pose7: np.ndarray,
    gt_times: np.ndarray | None,
    est_pose7: np.ndarray,
    est_times: np.ndarray | None,
    *,
    gt_name: str = "ground truth",
    est_name: str = "estimate",
    max_diff_s: float = ASSOCIATION_MAX_DIFF_S,
    **kwargs,
) -> TrajectoryMetrics:
    """Evaluate poses that may carry times: when both do, the pairs are associated by time
    (:func:`associate_by_time`) and ``n_poses`` counts the associated pairs; otherwise the
    rows pair up one to one and must be as many. ``kwargs`` go to :func:`evaluate_trajectory`.
    """
    if gt_times is not None and est_times is not None:
        i_gt, i_est = associate_by_time(gt_times, est_times, max_diff_s)
        if len(i_gt) < 2:
            raise InputError(
                f"{len(i_gt)} of its {len(est_pose7)} poses match a ground-truth time within "
                f"{max_diff_s:g} s; need at least 2 (do the files use the same clock?)",
                est_name,
            )
        gt_pose7, est_pose7 = np.asarray(gt_pose7)[i_gt], np.asarray(est_pose7)[i_est]
    elif len(gt_pose7) != len(est_pose7):
        raise InputError(
            f"{len(est_pose7)} poses but the ground truth {gt_name} has {len(gt_pose7)}; "
            f"files must have one row per frame (or both carry timestamps)",
            est_name,
        )
    return evaluate_trajectory(gt_pose7, est_pose7, **kwargs)
