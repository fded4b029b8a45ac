"""Training data for ForestGlue: labelled pair datasets on frozen-extractor features, caches, batching.

An *item* is one labelled pair of feature sets (numpy):

    kpts0 (N0, 2) float32 px, scores0 (N0,), desc0 (N0, D) float32, size0 (2,) (W, H), same for 1,
    gt_matches0 (N0,) int64, gt_matches1 (N1,) int64 (partner, -1 unmatched, -2 ignored),
    K0, K1 (3, 3), T_0to1 (4, 4) float64 and has_pose (bool) -- identity/False for homographies.

Pairs come from the data layer (``loaders/homography.py`` for homographies of any image folder, a
pair set for depth) and so do the labels (``forestbench.loaders.labels``): training and evaluation
share one code path. Features come from a frozen extractor (``extractor.py``). With a cache folder
(``data.cache_dir``), items of fixed data are computed once into an item cache (:class:`FeatureCache`,
named by the extractor hash and the data config hash) and read back after, and:

* a pair set's frames are extracted through the runner's features cache of that pair set and
  extractor config (``forestbench.core.features_cache``: ``<cache_dir>/features/<pair set hash>-
  <extractor>-<hash>.h5``), so a frame that ``forestbench run --out R`` extracted with the same
  network is read, not extracted again, when ``data.cache_dir`` is ``R/cache`` (and the reverse);
* homography pairs are random warps of image-folder patches, not frames of a pair set: their
  features exist only in the item cache, keyed by the extractor hash and the data config hash
  (images, homography and augmentation config, seed, label thresholds).

:func:`collate` pads items to a batch with masks. ``default_conf`` is the ``[data]`` table.
"""

from __future__ import annotations

import copy
import logging
import time
import uuid
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from forestbench.core.cache import ItemStore, config_hash, file_digest, storage_error
from forestbench.core.conventions import IGNORED, INDEX_DTYPE, KPTS_DTYPE
from forestbench.core.errors import ConfigError, InputError
from forestbench.core.features_cache import features_cache_path, open_features, read_features, write_features
from forestbench.core.registry import merge_config
from forestbench.core.types import Features, View
from forestbench.loaders import PairSet, augment, homography
from forestbench.loaders.homography import HomographyPairs, list_images, split_sequences
from forestbench.loaders.labels import label_depth, label_homography
from forestbench.loaders.protocol_pairsets import check_pairset_protocol

logger = logging.getLogger(__name__)

FEATURE_CACHE_KIND = "forestglue_features"
#: 2: the items under /items of an ItemStore (1: at the root).
FEATURE_CACHE_VERSION = 2
#: What the refusal of an item cache of another config or schema tells the user.
REBUILD = "delete it to rebuild (or set another data.cache_dir)"

default_conf = {
    "kind": "homography",  # "homography" (any image folder) or "depth" (a pair set)
    "images": "",  # homography: folder of training images (searched recursively)
    "val_images": "",  # homography: validation folder (another forest / trajectory than data.images)
    "val_sequences": [],  # homography: trajectories under data.images held out for validation, by name
    # (path parts relative to data.images, e.g. "P002" or "synthforest/Easy/P002"); one of the two is needed
    "n_train": 0,  # homography pairs per epoch; 0 = one per image
    "n_val": 64,  # homography validation pairs
    "fixed": True,  # homography: same pairs every epoch (features cached once) vs. new ones each epoch
    "cache": True,  # cache features + labels of fixed data in cache_dir
    # cache folder; "" = <out>/cache. Files are named by config hash, so runs share one; a `forestbench run
    # --out R` folder's R/cache shares the pair sets' frame features with the runner (module docstring)
    "cache_dir": "",
    "pairset": "",  # depth: training pair set (.h5)
    "protocol": "",  # depth: the protocol data.pairset must be built with, e.g. "tartanair-forest-train"
    # (`forestbench data build tartanair ROOT --protocol ...`); "" = any pair set
    "val_pairset": "",  # pair set for validation (pose AUC); "" -> no pose validation for homographies
    "val_protocol": "",  # the protocol data.val_pairset must be built with, e.g. "tartanair-forest-val"
    "max_pairs": 0,  # depth: use at most this many training pairs (0 = all)
    "max_val_pairs": 64,  # validation pairs from val_pairset
    "homography": copy.deepcopy(homography.default_conf),  # homography sampling (loaders/homography.py)
    "augment": copy.deepcopy(augment.default_conf),  # photometric augmentation (loaders/augment.py)
    "labels": {  # depth labels (forestbench.loaders.labels.label_depth)
        "pos_th_px": 3.0,  # positive: mutual nearest reprojection within this many pixels
        "neg_th_px": 5.0,  # unmatched: nearest reprojection farther than this (3-5 px is ignored)
        "occlusion": True,  # reject projections that disagree with the other image's depth
        "occlusion_rel_tol": 0.1,  # relative depth tolerance of the occlusion check
        "colour_filter": True,  # drop positives whose RGB difference exceeds colour_th (paper: moving leaves)
        "colour_th": 10.0,  # Euclidean RGB difference on the 0-255 scale
    },
    "pos_th_px": 3.0,  # homography positives: mutual nearest within this many pixels
    "neg_th_px": 5.0,  # homography unmatched: farther than this
}


# -- caches ------------------------------------------------------------------------------------------
class FeatureCache:
    """The item cache: labelled feature pairs of one extractor and data config, one group per key
    under ``/items`` of an :class:`~forestbench.core.cache.ItemStore` (resumable, each item flagged
    done once whole). A file made by another config or schema version is refused (delete it or change
    ``data.cache_dir``). ``read_only``: a cache this run's rank 0 has just filled, which every process
    then reads at once (its config is not checked)."""

    def __init__(self, path: str | Path, config: dict | None, *, read_only: bool = False):
        self.path, self.read_only = Path(path), read_only
        if not read_only:
            self.store = ItemStore.open(
                self.path, FEATURE_CACHE_KIND, FEATURE_CACHE_VERSION, config, group="items", remedy=REBUILD
            )
            return
        try:
            self.store = ItemStore.read(self.path, FEATURE_CACHE_KIND, FEATURE_CACHE_VERSION, group="items")
        except OSError as exc:
            raise storage_error(self.path, exc) from None

    def get(self, key: str) -> dict | None:
        g = self.store.get(key)
        if g is None:
            return None
        out = {k: g[k][()] for k in g.keys()}
        out["has_pose"] = bool(g.attrs.get("has_pose", False))
        return out

    def put(self, key: str, item: dict) -> None:
        if self.read_only:
            raise InputError(f"item {key!r} is missing from the prepared feature cache", path=self.path)
        g = self.store.new_group(key)
        for k, v in item.items():
            if k != "has_pose":
                g.create_dataset(k, data=np.asarray(v))
        self.store.finish(g, has_pose=bool(item.get("has_pose", False)))

    def close(self) -> None:
        if self.store is not None:
            self.store.close()
            self.store = None


def _timed_extract(extractor, view: View) -> tuple[Features, float]:
    """``extractor(view)`` and its time in ms, a CUDA device synchronised on both sides."""
    cuda = str(getattr(extractor, "device", "cpu")).startswith("cuda")
    if cuda:
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    feats = extractor(view)
    if cuda:
        torch.cuda.synchronize()
    return feats, (time.perf_counter() - t0) * 1e3


def _features_item(f0: Features, f1: Features, m0, m1, K0=None, K1=None, T_0to1=None) -> dict:
    return {
        "kpts0": f0.keypoints.astype(KPTS_DTYPE),
        "kpts1": f1.keypoints.astype(KPTS_DTYPE),
        "scores0": f0.scores.astype(np.float32),
        "scores1": f1.scores.astype(np.float32),
        "desc0": np.asarray(f0.descriptors, np.float32),
        "desc1": np.asarray(f1.descriptors, np.float32),
        "size0": np.asarray(f0.image_size_wh, np.float32),
        "size1": np.asarray(f1.image_size_wh, np.float32),
        "gt_matches0": np.asarray(m0, INDEX_DTYPE),
        "gt_matches1": np.asarray(m1, INDEX_DTYPE),
        "K0": np.eye(3) if K0 is None else np.asarray(K0, np.float64),
        "K1": np.eye(3) if K1 is None else np.asarray(K1, np.float64),
        "T_0to1": np.eye(4) if T_0to1 is None else np.asarray(T_0to1, np.float64),
        "has_pose": T_0to1 is not None,
    }


# -- datasets ----------------------------------------------------------------------------------------
class _FeatureData:
    """Labelled feature pairs; with a feature cache each item is computed once and read back after."""

    cache = None

    def _open_cache(self, cache_dir, data_conf: dict) -> None:
        cfg = {"extractor": self.extractor.hash, "data": config_hash(data_conf)}
        self.cache = FeatureCache(Path(cache_dir) / f"features-{config_hash(cfg)}.h5", cfg)

    def get(self, i: int, epoch: int = 0) -> dict:
        key = self._key(i, epoch)
        item = self.cache.get(key) if self.cache is not None else None
        if item is None:
            item = self._item(i, epoch)
            if self.cache is not None:
                self.cache.put(key, item)
        return item


class HomographyFeatureData(_FeatureData):
    """Labelled feature pairs from :class:`forestbench.loaders.homography.HomographyPairs`.

    ``fixed=True`` uses the same pairs every epoch (features cached once); otherwise epoch e
    draws new homographies and augmentations, extracted on the fly (the paper's setting).
    """

    def __init__(
        self,
        pairs,
        extractor,
        *,
        fixed: bool = True,
        cache_dir=None,
        pos_th_px: float = 3.0,
        neg_th_px: float = 5.0,
    ):
        self.pairs, self.extractor, self.fixed = pairs, extractor, bool(fixed)
        self.pos_th_px, self.neg_th_px = float(pos_th_px), float(neg_th_px)
        if cache_dir is not None and self.fixed:
            self._open_cache(
                cache_dir,
                {
                    "kind": "homography",
                    "images": [str(p) for p in pairs.images],
                    "length": len(pairs),
                    "homography": pairs.conf,
                    "augment": pairs.augment_conf,
                    "seed": pairs.seed,
                    "pos_th_px": self.pos_th_px,
                    "neg_th_px": self.neg_th_px,
                },
            )

    def __len__(self) -> int:
        return len(self.pairs)

    def _key(self, i: int, epoch: int) -> str:
        return f"{0 if self.fixed else int(epoch)}/{i}"

    def _item(self, i: int, epoch: int) -> dict:
        e = 0 if self.fixed else int(epoch)
        pair = self.pairs.get(i, e)
        f0 = self.extractor(View(image=pair.image0, name=f"{pair.source}#{e}/{i}/0"))
        f1 = self.extractor(View(image=pair.image1, name=f"{pair.source}#{e}/{i}/1"))
        m0, m1 = label_homography(
            pair.H_0to1,
            f0.keypoints,
            f1.keypoints,
            f0.image_size_wh,
            f1.image_size_wh,
            pos_th_px=self.pos_th_px,
            neg_th_px=self.neg_th_px,
        )
        return {**_features_item(f0, f1, m0, m1), "H_0to1": pair.H_0to1}


class DepthFeatureData(_FeatureData):
    """Labelled feature pairs from a pair set: depth + pose labels with occlusion check and colour filter.

    With ``cache_dir``, the frames' features go through the runner's features cache of this pair set
    and extractor config (``features_path``; the extractor's ``features_key()`` names it): a frame
    found there is read, a missing one is extracted, timed and stored there (the first extraction of
    each dataset is flagged warm-up, as the runner flags its first call), each frame once.
    """

    def __init__(
        self,
        pairset_path: str | Path,
        extractor,
        *,
        cache_dir=None,
        label_conf: dict | None = None,
        max_pairs: int = 0,
    ):
        self.path, self.extractor = Path(pairset_path), extractor
        self.ps = PairSet.open(self.path)
        self.label_conf = merge_config(default_conf["labels"], label_conf, "labels")
        n = len(self.ps)
        self.indices = list(range(n if not max_pairs else min(n, int(max_pairs))))
        self.features_path, self.features_config = None, None
        self.session, self.extracted = uuid.uuid4().hex[:12], 0  # stored on the frames it extracts
        if cache_dir is not None:
            self.features_config = {"pairset_hash": str(self.ps.config_hash), **extractor.features_key()}
            self.features_path = features_cache_path(cache_dir, self.features_config)
            # the pair set's own config hash names its content; hashing a multi-GB file would be slow
            ident = getattr(self.ps, "config_hash", None) or file_digest(self.path)
            self._open_cache(
                cache_dir,
                {
                    "kind": "depth",
                    "pairset": str(self.path.resolve()),
                    "pairset_id": ident,
                    "labels": self.label_conf,
                    "n": len(self.indices),
                },
            )

    def __len__(self) -> int:
        return len(self.indices)

    def _key(self, i: int, epoch: int) -> str:
        return f"pair/{self.indices[i]}"

    def _item(self, i: int, epoch: int) -> dict:
        p = self.ps[self.indices[i]]  # views with depth (and the right image when the set has it)
        v0, v1 = self.ps.view(int(p.idx0)), self.ps.view(int(p.idx1))
        if v0.depth is None or v1.depth is None:
            raise InputError("depth fine-tuning needs a pair set with depth", path=self.path)
        f0, f1 = self._frame_features([int(p.idx0), int(p.idx1)], [v0, v1])
        lc = self.label_conf
        m0, m1 = label_depth(
            f0.keypoints,
            f1.keypoints,
            v0.depth,
            v1.depth,
            p.K0,
            p.K1,
            p.T_0to1,
            image0=v0.image if lc["colour_filter"] else None,
            image1=v1.image if lc["colour_filter"] else None,
            pos_th_px=lc["pos_th_px"],
            neg_th_px=lc["neg_th_px"],
            occlusion=lc["occlusion"],
            occlusion_rel_tol=lc["occlusion_rel_tol"],
            colour_th=lc["colour_th"],
        )
        return _features_item(f0, f1, m0, m1, p.K0, p.K1, p.T_0to1)

    def _frame_features(self, frames: list[int], views: list[View]) -> list[Features]:
        """Features of pair set frames: read from the features cache, else extracted (and stored)."""
        if self.features_path is None:
            return [self.extractor(v) for v in views]
        out = []
        # train's --overwrite keeps cached features: the way to recompute them is to delete the file
        remedy = "delete it to extract its frames again (or rerun the benchmark with --overwrite)"
        with open_features(self.features_path, self.features_config, remedy=remedy) as store:
            for f, view in zip(frames, views):
                item = store.get(f)
                if item is not None:
                    out.append(read_features(item))
                    continue
                feats, ms = _timed_extract(self.extractor, view)
                write_features(
                    store, f, feats, ms, image=view.image, warmup=self.extracted == 0, session=self.session
                )
                self.extracted += 1
                out.append(feats)
        return out


# -- batching ---------------------------------------------------------------------------------------
def collate(items: Sequence[dict], device="cpu") -> dict:
    """Pad a list of items to one batch of tensors.

    kpts* (B, M, 2) f32, desc* (B, M, D) f32, scores* (B, M), mask* (B, M) bool (False = padding),
    gt_matches* (B, M) int64 (padding: -2, ignored), size* (B, 2), K* (B, 3, 3) f64,
    T_0to1 (B, 4, 4) f64, has_pose (B,) bool. Padded keypoints sit at the image centre, so the
    positional encoding stays in range.
    """
    if not items:
        raise ValueError("collate: empty batch")
    B, out = len(items), {}
    for s in ("0", "1"):
        n = max(len(it["kpts" + s]) for it in items)
        D = items[0]["desc" + s].shape[1] if items[0]["desc" + s].ndim == 2 else 0
        padded = {
            "kpts": np.zeros((B, n, 2), np.float32),
            "desc": np.zeros((B, n, D), np.float32),
            "scores": np.zeros((B, n), np.float32),
            "gt_matches": np.full((B, n), IGNORED, np.int64),
            "mask": np.zeros((B, n), bool),
        }
        for b, it in enumerate(items):
            k = len(it["kpts" + s])
            padded["kpts"][b] = np.asarray(it["size" + s], np.float32) / 2.0
            for name in ("kpts", "desc", "scores", "gt_matches"):
                padded[name][b, :k] = it[name + s]
            padded["mask"][b, :k] = True
        out.update({name + s: torch.from_numpy(a) for name, a in padded.items()})
        for name, dtype in (("size", np.float32), ("K", np.float64)):
            out[name + s] = torch.from_numpy(np.stack([np.asarray(it[name + s], dtype) for it in items]))
    out["T_0to1"] = torch.from_numpy(np.stack([np.asarray(it["T_0to1"], np.float64) for it in items]))
    out["has_pose"] = torch.tensor([bool(it["has_pose"]) for it in items])
    return {k: v.to(device) for k, v in out.items()}


# -- the datasets of a training config ---------------------------------------------------------
def depth_data(d: dict, key: str, max_pairs, extractor, cache_dir) -> DepthFeatureData:
    """The labelled pairs of the pair set ``d[key]`` (key "pairset" or "val_pairset" of the [data] table
    ``d``), refused (ConfigError naming it) when it is not of the protocol data.protocol /
    data.val_protocol names (the paper's splits); a partial one is warned about."""
    data = DepthFeatureData(
        d[key], extractor, cache_dir=cache_dir, label_conf=d["labels"], max_pairs=int(max_pairs)
    )
    protocol = d["val_protocol"] if key == "val_pairset" else d["protocol"]
    if protocol:
        try:
            check_pairset_protocol(data.ps, protocol, f"data.{key}")
        except BaseException:
            if data.cache is not None:
                data.cache.close()
            data.ps.close()
            raise
    return data


def build_datasets(conf: dict, extractor, out: Path):
    """(train data, validation data or None, pose validation data or None)."""
    d, seed = conf["data"], int(conf["train"]["seed"])
    cache_dir = (Path(d["cache_dir"]) if d["cache_dir"] else out / "cache") if d["cache"] else None

    def depth(max_pairs, key: str):
        return depth_data(d, key, max_pairs, extractor, cache_dir)

    pose_val = depth(d["max_val_pairs"], "val_pairset") if d["val_pairset"] else None
    if d["kind"] == "depth":
        if not d["pairset"]:
            raise ConfigError("data.kind = 'depth' needs data.pairset (a pair set .h5 with depth)")
        train = depth(d["max_pairs"], "pairset")
        if pose_val is None:
            logger.warning(
                "no data.val_pairset: validating on the first %d training pairs (not held out)",
                int(d["max_val_pairs"]),
            )
            same = int(d["max_val_pairs"]) == int(d["max_pairs"])
            pose_val = train if same else depth(d["max_val_pairs"], "pairset")
        return train, pose_val, pose_val
    images, val_images = _homography_images(d)
    aug, hconf = d["augment"], d["homography"]
    train_pairs = HomographyPairs(
        images, hconf, seed=seed, augment_conf=aug, length=int(d["n_train"]) or None
    )
    val_pairs = HomographyPairs(
        val_images, hconf, seed=seed + 1_000_003, augment_conf=aug, length=int(d["n_val"])
    )
    kw = dict(cache_dir=cache_dir, pos_th_px=float(d["pos_th_px"]), neg_th_px=float(d["neg_th_px"]))
    train = HomographyFeatureData(train_pairs, extractor, fixed=bool(d["fixed"]), **kw)
    val = HomographyFeatureData(val_pairs, extractor, fixed=True, **kw)
    return train, val, pose_val


def _homography_images(d: dict) -> tuple[list, list]:
    """(training images, validation images) of homography data: validation from other sequences."""
    if not d["images"]:
        raise ConfigError("data.kind = 'homography' needs data.images (a folder of images)")
    images, val_images = split_sequences(d["images"], d["val_sequences"])
    if d["val_images"]:
        val_images = val_images + list_images(d["val_images"])
    if not val_images:
        raise ConfigError(
            "homography training needs validation frames from other sequences than the training "
            "frames: set data.val_sequences (trajectory names under data.images) or data.val_images "
            "(another folder); neighbouring frames of one trajectory would leak into validation"
        )
    shared = set(map(str, images)) & set(map(str, val_images))
    if shared:
        raise ConfigError(
            f"data.val_images shares {len(shared)} frames with the training frames (e.g. "
            f"{sorted(shared)[0]}): validation must come from other sequences"
        )
    return images, val_images
