"""HDF5 cache helpers shared by every stage: config hashes, atomic writes, schema checks.

Every cache file carries three root attributes:

* ``schema_version`` (int) -- of its kind; a reader refuses other versions.
* ``kind`` (str) -- "pairset", "predictions", "vo_trainset", ...
* ``config`` (JSON str) and ``config_hash`` (hex str) -- of the config that made it.

Files are written to ``.<name>.tmp-<pid>`` beside the target and renamed on
success (:func:`atomic_path`, the project's one atomic-write helper), so an
interrupted write never leaves a file that looks complete.
Stages that append item by item (the prediction caches, ForestGlue training's
item cache, ForestVO's training set, a pair set's label sidecar) use
:class:`ItemStore`: the file is created whole, then opened in place, and each
finished item is flagged ``done``; a crash then loses at most the item in flight.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import logging
import os
import shutil
import time
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from forestbench import __version__
from forestbench.core.errors import CacheExistsError, InputError, SchemaError, StorageError

log = logging.getLogger(__name__)

HASH_LEN = 16
#: The first bytes of every HDF5 file forestbench writes (the superblock's signature, written at creation).
HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"


def canonical_json(obj: Any) -> str:
    """JSON with sorted keys and no whitespace: the same config always gives the same text."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=_json_default)


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def config_hash(config: Any) -> str:
    """Short sha256 of the canonical JSON of ``config``; names caches (never build names by hand)."""
    return hashlib.sha256(canonical_json(config).encode()).hexdigest()[:HASH_LEN]


def file_digest(path: str | Path, algo: str = "sha256", chunk: int = 1 << 20) -> str:
    """Hex digest of a file's bytes."""
    h = hashlib.new(algo)
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


@contextlib.contextmanager
def atomic_path(target: str | Path, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside ``target``; rename it onto ``target`` when the block succeeds.

    The project's one way to write an output: the block writes a file (or creates a folder) at the
    temporary path. Raises CacheExistsError if ``target`` exists and ``overwrite`` is false. On any
    exception the temporary file or folder is removed and ``target`` is left untouched. A folder
    replaces an existing one by moving the old one aside first, then deleting it.
    """
    target = Path(target)
    if not target.name or target.name == "..":
        raise InputError("names a folder, not an output to write", target)
    if target.exists() and not overwrite:
        raise CacheExistsError(f"{target} exists; pass --overwrite to replace it")
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.name}.tmp-{os.getpid()}")  # hidden: a killed write is no output
    _remove(tmp)
    try:
        yield tmp
        if tmp.is_dir() and target.exists():
            old = target.with_name(f".{target.name}.old-{os.getpid()}")
            os.replace(target, old)
            os.replace(tmp, target)
            _remove(old)
        else:
            if target.is_dir():  # a file never replaces a folder (it may hold anything)
                raise InputError("is a folder; expected a file to write", target)
            os.replace(tmp, target)
    except BaseException:
        _remove(tmp)
        raise


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()


def write_header(h5, kind: str, schema_version: int, config: Any, **extra: Any) -> None:
    """Write the standard root attributes onto an open h5py File."""
    h5.attrs["kind"] = kind
    h5.attrs["schema_version"] = int(schema_version)
    h5.attrs["config"] = canonical_json(config)
    h5.attrs["config_hash"] = config_hash(config)
    h5.attrs["forestbench_version"] = __version__
    for k, v in extra.items():
        h5.attrs[k] = v if not isinstance(v, (dict, list)) else canonical_json(v)


def check_header(h5, path: str | Path, kind: str, schema_version: int) -> dict:
    """Validate kind and schema version of an open h5py File; return its config dict."""
    got_kind = _attr_str(h5.attrs.get("kind"))
    if got_kind != kind:
        raise SchemaError(f"{path}: is a {got_kind or 'unknown'!s} file, expected a {kind} file")
    got = h5.attrs.get("schema_version")
    if got is None or int(got) != schema_version:
        raise SchemaError(
            f"{path}: {kind} schema_version {got} but this forestbench reads version {schema_version}; "
            f"rebuild it with this version (the file was not modified)"
        )
    return json.loads(_attr_str(h5.attrs.get("config")) or "{}")


def _attr_str(v: Any) -> str | None:
    if v is None:
        return None
    if isinstance(v, bytes):
        return v.decode()
    return str(v)


def storage_error(path: str | Path, exc: OSError) -> StorageError:
    """A StorageError naming ``path``, the system's reason and what to check; the file is not touched."""
    reason = (
        os.strerror(exc.errno) if exc.errno else str(exc).splitlines()[0]
    )  # h5py's strerror is its whole text
    if exc.errno in (errno.ENOLCK, errno.ENOSYS, errno.EOPNOTSUPP) or "lock" in str(exc).lower():
        hint = (
            "its filesystem does not support HDF5's file locking: set HDF5_USE_FILE_LOCKING=FALSE "
            "(docs/distributed.md, shared filesystem)"
        )
    elif exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        hint = "check the permissions of the file and its folder (and that the filesystem is writable)"
    elif exc.errno in (errno.ENOSPC, errno.EDQUOT):
        hint = "the disk (or your quota) is full: free space and run the same command again"
    else:
        hint = "check the file and its filesystem"
    return StorageError(f"{path}: cannot be opened or written ({reason}); {hint}; the file was left as it is")


def refuse_unless_half_written(path: str | Path, exc: OSError) -> None:
    """Return if ``path``, which h5py failed to open with ``exc``, is provably half-written (its writer
    was killed): HDF5 itself failed (no OS errno) on a file that is empty or starts with the HDF5
    signature. Otherwise raise: an OS error (permission, full disk, a lock the filesystem refuses)
    as :func:`storage_error`; a file that is not HDF5 at all as a StorageError. Only a half-written
    file may be moved aside or deleted by the caller."""
    path = Path(path)
    if exc.errno is not None:
        raise storage_error(path, exc) from None
    try:
        with open(path, "rb") as f:
            head = f.read(len(HDF5_SIGNATURE))
    except OSError as err:
        raise storage_error(path, err) from None
    if head and head != HDF5_SIGNATURE:
        raise StorageError(
            f"{path}: not an HDF5 file (no HDF5 signature at its start), so not a file forestbench "
            f"wrote; move it away or pass --overwrite (the file was left as it is)"
        )


# -- the item store ---------------------------------------------------------------------------------
#: The attribute that marks an item complete: written last, the file flushed right after it.
DONE_ATTR = "done"


def item_done(item) -> bool:
    """Whether an h5py item (a group or dataset; None for a missing one) carries a true done flag."""
    return item is not None and bool(item.attrs.get(DONE_ATTR, False))


def same_data(a, b) -> bool:
    """Whether two h5py items hold the same datasets (names, dtypes, shapes, values; attributes apart)."""
    if hasattr(a, "keys") != hasattr(b, "keys"):
        return False
    if hasattr(a, "keys"):
        return set(a) == set(b) and all(same_data(a[k], b[k]) for k in a)
    return a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a[()], b[()])


class ItemStore:
    """An HDF5 file of items, each an h5py group or dataset under one group, flagged done once whole.

    The one store of every file forestbench fills item by item (the prediction caches, ForestGlue
    training's item cache, ForestVO's training set, a pair set's label sidecar)::

        / attrs  kind, schema_version, config (JSON), config_hash, forestbench_version[, header extras]
        /<group>/<key>   one item: its datasets (or its data) and attributes, then done=True

    :meth:`open` creates a missing (or empty) file whole: header and item group are written to a
    temporary file renamed into place, so a killed creation leaves nothing. An existing file is
    reopened for appending when its kind, schema version and config are the ones asked for, and
    refused otherwise unless ``overwrite``. An item counts only once :meth:`finish` has flagged it done
    (the flag is written last and the file flushed right after), so a killed writer loses at most
    the item it was writing: a reopened store skips its done items, and :meth:`new_group` /
    :meth:`new_dataset` replace a half-written one. A file that h5py cannot open is moved aside to
    ``<name>.broken-<time>`` and started again only when it is provably half-written
    (:func:`refuse_unless_half_written`); a file another process holds open (HDF5's file lock)
    raises CacheExistsError. Keys are str (an int stands for its decimal text); a key may be a path
    ("0/12"), whose parents are plain groups.
    """

    def __init__(self, h5, group: str):
        self.h5 = h5  # the open h5py File; its root attributes are the header
        self.items = h5[group]  # the h5py Group holding the items
        self.path = Path(h5.filename)

    @classmethod
    def open(
        cls,
        path: str | Path,
        kind: str,
        schema_version: int,
        config: Any,
        *,
        group: str,
        overwrite: bool = False,
        header: dict | None = None,
        remedy: str = "pass --overwrite to recompute it",
    ) -> ItemStore:
        """The store at ``path`` opened for appending, created when absent.

        config: what made the items (stored as JSON; a reopened file must hold the same). header:
        extra root attributes written at creation (dicts and lists as JSON). remedy: what a refusal
        (another kind, schema version or config) tells the user to do. Errors: CacheExistsError
        (another config, or the file is open in another process), SchemaError (another kind or
        schema version), StorageError (permissions, a full disk, not an HDF5 file).
        """
        import h5py

        path = Path(path)
        if overwrite and path.exists():
            log.info("overwrite: removing %s", path)
            path.unlink()
        if not path.exists() or path.stat().st_size == 0:
            _create_store(path, kind, schema_version, config, group, header)
        try:
            h5 = h5py.File(path, "a")
        except BlockingIOError:
            raise CacheExistsError(
                f"{path} is open in another process (HDF5 file lock); wait for that run to "
                f"finish, or stop it (a rerun resumes its work)"
            ) from None
        except OSError as exc:
            _move_aside(path, exc)
            _create_store(path, kind, schema_version, config, group, header)
            h5 = h5py.File(path, "a")
        try:
            _check_store(h5, path, kind, schema_version, config, group, remedy)
        except BaseException as exc:
            h5.close()
            if isinstance(exc, OSError) and exc.errno:  # e.g. a full disk
                raise storage_error(path, exc) from exc
            raise
        return cls(h5, group)

    @classmethod
    def read(cls, path: str | Path, kind: str, schema_version: int, *, group: str) -> ItemStore:
        """The store at ``path`` opened read-only, its kind and schema version checked (any config)."""
        import h5py

        h5 = h5py.File(path, "r")
        try:
            check_header(h5, path, kind, schema_version)
            if group not in h5:
                raise SchemaError(f"{path}: {kind} file without its /{group} group")
        except BaseException:
            h5.close()
            raise
        return cls(h5, group)

    @property
    def config(self) -> dict:
        """The config the header records."""
        return json.loads(_attr_str(self.h5.attrs.get("config")) or "{}")

    def close(self) -> None:
        self.h5.close()

    def __enter__(self) -> ItemStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- reading -------------------------------------------------------------------------------
    def is_done(self, key) -> bool:
        """Whether item ``key`` is complete."""
        return item_done(self.items.get(str(key)))

    def done_keys(self) -> set[str]:
        """Keys of the complete items (direct children of the item group)."""
        return {k for k, item in self.items.items() if item_done(item)}

    def get(self, key):
        """Item ``key`` (its h5py group or dataset) if it is complete, else None."""
        item = self.items.get(str(key))
        return item if item_done(item) else None

    # -- writing -------------------------------------------------------------------------------
    def new_group(self, key):
        """An empty group for item ``key`` (an older, half-written item of that key removed)."""
        return self.items.create_group(self._free(key))

    def new_dataset(self, key, data, **kwargs):
        """A dataset of ``data`` for item ``key`` (an older item removed); kwargs go to h5py."""
        return self.items.create_dataset(self._free(key), data=data, **kwargs)

    def finish(self, item, **attrs: Any) -> None:
        """Set ``attrs`` on an item written by :meth:`new_group` / :meth:`new_dataset`, then its done
        flag (last), then flush: done=True means the whole item is on disk."""
        for k, v in attrs.items():
            item.attrs[k] = v
        item.attrs[DONE_ATTR] = True
        self.h5.flush()

    def copy_item(self, src_item, key) -> None:
        """Copy a complete item of another store (with its attributes) in as ``key``: it enters not
        done, its data are compared with the source's, then it is flagged done and the file flushed,
        so a reader that sees the flag sees the whole, verified item."""
        key = self._free(key)
        self.items.copy(src_item, key)
        dst = self.items[key]
        dst.attrs[DONE_ATTR] = False
        if not same_data(src_item, dst):
            raise CacheExistsError(
                f"{self.path}: {dst.name} differs from {src_item.file.filename} after the copy"
            )
        self.finish(dst)

    def _free(self, key) -> str:
        key = str(key)
        if key in self.items:
            del self.items[key]
        return key


def _create_store(path: Path, kind: str, schema_version: int, config: Any, group: str, header) -> None:
    """Write a new store's header and empty item group to a temporary file, then rename it onto ``path``."""
    import h5py

    try:
        with atomic_path(path, overwrite=path.exists()) as tmp, h5py.File(tmp, "w") as h5:
            write_header(h5, kind, schema_version, config, **(header or {}))
            h5.create_group(group)
    except OSError as exc:
        if exc.errno:  # e.g. a full disk
            raise storage_error(path, exc) from exc
        raise


def _move_aside(path: Path, exc: OSError) -> None:
    """Move a store h5py failed to open with ``exc`` to ``<name>.broken-<time>`` if it is provably
    half-written (kept for inspection, not deleted); raise otherwise (:func:`refuse_unless_half_written`)."""
    refuse_unless_half_written(path, exc)
    broken = path.with_name(f"{path.name}.broken-{int(time.time())}")
    os.replace(path, broken)
    log.warning("%s is half-written (%s); moved to %s and starting it again", path, exc, broken)


def _check_store(
    h5, path: Path, kind: str, schema_version: int, config: Any, group: str, remedy: str
) -> None:
    try:
        stored = check_header(h5, path, kind, schema_version)
    except SchemaError as exc:
        raise SchemaError(f"{exc}; {remedy}") from None
    if canonical_json(stored) != canonical_json(config):
        raise CacheExistsError(f"{path} was made by another config; {remedy}")
    if group not in h5:
        raise SchemaError(f"{path}: {kind} file without its /{group} group; {remedy}")
