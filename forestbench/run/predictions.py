"""The prediction caches (schema 3): what stage 1 writes and stage 2 reads, nothing else.

Features and matches live in separate files (hloc's layout): a features cache per (pair set,
extractor config, extractor weights), shared by the baselines of that extractor config, and a
matches cache per (features cache, baseline, config, weights); a dense baseline has no features::

    / attrs: kind="features"|"predictions" (matches), schema_version=3, config (JSON), config_hash,
             pairset_hash, weights_sha256, forestbench_version; matches: baseline
    /features/<frame>  group: keypoints (N, 2) f4, scores (N,) f4, descriptors (N, D),
                       [extra/<name>]; attrs image_size_wh (2,) i8, extract_ms f8, warmup, session, done
    /matches/<pair>    compound dataset, one row per match (MATCH_DTYPE_SPARSE: kpts0, kpts1,
                       scores, idx0, idx1; MATCH_DTYPE_DENSE without the indices);
                       attrs match_ms f8, warmup, session, done

An item counts only once its ``done`` flag is set; the flag is written last and the file flushed
right after, so a killed process loses at most the item it was writing, and a half-written item
is replaced when the item is written again. Every write goes through h5py's high-level API.
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path

import numpy as np

from forestbench.core.cache import (
    canonical_json,
    check_header,
    refuse_unless_half_written,
    storage_error,
    write_header,
)
from forestbench.core.errors import CacheExistsError, SchemaError
from forestbench.core.types import Features, Matches

log = logging.getLogger(__name__)

CACHE_KIND = "predictions"  # the matches cache
FEATURES_KIND = "features"
#: 3: features apart from matches (2: both in one file; 1: a pair's matches as five datasets).
CACHE_SCHEMA_VERSION = 3
#: The header attributes copied from a cache's config (besides config and config_hash).
_HEADER_KEYS = ("baseline", "pairset_hash", "weights_sha256")
MATCH_FIELDS = [("kpts0", "<f4", (2,)), ("kpts1", "<f4", (2,)), ("scores", "<f4")]
MATCH_DTYPE_DENSE = np.dtype(MATCH_FIELDS)
MATCH_DTYPE_SPARSE = np.dtype(MATCH_FIELDS + [("idx0", "<i8"), ("idx1", "<i8")])


def open_cache(path: str | Path, cache_config: dict, *, overwrite: bool = False, kind: str = CACHE_KIND):
    """Open the prediction cache at ``path`` for appending (created when absent); an h5py File.

    kind: CACHE_KIND (matches) or FEATURES_KIND. cache_config: the plan's (``RunPlan.cache_config``
    or ``RunPlan.features_config``); an existing cache made by another
    config or schema raises (pass overwrite). A cache locked by another process raises
    CacheExistsError; a half-written one (``cache.refuse_unless_half_written``) is moved aside to
    ``<name>.broken-<time>`` and started again; permission, full disk, not HDF5: StorageError.
    """
    import h5py

    path = Path(path)
    if overwrite and path.exists():
        log.info("--overwrite: removing cache %s", path)
        path.unlink()
    path.parent.mkdir(parents=True, exist_ok=True)
    fresh = not path.exists() or path.stat().st_size == 0
    try:
        h5 = h5py.File(path, "a")
    except BlockingIOError:
        raise CacheExistsError(
            f"{path} is open in another process (HDF5 file lock); wait for that run to "
            f"finish, or stop it (a rerun resumes its work)"
        ) from None
    except OSError as exc:
        refuse_unless_half_written(path, exc)
        broken = path.with_name(path.name + f".broken-{int(time.time())}")
        os.replace(path, broken)
        log.warning("cache %s is half-written (%s); moved to %s and starting it again", path, exc, broken)
        h5, fresh = h5py.File(path, "a"), True
    try:
        _init_or_check(h5, path, cache_config, fresh, kind)
    except BaseException as exc:
        h5.close()
        if isinstance(exc, OSError) and exc.errno:  # e.g. a full disk
            raise storage_error(path, exc) from exc
        raise
    return h5


def _init_or_check(h5, path: Path, cache_config: dict, fresh: bool, kind: str) -> None:
    if fresh:
        write_header(
            h5,
            kind,
            CACHE_SCHEMA_VERSION,
            cache_config,
            **{k: cache_config[k] for k in _HEADER_KEYS if k in cache_config},
        )
        h5.require_group("features" if kind == FEATURES_KIND else "matches")
        h5.flush()
        return
    try:
        stored = check_header(h5, path, kind, CACHE_SCHEMA_VERSION)
    except SchemaError as exc:
        raise SchemaError(f"{exc}; pass --overwrite to recompute it") from None
    if canonical_json(stored) != canonical_json(cache_config):
        raise CacheExistsError(f"{path} was made by another config; pass --overwrite to recompute it")


def read_cache(path: str | Path, kind: str = CACHE_KIND):
    """The prediction cache of ``kind`` at ``path`` opened read-only (an h5py File), its header checked."""
    import h5py

    h5 = h5py.File(path, "r")
    try:
        check_header(h5, path, kind, CACHE_SCHEMA_VERSION)
    except BaseException:
        h5.close()
        raise
    return h5


def is_done(group, key) -> bool:
    """Whether item ``key`` (a frame or pair index) of ``group`` ("features" or "matches") is complete."""
    item = group.get(str(key))
    return item is not None and bool(item.attrs.get("done", False))


def done_items(group) -> set[int]:
    """Indices of the complete items of a cache group."""
    return {int(k) for k, item in group.items() if bool(item.attrs.get("done", False))}


def _fresh_key(group, index: int) -> str:
    """The key of item ``index`` in ``group``, freed of an older item (half-written by a killed run)."""
    key = str(int(index))
    if key in group:
        del group[key]
    return key


def _finish(item, ms_key: str, ms: float, warmup: bool, session: str) -> None:
    item.attrs[ms_key] = float(ms)
    item.attrs["warmup"] = bool(warmup)
    item.attrs["session"] = str(session)
    item.attrs["done"] = True  # last, then flushed: done=True means the whole item is on disk
    item.file.flush()


def write_features(h5, frame: int, feats: Features, ms: float, *, warmup: bool, session: str) -> None:
    """Store frame ``frame``'s features with its extract time and flag it done (replaces a stale item)."""
    g = h5["features"].create_group(_fresh_key(h5["features"], frame))
    g.create_dataset("keypoints", data=np.asarray(feats.keypoints, np.float32), track_times=False)
    g.create_dataset("scores", data=np.asarray(feats.scores, np.float32), track_times=False)
    g.create_dataset("descriptors", data=np.asarray(feats.descriptors), track_times=False)
    for k, v in (feats.extra or {}).items():
        g.create_dataset(f"extra/{k}", data=np.asarray(v), track_times=False)
    g.attrs["image_size_wh"] = np.asarray(feats.image_size_wh, dtype=np.int64)
    _finish(g, "extract_ms", ms, warmup, session)


def match_table(m: Matches) -> np.ndarray:
    """The structured array of a pair's matches as the cache stores it (MATCH_DTYPE_*)."""
    table = np.empty(len(m.kpts0), MATCH_DTYPE_DENSE if m.idx0 is None else MATCH_DTYPE_SPARSE)
    table["kpts0"], table["kpts1"], table["scores"] = m.kpts0, m.kpts1, m.scores
    if m.idx0 is not None:
        table["idx0"], table["idx1"] = m.idx0, m.idx1
    return table


def write_matches(h5, pair: int, m: Matches, ms: float, *, warmup: bool, session: str) -> None:
    """Store pair ``pair``'s match table with its match time and flag it done (replaces a stale item)."""
    dset = h5["matches"].create_dataset(
        _fresh_key(h5["matches"], pair), data=match_table(m), track_times=False
    )
    _finish(dset, "match_ms", ms, warmup, session)


def read_features(group) -> Features:
    """Features of one cached frame (its h5py group, e.g. ``h5["features/12"]``)."""
    extra = {k: np.asarray(v[()]) for k, v in group["extra"].items()} if "extra" in group else {}
    wh = tuple(int(x) for x in group.attrs.get("image_size_wh", (0, 0)))
    return Features(
        np.asarray(group["keypoints"][()], np.float32),
        np.asarray(group["scores"][()], np.float32),
        group["descriptors"][()],
        wh,
        extra,
    )


def read_matches(dset) -> Matches:
    """Matches of one cached pair (its h5py dataset, e.g. ``h5["matches/7"]``), read by field name."""
    table = dset[()]
    missing = {"kpts0", "kpts1", "scores"} - set(table.dtype.names or ())
    if missing:
        raise SchemaError(
            f"{dset.file.filename}: matches table {dset.name} has no field(s) {sorted(missing)}; "
            f"expected {', '.join(MATCH_DTYPE_SPARSE.names)}"
        )
    kpts0, kpts1, scores = (np.ascontiguousarray(table[k], np.float32) for k in ("kpts0", "kpts1", "scores"))
    sparse = "idx0" in table.dtype.names
    idx0, idx1 = (np.ascontiguousarray(table[k], np.int64) if sparse else None for k in ("idx0", "idx1"))
    return Matches(kpts0, kpts1, scores, idx0, idx1)


def item_ms(item, key: str) -> float:
    """A cached item's model time (``extract_ms`` or ``match_ms``); NaN for a warm-up call."""
    return float("nan") if item.attrs.get("warmup", False) else float(item.attrs[key])
