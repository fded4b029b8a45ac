"""The label cache of a pair set: a sidecar HDF5 file (``<pairset>.h5.labels.h5``) of the labels
:meth:`PairSet.label <loaders.pairset.PairSet.label>` computed for an extractor's keypoints.

An :class:`~forestbench.core.cache.ItemStore` of kind "pairset_labels" bound to one pair set::

    / attrs: kind="pairset_labels", schema_version=2, config {"pairset_config_hash": ...}, config_hash
    /labels/<cache_key>/<pair_idx>  group: matches0 (N0,) i8, matches1 (N1,) i8; attrs entry_key, done

Only ``PairSet.label`` with a ``cache_key`` reads and writes it; the runner computes its labels in
stage 2 (``forestbench.run.pairs.depth_labels``) and caches none.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from forestbench.core.cache import ItemStore
from forestbench.core.errors import CacheExistsError

LABELS_KIND = "pairset_labels"
#: 2: the entries under /labels of an ItemStore (1: at the root).
LABELS_SCHEMA_VERSION = 2
#: What a refusal of the sidecar tells the user.
RECOMPUTED = "delete it (it is recomputed on demand)"


class LabelCache:
    """Sidecar HDF5 of labels, one entry per (cache key, pair), each flagged done once whole.

    Bound to one pair set by its config hash; a sidecar of another pair set is refused. Each call
    opens and closes the file, so a crash loses at most the entry being written.
    """

    def __init__(self, path: Path, pairset_hash: str):
        self.path = Path(path)
        self.pairset_hash = pairset_hash
        self.config = {"pairset_config_hash": pairset_hash}

    def get(self, cache_key: str, pair_idx: int, entry_key: str):
        """(matches0, matches1) int64 of an entry stored for exactly these keypoints, else None."""
        if not self.path.is_file():
            return None
        with ItemStore.read(self.path, LABELS_KIND, LABELS_SCHEMA_VERSION, group="labels") as store:
            stored = store.config.get("pairset_config_hash")
            if stored != self.pairset_hash:
                raise CacheExistsError(
                    f"{self.path}: label cache belongs to pair set {stored}, not {self.pairset_hash}; "
                    f"{RECOMPUTED}"
                )
            g = store.get(f"{cache_key}/{int(pair_idx)}")
            if g is None or str(g.attrs.get("entry_key")) != entry_key:
                return None
            return g["matches0"][()].astype(np.int64), g["matches1"][()].astype(np.int64)

    def put(self, cache_key: str, pair_idx: int, entry_key: str, m0: np.ndarray, m1: np.ndarray) -> None:
        """Store (or replace) the entry of (cache_key, pair_idx)."""
        with ItemStore.open(
            self.path, LABELS_KIND, LABELS_SCHEMA_VERSION, self.config, group="labels", remedy=RECOMPUTED
        ) as store:
            g = store.new_group(f"{cache_key}/{int(pair_idx)}")
            g.create_dataset("matches0", data=np.asarray(m0, dtype=np.int64))
            g.create_dataset("matches1", data=np.asarray(m1, dtype=np.int64))
            store.finish(g, entry_key=entry_key)
