"""The features cache: every frame's features of one pair set under one extractor config, extracted once.

One file per (pair set, extractor config, extractor weights), an :class:`~forestbench.core.cache.ItemStore`
of kind "features"::

    / attrs: kind="features", schema_version=4, config (JSON), config_hash, pairset_hash,
             weights_sha256, forestbench_version
    /features/<frame>  group: keypoints (N, 2) f4, scores (N,) f4, descriptors (N, D),
                       colours (N, 3) u1, [extra/<name>]; attrs image_size_wh (2,) i8, extract_ms f8,
                       warmup, session, done

``<frame>`` is the frame's index in the pair set. The runner's stage 1 fills it (every baseline of
one extractor config reads the same file) and so does ForestGlue training's data preparation on a
pair set, so a frame is extracted once across benchmarking and training. ``extract_ms`` is the time
of the call that extracted the frame, ``warmup`` whether it was the first call of its process.
``colours`` are the frame's own RGB pixels nearest each keypoint (``geometry.nearest_pixels`` of the
native image), written with the keypoints so the labels' colour filter never decodes the image again.
The matches caches beside it are ``forestbench.run.predictions``'s.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from forestbench.core.cache import ItemStore, config_hash
from forestbench.core.errors import SchemaError
from forestbench.core.geometry import nearest_pixels
from forestbench.core.types import Features

FEATURES_KIND = "features"
#: Of the features and the matches caches (4: keypoint colours stored; 3: features apart from
#: matches; 2: both in one file).
FEATURES_SCHEMA_VERSION = 4
#: The header attributes copied from a features cache's config (besides config and config_hash).
HEADER_KEYS = ("pairset_hash", "weights_sha256")


def features_cache_config(
    cls, baseline: str, hashed: dict, pairset_hash: str, weights: dict, code: dict | None = None
) -> dict | None:
    """The features cache's config of a sparse baseline (None for a dense one): the pair set, the
    extractor config (``cls.extractor_config`` of the merged config ``hashed``) and the extractor's
    weight digests; a baseline that names no extractor keys its features by its whole config.
    ``code``: the identity of a baseline from outside forestbench (``BaselineSource.identity``: its
    module file's sha256 and version), so features made by an edited module are not reused."""
    if getattr(cls, "kind", "sparse") != "sparse":
        return None
    extractor = getattr(cls, "extractor_config", lambda conf: None)(hashed)
    if extractor is None:
        config = {
            "pairset_hash": pairset_hash,
            "extractor": {"baseline": baseline, "conf": hashed},
            "weights_sha256": weights,
        }
    else:
        config = {
            "pairset_hash": pairset_hash,
            "extractor": extractor,
            "weights_sha256": {s.filename: weights[s.filename] for s in cls.extractor_weights(hashed)},
        }
    return config if code is None else {**config, "baseline_code": code}


def features_cache_path(cache_dir: str | Path, config: dict, name: str | None = None) -> Path:
    """Where the features cache of ``config`` lives under a cache folder (the runner's ``<out>/cache``):
    ``features/<pair set hash>-<extractor name>-<config hash>.h5``; ``name`` stands in for a
    baseline's name when the extractor has none (a ``module:Class`` made safe for a file name)."""
    name = config["extractor"].get("extractor") or name or config["extractor"].get("baseline", "features")
    return Path(cache_dir) / "features" / f"{config['pairset_hash']}-{name}-{config_hash(config)}.h5"


def open_features(
    path: str | Path,
    config: dict,
    *,
    overwrite: bool = False,
    remedy: str = "pass --overwrite to recompute it",
) -> ItemStore:
    """The features cache at ``path`` opened for appending (created when absent); another config or
    schema raises unless ``overwrite`` (:meth:`ItemStore.open`), its message ending in ``remedy``."""
    return ItemStore.open(
        path,
        FEATURES_KIND,
        FEATURES_SCHEMA_VERSION,
        config,
        group="features",
        overwrite=overwrite,
        header={k: config[k] for k in HEADER_KEYS if k in config},
        remedy=remedy,
    )


def read_features_cache(path: str | Path) -> ItemStore:
    """The features cache at ``path`` opened read-only, its header checked."""
    return ItemStore.read(path, FEATURES_KIND, FEATURES_SCHEMA_VERSION, group="features")


def write_features(
    store: ItemStore,
    frame: int,
    feats: Features,
    ms: float,
    *,
    image: np.ndarray,
    warmup: bool,
    session: str,
) -> None:
    """Store frame ``frame``'s features, the colours of ``image`` (the frame's (H, W, 3) uint8 RGB at
    native size: the pixels the keypoints are in) at its keypoints and its extract time, and flag it
    done (replaces a stale item)."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"frame {frame}: image {image.dtype} {image.shape}, expected (H, W, 3) uint8 RGB")
    g = store.new_group(int(frame))
    g.create_dataset("keypoints", data=np.asarray(feats.keypoints, np.float32), track_times=False)
    g.create_dataset("scores", data=np.asarray(feats.scores, np.float32), track_times=False)
    g.create_dataset("descriptors", data=np.asarray(feats.descriptors), track_times=False)
    g.create_dataset("colours", data=nearest_pixels(image, feats.keypoints), track_times=False)
    for k, v in (feats.extra or {}).items():
        g.create_dataset(f"extra/{k}", data=np.asarray(v), track_times=False)
    store.finish(
        g,
        image_size_wh=np.asarray(feats.image_size_wh, dtype=np.int64),
        extract_ms=float(ms),
        warmup=bool(warmup),
        session=str(session),
    )


def read_features(group) -> Features:
    """Features of one cached frame (its h5py group, e.g. ``store.get(12)``)."""
    extra = {k: np.asarray(v[()]) for k, v in group["extra"].items()} if "extra" in group else {}
    wh = tuple(int(x) for x in group.attrs.get("image_size_wh", (0, 0)))
    return Features(
        np.asarray(group["keypoints"][()], np.float32),
        np.asarray(group["scores"][()], np.float32),
        group["descriptors"][()],
        wh,
        extra,
    )


def read_colours(group) -> np.ndarray:
    """(N, 3) float64 RGB of a cached frame at its keypoints (:func:`write_features`), as
    ``geometry.sample_image`` gives them; SchemaError naming the item when they are missing."""
    if "colours" not in group:
        raise SchemaError(
            f"{group.file.filename}: {group.name} has no colours dataset (schema_version "
            f"{FEATURES_SCHEMA_VERSION} stores one per frame); rerun with --overwrite to recompute the cache"
        )
    return np.asarray(group["colours"][()], np.float64)
