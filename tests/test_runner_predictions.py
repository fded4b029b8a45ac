"""The prediction cache's primitives (forestbench.run.predictions): what they write, what they read,
when an item counts as done; and the size rule of the runner's code."""

import ast
from pathlib import Path

import h5py
import numpy as np
import pytest

from forestbench.core.errors import CacheExistsError, SchemaError
from forestbench.core.features_cache import read_colours
from forestbench.core.types import Features, Matches
from forestbench.run import predictions as pr

CONFIG = {"pairset_hash": "p" * 16, "baseline": "sift-nn", "conf": {"max_keypoints": 8}, "weights_sha256": {}}


def _feats(n=5, extra=False):
    rng = np.random.default_rng(n)
    return Features(
        rng.uniform(0, 300, (n, 2)).astype(np.float32),
        rng.uniform(0, 1, n).astype(np.float32),
        rng.integers(0, 255, (n, 32), dtype=np.uint8),
        (320, 240),
        {"sizes": np.arange(n, dtype=np.float32)} if extra else {},
    )


#: A frame's image for write_features: the colours at the keypoints come from it.
IMAGE = np.random.default_rng(0).integers(0, 256, (240, 320, 3), dtype=np.uint8)


def _matches(n=4, sparse=True):
    k = np.arange(2 * n, dtype=np.float32).reshape(n, 2)
    idx = np.arange(n, dtype=np.int64)
    return Matches(k, k + 1, np.ones(n, np.float32), idx if sparse else None, idx + 1 if sparse else None)


FEATURES_CONFIG = {
    "pairset_hash": "p" * 16,
    "extractor": {"extractor": "sift", "max_keypoints": 8},
    "weights_sha256": {},
}


def test_written_items_round_trip_with_the_schema_types(tmp_path):
    path, fpath = tmp_path / "c.h5", tmp_path / "f.h5"
    with pr.open_cache(fpath, FEATURES_CONFIG, kind=pr.FEATURES_KIND) as store:
        assert set(store.h5) == {"features"} and "baseline" not in store.h5.attrs
        pr.write_features(store, 3, _feats(extra=True), 12.5, image=IMAGE, warmup=False, session="s1")
    with pr.open_cache(path, CONFIG) as store:
        assert set(store.h5) == {"matches"} and store.h5.attrs["baseline"] == "sift-nn"
        pr.write_matches(store, 7, _matches(), 3.0, warmup=True, session="s1")
        pr.write_matches(store, 8, _matches(3, sparse=False), 2.0, warmup=False, session="s1")
        pr.write_matches(store, 9, _matches(0), 1.0, warmup=False, session="s1")  # no matches: 0 rows
    with pytest.raises(SchemaError, match=r"f\.h5: is a features file, expected a predictions file"):
        pr.read_cache(fpath)
    with pr.read_cache(path) as store, pr.read_cache(fpath, pr.FEATURES_KIND) as features:
        h5, fh5 = store.h5, features.h5
        g, m7 = fh5["features/3"], h5["matches/7"]
        assert h5.attrs["kind"] == "predictions" and int(h5.attrs["schema_version"]) == 4
        assert fh5.attrs["kind"] == "features" and int(fh5.attrs["schema_version"]) == 4
        assert g.attrs["extract_ms"].dtype == np.float64 and g.attrs["image_size_wh"].dtype == np.int64
        assert isinstance(g.attrs["session"], str) and g.attrs["done"].dtype == np.bool_
        assert m7.dtype == pr.MATCH_DTYPE_SPARSE and h5["matches/8"].dtype == pr.MATCH_DTYPE_DENSE
        assert (
            h5py.h5o.get_info(g["keypoints"].id).ctime == h5py.h5o.get_info(m7.id).ctime == 0
        )  # no timestamps
        feats = pr.read_features(g)
        np.testing.assert_array_equal(feats.keypoints, _feats().keypoints)
        np.testing.assert_array_equal(feats.extra["sizes"], np.arange(5, dtype=np.float32))
        assert feats.descriptors.dtype == np.uint8 and feats.image_size_wh == (320, 240)
        # The colours are the image's nearest pixels (rounded, clipped to the image), stored as uint8.
        k = np.clip(np.rint(_feats().keypoints).astype(int), 0, [319, 239])
        assert g["colours"].dtype == np.uint8
        np.testing.assert_array_equal(read_colours(g), IMAGE[k[:, 1], k[:, 0]].astype(np.float64))
        assert read_colours(g).dtype == np.float64
        m = pr.read_matches(m7)
        np.testing.assert_array_equal(m.idx1, _matches().idx1)
        assert pr.read_matches(h5["matches/8"]).idx0 is None and len(pr.read_matches(h5["matches/9"])) == 0
        assert pr.item_ms(g, "extract_ms") == 12.5 and np.isnan(pr.item_ms(m7, "match_ms"))  # warm-up
        assert pr.done_items(store.items) == {7, 8, 9} and pr.is_done(features.items, 3)
        assert not pr.is_done(features.items, 4) and features.get(3) == g and features.get(4) is None


def test_items_of_another_writer_are_read_by_field_name(tmp_path):
    """A match table with another field order and wider types reads the same; one without kpts1
    raises a SchemaError naming the file and the item; an item without its done flag is not done."""
    table = pr.match_table(_matches(10))
    other = np.empty(
        10,
        [("idx1", "<i4"), ("scores", "<f8"), ("kpts1", "<f8", (2,)), ("kpts0", "<f8", (2,)), ("idx0", "<i4")],
    )
    for name in table.dtype.names:
        other[name] = table[name]
    with h5py.File(tmp_path / "c.h5", "w") as h5:
        h5.create_dataset("matches/8", data=other)
        h5.create_dataset("matches/9", data=table[["kpts0", "scores"]])
    with h5py.File(tmp_path / "c.h5", "r") as h5:
        m8, ref = pr.read_matches(h5["matches/8"]), _matches(10)
        for name in ("kpts0", "kpts1", "scores", "idx0", "idx1"):
            np.testing.assert_array_equal(getattr(m8, name), getattr(ref, name))
            assert (
                getattr(m8, name).dtype == getattr(ref, name).dtype and getattr(m8, name).flags.c_contiguous
            )
        with pytest.raises(
            SchemaError, match=r"c\.h5: matches table /matches/9 has no field\(s\) \['kpts1'\]"
        ):
            pr.read_matches(h5["matches/9"])
        assert not pr.is_done(h5["matches"], 8) and pr.done_items(h5["matches"]) == set()


def test_rewriting_an_item_replaces_it(tmp_path):
    with pr.open_cache(tmp_path / "c.h5", FEATURES_CONFIG, kind=pr.FEATURES_KIND) as store:
        pr.write_features(store, 1, _feats(5), 1.0, image=IMAGE, warmup=False, session="a")
        del store.h5["features/1"].attrs["done"]  # as a kill before the flag leaves it
        assert pr.done_items(store.items) == set()
        pr.write_features(store, 1, _feats(7), 2.0, image=IMAGE, warmup=False, session="b")
        assert len(store.h5["features/1/keypoints"]) == 7 and store.h5["features/1"].attrs["session"] == "b"
        assert pr.done_items(store.items) == {1}


def test_features_without_colours_or_with_a_wrong_image_are_refused(tmp_path):
    """A features item that lacks its colours (written by hand or by another tool) is a SchemaError
    naming the file and the item, never read as a frame without a colour filter; write_features
    refuses an image that is not (H, W, 3) uint8 RGB before it writes anything."""
    with pr.open_cache(tmp_path / "f.h5", FEATURES_CONFIG, kind=pr.FEATURES_KIND) as store:
        pr.write_features(store, 2, _feats(), 1.0, image=IMAGE, warmup=False, session="a")
        del store.h5["features/2/colours"]
        with pytest.raises(SchemaError, match=r"f\.h5: /features/2 has no colours dataset.*--overwrite"):
            read_colours(store.get(2))
        for bad in (IMAGE[..., 0], IMAGE.astype(np.float32), IMAGE[..., :2]):
            with pytest.raises(ValueError, match=r"frame 5: image .* expected \(H, W, 3\) uint8 RGB"):
                pr.write_features(store, 5, _feats(), 1.0, image=bad, warmup=False, session="a")
        assert "5" not in store.items


def test_cache_header_checks(tmp_path):
    path = tmp_path / "c.h5"
    pr.open_cache(path, CONFIG).close()
    with pytest.raises(CacheExistsError, match="another config; pass --overwrite"):
        pr.open_cache(path, {**CONFIG, "conf": {"max_keypoints": 9}})
    with pr.open_cache(path, {**CONFIG, "conf": {"max_keypoints": 9}}, overwrite=True) as store:
        assert store.h5.attrs["baseline"] == "sift-nn"
    with h5py.File(path, "a") as h5:
        h5.attrs["schema_version"] = 2  # a cache of before the features/matches split
    with pytest.raises(
        SchemaError, match=r"c\.h5: predictions schema_version 2 .* reads version 4.*--overwrite"
    ):
        pr.open_cache(path, CONFIG)
    with pytest.raises(SchemaError, match="schema_version 2"):
        pr.read_cache(path)
    path.write_bytes(
        b"\x89HDF\r\n\x1a\n" + b"\0" * 64
    )  # killed during a metadata write: kept aside, started again
    pr.open_cache(path, CONFIG).close()
    assert len(list(tmp_path.glob("c.h5.broken-*"))) == 1


RUN_CODE = Path(__file__).resolve().parents[1] / "forestbench"


#: The runner's own modules (results.py and pairs.py beside them are the Parquet tables and the per-pair
#: metric composition the runner calls).
RUNNER_MODULES = (
    "__init__",
    "benchmark",
    "evaluate",
    "export",
    "matrix",
    "plan",
    "predictions",
    "provenance",
)


def _statement_lines(node) -> int:
    return len({n.lineno for n in ast.walk(node) if isinstance(n, ast.stmt)})


def test_runner_code_stays_small():
    """The runner's modules ~730 statement lines at most (its features and matches caches, stored-run
    reuse), no function over 40 statements (statement lines: independent of the formatter's line breaks)."""
    files = [RUN_CODE / "run" / f"{m}.py" for m in RUNNER_MODULES]
    assert sum(_statement_lines(ast.parse(f.read_text())) for f in files) <= 760
    for f in files:
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                length = _statement_lines(node)
                assert length <= 40, f"{f.name}:{node.lineno} {node.name} has {length} statements"
