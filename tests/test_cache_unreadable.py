"""A cache or shard h5py cannot open: only a provably half-written file (its writer killed) is moved
aside or deleted; a permission error, a full disk, unsupported locking or a file that is not HDF5
is refused, naming the file, and the file is left as it is."""

from __future__ import annotations

import errno
import os

import h5py
import numpy as np
import pytest

from forestbench.core.cache import HDF5_SIGNATURE, refuse_unless_half_written
from forestbench.core.errors import StorageError
from forestbench.distributed import shards as sh
from forestbench.distributed.tasks import _discard_unreadable
from forestbench.run import CACHE_KIND, CACHE_SCHEMA_VERSION, open_cache

CONFIG = {"baseline": "orb-nn", "conf": {"max_keypoints": 8}, "pairset_hash": "p" * 16, "weights_sha256": {}}
# What h5py raises (the same text as h5py 3 prints for these errno values).
PERMISSION = PermissionError(
    errno.EACCES,
    "Unable to synchronously open file (unable to open file: name = 'c.h5', "
    "errno = 13, error message = 'Permission denied', flags = 1, o_flags = 2)",
)
FULL = OSError(
    errno.ENOSPC,
    "Unable to synchronously open file (file write failed: errno = 28, error message = "
    "'No space left on device')",
)
NO_LOCKS = OSError(
    errno.ENOSYS,
    "Unable to synchronously open file (unable to lock file, errno = 38, error message = "
    "'Function not implemented')",
)


def _cache(tmp_path, items: int = 20):
    path = tmp_path / "c.h5"
    with open_cache(path, CONFIG) as store:
        for i in range(items):
            store.new_dataset(i, np.arange(2000, dtype=np.float32))
    return path


def _aside(tmp_path) -> list:
    return sorted(p.name for p in tmp_path.iterdir() if ".broken-" in p.name)


def test_a_truncated_cache_is_moved_aside_and_started_again(tmp_path, caplog):
    path = _cache(tmp_path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # a kill mid-write leaves a truncated file
    with open_cache(path, CONFIG) as store:
        assert len(store.items) == 0
    assert len(_aside(tmp_path)) == 1
    assert any("half-written" in r.getMessage() for r in caplog.records)


def test_an_empty_file_becomes_a_fresh_cache(tmp_path):
    path = tmp_path / "c.h5"
    path.write_bytes(b"")
    with open_cache(path, CONFIG) as store:
        attrs = store.h5.attrs
        assert attrs["kind"] == CACHE_KIND and int(attrs["schema_version"]) == CACHE_SCHEMA_VERSION
    assert _aside(tmp_path) == []


def test_a_file_that_is_not_hdf5_is_refused_and_kept(tmp_path):
    path = tmp_path / "c.h5"
    path.write_bytes(b"results of something else\n")
    with pytest.raises(StorageError, match=r"c\.h5: not an HDF5 file .* move it away or pass --overwrite"):
        open_cache(path, CONFIG)
    assert path.read_bytes() == b"results of something else\n" and _aside(tmp_path) == []


@pytest.mark.parametrize(
    "exc, says",
    [
        (PERMISSION, "Permission denied); check the permissions"),
        (FULL, "No space left on device); the disk (or your quota) is full"),
        (NO_LOCKS, "HDF5_USE_FILE_LOCKING=FALSE"),
    ],
)
def test_system_errors_are_refused_naming_the_file(tmp_path, monkeypatch, exc, says):
    path = _cache(tmp_path)
    before = path.read_bytes()

    def refuse(*args, **kwargs):
        raise exc

    monkeypatch.setattr(h5py, "File", refuse)
    with pytest.raises(StorageError) as info:
        open_cache(path, CONFIG)
    assert str(info.value).startswith(f"{path}: cannot be opened or written (") and says in str(info.value)
    assert "left as it is" in str(info.value)
    monkeypatch.undo()
    assert path.read_bytes() == before and _aside(tmp_path) == []


def test_a_full_disk_while_writing_a_new_header_names_the_file(tmp_path, monkeypatch):
    from forestbench.core import cache

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "Unable to flush file's cached information (No space left on device)")

    monkeypatch.setattr(cache, "write_header", full)
    with pytest.raises(StorageError, match=r"c\.h5: cannot be opened or written .* is full"):
        open_cache(tmp_path / "c.h5", CONFIG)
    assert list(tmp_path.iterdir()) == []  # the new file is written whole or not at all


@pytest.mark.skipif(
    not hasattr(os, "geteuid") or os.geteuid() == 0, reason="root reads and writes every file"
)
def test_a_read_only_cache_is_refused_for_real(tmp_path):
    path = _cache(tmp_path)
    path.chmod(0o444)
    try:
        with pytest.raises(StorageError, match="Permission denied"):
            open_cache(path, CONFIG)
    finally:
        path.chmod(0o644)
    assert _aside(tmp_path) == []


def test_the_shard_checks_share_the_rule(tmp_path, monkeypatch):
    half = tmp_path / "c.shard-a.h5"
    half.write_bytes(HDF5_SIGNATURE + b"\0" * 64)
    _discard_unreadable(half)
    assert not half.exists()
    other = tmp_path / "c.shard-b.h5"
    other.write_bytes(b"not hdf5")
    with pytest.raises(StorageError, match="not an HDF5 file"):
        _discard_unreadable(other)
    cache = _cache(tmp_path, items=0)
    with pytest.raises(StorageError, match="not an HDF5 file"):
        sh.merge_shard(cache, other, CONFIG, CACHE_KIND, CACHE_SCHEMA_VERSION)
    assert other.exists()
    with pytest.raises(StorageError, match="Permission denied"):
        refuse_unless_half_written(other, PERMISSION)
