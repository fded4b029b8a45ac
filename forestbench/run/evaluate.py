"""Stage 2: the per-pair table of a run, from the prediction cache and the pair set's GT only.

Pass 1 estimates every pair's relative pose (``run.pairs.pose_metrics``, timed as
``estimate_ms``) with nothing else running in the process; its RANSAC inlier masks are stored
for the drawings (``run.inliers``, ``inliers/<run_id>.h5``), never read by a metric. Pass 2
computes the untimed columns: depth labels, match precisions, keypoint counts and the cached model
times, preparing each frame once for all its pairs (depth map, cleaned depth, keypoints with their
colours from the features cache, and their unprojection with its KD-tree); it decodes no image.
In this process the two passes take the pairs READ_PAIRS at a time: each match table is read
once, estimated (one pair after another, each timed alone) and then scored. With ``workers > 1``
pass 1 runs here over all pairs first and pass 2 in that many processes, each scoring a
contiguous run of pairs (reading its matches again); the table is the same either way, in the
plan's pair order.
"""

from __future__ import annotations

import multiprocessing
from collections import OrderedDict, deque
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from contextlib import ExitStack
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from forestbench.core.errors import CacheExistsError, ConfigError
from forestbench.core.features_cache import read_colours
from forestbench.loaders.labels import DepthFrame, clean_depth
from forestbench.run.pairs import pair_gt, pair_metric_row, per_pair_frame, pose_metrics

from .export import usable_cores
from .inliers import inliers_config, inliers_path, write_inliers
from .plan import open_pairset
from .predictions import FEATURES_KIND, item_ms, read_cache, read_matches

#: Frames whose prepared inputs pass 2 keeps (pairs come in frame order: gaps 1..k of a sequence).
FRAMES_IN_MEMORY = 32
#: Pairs whose matches and frames are read in one go (their frames stay well within FRAMES_IN_MEMORY).
READ_PAIRS = 8


def evaluate(
    plan,
    *,
    progress: bool = True,
    workers: int = 1,
    cache_path: str | Path | None = None,
    features_path: str | Path | None = None,
):
    """Stage 2: the per-pair DataFrame (PER_PAIR_COLUMNS) of ``plan`` from its caches (or from
    ``cache_path`` and ``features_path``).

    Every planned pair must be exported (CacheExistsError names the first that is not).
    workers: processes for pass 2 (labels and metrics); 1 runs it in this process. The inlier
    masks of pass 1 are written to the run's inlier file (``run.inliers.inliers_path``) once the
    table is complete, unless ``cache_path`` names other matches than the run's cache.
    """
    if int(workers) < 1:
        raise ConfigError(f"--workers must be >= 1, got {workers}")
    path = Path(cache_path) if cache_path is not None else plan.cache_path
    fpath = features_path if features_path is not None else plan.features_path
    job = ScoreJob(
        str(plan.pairset_path),
        str(plan.pairset.source_root),
        str(path),
        str(fpath) if plan.kind == "sparse" else "",
        [int(p) for p in plan.pair_indices],
    )
    poses: list[tuple[dict, np.ndarray]] = []  # pass 1's (pose columns, inlier mask) of each pair
    with read_cache(path) as store:
        matches_hash = str(store.h5.attrs.get("config_hash", ""))
        blocks = _estimated_blocks(plan, store, job.pairs, poses, progress)
        if workers == 1:
            rows = score_pairs(job, plan.pairset, blocks)
        else:
            deque(blocks, maxlen=0)  # pass 1 alone (the blocks run and are dropped); the workers read again
            rows = _score_in_processes(job, int(workers))
    table = per_pair_frame([{"run_id": plan.run_id, **row, **pose} for row, (pose, _) in zip(rows, poses)])
    if cache_path is None:
        write_inliers(
            inliers_path(plan.out_dir, plan.run_id),
            inliers_config(plan.run_id, matches_hash),
            job.pairs,
            [m for _, m in poses],
        )
    return table


def _matches(store, p: int):
    """Pair p's matches and their cache item; CacheExistsError when the pair is not exported."""
    item = store.get(p)  # opened once: each HDF5 open costs ~0.3 ms
    if item is None:
        raise CacheExistsError(f"{store.path}: pair {p} is not exported; rerun the export stage")
    return read_matches(item), item


def _read_blocks(store, pairs: list[int]):
    """The pairs READ_PAIRS at a time (read as they are asked for), each a list of (pair, Matches,
    cache item)."""
    return (
        [(p, *_matches(store, p)) for p in pairs[b : b + READ_PAIRS]]
        for b in range(0, len(pairs), READ_PAIRS)
    )


def _estimated_blocks(plan, store, pairs: list[int], poses: list, progress: bool):
    """:func:`_read_blocks`, each block yielded once pass 1 has appended its pairs' (pose columns,
    inlier mask) to ``poses``: the estimates run one after another (pass 2's readers idle), each
    timed alone."""
    with tqdm(total=len(pairs), desc=f"evaluate {plan.baseline}", unit="pair", disable=not progress) as bar:
        for block in _read_blocks(store, pairs):
            poses += [
                pose_metrics(
                    m,
                    pair_gt(plan.pairset, p),
                    estimator=plan.estimator,
                    ransac_th_px=plan.ransac_th_px,
                    seed=plan.seed,
                )
                for p, m, _ in block
            ]
            bar.update(len(block))
            yield block


@dataclass
class ScoreJob:
    """Pass 2's work on a run of pairs, in a form another process can take (paths, no open files)."""

    pairset_path: str
    source_root: str
    cache_path: str
    features_path: str  # "" for a dense baseline (no features cache)
    pairs: list

    @property
    def sparse(self) -> bool:
        return bool(self.features_path)


def _score_in_processes(job: ScoreJob, workers: int) -> list[dict]:
    """Pass 2 split into ``workers`` contiguous runs of pairs, scored in spawned processes.

    The parts' rows are joined in pair order."""
    parts = np.array_split(np.asarray(job.pairs, np.int64), workers)
    jobs = [replace(job, pairs=part.tolist()) for part in parts if len(part)]
    if not jobs:
        return []
    ctx = multiprocessing.get_context("spawn")  # a fork would copy this process's open HDF5 handles
    with ProcessPoolExecutor(max_workers=len(jobs), mp_context=ctx) as pool:
        return [row for rows in pool.map(score_pairs, jobs) for row in rows]


def score_pairs(job: ScoreJob, pairset=None, blocks=None) -> list[dict]:
    """Pass 2 of ``job.pairs``: every column but run_id and the pose ones, one dict per pair in order.

    pairset: the open PairSet of ``job.pairset_path`` (opened here when None, as in a worker).
    blocks: the pairs' matches as :func:`_read_blocks` gives them (read here when None). The frames
    of a block are read by one thread per core (pass 2 is untimed), then its pairs scored in order.
    """
    ps = pairset if pairset is not None else open_pairset(job.pairset_path, job.source_root)
    pf, rows = np.asarray(ps.pair_frames), []
    with ExitStack() as stack:
        pool = stack.enter_context(ThreadPoolExecutor(usable_cores()))
        features = stack.enter_context(read_cache(job.features_path, FEATURES_KIND)) if job.sparse else None
        blocks = (
            _read_blocks(stack.enter_context(read_cache(job.cache_path)), job.pairs)
            if blocks is None
            else blocks
        )
        frames = FrameInputs(ps, features.items if job.sparse else None)
        for block in blocks:
            frames.read_ahead(pf[[p for p, _, _ in block]].reshape(-1), pool)
            rows += [_pair_row(job, ps, frames, p, m, item) for p, m, item in block]
    return rows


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

    def read_ahead(self, frames, pool) -> None:
        """Read the depth maps (cleaned too) of these frames in the pool's threads (HDF5's zlib
        releases the GIL)."""

        def depth_job(f):
            depth = self.ps.depth_stored(f)
            return {"depth": depth, "clean_depth": clean_depth(depth)}

        jobs = []
        for f in dict.fromkeys(int(x) for x in frames):
            have = self._items.get(f, {})
            if self.ps.has_depth and "depth" not in have:
                jobs.append((f, pool.submit(depth_job, f)))
        for f, fut in jobs:
            for what, value in fut.result().items():
                self._get(f, what, lambda _k, v=value: v)

    def depth(self, f: int):
        return self._get(f, "depth", self.ps.depth_stored)

    def clean_depth(self, f: int):
        return self._get(f, "clean_depth", lambda k: clean_depth(self.depth(k)))

    def keypoints(self, f: int) -> np.ndarray:
        """(N, 2) float32 keypoints of frame f from the prediction cache."""
        return self._get(f, "kpts", lambda k: np.asarray(self.feats_g[str(k)]["keypoints"][()], np.float32))

    def colours(self, f: int) -> np.ndarray:
        """(N, 3) float64 colours of frame f's cached keypoints (the features cache's, no image decoded)."""
        return self._get(f, "colours", lambda k: read_colours(self.feats_g[str(k)]))

    def extract_ms(self, f: int) -> float:
        """Extraction time of frame f; NaN for a warm-up call."""
        return self._get(f, "extract_ms", lambda k: item_ms(self.feats_g[str(k)], "extract_ms"))

    def depth_frame(self, f: int):
        """The ``DepthFrame`` of frame f's cached keypoints (depth at them, camera points, KD-tree)."""
        return self._get(
            f,
            "depth_frame",
            lambda k: DepthFrame(self.keypoints(k), self.clean_depth(k), self.ps.K[k], clean=False),
        )


def _pair_row(job: ScoreJob, ps, frames: FrameInputs, p: int, m, item) -> dict:
    """Pair p's row without run_id and the pose columns: counts, labels, precisions and cached model
    times, from its matches ``m`` and their cache ``item``."""
    i0, i1 = (int(x) for x in ps.pair_frames[p])
    row = pair_metric_row(ps, frames, p, m, sparse=job.sparse)
    row["extract_ms"] = frames.extract_ms(i0) + frames.extract_ms(i1) if job.sparse else 0.0
    row["match_ms"] = item_ms(item, "match_ms")
    return row
