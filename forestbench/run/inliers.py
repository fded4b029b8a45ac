"""The RANSAC inlier masks of a run (schema 1): what stage 2's pose estimation found, kept for drawing.

Pass 1 of stage 2 (``run.evaluate``) estimates every pair's pose and keeps only the counts in
per_pair.parquet; the drawings (``forestbench show``, the site's pair pages) mark the inliers, so
the masks are stored too, one file per run (the matches cache is shared by runs that differ only
in the estimator, its threshold or seed, so it cannot hold them)::

    RESULTS_DIR/inliers/<run_id>.h5
    / attrs: kind="inliers", schema_version=1, config (JSON: run_id, matches cache config_hash),
             config_hash, forestbench_version
    /pair_idx   (P,) i8   the run's pairs, in its order
    /offsets    (P+1,) i8 pair k's mask is inliers[offsets[k]:offsets[k+1]]
    /inliers    (sum M,) bool, one per cached match of each pair, in the cache's match order

The file is written whole when stage 2 has estimated every pair (a temporary file renamed into
place), so it is either absent or complete. A reader gets a pair's mask only when the file is the
run's (its run id and the matches cache's config hash), of this schema, and the mask is as long as
the pair's cached matches: anything else raises SchemaError naming the file and what differs, and
the caller re-estimates instead of drawing another run's mask.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from forestbench.core.cache import atomic_path, canonical_json, check_header, storage_error, write_header
from forestbench.core.errors import SchemaError

INLIERS_KIND = "inliers"
INLIERS_SCHEMA_VERSION = 1
INLIERS_DIR = Path("inliers")


def inliers_path(results_dir: str | Path, run_id: str) -> Path:
    """Where the inlier masks of run ``run_id`` live in its results folder."""
    return Path(results_dir) / INLIERS_DIR / f"{run_id}.h5"


def inliers_config(run_id: str, matches_config_hash: str) -> dict:
    """The header config of a run's inlier file: the run and the matches cache whose matches it masks."""
    return {"run_id": str(run_id), "matches_config_hash": str(matches_config_hash)}


def write_inliers(path: str | Path, config: dict, pair_indices, masks: list[np.ndarray]) -> None:
    """Write the masks (one (M,) bool per pair of ``pair_indices``) to ``path``, replacing it atomically."""
    import h5py

    if len(masks) != len(pair_indices):
        raise ValueError(f"{len(masks)} inlier masks for {len(pair_indices)} pairs")
    lengths = np.array([len(m) for m in masks], np.int64)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    flat = np.concatenate([np.asarray(m, bool).reshape(-1) for m in masks]) if masks else np.zeros(0, bool)
    try:
        with atomic_path(path, overwrite=True) as tmp, h5py.File(tmp, "w") as h5:
            write_header(h5, INLIERS_KIND, INLIERS_SCHEMA_VERSION, config)
            h5.create_dataset("pair_idx", data=np.asarray(pair_indices, np.int64))
            h5.create_dataset("offsets", data=offsets)
            h5.create_dataset("inliers", data=flat)
    except OSError as exc:
        if exc.errno:  # permissions, a full disk: one line naming the file
            raise storage_error(path, exc) from exc
        raise


def read_inlier_mask(path: str | Path, config: dict, pair_idx: int, n_matches: int) -> np.ndarray:
    """(n_matches,) bool: pair ``pair_idx``'s mask from the file at ``path`` (only its slice is read).

    The file must be ``config``'s (:func:`inliers_config`), of this schema, hold the pair, and its
    mask must be ``n_matches`` long (the pair's cached matches). FileNotFoundError when the file is
    absent; SchemaError naming the file and what differs otherwise.
    """
    import h5py

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(path)
    with h5py.File(path, "r") as h5:
        stored = check_header(h5, path, INLIERS_KIND, INLIERS_SCHEMA_VERSION)
        if canonical_json(stored) != canonical_json(config):
            raise SchemaError(
                f"{path}: inlier masks of another run or matches cache ({stored}, not {config})"
            )
        missing = [k for k in ("pair_idx", "offsets", "inliers") if k not in h5]
        if missing:
            raise SchemaError(f"{path}: inlier file without {', '.join(missing)}")
        rows = np.flatnonzero(h5["pair_idx"][()] == int(pair_idx))
        if not len(rows):
            raise SchemaError(f"{path}: no inlier mask of pair {pair_idx}")
        a, b = (int(x) for x in h5["offsets"][rows[0] : rows[0] + 2])
        if b - a != int(n_matches):
            raise SchemaError(
                f"{path}: the inlier mask of pair {pair_idx} has {b - a} entries, the cache "
                f"{n_matches} matches (the matches were recomputed after the run was evaluated)"
            )
        return np.asarray(h5["inliers"][a:b], bool)
