"""HDF5 cache helpers shared by every stage: config hashes, atomic writes, schema checks.

Every cache file carries three root attributes:

* ``schema_version`` (int) -- of its kind; a reader refuses other versions.
* ``kind`` (str) -- "pairset", "predictions", "vo_trainset", ...
* ``config`` (JSON str) and ``config_hash`` (hex str) -- of the config that made it.

Files are written to ``.<name>.tmp-<pid>`` beside the target and renamed on
success (:func:`atomic_path`, the project's one atomic-write helper), so an
interrupted write never leaves a file that looks complete.
Stages that append (prediction caches) open the file in place and mark each
finished item; a crash then loses at most the item in flight.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Any, Iterator

from forestbench import __version__
from forestbench.core.errors import CacheExistsError, InputError, SchemaError, StorageError

HASH_LEN = 16
#: The first bytes of every HDF5 file forestbench writes (the superblock's signature, written at creation).
HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"


def canonical_json(obj: Any) -> str:
    """JSON with sorted keys and no whitespace: the same config always gives the same text."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=_json_default)


def _json_default(o: Any) -> Any:
    import numpy as np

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
