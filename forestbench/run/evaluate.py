"""Stage 2: the per-pair table of a run, from the prediction cache and the pair set's GT only.

Pass 1 estimates every pair's relative pose (``metrics.pairs.pose_metrics``, timed as
``estimate_ms``) with nothing else running in the process. Pass 2 computes the untimed columns:
depth labels, match precisions, keypoint counts and the cached model times, preparing each frame
once for all its pairs (depth map, cleaned depth, image, keypoints and their unprojection with
its KD-tree). Pass 2 runs here or, with ``workers > 1``, in that many processes, each scoring a
contiguous run of pairs; the table is the same either way, in the plan's pair order.
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import CacheExistsError, ConfigError
from ..metrics.pairs import depth_labels, match_metrics, pair_gt, per_pair_frame, pose_metrics
from .export import progress_bar
from .predictions import item_ms, read_cache, read_matches

log = logging.getLogger(__name__)

#: Frames whose prepared inputs pass 2 keeps (pairs come in frame order: gaps 1..k of a sequence).
FRAMES_IN_MEMORY = 32


def evaluate(plan, *, progress: bool = True, workers: int = 1, cache_path: str | Path | None = None):
    """Stage 2: the per-pair DataFrame (PER_PAIR_COLUMNS) of ``plan`` from its cache (or ``cache_path``).

    Every planned pair must be exported (CacheExistsError names the first that is not).
    workers: processes for pass 2 (labels and metrics); 1 runs it in this process.
    """
    if int(workers) < 1:
        raise ConfigError(f"--workers must be >= 1, got {workers}")
    path = Path(cache_path) if cache_path is not None else plan.cache_path
    pairs = [int(p) for p in plan.pair_indices]
    with read_cache(path) as h5:
        poses = _estimate_poses(plan, h5, pairs, progress)
    job = ScoreJob(str(plan.pairset_path), str(plan.pairset.source_root), str(path), plan.kind == "sparse",
                   plan.run_id, pairs)
    rows = score_pairs(job, plan.pairset) if workers == 1 else _score_in_processes(job, int(workers))
    return per_pair_frame([{**row, **pose} for row, pose in zip(rows, poses)])


def _matches(h5, path, p: int):
    key = f"matches/{p}"
    if key not in h5 or not bool(h5[key].attrs.get("done", False)):
        raise CacheExistsError(f"{path}: pair {p} is not exported; rerun the export stage")
    return read_matches(h5[key]), h5[key]


def _estimate_poses(plan, h5, pairs: list[int], progress: bool) -> list[dict]:
    """Pass 1: the pose columns of every pair, each estimate timed alone."""
    rows = []
    for p in progress_bar(pairs, progress, desc=f"estimate {plan.baseline}", unit="pair"):
        m, _ = _matches(h5, h5.filename, p)
        rows.append(pose_metrics(m, pair_gt(plan.pairset, p), estimator=plan.estimator,
                                 ransac_th_px=plan.ransac_th_px, seed=plan.seed))
    return rows


@dataclass
class ScoreJob:
    """Pass 2's work on a run of pairs, in a form another process can take (paths, no open files)."""

    pairset_path: str
    source_root: str
    cache_path: str
    sparse: bool
    run_id: str
    pairs: list


def _score_in_processes(job: ScoreJob, workers: int) -> list[dict]:
    """Pass 2 split into ``workers`` contiguous runs of pairs, scored in spawned processes, joined in order."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor
    from dataclasses import replace

    parts = [list(a) for a in np.array_split(np.asarray(job.pairs, np.int64), workers) if len(a)]
    jobs = [replace(job, pairs=[int(p) for p in part]) for part in parts]
    ctx = multiprocessing.get_context("spawn")  # a fork would copy this process's open HDF5 handles
    with ProcessPoolExecutor(max_workers=len(jobs), mp_context=ctx) as pool:
        return [row for rows in pool.map(score_pairs, jobs) for row in rows]


def score_pairs(job: ScoreJob, pairset=None) -> list[dict]:
    """Pass 2 of ``job.pairs``: every column but the pose ones, one dict per pair in order.

    pairset: the open PairSet of ``job.pairset_path`` (opened here when None, as in a worker).
    """
    from .plan import open_pairset

    ps = pairset if pairset is not None else open_pairset(job.pairset_path, job.source_root)
    with read_cache(job.cache_path) as h5:
        frames = FrameInputs(ps, h5["features"] if job.sparse else None)
        return [_pair_row(job, ps, h5, frames, p) for p in job.pairs]


class FrameInputs:
    """Per-frame inputs of the metrics, prepared once for all the pairs of a frame (most recent frames).

    Depth maps stay in the pair set's stored dtype (float16 by default): the labels and metrics
    sample them in float64, so the numbers equal those of ``PairSet.depth``'s float32 maps.
    """

    def __init__(self, ps, feats_g=None, size: int = FRAMES_IN_MEMORY):
        self.ps, self.feats_g, self.size = ps, feats_g, size
        self._items: OrderedDict = OrderedDict()

    def _get(self, f: int, what: str, make):
        items = self._items.setdefault(int(f), {})
        self._items.move_to_end(int(f))
        if len(self._items) > self.size:
            self._items.popitem(last=False)
        if what not in items:
            items[what] = make(int(f))
        return items[what]

    def depth(self, f: int):
        return self._get(f, "depth", self.ps.depth_stored)

    def clean_depth(self, f: int):
        from forestbench.loaders.labels import clean_depth

        return self._get(f, "clean_depth", lambda k: clean_depth(self.depth(k)))

    def image(self, f: int):
        return self._get(f, "image", self.ps.image)

    def keypoints(self, f: int) -> np.ndarray:
        """(N, 2) float32 keypoints of frame f from the prediction cache."""
        return self._get(f, "kpts", lambda k: np.asarray(self.feats_g[str(k)]["keypoints"][()], np.float32))

    def extract_ms(self, f: int) -> float:
        """Extraction time of frame f; NaN for a warm-up call."""
        return self._get(f, "extract_ms", lambda k: item_ms(self.feats_g[str(k)], "extract_ms"))

    def depth_frame(self, f: int):
        """The ``DepthFrame`` of frame f's cached keypoints (depth at them, camera points, KD-tree)."""
        from forestbench.loaders.labels import DepthFrame

        return self._get(f, "depth_frame", lambda k: DepthFrame(self.keypoints(k), self.clean_depth(k),
                                                                  self.ps.K[k], clean=False))


def _labels(ps, frames: FrameInputs, p: int, i0: int, i1: int):
    """(DepthFrame 0, depth labels matches0, frame 0's reprojection into image 1) of a sparse pair."""
    from forestbench.loaders import DEFAULT_LABEL_CONF
    from forestbench.loaders.labels import reproject_frame

    frame0, frame1 = frames.depth_frame(i0), frames.depth_frame(i1)
    reproj0 = reproject_frame(frame0, frame1.K, ps.T_0to1[p], frame1.size_wh)
    rgb = DEFAULT_LABEL_CONF["colour_th"] is not None
    gt_matches0 = depth_labels(frame0, frame1, ps.T_0to1[p], image0=frames.image(i0) if rgb else None,
                               image1=frames.image(i1) if rgb else None, reprojection0=reproj0)
    return frame0, gt_matches0, reproj0


def _pair_row(job: ScoreJob, ps, h5, frames: FrameInputs, p: int) -> dict:
    """Pair p's row without the pose columns: counts, labels, precisions and cached model times."""
    m, item = _matches(h5, job.cache_path, p)
    i0, i1 = (int(x) for x in ps.pair_frames[p])
    gt = pair_gt(ps, p, frames.depth(i0) if ps.has_depth else None)
    gt_matches0 = frame0 = k0 = reproj0 = None
    n0 = n1 = len(m)  # a dense matcher's keypoints are its matches
    if job.sparse:
        k0, k1 = frames.keypoints(i0), frames.keypoints(i1)
        n0, n1 = len(k0), len(k1)
        if ps.has_depth:
            frame0, gt_matches0, reproj0 = _labels(ps, frames, p, i0, i1)
    row = {"run_id": job.run_id, "pair_idx": p, "name0": gt.name0, "name1": gt.name1, "group": gt.group,
           "n_kpts0": n0, "n_kpts1": n1}
    row.update(match_metrics(m, gt, gt_matches0=gt_matches0, frame0=frame0, kpts0_all=k0, reprojection0=reproj0))
    row["extract_ms"] = frames.extract_ms(i0) + frames.extract_ms(i1) if job.sparse else 0.0
    row["match_ms"] = item_ms(item, "match_ms")
    return row
