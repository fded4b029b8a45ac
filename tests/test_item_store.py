"""forestbench.core.cache.ItemStore, the one HDF5 store of items with done flags: created whole, its header
checked on reopening, an item done only once its flag is written (last, then flushed), a half-written
item replaced, a copied item verified before it counts."""

from __future__ import annotations

import shutil

import h5py
import numpy as np
import pytest

from forestbench.core import cache
from forestbench.core.cache import ItemStore, item_done
from forestbench.core.errors import CacheExistsError, SchemaError

KIND, VERSION = "test_items", 4
CONFIG = {"extractor": "grid", "step": 3}


def _open(path, config=CONFIG, **kwargs) -> ItemStore:
    return ItemStore.open(path, KIND, VERSION, config, group="items", **kwargs)


def test_a_new_store_has_its_header_and_group_and_nothing_beside_it(tmp_path):
    with _open(tmp_path / "s.h5", header={"pairset_hash": "p" * 16, "weights_sha256": {"a.pth": "f0"}}) as s:
        assert s.config == CONFIG and s.done_keys() == set() and len(s.items) == 0
        attrs = s.h5.attrs
        assert attrs["kind"] == KIND and int(attrs["schema_version"]) == VERSION
        assert attrs["config_hash"] == cache.config_hash(CONFIG) and attrs["pairset_hash"] == "p" * 16
        assert attrs["weights_sha256"] == '{"a.pth":"f0"}'
    assert [p.name for p in tmp_path.iterdir()] == ["s.h5"]


def test_an_item_is_done_only_once_finished_and_the_flag_is_on_disk_at_once(tmp_path):
    path = tmp_path / "s.h5"
    with _open(path) as s:
        g = s.new_group(3)
        g.create_dataset("x", data=np.arange(4))
        assert not s.is_done(3) and s.get(3) is None and s.done_keys() == set()
        s.finish(g, ms=1.5)
        shutil.copyfile(path, tmp_path / "copy.h5")  # the file as a reader sees it while the writer runs
        s.new_dataset("7", np.zeros(2))  # written, never finished (its writer was killed)
        assert s.is_done("3") and s.get(3)["x"][()].tolist() == [0, 1, 2, 3] and s.done_keys() == {"3"}
    with h5py.File(tmp_path / "copy.h5", "r") as h5:
        assert item_done(h5["items/3"]) and h5["items/3"].attrs["ms"] == 1.5 and not item_done(None)


def test_a_reopened_store_keeps_done_items_and_replaces_a_half_written_one(tmp_path):
    path = tmp_path / "s.h5"
    with _open(path) as s:
        s.finish(s.new_dataset(1, np.ones(3)))
        half = s.new_group("2")
        half.create_dataset("a", data=np.ones(5))  # killed before its second dataset and its flag
    with _open(path) as s:
        assert s.done_keys() == {"1"} and not s.is_done(2)
        g = s.new_group(2)
        assert len(g) == 0  # the half-written item is gone
        g.create_dataset("b", data=np.zeros(1))
        s.finish(g)
        assert s.done_keys() == {"1", "2"} and set(s.get(2)) == {"b"}
    with ItemStore.read(path, KIND, VERSION, group="items") as s:
        assert s.done_keys() == {"1", "2"}


def test_another_config_kind_or_version_is_refused_with_the_remedy(tmp_path):
    path = tmp_path / "s.h5"
    _open(path).close()
    with pytest.raises(CacheExistsError, match=r"s\.h5 was made by another config; delete it"):
        _open(path, {"extractor": "grid", "step": 4}, remedy="delete it")
    with pytest.raises(
        SchemaError, match=r"s\.h5: is a test_items file, expected a other file; pass --overwrite"
    ):
        ItemStore.open(path, "other", VERSION, CONFIG, group="items")
    with pytest.raises(
        SchemaError, match=r"test_items schema_version 4 but this forestbench reads version 5"
    ):
        ItemStore.open(path, KIND, 5, CONFIG, group="items")
    with pytest.raises(SchemaError, match="schema_version 4"):
        ItemStore.read(path, KIND, 5, group="items")
    with _open(path, {"step": 4}, overwrite=True) as s:  # overwrite: a new, empty store
        assert s.config == {"step": 4} and s.done_keys() == set()


def test_copy_item_verifies_the_copy_before_flagging_it(tmp_path, monkeypatch):
    with _open(tmp_path / "src.h5") as src, _open(tmp_path / "dst.h5") as dst:
        g = src.new_group(0)
        g.create_dataset("kpts", data=np.arange(6.0).reshape(3, 2))
        src.finish(g, session="s1")
        dst.copy_item(src.get(0), "0")
        assert dst.is_done(0) and dst.get(0).attrs["session"] == "s1"
        assert cache.same_data(src.get(0), dst.get(0))
        monkeypatch.setattr(cache, "same_data", lambda a, b: False)  # as a copy that came out different
        with pytest.raises(CacheExistsError, match=r"dst\.h5: /items/0 differs from .*src\.h5"):
            dst.copy_item(src.get(0), "0")
        assert not dst.is_done(0)


def test_a_half_written_file_is_moved_aside_and_started_again(tmp_path):
    path = tmp_path / "s.h5"
    path.write_bytes(cache.HDF5_SIGNATURE + bytes(64))  # a writer killed during a metadata write
    with _open(path) as s:
        assert s.done_keys() == set()
    assert len(list(tmp_path.glob("s.h5.broken-*"))) == 1
