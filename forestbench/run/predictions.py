"""The prediction caches (schema 3): what stage 1 writes and stage 2 reads, nothing else.

Features and matches live in separate files (hloc's layout): a features cache per (pair set,
extractor config, extractor weights), shared by the baselines of that extractor config and by
ForestGlue training (its layout: ``forestbench.core.features_cache``), and a matches cache per
(features cache, baseline, config, weights); a dense baseline has no features. Both are
:class:`~forestbench.core.cache.ItemStore` files::

    / attrs: kind="predictions", schema_version=3, config (JSON), config_hash, baseline,
             pairset_hash, weights_sha256, forestbench_version
    /matches/<pair>    compound dataset, one row per match (MATCH_DTYPE_SPARSE: kpts0, kpts1,
                       scores, idx0, idx1; MATCH_DTYPE_DENSE without the indices);
                       attrs match_ms f8, warmup, session, done

An item counts only once its ``done`` flag is set; the flag is written last and the file flushed
right after, so a killed process loses at most the item it was writing, and a half-written item
is replaced when the item is written again. Every write goes through h5py's high-level API.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from forestbench.core.cache import ItemStore, item_done
from forestbench.core.errors import SchemaError
from forestbench.core.features_cache import (
    FEATURES_KIND,
    FEATURES_SCHEMA_VERSION,
    open_features,
    read_features,
    read_features_cache,
    write_features,
)
from forestbench.core.types import Matches

CACHE_KIND = "predictions"  # the matches cache
#: One schema version for the features and the matches caches.
CACHE_SCHEMA_VERSION = FEATURES_SCHEMA_VERSION
#: The group holding the items of each kind of prediction cache.
ITEM_GROUPS = {FEATURES_KIND: "features", CACHE_KIND: "matches"}
#: The header attributes copied from a matches cache's config (besides config and config_hash).
_HEADER_KEYS = ("baseline", "pairset_hash", "weights_sha256")
MATCH_FIELDS = [("kpts0", "<f4", (2,)), ("kpts1", "<f4", (2,)), ("scores", "<f4")]
MATCH_DTYPE_DENSE = np.dtype(MATCH_FIELDS)
MATCH_DTYPE_SPARSE = np.dtype(MATCH_FIELDS + [("idx0", "<i8"), ("idx1", "<i8")])

__all__ = [
    "CACHE_KIND",
    "CACHE_SCHEMA_VERSION",
    "FEATURES_KIND",
    "ITEM_GROUPS",
    "MATCH_DTYPE_DENSE",
    "MATCH_DTYPE_SPARSE",
    "done_items",
    "is_done",
    "item_ms",
    "match_table",
    "open_cache",
    "read_cache",
    "read_features",
    "read_matches",
    "write_features",
    "write_matches",
]


def open_cache(
    path: str | Path, cache_config: dict, *, overwrite: bool = False, kind: str = CACHE_KIND
) -> ItemStore:
    """The prediction cache at ``path`` opened for appending (created when absent): an ItemStore.

    kind: CACHE_KIND (matches) or FEATURES_KIND. cache_config: the plan's (``RunPlan.cache_config``
    or ``RunPlan.features_config``); an existing cache made by another config or schema raises (pass
    overwrite). A cache locked by another process raises CacheExistsError; a half-written one is
    moved aside to ``<name>.broken-<time>`` and started again; permission, full disk, not HDF5:
    StorageError (:meth:`ItemStore.open`).
    """
    if kind == FEATURES_KIND:
        return open_features(path, cache_config, overwrite=overwrite)
    return ItemStore.open(
        path,
        kind,
        CACHE_SCHEMA_VERSION,
        cache_config,
        group=ITEM_GROUPS[kind],
        overwrite=overwrite,
        header={k: cache_config[k] for k in _HEADER_KEYS if k in cache_config},
    )


def read_cache(path: str | Path, kind: str = CACHE_KIND) -> ItemStore:
    """The prediction cache of ``kind`` at ``path`` opened read-only, its header checked."""
    if kind == FEATURES_KIND:
        return read_features_cache(path)
    return ItemStore.read(path, kind, CACHE_SCHEMA_VERSION, group=ITEM_GROUPS[kind])


def is_done(group, key) -> bool:
    """Whether item ``key`` (a frame or pair index) of ``group`` (a cache's ``store.items``, or the
    "features" / "matches" group of an h5py File) is complete."""
    return item_done(group.get(str(key)))


def done_items(group) -> set[int]:
    """Indices of the complete items of a cache group (as in :func:`is_done`)."""
    return {int(k) for k, item in group.items() if item_done(item)}


def match_table(m: Matches) -> np.ndarray:
    """The structured array of a pair's matches as the cache stores it (MATCH_DTYPE_*)."""
    table = np.empty(len(m.kpts0), MATCH_DTYPE_DENSE if m.idx0 is None else MATCH_DTYPE_SPARSE)
    table["kpts0"], table["kpts1"], table["scores"] = m.kpts0, m.kpts1, m.scores
    if m.idx0 is not None:
        table["idx0"], table["idx1"] = m.idx0, m.idx1
    return table


def write_matches(store: ItemStore, pair: int, m: Matches, ms: float, *, warmup: bool, session: str) -> None:
    """Store pair ``pair``'s match table with its match time and flag it done (replaces a stale item)."""
    dset = store.new_dataset(int(pair), match_table(m), track_times=False)
    store.finish(dset, match_ms=float(ms), warmup=bool(warmup), session=str(session))


def read_matches(dset) -> Matches:
    """Matches of one cached pair (its h5py dataset, e.g. ``store.get(7)``), read by field name."""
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
