"""Units of work of a distributed export and the merge of their shard files into a cache.

A features or matches cache is filled by *shards*: each task writes the items it computes to its
own HDF5 file beside the cache (``<cache stem>.shard-<id>.h5``, the cache's kind, schema and
header), and only the driver copies finished items into the cache, verifies them and deletes
the shard. A features task extracts a block of contiguous frames; a matches task matches a block
of pairs, reading their features from the (complete) features cache. Every frame is extracted
once per extractor config.
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from forestbench.core.cache import ItemStore, canonical_json, config_hash, refuse_unless_half_written
from forestbench.core.errors import CacheExistsError

from ..run.predictions import FEATURES_KIND, ITEM_GROUPS, done_items, is_done, open_cache

log = logging.getLogger(__name__)

#: Root attribute of a cache or shard: json list of the hosts that exported its items.
HOSTS_ATTR = "export_hosts"
#: Root attribute of a cache: the largest peak RSS (MiB) of the export tasks that filled it.
PEAK_ATTR = "export_peak_rss_mb"


@dataclass(frozen=True)
class RunSpec:
    """What a worker needs to plan a run again (paths and config only: picklable, no open file)."""

    pairset_path: str
    baseline: str
    conf: dict  # merged baseline config, weights_dir included
    estimator: str
    ransac_th_px: float
    out_dir: str
    max_pairs: int | None
    pair_stride: int
    seed: int
    dataset_label: str | None
    # What the driver planned; a worker whose plan differs refuses the task.
    run_hash: str
    run_id: str
    weights_sha256: dict
    forestbench_version: str
    resize_long_side: int | None = None


@dataclass(frozen=True)
class ShardSpec:
    """One export task: extract ``frames`` (into a features shard) or match ``pairs`` (into a
    matches shard, the frames' features read from the features cache) of a run."""

    run: RunSpec
    shard_path: str
    frames: tuple = ()
    pairs: tuple = ()
    threads: int = 1

    @property
    def items(self) -> int:
        return len(self.frames) + len(self.pairs)


def shard_path(cache_path: Path, frames, pairs) -> Path:
    """Where the shard of these items lives: named by them, so a retry or a rerun finds it."""
    key = config_hash({"frames": [int(f) for f in frames], "pairs": [int(p) for p in pairs]})[:12]
    return cache_path.with_name(f"{cache_path.stem}.shard-{key}.h5")


def leftover_shards(cache_path: Path) -> list[Path]:
    """Shard files of a cache that an interrupted run left behind (merged before planning)."""
    return sorted(cache_path.parent.glob(f"{cache_path.stem}.shard-*.h5*"))


def chunks(items: list, size: int) -> list[list]:
    size = max(1, int(size))
    return [items[i : i + size] for i in range(0, len(items), size)]


# ---------------------------------------------------------------------------------------------
# Hosts of a cache, and the merge of a shard
# ---------------------------------------------------------------------------------------------
def read_hosts(h5) -> list:
    raw = h5.attrs.get(HOSTS_ATTR)
    return json.loads(raw) if raw is not None else []


def add_hosts(h5, hosts: list) -> None:
    """Record hosts (dicts) that exported items of a cache or shard, each once."""
    known = read_hosts(h5)
    for host in hosts:
        if host not in known:
            known.append(host)
    h5.attrs[HOSTS_ATTR] = canonical_json(known)


def read_peak_mb(h5) -> float | None:
    """The largest peak RSS (MiB) of the export tasks that filled a cache; None when none recorded."""
    peak = h5.attrs.get(PEAK_ATTR)
    return float(peak) if peak is not None and np.isfinite(peak) else None


def record_peak_mb(h5, mb: float) -> float | None:
    """Keep the larger of the recorded peak and ``mb`` (a task's; NaN where it was not measured)."""
    known = read_peak_mb(h5)
    if np.isfinite(mb) and (known is None or mb > known):
        h5.attrs[PEAK_ATTR] = float(mb)
        return float(mb)
    return known


def export_threads(hosts: list, default: int, cache) -> int:
    """The threads the tasks that exported a cache's items used (its hosts record them); ``default``
    for a cache from before that record. Several counts (runs with other ``--cpus-per-task`` filled
    one cache) give the largest, with a warning: its numbers mix thread counts."""
    counts = sorted({int(h["threads"]) for h in hosts if "threads" in h})
    if len(counts) > 1:
        log.warning("%s: items exported with %s threads; runs.parquet records %d", cache, counts, counts[-1])
    return counts[-1] if counts else int(default)


@dataclass
class Merged:
    frames: int = 0  # items copied into the cache
    pairs: int = 0
    skipped: int = 0  # done in the shard and already done in the cache


def merge_shard(cache_path: Path, shard: Path, cache_config: dict, kind: str, schema_version: int) -> Merged:
    """Copy a shard's done items that the cache lacks into it (each verified), then delete the shard.

    An unreadable shard (its writer was killed) is deleted: it holds only that task's work, which
    is planned again. A shard made by another config raises."""
    merged = Merged()
    try:
        src = ItemStore.read(shard, kind, schema_version, group=ITEM_GROUPS[kind])
    except BlockingIOError:
        raise CacheExistsError(
            f"shard {shard} is open in another process (a task of another run still "
            f"writes it); wait for it to finish"
        ) from None
    except OSError as exc:
        refuse_unless_half_written(shard, exc)  # e.g. a permission error is refused, naming the shard
        log.warning("shard %s is half-written (%s; its task was killed); deleting it", shard, exc)
        os.unlink(shard)
        return merged
    with src, open_cache(cache_path, cache_config, kind=kind) as dst:
        if canonical_json(src.config) != canonical_json(cache_config):
            raise CacheExistsError(f"shard {shard} was made by another config than its cache {cache_path}")
        _merge_items(src, dst, kind, merged)
        add_hosts(dst.h5, read_hosts(src.h5))
        dst.h5.flush()
    os.unlink(shard)
    log.info(
        "merged %s: %d frames, %d pairs (%d already cached)",
        shard.name,
        merged.frames,
        merged.pairs,
        merged.skipped,
    )
    return merged


def _merge_items(src: ItemStore, dst: ItemStore, kind: str, merged: Merged) -> None:
    for key in sorted(done_items(src.items)):
        if is_done(dst.items, key):  # only the shard's keys are looked up: a merge costs its own items
            merged.skipped += 1
            continue
        dst.copy_item(src.items[str(key)], str(key))
        if kind == FEATURES_KIND:
            merged.frames += 1
        else:
            merged.pairs += 1
