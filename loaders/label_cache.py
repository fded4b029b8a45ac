"""The label cache of a pair set: a sidecar HDF5 file (``<pairset>.labels.h5``) of the labels
:meth:`PairSet.label <loaders.pairset.PairSet.label>` computed for an extractor's keypoints."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from forestbench.core.cache import check_header, write_header
from forestbench.core.errors import SchemaError

LABELS_KIND = "pairset_labels"
LABELS_SCHEMA_VERSION = 1


class LabelCache:
    """Sidecar HDF5 of labels: ``/<cache_key>/<pair_idx>/{matches0, matches1}`` attrs entry_key, done.

    Bound to one pair set by its config hash; a sidecar of another pair set is refused.
    Each entry is opened, written and closed per call, so a crash loses at most that entry.
    """

    def __init__(self, path: Path, pairset_hash: str):
        self.path = Path(path)
        self.pairset_hash = pairset_hash

    def _open(self, mode: str):
        import h5py

        h5 = h5py.File(self.path, mode)
        if "kind" not in h5.attrs:
            if mode == "r":
                h5.close()
                return None
            write_header(h5, LABELS_KIND, LABELS_SCHEMA_VERSION, {"pairset_config_hash": self.pairset_hash})
        else:
            conf = check_header(h5, self.path, LABELS_KIND, LABELS_SCHEMA_VERSION)
            if conf.get("pairset_config_hash") != self.pairset_hash:
                h5.close()
                raise SchemaError(
                    f"{self.path}: label cache belongs to pair set {conf.get('pairset_config_hash')}, "
                    f"not {self.pairset_hash}; delete it (it is recomputed on demand)"
                )
        return h5

    def get(self, cache_key: str, pair_idx: int, entry_key: str):
        if not self.path.is_file():
            return None
        h5 = self._open("r")
        if h5 is None:
            return None
        with h5:
            g = h5.get(f"{cache_key}/{pair_idx}")
            if g is None or not g.attrs.get("done", False) or str(g.attrs.get("entry_key")) != entry_key:
                return None
            return g["matches0"][()].astype(np.int64), g["matches1"][()].astype(np.int64)

    def put(self, cache_key: str, pair_idx: int, entry_key: str, m0: np.ndarray, m1: np.ndarray) -> None:
        with self._open("a") as h5:
            name = f"{cache_key}/{pair_idx}"
            if name in h5:
                del h5[name]
            g = h5.create_group(name)
            g.create_dataset("matches0", data=np.asarray(m0, dtype=np.int64))
            g.create_dataset("matches1", data=np.asarray(m1, dtype=np.int64))
            g.attrs["entry_key"] = entry_key
            g.attrs["done"] = True
