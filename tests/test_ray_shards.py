"""The Ray engine's units of work and shard merges, without Ray: plain h5py files and numpy."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from forestbench.core.errors import CacheExistsError, SchemaError
from forestbench.core.types import Features, Matches
from forestbench.distributed import shards as sh
from forestbench.run import (
    CACHE_KIND,
    CACHE_SCHEMA_VERSION,
    FEATURES_KIND,
    done_items,
    open_cache,
    read_features,
    read_matches,
)
from forestbench.run.predictions import read_cache, write_features, write_matches

CONFIG = {"pairset_hash": "p" * 16, "baseline": "orb-nn", "conf": {"max_keypoints": 8}, "weights_sha256": {}}
FEATURES_CONFIG = {
    "pairset_hash": "p" * 16,
    "extractor": {"extractor": "orb", "max_keypoints": 8},
    "weights_sha256": {},
}


def _features_shard(tmp_path, n_frames=3):
    rng = np.random.default_rng(0)
    shard = tmp_path / "f.shard-aa.h5"
    with open_cache(shard, FEATURES_CONFIG, kind=FEATURES_KIND) as store:
        for f in range(n_frames):
            feats = Features(
                rng.random((5, 2), np.float32),
                rng.random(5, np.float32),
                rng.integers(0, 255, (5, 32)).astype(np.uint8),
                (64, 48),
                {},
            )
            image = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
            write_features(store, f, feats, 1.5, image=image, warmup=f == 0, session="s1")
        store.new_group(9)  # a half-written item: not done, never merged
    return shard


def _item_files(tmp_path, pairs=(0, 1)):
    rng = np.random.default_rng(0)
    shard = tmp_path / "c.shard-aa.h5"
    with open_cache(shard, CONFIG) as store:
        for p in pairs:
            m = Matches(
                rng.random((2, 2), np.float32),
                rng.random((2, 2), np.float32),
                rng.random(2, np.float32),
                np.array([0, 1]),
                np.array([1, 2]),
            )
            write_matches(store, p, m, 0.5, warmup=False, session="s1")
        store.new_group(9)  # a half-written item: not done, never merged
    return shard


def test_merge_copies_done_items_with_their_attributes_then_deletes_the_shard(tmp_path):
    shard, fshard = _item_files(tmp_path), _features_shard(tmp_path)
    cache, fcache = tmp_path / "c.h5", tmp_path / "f.h5"
    with h5py.File(shard, "r") as src, h5py.File(fshard, "r") as fsrc:
        want = {f: read_features(fsrc["features"][str(f)]) for f in range(3)}
        want_colours = {f: fsrc["features"][str(f)]["colours"][()] for f in range(3)}
        want_m = read_matches(src["matches"]["1"])
        attrs = dict(fsrc["features"]["0"].attrs)
    open_cache(cache, CONFIG).close()
    with pytest.raises(SchemaError, match="is a features file, expected a predictions file"):
        sh.merge_shard(cache, fshard, CONFIG, CACHE_KIND, CACHE_SCHEMA_VERSION)
    merged = sh.merge_shard(fcache, fshard, FEATURES_CONFIG, FEATURES_KIND, CACHE_SCHEMA_VERSION)
    assert (merged.frames, merged.pairs, merged.skipped) == (3, 0, 0)
    merged = sh.merge_shard(cache, shard, CONFIG, CACHE_KIND, CACHE_SCHEMA_VERSION)
    assert (merged.frames, merged.pairs, merged.skipped) == (0, 2, 0)
    assert not shard.exists() and not fshard.exists()
    with read_cache(cache) as store, read_cache(fcache, FEATURES_KIND) as features:
        h5, fh5 = store.h5, features.h5
        assert set(h5) == {"matches"} and set(fh5) == {"features"}
        assert done_items(features.items) == {0, 1, 2} and "9" not in fh5["features"]
        assert done_items(store.items) == {0, 1} and "9" not in h5["matches"]
        for f, feats in want.items():
            got = read_features(fh5["features"][str(f)])
            assert np.array_equal(got.keypoints, feats.keypoints) and np.array_equal(
                got.descriptors, feats.descriptors
            )
            assert np.array_equal(fh5["features"][str(f)]["colours"][()], want_colours[f])
        assert np.array_equal(read_matches(h5["matches"]["1"]).idx1, want_m.idx1)
        assert {k: np.asarray(v).tolist() for k, v in fh5["features"]["0"].attrs.items()} == {
            k: np.asarray(v).tolist() for k, v in attrs.items()
        }


def test_merge_skips_items_the_cache_has_and_records_hosts_once(tmp_path):
    cache = tmp_path / "c.h5"
    first = _item_files(tmp_path, pairs=(0,))
    with h5py.File(first, "a") as h5:
        sh.add_hosts(h5, [{"host": "a", "gpus": []}])
    open_cache(cache, CONFIG).close()
    sh.merge_shard(cache, first, CONFIG, CACHE_KIND, CACHE_SCHEMA_VERSION)
    second = _item_files(tmp_path, pairs=(0, 1))
    with h5py.File(second, "a") as h5:
        sh.add_hosts(h5, [{"host": "a", "gpus": []}, {"host": "b", "gpus": ["H100"]}])
    merged = sh.merge_shard(cache, second, CONFIG, CACHE_KIND, CACHE_SCHEMA_VERSION)
    assert (merged.frames, merged.pairs, merged.skipped) == (0, 1, 1)
    with h5py.File(cache, "r") as h5:
        assert sh.read_hosts(h5) == [{"host": "a", "gpus": []}, {"host": "b", "gpus": ["H100"]}]


def test_export_threads_are_the_hosts_counts(caplog):
    """runs.parquet's threads of a Ray run: what the exporting tasks recorded, not the driver's."""
    assert sh.export_threads([{"host": "a", "threads": 1}, {"host": "b", "threads": 1}], 4, "c.h5") == 1
    assert sh.export_threads([{"host": "a", "gpus": []}], 4, "c.h5") == 4  # a cache from before the record
    with caplog.at_level("WARNING"):
        assert sh.export_threads([{"host": "a", "threads": 1}, {"host": "a", "threads": 2}], 1, "c.h5") == 2
    assert "c.h5: items exported with [1, 2] threads" in caplog.text


def test_merge_deletes_an_unreadable_shard_and_refuses_another_config(tmp_path):
    cache = tmp_path / "c.h5"
    open_cache(cache, CONFIG).close()
    broken = tmp_path / "c.shard-bb.h5"
    broken.write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 64)  # what a kill during the first write leaves
    assert sh.merge_shard(cache, broken, CONFIG, CACHE_KIND, CACHE_SCHEMA_VERSION).frames == 0
    assert not broken.exists()
    other = _item_files(tmp_path)
    with pytest.raises(CacheExistsError, match="made by another config"):
        sh.merge_shard(cache, other, {**CONFIG, "baseline": "sift-nn"}, CACHE_KIND, CACHE_SCHEMA_VERSION)
    assert other.exists()  # kept: it is not this cache's work to drop


def test_shard_names_are_stable_and_found_as_leftovers(tmp_path):
    cache = tmp_path / "abc-orb-nn-123.h5"
    a = sh.shard_path(cache, [1, 2], [3])
    assert a == sh.shard_path(cache, (1, 2), (3,)) != sh.shard_path(cache, [1, 2], [4])
    a.write_bytes(b"")
    (tmp_path / "abc-orb-nn-999.shard-x.h5").write_bytes(b"")  # another cache's
    assert sh.leftover_shards(cache) == [a]
