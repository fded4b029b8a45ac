"""The per-pair metrics of a benchmark run: one pair's matches against its ground truth.

Composes the matching metrics (``metrics.matching``), the pose errors (``metrics.pose``) and the
depth labels (``loaders.labels``) into the rows of per_pair.parquet (``PER_PAIR_COLUMNS``).
Everything here is pure: no cache, no model, no file. Stage 2 of the runner
(``forestbench.run.evaluate``) reads the inputs and calls these.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from forestbench.core.types import Matches
from forestbench.loaders import labels, pairset
from forestbench.loaders.labels import label_depth_frames, project_frame, project_with_depth
from forestbench.metrics.estimation import estimate_relative_pose
from forestbench.metrics.matching import (
    EPI_THRESHOLDS,
    REPROJ_THRESHOLDS_PX,
    epi_metric_name,
    label_precision_recall,
    precision_at,
    reproj_metric_name,
    reprojection_precision,
    sym_epipolar_error,
)
from forestbench.metrics.pose import pose_error

PER_PAIR_COLUMNS = (
    ["run_id", "pair_idx", "name0", "name1", "group", "n_kpts0", "n_kpts1", "n_matches"]
    + [epi_metric_name(t) for t in EPI_THRESHOLDS]
    + [reproj_metric_name(t) for t in REPROJ_THRESHOLDS_PX]
    + [
        "label_precision",
        "label_recall",
        "R_err_deg",
        "t_err_deg",
        "pose_err_deg",
        "n_inliers",
        "inlier_ratio",
        "extract_ms",
        "match_ms",
        "estimate_ms",
    ]
)
#: Per-pair columns stored as int64 (counts and the pair index); the others are float64 or str.
PER_PAIR_INT_COLUMNS = ("pair_idx", "n_kpts0", "n_kpts1", "n_matches", "n_inliers")


def per_pair_frame(rows: list[dict]):
    """The per-pair DataFrame of metric rows (dicts keyed by PER_PAIR_COLUMNS), built column by column."""
    import pandas as pd

    cols = {c: [r[c] for r in rows] for c in PER_PAIR_COLUMNS}
    for c in PER_PAIR_INT_COLUMNS:
        cols[c] = np.asarray(cols[c], dtype=np.int64)
    return pd.DataFrame(cols, columns=PER_PAIR_COLUMNS)


@dataclass
class PairGT:
    """Ground truth of one pair as the metrics need it."""

    name0: str
    name1: str
    group: str
    K0: np.ndarray  # (3, 3)
    K1: np.ndarray  # (3, 3)
    T_0to1: np.ndarray  # (4, 4) camera 0 -> camera 1
    size0_wh: tuple[int, int] | None
    size1_wh: tuple[int, int] | None
    depth0: np.ndarray | None  # (H, W) metres of image 0, None without depth


def pair_gt(ps, p: int, depth0: np.ndarray | None = None) -> PairGT:
    """The PairGT of pair p of a PairSet (depth0: image 0's depth map, when the metrics use it)."""
    pair = ps[p]
    size_wh = np.asarray(ps.size_wh)
    return PairGT(
        str(pair.name0),
        str(pair.name1),
        str(pair.group),
        np.asarray(pair.K0, np.float64),
        np.asarray(pair.K1, np.float64),
        np.asarray(pair.T_0to1, np.float64),
        tuple(int(x) for x in size_wh[pair.idx0]),
        tuple(int(x) for x in size_wh[pair.idx1]),
        depth0,
    )


def depth_labels(
    frame0, frame1, T_0to1, *, image0=None, image1=None, colours0=None, colours1=None, reprojection0=None
) -> np.ndarray:
    """GT matches0 of a pair from its two ``DepthFrame``: ``PairSet.label`` with its defaults.

    The label settings are ``loaders.pairset.default_conf``.
    image0/image1: (H, W, 3) uint8, or colours0/colours1: the frames' colours at their keypoints
    (the features cache's), needed when the label config's colour filter is on;
    reprojection0: ``loaders.labels.reproject_frame`` of frame0 into image 1, shared with the metrics.
    """
    c = pairset.default_conf
    m0, _ = label_depth_frames(
        frame0,
        frame1,
        T_0to1,
        image0=image0,
        image1=image1,
        pos_th_px=c["pos_th_px"],
        neg_th_px=c["neg_th_px"],
        occlusion=c["occlusion"],
        occlusion_rel_tol=c["occlusion_rel_tol"],
        colour_th=c["colour_th"],
        matches1=False,
        reprojection0=reprojection0,
        colours0=colours0,
        colours1=colours1,
    )
    return m0


def _reprojected_kpts0(m: Matches, gt: PairGT, frame0=None, kpts0_all=None, reprojection0=None) -> np.ndarray:
    """GT projection of the matches' kpts0 into image 1 (no occlusion test), NaN where undefined;
    reuses frame0's unprojection where the matches index the keypoints it was built from."""
    if (
        frame0 is not None
        and m.idx0 is not None
        and kpts0_all is not None
        and np.array_equal(m.kpts0, kpts0_all[m.idx0])
    ):
        return project_frame(
            frame0, gt.K1, gt.T_0to1, index=m.idx0, size1_wh=gt.size1_wh, reprojection=reprojection0
        )
    return project_with_depth(
        m.kpts0, gt.depth0, gt.K0, gt.K1, gt.T_0to1, size1_wh=gt.size1_wh, occlusion=False
    )


def match_metrics(
    m: Matches,
    gt: PairGT,
    *,
    gt_matches0: np.ndarray | None = None,
    frame0=None,
    kpts0_all: np.ndarray | None = None,
    reprojection0=None,
) -> dict:
    """Match counts and precisions of one pair against the GT geometry (no estimation).

    gt_matches0: depth labels of the keypoints (label precision/recall; NaN without). frame0,
    kpts0_all, reprojection0 (optional): frame 0's ``DepthFrame``, the keypoints it was built from
    and its reprojection into image 1, reused by the reprojection metric; the numbers are the same.
    """
    row: dict = {"n_matches": len(m)}
    row.update(
        precision_at(
            sym_epipolar_error(m.kpts0, m.kpts1, gt.K0, gt.K1, gt.T_0to1), EPI_THRESHOLDS, epi_metric_name
        )
    )
    if gt.depth0 is not None:
        # One-way projection without the occlusion test: reprojection precision judges geometry only.
        row.update(
            reprojection_precision(
                m.kpts1, _reprojected_kpts0(m, gt, frame0, kpts0_all, reprojection0), REPROJ_THRESHOLDS_PX
            )
        )
    else:
        row.update({reproj_metric_name(t): float("nan") for t in REPROJ_THRESHOLDS_PX})
    if gt_matches0 is not None and m.idx0 is not None:
        row["label_precision"], row["label_recall"] = label_precision_recall(m.idx0, m.idx1, gt_matches0)
    else:
        row["label_precision"] = row["label_recall"] = float("nan")
    return row


def _sparse_labels(ps, frames, p: int, i0: int, i1: int):
    """(DepthFrame 0, depth labels matches0, frame 0's reprojection into image 1) of a sparse pair."""
    frame0, frame1 = frames.depth_frame(i0), frames.depth_frame(i1)
    reproj0 = labels.reproject_frame(frame0, frame1.K, ps.T_0to1[p], frame1.size_wh)
    rgb = pairset.default_conf["colour_th"] is not None
    gt_matches0 = depth_labels(
        frame0,
        frame1,
        ps.T_0to1[p],
        colours0=frames.colours(i0) if rgb else None,
        colours1=frames.colours(i1) if rgb else None,
        reprojection0=reproj0,
    )
    return frame0, gt_matches0, reproj0


def pair_metric_row(ps, frames, p: int, m: Matches, *, sparse: bool) -> dict:
    """Pair p's identity, keypoint counts, labels and match metrics (no pose, no times).

    ps: the PairSet; frames: its per-frame inputs, prepared once per frame
    (``forestbench.run.evaluate.FrameInputs``: ``depth(f)``, ``keypoints(f)`` (N, 2) f4, their
    ``colours(f)`` (N, 3) and ``depth_frame(f)``, the DepthFrame of those keypoints); sparse: m indexes
    the frames' keypoints (labels are computed), else a dense matcher's keypoints are its matches.
    """
    i0, i1 = (int(x) for x in ps.pair_frames[p])
    gt = pair_gt(ps, p, frames.depth(i0) if ps.has_depth else None)
    gt_matches0 = frame0 = k0 = reproj0 = None
    n0 = n1 = len(m)
    if sparse:
        k0, k1 = frames.keypoints(i0), frames.keypoints(i1)
        n0, n1 = len(k0), len(k1)
        if ps.has_depth:
            frame0, gt_matches0, reproj0 = _sparse_labels(ps, frames, p, i0, i1)
    row = {
        "pair_idx": p,
        "name0": gt.name0,
        "name1": gt.name1,
        "group": gt.group,
        "n_kpts0": n0,
        "n_kpts1": n1,
    }
    row.update(
        match_metrics(m, gt, gt_matches0=gt_matches0, frame0=frame0, kpts0_all=k0, reprojection0=reproj0)
    )
    return row


def pose_metrics(
    m: Matches, gt: PairGT, *, estimator: str, ransac_th_px: float, seed: int
) -> tuple[dict, np.ndarray]:
    """Robust relative pose of one pair (timed: estimate_ms) and its errors against the GT: (the pose
    columns of its row, the estimator's (M,) bool inlier mask over the matches)."""
    t0 = time.perf_counter()
    est = estimate_relative_pose(
        m.kpts0,
        m.kpts1,
        gt.K0,
        gt.K1,
        method=estimator,
        th_px=ransac_th_px,
        seed=seed,
        image_size0_wh=gt.size0_wh,
        image_size1_wh=gt.size1_wh,
    )
    row = {"estimate_ms": (time.perf_counter() - t0) * 1e3}
    row["R_err_deg"], row["t_err_deg"], row["pose_err_deg"] = pose_error(est.R, est.t, gt.T_0to1, est.success)
    row["n_inliers"] = est.n_inliers
    row["inlier_ratio"] = est.inlier_ratio
    return row, np.asarray(est.inliers, bool)
