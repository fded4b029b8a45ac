"""Training data for ForestGlue: frozen extractors, pair datasets with labels, feature cache, batching.

An *item* is one labelled pair of feature sets (numpy):

    kpts0 (N0, 2) float32 px, scores0 (N0,), desc0 (N0, D) float32, size0 (2,) (W, H), same for 1,
    gt_matches0 (N0,) int64, gt_matches1 (N1,) int64 (partner, -1 unmatched, -2 ignored),
    K0, K1 (3, 3), T_0to1 (4, 4) float64 and has_pose (bool) -- identity/False for homographies.

Labels always come from the data layer (``forestbench.loaders.labels``), so training and
evaluation share one code path. Features come from a frozen extractor, either on the fly or
from a feature cache (HDF5) keyed by the extractor config hash and the data config hash.
:func:`collate` pads items to a batch with masks.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Sequence

import h5py
import numpy as np
import torch
from kornia.feature import ALIKED

from forestbench.baselines import catalog
from forestbench.baselines.aliked import aliked_features, build_aliked
from forestbench.baselines.superpoint import SuperPoint, input_channels, multimodal_from_pretrained, superpoint_features
from forestbench.baselines.weights import find_weight, safe_torch_load
from forestbench.cache import atomic_path, check_header, config_hash, file_digest, write_header
from forestbench.conventions import IGNORED, INDEX_DTYPE, KPTS_DTYPE
from forestbench.errors import ConfigError, InputError
from forestbench.loaders import PairSet
from forestbench.loaders.labels import label_depth, label_homography
from forestbench.registry import merge_config
from forestbench.types import Features, View

from .homography import HomographyPairs, list_images

logger = logging.getLogger(__name__)

FEATURE_CACHE_KIND = "forestglue_features"
FEATURE_CACHE_VERSION = 1

extractor_default_conf = {
    "name": "aliked",  # "aliked" (kornia, real weights) or "superpoint" (forestbench's multi-modal SuperPoint)
    "model_name": "aliked-t16",  # ALIKED variant (aliked-t16: 64-D descriptors, aliked-n16: 128-D)
    "input_mode": "gray",  # SuperPoint input: gray | rgb | rgbd | stereo (ALIKED is always rgb)
    "weights": None,  # weight file path; None: the official file from the weights dir; "random": seeded random
    "random_seed": 0,  # seed of "random" weights
    # SuperPoint's "random" weights: "torch" (PyTorch's default layer init) | "kaiming" (He-normal
    # convolutions, zero biases; PyTorch's small default gains make the descriptors nearly identical)
    "random_init": "torch",
    "max_keypoints": 512,  # top-K keypoints per image (paper: 512 for depth fine-tuning)
    "detection_threshold": -1.0,  # ALIKED: <= 0 selects top-K mode; SuperPoint: heatmap threshold (0.005 if <= 0)
    "nms_radius": 2,  # non-maximum suppression radius in pixels (SuperPoint's default is 4)
}


#: Values of ``extractor.random_init``.
RANDOM_INITS = ("torch", "kaiming")


def _kaiming_init(model) -> None:
    """He-normal weights (fan-in, ReLU gain) for every convolution and zero biases, in place."""
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.Conv2d):
                torch.nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
                if m.bias is not None:
                    m.bias.zero_()


class FrozenExtractor:
    """A feature extractor whose weights never train; ``hash`` names its feature caches."""

    def __init__(self, conf: dict | None = None, *, weights_dir=None, device: str = "cpu"):
        self.conf = merge_config(extractor_default_conf, conf, "extractor")
        self.device = device
        name = self.conf["name"]
        if self.conf["random_init"] not in RANDOM_INITS:
            raise ConfigError(f"extractor.random_init must be one of {', '.join(RANDOM_INITS)}, "
                              f"got {self.conf['random_init']!r}")
        if self.conf["random_init"] != "torch" and (name != "superpoint" or self.conf["weights"] != "random"):
            raise ConfigError("extractor.random_init applies to SuperPoint with weights = 'random' only "
                              f"(got name {name!r}, weights {self.conf['weights']!r})")
        if name == "aliked":
            self.model, ident = self._build_aliked(weights_dir)
            self.input_mode = "rgb"
        elif name == "superpoint":
            self.model, ident = self._build_superpoint(weights_dir)
            self.input_mode = self.conf["input_mode"]
        else:
            raise ConfigError(f"extractor.name must be 'aliked' or 'superpoint', got {name!r}")
        self.model.eval().to(device)
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.weights_id = ident
        self.hash = config_hash({"conf": self.conf, "weights": ident})

    # -- construction ---------------------------------------------------------------------------
    def _weight_file(self, filename: str, weights_dir) -> Path:
        if self.conf["weights"]:
            p = Path(self.conf["weights"]).expanduser()
            if not p.is_file():
                raise InputError("extractor weight file not found", path=p)
            return p
        return find_weight(catalog.spec(filename), weights_dir)  # the catalog's spec: its sha256, its package file

    def _build_aliked(self, weights_dir):
        c = self.conf
        if c["weights"] == "random":
            torch.manual_seed(int(c["random_seed"]))
            model = ALIKED(model_name=c["model_name"], max_num_keypoints=int(c["max_keypoints"]),
                           detection_threshold=float(c["detection_threshold"]), nms_radius=int(c["nms_radius"]))
            return model, f"random:{c['random_seed']}"
        path = self._weight_file(f"{c['model_name']}.pth", weights_dir)
        model = build_aliked(path, c["model_name"], int(c["max_keypoints"]), float(c["detection_threshold"]),
                             int(c["nms_radius"]))
        return model, file_digest(path)

    def _build_superpoint(self, weights_dir):
        c = self.conf
        th = float(c["detection_threshold"]) if float(c["detection_threshold"]) > 0 else 0.005
        sp_conf = {"input_channels": input_channels(c["input_mode"]), "max_num_keypoints": int(c["max_keypoints"]),
                   "detection_threshold": th, "nms_radius": int(c["nms_radius"])}
        sp_conf = {k: v for k, v in sp_conf.items() if k in SuperPoint.default_conf}
        if c["weights"] == "random":
            torch.manual_seed(int(c["random_seed"]))
            model = SuperPoint(**sp_conf)
            if c["random_init"] == "kaiming":
                _kaiming_init(model)
            return model, f"random:{c['random_seed']}:{c['random_init']}"
        path = self._weight_file("superpoint_v1.pth", weights_dir)
        state = safe_torch_load(path)
        if isinstance(state, dict) and state.get("format") == "forestglue":  # a ForestGlue checkpoint's extractor
            state = state["extractor"]["state_dict"]
        if state["conv1a.weight"].shape[1] == 1 and sp_conf["input_channels"] != 1:
            state = multimodal_from_pretrained(state, c["input_mode"])
        model = SuperPoint(**sp_conf)
        model.load_state_dict(state, strict=True)
        return model, file_digest(path)

    # -- use ------------------------------------------------------------------------------------
    def __call__(self, view: View) -> Features:
        if self.conf["name"] == "aliked":
            f = aliked_features(self.model, view, self.device)
        else:
            f = superpoint_features(self.model, view, self.input_mode, self.device)
        k = int(self.conf["max_keypoints"])
        if k > 0 and len(f) > k:  # both extractors sort best first
            f = Features(f.keypoints[:k], f.scores[:k], f.descriptors[:k], f.image_size_wh, f.extra)
        return f

    @property
    def descriptor_dim(self) -> int:
        if self.conf["name"] == "aliked":
            return 64 if self.conf["model_name"] == "aliked-t16" else 128
        return int(getattr(self.model, "conf", {}).get("descriptor_dim", 256))

    def checkpoint_entry(self) -> dict:
        """The "extractor" entry of a ForestGlue checkpoint."""
        c = self.conf
        if c["name"] == "aliked":  # kornia ALIKED constructor keywords
            model_conf = {"model_name": c["model_name"], "max_num_keypoints": int(c["max_keypoints"]),
                          "detection_threshold": float(c["detection_threshold"]), "nms_radius": int(c["nms_radius"])}
        else:  # forestbench SuperPoint constructor keywords
            model_conf = dict(self.model.conf)
        return {"name": c["name"], "input_mode": self.input_mode, "conf": model_conf,
                "state_dict": {k: v.detach().cpu() for k, v in self.model.state_dict().items()}}


# -- feature cache ---------------------------------------------------------------------------------
class FeatureCache:
    """HDF5 store of items, one group per key, each flagged ``done`` once complete (resumable).

    The file is named by the hash of (extractor hash, data config); its header stores both,
    and a file whose header differs is refused (delete it or change ``cache_dir``).
    """

    def __init__(self, path: str | Path, config: dict | None, *, read_only: bool = False):
        self.path, self.config, self.read_only = Path(path), config, read_only
        if not self.path.exists() and not read_only:  # created whole (header written, file closed): a run
            with atomic_path(self.path) as tmp, h5py.File(tmp, "w") as h5:  # killed here leaves no stub
                write_header(h5, FEATURE_CACHE_KIND, FEATURE_CACHE_VERSION, config)
        try:
            self._h5 = h5py.File(self.path, "r" if read_only else "a")
        except OSError as exc:
            raise InputError(f"unreadable feature cache ({exc}); delete it to rebuild", path=self.path) from None
        if read_only:  # a cache this run's rank 0 has just filled: every process reads it at once
            return
        if "kind" in self._h5.attrs:
            got = check_header(self._h5, self.path, FEATURE_CACHE_KIND, FEATURE_CACHE_VERSION)
            if config_hash(got) != config_hash(config):
                self._h5.close()
                raise ConfigError(f"{self.path}: feature cache made by another config; delete it to rebuild")
        else:
            write_header(self._h5, FEATURE_CACHE_KIND, FEATURE_CACHE_VERSION, config)

    def get(self, key: str) -> dict | None:
        g = self._h5.get(key)
        if g is None or not g.attrs.get("done", False):
            return None
        out = {k: g[k][()] for k in g.keys()}
        out["has_pose"] = bool(g.attrs.get("has_pose", False))
        return out

    def put(self, key: str, item: dict) -> None:
        if self.read_only:
            raise InputError(f"item {key!r} is missing from the prepared feature cache", path=self.path)
        if key in self._h5:
            del self._h5[key]
        g = self._h5.create_group(key)
        for k, v in item.items():
            if k == "has_pose":
                g.attrs["has_pose"] = bool(v)
            else:
                g.create_dataset(k, data=np.asarray(v))
        g.attrs["done"] = True
        self._h5.flush()

    def close(self) -> None:
        if self._h5:
            self._h5.close()
            self._h5 = None


def _features_item(f0: Features, f1: Features, m0, m1, K0=None, K1=None, T_0to1=None) -> dict:
    has_pose = T_0to1 is not None
    return {
        "kpts0": f0.keypoints.astype(KPTS_DTYPE), "kpts1": f1.keypoints.astype(KPTS_DTYPE),
        "scores0": f0.scores.astype(np.float32), "scores1": f1.scores.astype(np.float32),
        "desc0": np.asarray(f0.descriptors, np.float32), "desc1": np.asarray(f1.descriptors, np.float32),
        "size0": np.asarray(f0.image_size_wh, np.float32), "size1": np.asarray(f1.image_size_wh, np.float32),
        "gt_matches0": np.asarray(m0, INDEX_DTYPE), "gt_matches1": np.asarray(m1, INDEX_DTYPE),
        "K0": np.eye(3) if K0 is None else np.asarray(K0, np.float64),
        "K1": np.eye(3) if K1 is None else np.asarray(K1, np.float64),
        "T_0to1": np.eye(4) if T_0to1 is None else np.asarray(T_0to1, np.float64),
        "has_pose": has_pose,
    }


# -- datasets ----------------------------------------------------------------------------------------
class HomographyFeatureData:
    """Labelled feature pairs from :class:`forestbench.train.homography.HomographyPairs`.

    ``fixed=True`` uses the same pairs every epoch (features cached once); otherwise epoch e
    draws new homographies and augmentations, extracted on the fly (the paper's setting).
    """

    def __init__(self, pairs, extractor: FrozenExtractor, *, fixed: bool = True, cache_dir=None,
                 pos_th_px: float = 3.0, neg_th_px: float = 5.0):
        self.pairs, self.extractor, self.fixed = pairs, extractor, bool(fixed)
        self.pos_th_px, self.neg_th_px = float(pos_th_px), float(neg_th_px)
        self.cache = None
        if cache_dir is not None and self.fixed:
            data_conf = {"kind": "homography", "images": [str(p) for p in pairs.images], "length": len(pairs),
                         "homography": pairs.conf, "augment": pairs.augment_conf, "seed": pairs.seed,
                         "pos_th_px": self.pos_th_px, "neg_th_px": self.neg_th_px}
            cfg = {"extractor": extractor.hash, "data": config_hash(data_conf)}
            self.cache = FeatureCache(Path(cache_dir) / f"features-{config_hash(cfg)}.h5", cfg)

    def __len__(self) -> int:
        return len(self.pairs)

    def get(self, i: int, epoch: int = 0) -> dict:
        e = 0 if self.fixed else int(epoch)
        key = f"{e}/{i}"
        if self.cache is not None:
            hit = self.cache.get(key)
            if hit is not None:
                return hit
        pair = self.pairs.get(i, e)
        f0 = self.extractor(View(image=pair.image0, name=f"{pair.source}#{e}/{i}/0"))
        f1 = self.extractor(View(image=pair.image1, name=f"{pair.source}#{e}/{i}/1"))
        m0, m1 = label_homography(pair.H_0to1, f0.keypoints, f1.keypoints, f0.image_size_wh, f1.image_size_wh,
                                  pos_th_px=self.pos_th_px, neg_th_px=self.neg_th_px)
        item = _features_item(f0, f1, m0, m1)
        item["H_0to1"] = pair.H_0to1
        if self.cache is not None:
            self.cache.put(key, item)
        return item


class DepthFeatureData:
    """Labelled feature pairs from a pair set: depth + pose labels with occlusion check and colour filter."""

    def __init__(self, pairset_path: str | Path, extractor: FrozenExtractor, *, cache_dir=None,
                 label_conf: dict | None = None, max_pairs: int = 0):
        self.path = Path(pairset_path)
        self.ps = PairSet.open(self.path)
        self.extractor = extractor
        self.label_conf = merge_config(label_default_conf, label_conf, "labels")
        n = len(self.ps)
        self.indices = list(range(n if not max_pairs else min(n, int(max_pairs))))
        self.cache = None
        if cache_dir is not None:
            # the pair set's own config hash names its content; hashing a multi-GB file would be slow
            ident = getattr(self.ps, "config_hash", None) or file_digest(self.path)
            data_conf = {"kind": "depth", "pairset": str(self.path.resolve()), "pairset_id": ident,
                         "labels": self.label_conf, "n": len(self.indices)}
            cfg = {"extractor": extractor.hash, "data": config_hash(data_conf)}
            self.cache = FeatureCache(Path(cache_dir) / f"features-{config_hash(cfg)}.h5", cfg)

    def __len__(self) -> int:
        return len(self.indices)

    def get(self, i: int, epoch: int = 0) -> dict:
        key = f"pair/{self.indices[i]}"
        if self.cache is not None:
            hit = self.cache.get(key)
            if hit is not None:
                return hit
        p = self.ps[self.indices[i]]  # views with depth (and the right image when the set has it)
        v0, v1 = self.ps.view(int(p.idx0)), self.ps.view(int(p.idx1))
        if v0.depth is None or v1.depth is None:
            raise InputError("depth fine-tuning needs a pair set with depth", path=self.path)
        f0, f1 = self.extractor(v0), self.extractor(v1)
        lc = self.label_conf
        m0, m1 = label_depth(f0.keypoints, f1.keypoints, v0.depth, v1.depth, p.K0, p.K1, p.T_0to1,
                             image0=v0.image if lc["colour_filter"] else None,
                             image1=v1.image if lc["colour_filter"] else None,
                             pos_th_px=lc["pos_th_px"], neg_th_px=lc["neg_th_px"], occlusion=lc["occlusion"],
                             occlusion_rel_tol=lc["occlusion_rel_tol"], colour_th=lc["colour_th"])
        item = _features_item(f0, f1, m0, m1, p.K0, p.K1, p.T_0to1)
        if self.cache is not None:
            self.cache.put(key, item)
        return item


label_default_conf = {
    "pos_th_px": 3.0,  # positive: mutual nearest reprojection within this many pixels
    "neg_th_px": 5.0,  # unmatched: nearest reprojection farther than this (3-5 px is ignored)
    "occlusion": True,  # reject projections that disagree with the other image's depth
    "occlusion_rel_tol": 0.1,  # relative depth tolerance of the occlusion check
    "colour_filter": True,  # drop positives whose RGB difference exceeds colour_th (paper: moving leaves)
    "colour_th": 10.0,  # Euclidean RGB difference on the 0-255 scale
}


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
    B = len(items)
    out = {}
    for s in ("0", "1"):
        n = max(len(it["kpts" + s]) for it in items)
        D = items[0]["desc" + s].shape[1] if items[0]["desc" + s].ndim == 2 else 0
        kp = np.zeros((B, n, 2), np.float32)
        de = np.zeros((B, n, D), np.float32)
        sc = np.zeros((B, n), np.float32)
        gt = np.full((B, n), IGNORED, np.int64)
        mk = np.zeros((B, n), bool)
        for b, it in enumerate(items):
            k = len(it["kpts" + s])
            kp[b] = np.asarray(it["size" + s], np.float32) / 2.0
            kp[b, :k] = it["kpts" + s]
            de[b, :k] = it["desc" + s]
            sc[b, :k] = it["scores" + s]
            gt[b, :k] = it["gt_matches" + s]
            mk[b, :k] = True
        out["kpts" + s] = torch.from_numpy(kp)
        out["desc" + s] = torch.from_numpy(de)
        out["scores" + s] = torch.from_numpy(sc)
        out["gt_matches" + s] = torch.from_numpy(gt)
        out["mask" + s] = torch.from_numpy(mk)
        out["size" + s] = torch.from_numpy(np.stack([np.asarray(it["size" + s], np.float32) for it in items]))
        out["K" + s] = torch.from_numpy(np.stack([np.asarray(it["K" + s], np.float64) for it in items]))
    out["T_0to1"] = torch.from_numpy(np.stack([np.asarray(it["T_0to1"], np.float64) for it in items]))
    out["has_pose"] = torch.tensor([bool(it["has_pose"]) for it in items])
    return {k: v.to(device) for k, v in out.items()}


# -- the datasets of a training config ---------------------------------------------------------
def build_datasets(conf: dict, extractor, out: Path):
    """(train data, validation data or None, pose validation data or None)."""
    d, seed = conf["data"], int(conf["train"]["seed"])
    cache_dir = (Path(d["cache_dir"]) if d["cache_dir"] else out / "cache") if d["cache"] else None
    pose_val = None
    if d["val_pairset"]:
        pose_val = DepthFeatureData(d["val_pairset"], extractor, cache_dir=cache_dir, label_conf=d["labels"],
                                    max_pairs=int(d["max_val_pairs"]))
    if d["kind"] == "depth":
        if not d["pairset"]:
            raise ConfigError("data.kind = 'depth' needs data.pairset (a pair set .h5 with depth)")
        train = DepthFeatureData(d["pairset"], extractor, cache_dir=cache_dir, label_conf=d["labels"],
                                 max_pairs=int(d["max_pairs"]))
        if pose_val is None:
            logger.warning("no data.val_pairset: validating on the first %d training pairs (not held out)",
                           int(d["max_val_pairs"]))
        if pose_val is None and int(d["max_val_pairs"]) == int(d["max_pairs"]):
            pose_val = train
        elif pose_val is None:
            pose_val = DepthFeatureData(d["pairset"], extractor, cache_dir=cache_dir, label_conf=d["labels"],
                                        max_pairs=int(d["max_val_pairs"]))
        return train, pose_val, pose_val
    if not d["images"]:
        raise ConfigError("data.kind = 'homography' needs data.images (a folder of images)")
    images, val_images = split_sequences(d["images"], d["val_sequences"])
    if d["val_images"]:
        val_images = val_images + list_images(d["val_images"])
    if not val_images:
        raise ConfigError("homography training needs validation frames from other sequences than the training "
                          "frames: set data.val_sequences (trajectory names under data.images) or data.val_images "
                          "(another folder); neighbouring frames of one trajectory would leak into validation")
    shared = set(map(str, images)) & set(map(str, val_images))
    if shared:
        raise ConfigError(f"data.val_images shares {len(shared)} frames with the training frames (e.g. "
                          f"{sorted(shared)[0]}): validation must come from other sequences")
    aug = d["augment"]
    hconf = d["homography"]
    train_pairs = HomographyPairs(images, hconf, seed=seed, augment_conf=aug, length=int(d["n_train"]) or None)
    val_pairs = HomographyPairs(val_images, hconf, seed=seed + 1_000_003, augment_conf=aug, length=int(d["n_val"]))
    kw = dict(cache_dir=cache_dir, pos_th_px=float(d["pos_th_px"]), neg_th_px=float(d["neg_th_px"]))
    train = HomographyFeatureData(train_pairs, extractor, fixed=bool(d["fixed"]), **kw)
    val = HomographyFeatureData(val_pairs, extractor, fixed=True, **kw)
    return train, val, pose_val


def split_sequences(root, names, *, key: str = "data.val_sequences", need_rest: bool = True) -> tuple[list, list]:
    """(training images, validation images) of the images under ``root``: an image is held out when
    its folder path (relative to root) contains the parts of one of ``names`` as a contiguous run.

    Every name must hold out at least one image and (``need_rest``) some image must stay for training
    (ConfigError naming ``key``).
    """
    images = list_images(root)
    if not names:
        return images, []
    if isinstance(names, str):
        names = [names]
    root = Path(root)
    wanted = [tuple(Path(str(n)).parts) for n in names]
    if any(not w for w in wanted):
        raise ConfigError(f"{key}: empty name in {list(names)}")

    def holds(folder: tuple, w: tuple) -> bool:
        return any(folder[k:k + len(w)] == w for k in range(len(folder) - len(w) + 1))

    folders = [p.relative_to(root).parts[:-1] for p in images]
    hit = [[holds(f, w) for w in wanted] for f in folders]
    unused = [str(n) for k, n in enumerate(names) if not any(h[k] for h in hit)]
    if unused:
        seqs = sorted({"/".join(f) for f in folders})
        raise ConfigError(f"{key}: {unused} name no folder under {root}; folders: {seqs[:10]}")
    train = [p for p, h in zip(images, hit) if not any(h)]
    val = [p for p, h in zip(images, hit) if any(h)]
    if need_rest and not train:
        raise ConfigError(f"{key} {list(names)} hold out every image under {root}: none left to train on")
    return train, val
