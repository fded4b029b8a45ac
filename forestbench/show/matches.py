"""What a drawing of one run on one pair shows, read from the run's caches and tables (never recomputed).

The matches come from the run's matches cache (``run.predictions``); the pose error, match count and
inlier count from per_pair.parquet. Each match is classified against the pair set's ground truth:
by the reprojection of its image-0 keypoint with depth (where the pair set has depth and the
keypoint's depth is valid), else by its symmetric epipolar error; a match whose reprojection is
undefined on a pair set with depth is unlabelled. The RANSAC inlier mask is the one stage 2 stored
(``run.inliers``, ``inliers/<run_id>.h5``); for a run evaluated before the masks were
stored (or a file that is not the run's) it is the seeded estimator's on the cached matches, with
the run's estimator, threshold and seed, and is checked against the stored inlier count.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from forestbench.core.errors import ConfigError, InputError, SchemaError
from forestbench.core.types import Matches
from forestbench.loaders.labels import project_with_depth
from forestbench.metrics.estimation import estimate_relative_pose
from forestbench.metrics.matching import reprojection_error, sym_epipolar_error
from forestbench.run.inliers import inliers_config, inliers_path, read_inlier_mask
from forestbench.run.predictions import read_cache, read_matches

log = logging.getLogger(__name__)

#: Match labels of a drawing.
CORRECT, WRONG, UNLABELLED = 1, 0, -1
#: A match is correct when its GT reprojection lies within this many pixels of its keypoint 1 (the
#: middle reproj_prec threshold of the tables) ...
REPROJ_TH_PX = 3.0
#: ... or, on a pair set without depth, when its symmetric epipolar error is below this (the
#: leaderboard's primary precision threshold, P@1e-3).
EPI_TH = 1e-3


@dataclass
class RunRef:
    """One run of a results folder, as a drawing needs it (a runs.parquet row, its paths resolved)."""

    run_id: str
    baseline: str
    pairset_hash: str
    pairset_path: Path
    cache_path: Path
    estimator: str
    ransac_th_px: float
    seed: int
    max_keypoints: int
    inliers_path: Path | None = None  # stage 2's inlier masks (None: re-estimated for drawing)

    @property
    def label(self) -> str:
        """``baseline`` with its keypoint budget where it has one (``aliked-lightglue@2048``)."""
        return self.baseline + (f"@{self.max_keypoints}" if self.max_keypoints > 0 else "")


@dataclass
class PairDrawing:
    """Everything one panel draws: images, matches, their labels and inliers, and the title's numbers.

    kpts0, kpts1 (M, 2) f4 pixels; labels (M,) int8 CORRECT/WRONG/UNLABELLED; inliers (M,) bool.
    """

    run: RunRef
    pair_idx: int
    name0: str
    name1: str
    gap: int
    overlap: float
    image0: np.ndarray
    image1: np.ndarray
    kpts0: np.ndarray
    kpts1: np.ndarray
    labels: np.ndarray
    inliers: np.ndarray
    pose_err_deg: float
    labelled_by: str  # "reproj<=3px", "epi<1e-3"


def run_refs(results_dir: str | Path, runs) -> list[RunRef]:
    """The RunRef of every matching run (a row with a matches cache) of a runs.parquet DataFrame."""
    results_dir = Path(results_dir)
    out = []
    for rec in runs.to_dict("records"):
        if "cache" not in rec or not isinstance(rec.get("cache"), str) or not rec["cache"]:
            continue  # a VO run: no matches cache
        cache = Path(rec["cache"])
        ps = Path(str(rec.get("pairset", "")))
        out.append(
            RunRef(
                run_id=str(rec["run_id"]),
                baseline=str(rec["baseline"]),
                pairset_hash=str(rec.get("pairset_hash", "")),
                pairset_path=ps if ps.is_absolute() or ps.exists() else results_dir / ps,
                cache_path=cache if cache.is_absolute() else results_dir / cache,
                estimator=str(rec.get("estimator", "poselib")),
                ransac_th_px=float(rec.get("ransac_th_px", 1.0)),
                seed=int(rec.get("seed", 0)),
                max_keypoints=int(rec.get("max_keypoints", -1)),
                inliers_path=inliers_path(results_dir, str(rec["run_id"])),
            )
        )
    return out


def choose_run(
    refs: list[RunRef],
    pairset_hash: str,
    baseline: str,
    *,
    max_keypoints: int | None = None,
    run_id: str | None = None,
    where: str = "",
) -> RunRef:
    """The one run of ``baseline`` on the pair set (its config hash); ConfigError, naming the choices,
    when there is none or several and neither ``max_keypoints`` nor ``run_id`` picks one."""
    on_ps = [r for r in refs if r.pairset_hash == pairset_hash]
    cands = [r for r in on_ps if r.baseline == baseline]
    if run_id is not None:
        cands = [r for r in cands if r.run_id == run_id or r.run_id.startswith(run_id)]
    if max_keypoints is not None:
        cands = [r for r in cands if r.max_keypoints == int(max_keypoints)]
    if len(cands) == 1:
        return cands[0]
    if not cands:
        have = sorted({r.label for r in on_ps}) or ["none"]
        raise ConfigError(
            f"{where}: no run of {baseline!r} on this pair set"
            + (f" with --max-keypoints {max_keypoints}" if max_keypoints is not None else "")
            + (f" with --run {run_id}" if run_id is not None else "")
            + f"; runs on it: {', '.join(have)}"
        )
    choices = ", ".join(f"{r.run_id[:12]} (max_keypoints {r.max_keypoints})" for r in cands)
    raise ConfigError(
        f"{where}: {len(cands)} runs of {baseline!r} on this pair set ({choices}); "
        "pick one with --max-keypoints K or --run RUN_ID"
    )


def classify_matches(
    kpts0: np.ndarray,
    kpts1: np.ndarray,
    K0: np.ndarray,
    K1: np.ndarray,
    T_0to1: np.ndarray,
    depth0: np.ndarray | None = None,
    *,
    size1_wh: tuple[int, int] | None = None,
    reproj_th_px: float = REPROJ_TH_PX,
    epi_th: float = EPI_TH,
) -> tuple[np.ndarray, str]:
    """(labels (M,) int8, what labelled them) of matches kpts0 <-> kpts1 (M, 2) pixels.

    With depth0 (H, W) metres: CORRECT where keypoint 0's GT reprojection (no occlusion test, as the
    reproj_prec metric) lies within ``reproj_th_px`` of keypoint 1, WRONG beyond, UNLABELLED where the
    reprojection is undefined. Without depth: CORRECT where the symmetric epipolar error is below
    ``epi_th``, else WRONG (an undefined error, as on a zero-baseline pair, counts as wrong).
    """
    kpts0 = np.asarray(kpts0, np.float64).reshape(-1, 2)
    kpts1 = np.asarray(kpts1, np.float64).reshape(-1, 2)
    if depth0 is not None:
        proj = project_with_depth(kpts0, depth0, K0, K1, T_0to1, size1_wh=size1_wh, occlusion=False)
        err = reprojection_error(kpts1, proj)
        labels = np.where(np.isfinite(err), np.where(err <= reproj_th_px, CORRECT, WRONG), UNLABELLED)
        return labels.astype(np.int8), f"reproj<={reproj_th_px:g}px"
    err = sym_epipolar_error(kpts0, kpts1, K0, K1, T_0to1)
    labels = np.where(np.isfinite(err) & (err < epi_th), CORRECT, WRONG)
    return labels.astype(np.int8), f"epi<{epi_th:g}"


def read_run_matches(run: RunRef, pair_idx: int) -> tuple[Matches, str]:
    """(the cached matches of one pair of a run, the matches cache's config hash); InputError when
    the cache or the pair is missing."""
    if not run.cache_path.is_file():
        raise InputError(f"matches cache of run {run.run_id[:12]} ({run.baseline}) not found", run.cache_path)
    with read_cache(run.cache_path) as store:
        item = store.get(int(pair_idx))  # None unless the item is complete
        if item is None:
            raise InputError(
                f"pair {pair_idx} is not in the cache", run.cache_path, key=f"matches/{pair_idx}"
            )
        return read_matches(item), str(store.h5.attrs.get("config_hash", ""))


def run_inliers(run: RunRef, pair_idx: int, m: Matches, matches_config_hash: str, pair, sizes) -> np.ndarray:
    """Pair ``pair_idx``'s inlier mask as stage 2 stored it; re-estimated with the run's seeded
    estimator on its cached matches ``m`` (logged) when the run has no stored masks or they are not
    its own. pair: the pair set's Pair (K0, K1); sizes: the images' (w, h)."""
    if run.inliers_path is not None:
        config = inliers_config(run.run_id, matches_config_hash)
        try:
            return read_inlier_mask(run.inliers_path, config, pair_idx, len(m.kpts0))
        except FileNotFoundError:
            log.info("run %s: no stored inlier masks (evaluated before they were stored)", run.run_id)
        except SchemaError as exc:
            log.warning("%s; the inliers are re-estimated", exc)
    est = estimate_relative_pose(
        m.kpts0,
        m.kpts1,
        pair.K0,
        pair.K1,
        method=run.estimator,
        th_px=run.ransac_th_px,
        seed=run.seed,
        image_size0_wh=sizes[0],
        image_size1_wh=sizes[1],
    )
    return est.inliers


def pair_drawing(
    ps,
    run: RunRef,
    pair_idx: int,
    per_pair_row: dict,
    *,
    reproj_th_px: float = REPROJ_TH_PX,
    epi_th: float = EPI_TH,
) -> PairDrawing:
    """The PairDrawing of run ``run`` on pair ``pair_idx`` of the open PairSet ``ps``.

    per_pair_row: the run's per_pair.parquet row of the pair (pose error, inlier count).
    """
    pair = ps[int(pair_idx)]
    m, matches_hash = read_run_matches(run, pair_idx)
    size_wh = np.asarray(ps.size_wh)
    size0, size1 = (tuple(int(x) for x in size_wh[i]) for i in (pair.idx0, pair.idx1))
    labels, how = classify_matches(
        m.kpts0,
        m.kpts1,
        pair.K0,
        pair.K1,
        pair.T_0to1,
        ps.depth(pair.idx0) if ps.has_depth else None,
        size1_wh=size1,
        reproj_th_px=reproj_th_px,
        epi_th=epi_th,
    )
    inliers = run_inliers(run, int(pair_idx), m, matches_hash, pair, (size0, size1))
    stored = per_pair_row.get("n_inliers")
    if stored is not None and int(stored) != int(inliers.sum()):
        log.warning(
            "run %s pair %d: %d inliers drawn, %d stored (another estimator build?)",
            run.run_id[:12],
            pair_idx,
            int(inliers.sum()),
            int(stored),
        )
    err = per_pair_row.get("pose_err_deg")
    return PairDrawing(
        run=run,
        pair_idx=int(pair_idx),
        name0=pair.name0,
        name1=pair.name1,
        gap=pair.gap,
        overlap=pair.overlap,
        image0=pair.image0,
        image1=pair.image1,
        kpts0=m.kpts0,
        kpts1=m.kpts1,
        labels=labels,
        inliers=inliers,
        pose_err_deg=float("nan") if err is None else float(err),
        labelled_by=how,
    )


def format_pose_err(err: float) -> str:
    """A pose error for a title: ``3.2°``, ``failed`` for inf, ``—`` when unknown."""
    if err is None or (isinstance(err, float) and math.isnan(err)):
        return "—"
    return "failed" if math.isinf(err) else f"{err:.2f}°"
