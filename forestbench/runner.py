"""The benchmark runner: export predictions to a cache, then evaluate from the cache only.

Stage 1 (:func:`export_predictions`) runs the baseline: every distinct frame of the
selected pairs is extracted exactly once, every pair matched once, and each item is
written to the HDF5 prediction cache and flagged ``done`` before the next starts
(schema in docs/architecture.md). A killed run loses at most the item in flight; a
rerun skips done items. The cache name hashes the pair set, the baseline, its
merged config and the sha256 of its weight files, so a changed config can never
reuse stale predictions.

Stage 2 (:func:`evaluate`) reads only the cache and the pair set's ground truth,
estimates the relative pose (seeded) and computes the per-pair metrics and the
summary; :mod:`forestbench.results` stores them as Parquet.

Timing is honest: ``synchronize()`` brackets every timed call, and the first
extract and the first match of each process are recorded as warm-up (their times
are kept in the cache but left out of the timing columns), because they include
lazy initialisation (kernel compilation, allocator growth) that a steady-state
pipeline never pays.
"""

from __future__ import annotations

import functools
import json
import logging
import os
import time
import uuid
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from . import __version__
from .cache import canonical_json, check_header, config_hash, file_digest, write_header
from .errors import CacheExistsError, ConfigError, InputError, SchemaError, WeightsError
from .estimation import ESTIMATORS, default_ransac_th, estimate_relative_pose, estimator_cpu_threads
from .metrics.matching import (
    EPI_THRESHOLDS,
    REPROJ_THRESHOLDS_PX,
    epi_metric_name,
    label_precision_recall,
    precision_at,
    reproj_metric_name,
    reprojection_precision,
    sym_epipolar_error,
)
from .metrics.pose import pose_error
from .types import Features, Matches, View

log = logging.getLogger(__name__)

CACHE_KIND = "predictions"
CACHE_SCHEMA_VERSION = 2
#: Config keys that locate things on this machine and never change a prediction.
UNHASHED_CONF_KEYS = ("weights_dir",)


# ---------------------------------------------------------------------------------------------
# Planning: everything that names a run, before any model is built
# ---------------------------------------------------------------------------------------------
@dataclass
class RunPlan:
    """What one run computes and where; built by :func:`plan_run`, consumed by the stages."""

    pairset_path: Path
    pairset: object  # forestbench.loaders.PairSet
    baseline: str
    baseline_cls: type
    conf: dict  # merged baseline config (weights_dir included)
    weights_sha256: dict  # {file name: sha256}
    estimator: str
    ransac_th_px: float
    seed: int
    pair_indices: np.ndarray  # (P,) int64 into the pair set
    cache_config: dict
    run_hash: str
    cache_path: Path
    run_id: str
    out_dir: Path
    dataset: str = ""  # label of the tables' dataset column: dataset_label, else the pair set's dataset

    @property
    def kind(self) -> str:
        return getattr(self.baseline_cls, "kind", "sparse")

    @property
    def frame_indices(self) -> np.ndarray:
        """Distinct frames (sorted) of the selected pairs: each is extracted once."""
        pf = np.asarray(self.pairset.pair_frames)[self.pair_indices]
        return np.unique(pf.reshape(-1)).astype(np.int64)


def _open_pairset(path: str | Path, source_root: str | Path | None = None):
    from forestbench.loaders import PairSet

    path = Path(path)
    if not path.exists():
        raise InputError("pair set file not found (build one with `forestbench data build`)", path)
    return PairSet.open(path, source_root=source_root)


def weights_digests(baseline_cls, conf: dict) -> dict:
    """sha256 of the weight files a baseline config loads; WeightsError names a missing one.

    A baseline class may define ``required_weights(conf) -> specs`` (the files this
    config loads). Without it, every present file of ``cls.weights`` is hashed (a
    class may list several variants of which a config loads one), and a class with
    weights of which none is present raises for the first.
    """
    from forestbench.baselines.weights import find_weight

    weights_dir = conf.get("weights_dir")
    required = getattr(baseline_cls, "required_weights", None)
    if required is not None:
        return {s.filename: file_digest(find_weight(s, weights_dir)) for s in required(conf)}
    digests, errors = {}, {}
    for spec in baseline_cls.weights:
        try:
            digests[spec.filename] = file_digest(find_weight(spec, weights_dir))
        except WeightsError as exc:
            errors[spec.filename] = exc
    if baseline_cls.weights and not digests:
        # Name the file the config asks for when its name says so (e.g. model_name "aliked-n16").
        wanted = str(conf.get("model_name", "")) or "\0"
        named = [e for f, e in errors.items() if f.startswith(wanted)]
        raise (named or list(errors.values()))[0]
    return digests


def select_pairs(n_pairs: int, max_pairs: int | None = None, stride: int = 1) -> np.ndarray:
    """Indices of the evaluated pairs: every ``stride``-th, then the first ``max_pairs`` of those."""
    if stride < 1:
        raise ConfigError(f"pair stride must be >= 1, got {stride}")
    idx = np.arange(0, n_pairs, stride, dtype=np.int64)
    if max_pairs is not None:
        if max_pairs < 1:
            raise ConfigError(f"--max-pairs must be >= 1, got {max_pairs}")
        idx = idx[:max_pairs]
    return idx


def plan_run(pairset_path: str | Path, baseline: str, conf: dict | None = None, estimator: str = "poselib",
             ransac_th: float | None = None, out_dir: str | Path = "results", *, max_pairs: int | None = None,
             pair_stride: int = 1, seed: int = 0, pairset=None, source_root: str | Path | None = None,
             dataset_label: str | None = None) -> RunPlan:
    """Resolve a run: merged config, weight digests, cache path and run id (builds no model).

    source_root: where the pair set's images are now, when they moved since it was built.
    dataset_label: name of the dataset in the tables (e.g. "synthforest" for the synthetic
    forest, whose pair sets use TartanAir's layout and dataset attribute); the RANSAC
    default still follows the pair set's own dataset.
    """
    from forestbench.baselines import REGISTRY
    from forestbench.baselines.base import COMMON_CONF
    from forestbench.registry import merge_config

    if estimator not in ESTIMATORS:
        raise ConfigError(f"unknown estimator {estimator!r}; valid: {', '.join(ESTIMATORS)}")
    pairset_path = Path(pairset_path).resolve()
    ps = pairset if pairset is not None else _open_pairset(pairset_path, source_root)
    cls = REGISTRY.get(baseline)
    if getattr(cls, "kind", "sparse") not in ("sparse", "dense"):
        raise ConfigError(f"baseline {baseline!r} is a {cls.kind} method; `forestbench run` benchmarks "
                          f"matchers (use `forestbench vo` for visual odometry)")
    merged = merge_config({**COMMON_CONF, **cls.default_conf}, conf or {}, f"baseline {baseline!r}")
    weights = weights_digests(cls, merged)
    hashed = {k: v for k, v in merged.items() if k not in UNHASHED_CONF_KEYS}
    cache_config = {"pairset_hash": str(ps.config_hash), "baseline": baseline, "conf": hashed,
                    "weights_sha256": weights}
    run_hash = config_hash(cache_config)
    out_dir = Path(out_dir)
    cache_path = out_dir / "cache" / f"{ps.config_hash}-{baseline}-{run_hash}.h5"
    th = float(ransac_th) if ransac_th is not None else default_ransac_th(ps.dataset)
    pairs = select_pairs(len(ps), max_pairs, pair_stride)
    run_id = config_hash({"run_hash": run_hash, "estimator": estimator, "ransac_th_px": th, "seed": int(seed),
                          "pairs": config_hash(pairs.tolist())})
    return RunPlan(pairset_path, ps, baseline, cls, merged, weights, estimator, th, int(seed), pairs,
                   cache_config, run_hash, cache_path, run_id, out_dir, str(dataset_label or ps.dataset))


# ---------------------------------------------------------------------------------------------
# Stage 1: export
# ---------------------------------------------------------------------------------------------
@dataclass
class ExportStats:
    """What stage 1 did in this process. Times are milliseconds of model compute."""

    session: str = ""
    frames_cached: int = 0
    frames_computed: int = 0
    pairs_cached: int = 0
    pairs_computed: int = 0
    extract_calls: int = 0
    match_calls: int = 0
    extract_ms: float = 0.0
    match_ms: float = 0.0
    wall_s: float = 0.0
    build_s: float = 0.0  # building the model (loading weights), once per process
    warmup: dict = field(default_factory=dict)


def _is_done(group, key: str, existing=None) -> bool:
    """Whether item ``key`` of a cache group is complete; existing: the group's keys, listed once."""
    gid = _gid(group)
    if not (key in existing if existing is not None else gid.links.exists(key.encode())):
        return False
    return bool(_attr_read(_open_item(gid, key), "done", False, bool))


def _open_cache(plan: RunPlan, overwrite: bool):
    import h5py

    path = plan.cache_path
    if overwrite and path.exists():
        log.info("--overwrite: removing cache %s", path)
        path.unlink()
    path.parent.mkdir(parents=True, exist_ok=True)
    fresh = not path.exists()
    try:
        h5 = h5py.File(path, "a")
    except BlockingIOError:
        raise CacheExistsError(f"{path} is open in another process (HDF5 file lock); wait for that run to "
                               f"finish, or stop it (a rerun resumes its work)") from None
    except OSError as exc:
        # A kill during an HDF5 metadata write can leave an unreadable file; keep it for inspection.
        broken = path.with_name(path.name + f".broken-{int(time.time())}")
        os.replace(path, broken)
        log.warning("cache %s is unreadable (%s); moved to %s and starting it again", path, exc, broken)
        h5 = h5py.File(path, "a")
        fresh = True
    if fresh:
        write_header(h5, CACHE_KIND, CACHE_SCHEMA_VERSION, plan.cache_config, baseline=plan.baseline,
                     pairset_hash=str(plan.pairset.config_hash), weights_sha256=plan.weights_sha256)
        h5.require_group("features")
        h5.require_group("matches")
        h5.flush()
    else:
        try:
            stored = check_header(h5, path, CACHE_KIND, CACHE_SCHEMA_VERSION)
        except SchemaError as exc:
            h5.close()
            raise SchemaError(f"{exc}; pass --overwrite to recompute it") from None
        if canonical_json(stored) != canonical_json(plan.cache_config):
            h5.close()
            raise CacheExistsError(f"{path} was made by another config; pass --overwrite to recompute it")
    return h5


def _timed(baseline, fn, *args):
    baseline.synchronize()
    t0 = time.perf_counter()
    out = fn(*args)
    baseline.synchronize()
    return out, (time.perf_counter() - t0) * 1e3


#: Array kinds written and read through h5py's low-level API (plain numbers; others take the high-level path).
_LOW_LEVEL_KINDS = "iuf"
_MISSING = object()


def _gid(obj):
    """The low-level id of an h5py object (the helpers below take either)."""
    from h5py._objects import ObjectID

    return obj if isinstance(obj, ObjectID) else obj.id


def _hl(obj):
    """The high-level h5py group of a low-level group id (for the rare non-numeric item)."""
    import h5py
    from h5py._objects import ObjectID

    return h5py.Group(obj) if isinstance(obj, ObjectID) else obj


@functools.lru_cache(maxsize=None)
def _plists():
    """Property lists of the cache items, made once: (link creation: UTF-8 names as h5py makes them,
    dataset creation: no timestamps)."""
    from h5py import h5p, h5t

    lcpl = h5p.create(h5p.LINK_CREATE)
    lcpl.set_create_intermediate_group(True)
    lcpl.set_char_encoding(h5t.CSET_UTF8)
    dcpl = h5p.create(h5p.DATASET_CREATE)
    dcpl.set_obj_track_times(False)
    return lcpl, dcpl


@functools.lru_cache(maxsize=64)
def _h5_types(dtype: np.dtype):
    """(file type, memory type) of a numpy dtype, as h5py's high-level API derives them."""
    from h5py import h5t

    return h5t.py_create(dtype, logical=True), h5t.py_create(dtype)


def _create_group(parent, key: str):
    """``parent.create_group(key)`` through the low-level API; returns the group's id."""
    from h5py import h5g

    return h5g.create(_gid(parent), key.encode(), lcpl=_plists()[0])


def _open_item(parent, key: str):
    """The id of item ``key`` of ``parent``, a group (frame) or a dataset (pair's match table)."""
    from h5py import h5o

    return h5o.open(_gid(parent), key.encode())


def _open_group(parent, key: str):
    """The id of group ``key`` of ``parent`` (KeyError when absent)."""
    from h5py import h5g

    return h5g.open(_gid(parent), key.encode())


def _attr_write(obj, name: str, value) -> None:
    """``obj.attrs[name] = value`` for a *new* attribute (numbers, bools, str, small arrays).

    The same stored type and dataspace as h5py's ``attrs.create`` (a str becomes a scalar
    variable-length UTF-8 string), without its per-call Python work. A cache item gets 4-5
    attributes, written once each, so the few microseconds add up.
    """
    import h5py
    from h5py import h5a, h5s

    data = np.array(value, dtype=h5py.string_dtype()) if isinstance(value, str) else np.asarray(value)
    ftype, mtype = _h5_types(data.dtype)
    attr = h5a.create(_gid(obj), name.encode(), ftype, h5s.create_simple(data.shape))
    attr.write(data, mtype=mtype)


def _attr_read(obj, name: str, default=_MISSING, dtype=None):
    """``obj.attrs[name]`` (``.get(name, default)`` with a default) of a number, bool or numeric array.

    dtype: the type the cache writes there (np.float64 for times, bool for flags); an attribute
    stored as exactly that scalar type is read without asking HDF5 for its type (the costly
    part of a read), anything else takes the general path.
    """
    from h5py import h5a, h5s

    gid = _gid(obj)
    try:
        attr = h5a.open(gid, name.encode())
    except KeyError:
        if default is _MISSING:
            raise KeyError(f"no attribute {name!r}") from None
        return default
    if dtype is not None:
        ftype, mtype = _h5_types(np.dtype(dtype))
        if attr.get_type() == ftype and attr.get_space().get_simple_extent_type() == h5s.SCALAR:
            out = np.empty((), dtype=dtype)
            attr.read(out, mtype=mtype)
            return out[()]
    dtype = attr.dtype
    if dtype.kind not in _LOW_LEVEL_KINDS + "b" or dtype.metadata or dtype.subdtype is not None:
        return _hl(gid).attrs[name]
    out = np.empty(attr.shape, dtype=dtype)
    attr.read(out, mtype=_h5_types(dtype)[1])
    return out[()] if out.ndim == 0 else out


def _h5_write(group, name: str, data):
    """``group.create_dataset(name, data=data)`` (contiguous, no timestamps, as h5py makes it);
    returns the dataset's low-level id.

    A cache item holds a handful of small arrays, so h5py's per-dataset Python work
    (property lists, wrappers) costs more than the write: numbers and tables of numbers
    (structured arrays) go through the low-level API, which stores the same dataset.
    """
    from h5py import h5d, h5s

    data = np.asarray(data)
    if (data.dtype.kind not in _LOW_LEVEL_KINDS and data.dtype.names is None) or data.ndim == 0:
        return _hl(_gid(group)).create_dataset(name, data=data).id
    data = np.ascontiguousarray(data)
    ftype, mtype = _h5_types(data.dtype)
    lcpl, dcpl = _plists()
    dset = h5d.create(_gid(group), name.encode(), ftype, h5s.create_simple(data.shape), dcpl=dcpl, lcpl=lcpl)
    if data.size:
        dset.write(h5s.ALL, h5s.ALL, data, mtype=mtype)
    return dset


def _h5_read(group, name: str, dtype=None) -> np.ndarray:
    """``group[name][()]`` of a numeric dataset through the low-level API (see :func:`_h5_write`).

    dtype: the type the cache writes there; a dataset of exactly that type is read without
    asking HDF5 for its numpy dtype (the costly part of opening it).
    """
    from h5py import h5d, h5s

    dset = h5d.open(_gid(group), name.encode())
    if dtype is not None:
        ftype, mtype = _h5_types(np.dtype(dtype))
        if dset.get_type() == ftype:
            out = np.empty(dset.shape, dtype=dtype)
            if out.size:
                dset.read(h5s.ALL, h5s.ALL, out, mtype=mtype)
            return out
    dtype = dset.dtype
    if dtype.kind not in _LOW_LEVEL_KINDS or dset.shape == () or dtype.metadata:
        return _hl(_gid(group))[name][()]
    out = np.empty(dset.shape, dtype=dtype)
    if out.size:
        dset.read(h5s.ALL, h5s.ALL, out)
    return out


def _flush(obj) -> None:
    """Flush the file holding ``obj`` (``h5py.File.flush``)."""
    from h5py import h5f

    h5f.flush(_gid(obj))


def _write_features(group, feats: Features, ms: float, warmup: bool, session: str) -> None:
    _h5_write(group, "keypoints", np.asarray(feats.keypoints, dtype=np.float32))
    _h5_write(group, "scores", np.asarray(feats.scores, dtype=np.float32))
    _h5_write(group, "descriptors", np.asarray(feats.descriptors))
    if feats.extra:
        extra = _create_group(group, "extra")
        for k, v in feats.extra.items():
            _h5_write(extra, k, np.asarray(v))
    _attr_write(group, "image_size_wh", np.asarray(feats.image_size_wh, dtype=np.int64))
    _finish(group, ms, "extract_ms", warmup, session)


#: A pair's matches as one table (a compound dataset, one row per match): one HDF5 object per
#: pair instead of a group of five datasets (~0.6 ms less per pair, schema version 2).
#: Sparse matchers add the keypoint indices; dense ones (LoFTR) have none.
MATCH_FIELDS = [("kpts0", "<f4", (2,)), ("kpts1", "<f4", (2,)), ("scores", "<f4")]
MATCH_DTYPE_DENSE = np.dtype(MATCH_FIELDS)
MATCH_DTYPE_SPARSE = np.dtype(MATCH_FIELDS + [("idx0", "<i8"), ("idx1", "<i8")])


def match_table(m: Matches) -> np.ndarray:
    """The structured array of a pair's matches as the cache stores it (MATCH_DTYPE_*)."""
    table = np.empty(len(m.kpts0), MATCH_DTYPE_DENSE if m.idx0 is None else MATCH_DTYPE_SPARSE)
    table["kpts0"], table["kpts1"], table["scores"] = m.kpts0, m.kpts1, m.scores
    if m.idx0 is not None:
        table["idx0"], table["idx1"] = m.idx0, m.idx1
    return table


def _write_matches(matches_g, key: str, m: Matches, ms: float, warmup: bool, session: str, existing=None) -> None:
    """Pair ``key``'s item: its match table with the timing and flags as attributes (an item a
    killed run left half-written is replaced)."""
    _unlink_stale(matches_g, key, existing)
    _finish(_h5_write(matches_g, key, match_table(m)), ms, "match_ms", warmup, session)


def _finish(item, ms: float, key: str, warmup: bool, session: str) -> None:
    _attr_write(item, key, float(ms))
    _attr_write(item, "warmup", bool(warmup))
    _attr_write(item, "session", session)
    # Flag last and flush: a reader that sees done=True sees the whole item on disk.
    _attr_write(item, "done", True)
    _flush(item)


def _has(group, name: str) -> bool:
    return _gid(group).links.exists(name.encode())


def read_features(group) -> Features:
    """Features of one cached frame group (an h5py group or its low-level id)."""
    extra = {}
    if _has(group, "extra"):
        eg = _open_group(group, "extra")
        extra = {k: np.asarray(_h5_read(eg, k)) for k in _hl(eg)}
    wh = tuple(int(x) for x in _attr_read(group, "image_size_wh", (0, 0)))
    return Features(_h5_read(group, "keypoints", np.float32), _h5_read(group, "scores", np.float32),
                    _h5_read(group, "descriptors"), wh, extra)


def read_matches(item) -> Matches:
    """Matches of one cached pair (its table: an h5py dataset or its low-level id)."""
    from h5py import h5s

    dset = _gid(item)
    for dtype in (MATCH_DTYPE_SPARSE, MATCH_DTYPE_DENSE):
        ftype, mtype = _h5_types(dtype)
        if dset.get_type() == ftype:
            table = np.empty(dset.shape, dtype=dtype)
            if table.size:
                dset.read(h5s.ALL, h5s.ALL, table, mtype=mtype)
            break
    else:
        ds = _hl_dataset(dset)
        table = ds[()]
        missing = {"kpts0", "kpts1", "scores"} - set(table.dtype.names or ())
        if missing:
            raise SchemaError(f"{ds.file.filename}: matches table {ds.name} has no field(s) {sorted(missing)}; "
                              f"expected {', '.join(MATCH_DTYPE_SPARSE.names)}")
    sparse = "idx0" in table.dtype.names

    def field(name, dtype):
        return np.ascontiguousarray(table[name], dtype=dtype)

    f4, i8 = np.float32, np.int64
    return Matches(field("kpts0", f4), field("kpts1", f4), field("scores", f4),
                   field("idx0", i8) if sparse else None, field("idx1", i8) if sparse else None)


def _hl_dataset(dset_id):
    import h5py

    return h5py.Dataset(dset_id)


def _tqdm(it, progress: bool, **kw):
    if not progress:
        return it
    from tqdm import tqdm

    return tqdm(it, **kw)


def export_predictions(plan: RunPlan, *, overwrite: bool = False, progress: bool = True,
                       baseline_obj=None) -> ExportStats:
    """Stage 1: fill the prediction cache of ``plan`` (resumes; builds the model only if needed)."""
    stats = ExportStats(session=uuid.uuid4().hex[:12])
    t_start = time.perf_counter()
    h5 = _open_cache(plan, overwrite)
    try:
        feats_g, matches_g = h5.require_group("features"), h5.require_group("matches")
        frames = plan.frame_indices if plan.kind == "sparse" else np.zeros(0, np.int64)
        # Each group's keys are listed once: a fresh cache has none, and a resumed one is checked
        # (and its half-written items replaced) without a lookup per item.
        feats_keys, matches_keys = set(feats_g), set(matches_g)
        todo_frames = [int(f) for f in frames if not _is_done(feats_g, str(int(f)), feats_keys)]
        todo_pairs = [int(p) for p in plan.pair_indices if not _is_done(matches_g, str(int(p)), matches_keys)]
        stats.frames_cached = len(frames) - len(todo_frames)
        stats.pairs_cached = len(plan.pair_indices) - len(todo_pairs)
        log.info("%s on %s: %d/%d frames and %d/%d pairs cached in %s; computing %d frames, %d pairs",
                 plan.baseline, plan.pairset_path.name, stats.frames_cached, len(frames), stats.pairs_cached,
                 len(plan.pair_indices), plan.cache_path.name, len(todo_frames), len(todo_pairs))
        if not todo_frames and not todo_pairs:
            return stats
        t_build = time.perf_counter()
        model = baseline_obj if baseline_obj is not None else _build_baseline(plan)
        stats.build_s = time.perf_counter() - t_build
        if plan.kind == "sparse":
            lru = _LRU(FEATURE_LRU_SIZE)
            _export_features(plan, model, feats_g, todo_frames, stats, progress, lru, feats_keys)
            _export_sparse_matches(plan, model, feats_g, matches_g, todo_pairs, stats, progress, lru, matches_keys)
        else:
            _export_dense_matches(plan, model, matches_g, todo_pairs, stats, progress, matches_keys)
    finally:
        h5.close()
        stats.wall_s = time.perf_counter() - t_start
    return stats


def _build_baseline(plan: RunPlan):
    from forestbench.baselines import get_baseline

    t0 = time.perf_counter()
    model = get_baseline(plan.baseline, **plan.conf)
    log.info("built %s in %.2f s (device %s)", plan.baseline, time.perf_counter() - t0, plan.conf.get("device"))
    return model


def _unlink_stale(parent, key: str, existing=None) -> None:
    """Delete item ``key`` of ``parent`` where one exists (a killed run left it half-written).
    existing: the parent's keys, listed once by the caller."""
    if key in existing if existing is not None else _has(parent, key):
        _gid(parent).unlink(key.encode())


def _replace_group(parent, key: str, existing=None):
    """A new, empty group ``key`` of ``parent`` (low-level id), any stale item deleted first."""
    _unlink_stale(parent, key, existing)
    return _create_group(parent, key)


def make_view(ps, frame_idx: int, requires=frozenset()) -> View:
    """The View of a frame with only the inputs the baseline needs (depth, right image)."""
    f = int(frame_idx)
    return View(image=cached_image(ps, f), K=np.asarray(ps.K[f], dtype=np.float64).copy(),
                depth=cached_depth(ps, f) if "depth" in requires else None,
                image_right=ps.image_right(f) if "image_right" in requires else None,
                name=ps.frame_names[f])


def usable_cores() -> int:
    """CPU cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def model_cpu_threads(device: str | None) -> int:
    """CPU threads a baseline's timed calls may keep busy: 1 on a GPU (the host thread that
    launches its kernels), else the larger of OpenCV's and torch's thread pools (both are used:
    SIFT and the matchers' distance matrices run in OpenCV and numpy, the networks in torch)."""
    import sys

    if str(device or "cpu").startswith("cuda"):
        return 1
    import cv2

    n = int(cv2.getNumThreads())
    torch = sys.modules.get("torch")
    return max(n, int(torch.get_num_threads())) if torch is not None else n


#: The kernel's counts of runnable and all tasks (the 4th field, "R/T"), machine-wide.
_LOADAVG = "/proc/loadavg"
#: This process's threads, each with its scheduler state (the field after the name in its stat).
_OWN_TASKS = "/proc/self/task"


def _own_running_threads() -> int:
    """Threads of this process that are runnable now (this one included)."""
    n = 0
    for tid in os.listdir(_OWN_TASKS):
        try:
            with open(f"{_OWN_TASKS}/{tid}/stat", "rb") as f:
                n += f.read().rsplit(b")", 1)[1].split()[0] == b"R"
        except (OSError, IndexError):
            continue  # the thread ended
    return n


def _runnable_elsewhere(samples: int, interval_s: float) -> int:
    """Median over ``samples`` reads of the kernel's runnable tasks less this process's."""
    counts = []
    for k in range(samples):
        with open(_LOADAVG, "rb") as f:
            running = int(f.read().split()[3].split(b"/")[0])
        counts.append(running - _own_running_threads())
        if k + 1 < samples:
            time.sleep(interval_s)
    return int(np.median(counts))


def busy_cores_elsewhere() -> int:
    """Cores that other processes keep busy right now: the median, over a few reads (~1 ms), of the
    kernel's count of runnable tasks less this process's runnable threads (numpy's BLAS threads,
    say, spin for a while after each product); where that says busy, the median over ~10 ms more
    decides (a kernel thread can be runnable for a millisecond or two: 4 in 300 quick checks on an
    idle machine said busy, none of the longer ones). 0 where the OS does not say. In a container
    that sees the host's count this errs towards "busy", i.e. towards running the harness between
    the timed calls."""
    try:
        busy = _runnable_elsewhere(5, 0.0002)
        if busy > 0:
            busy = _runnable_elsewhere(10, 0.001)
    except (OSError, ValueError, IndexError):
        return 0
    return max(0, busy)


#: Whether harness work may run beside a timed call on a core it leaves free (stage 1's image
#: decoding beside a GPU model, stage 2's labels and metrics beside PoseLib). False
#: (``forestbench run --strict-timing``, :func:`set_strict_timing`): never, at the cost of wall time.
OVERLAP_HARNESS = True


def set_strict_timing(strict: bool = True) -> None:
    """Run no harness work beside any timed call, even on free cores (recorded in runs.parquet as
    ``harness_overlap``). A core that looks free may still slow the timed call a little: a
    hyperthread sibling, shared caches, a VM's host (docs/running.md)."""
    global OVERLAP_HARNESS
    OVERLAP_HARNESS = not strict


def cores_free_beside(timed_threads: int) -> int:
    """Cores that neither a timed call keeping ``timed_threads`` threads busy nor other processes
    use (0 when none is left, or with strict timing: :data:`OVERLAP_HARNESS`)."""
    if not OVERLAP_HARNESS:
        return 0
    left = usable_cores() - int(timed_threads)
    # Other processes' load is sampled (~1 ms) only where the timed call leaves a core to check.
    return max(0, left - busy_cores_elsewhere()) if left > 0 else 0


def free_cores(device: str | None) -> int:
    """Cores that neither the model's timed calls nor other processes use (:func:`cores_free_beside`).
    Harness work (image decoding) runs beside the model only on these: on a core the model uses it
    would slow the model down and move harness time into the timing columns; on a core another
    process uses it would do the same by taking the core the model would get (docs/running.md)."""
    return cores_free_beside(model_cpu_threads(device))


def _overlap_loading(plan: RunPlan, model) -> int:
    """Threads that may load images beside the model (0: load between its calls)."""
    n = free_cores(getattr(model, "device", plan.conf.get("device")))
    log.info("images of %s decode %s", plan.baseline, f"beside the model in {n} thread(s) (cores it leaves free)"
             if n else f"between the model's calls, {LOAD_BLOCK_ITEMS} at a time in {usable_cores()} thread(s) "
                       f"(no core is free beside the model)")
    return n


#: Items (frames) decoded in one go between the model's calls where no core is free beside it
#: (~15 MB of 640x480 images): decoding right after a model call runs on caches the model has
#: just filled with its own data, so a long run of decodes is faster per frame than one or two
#: (60 vs 72 ms per 16 frames on 2 cores, docs/running.md).
LOAD_BLOCK_ITEMS = 16


def _loaded(load, keys, *, overlap: bool | int, workers: int | None = None):
    """Yield (key, load(key)) in the order of ``keys``.

    overlap (True or a thread count; True is 1): the next items load in that many background
    threads while the caller works on this one (image decoding releases the GIL), so a fast
    model on a GPU is not held up by a single decoder. overlap=False (or 0): the items load in
    blocks of :data:`LOAD_BLOCK_ITEMS` by ``workers`` parallel threads (default: every usable
    core), each block before the caller works on it, so nothing of the loading runs beside the
    caller's timed model calls.
    """
    from collections import deque
    from concurrent.futures import ThreadPoolExecutor, wait

    keys = list(keys)
    if not keys:
        return
    if overlap:
        ahead = max(1, int(overlap))
        with ThreadPoolExecutor(max_workers=ahead, thread_name_prefix="forestbench-prefetch") as pool:
            pending = deque((k, pool.submit(load, k)) for k in keys[:ahead])
            rest = iter(keys[ahead:])
            while pending:
                k, fut = pending.popleft()
                item = fut.result()
                for nxt in rest:  # keep `ahead` loads in flight
                    pending.append((nxt, pool.submit(load, nxt)))
                    break
                yield k, item
        return
    workers = max(1, usable_cores() if workers is None else int(workers))
    if workers == 1:
        for k in keys:
            yield k, load(k)
        return
    block = max(workers, LOAD_BLOCK_ITEMS)
    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="forestbench-load") as pool:
        for b in range(0, len(keys), block):
            part = keys[b:b + block]
            futures = [pool.submit(load, k) for k in part]
            # The whole block, failed items too, is done before the caller's next timed call;
            # a failure is raised at its own place, after the items before it.
            wait(futures)
            for k, fut in zip(part, futures):
                yield k, fut.result()


def clear_frame_cache() -> None:
    """Forget the decoded images and depth maps of this process (the next run decodes them again)."""
    _FRAMES.clear()


class _LRU:
    """A small least-recently-used map (frames are visited in near-sequential order).

    Thread-safe: stage 1's image loaders fill it from several threads at once; ``make`` runs
    outside the lock, so two threads decode two frames in parallel.
    """

    def __init__(self, size: int):
        import threading
        from collections import OrderedDict

        self.size, self._d, self._lock = size, OrderedDict(), threading.Lock()

    def __contains__(self, key) -> bool:
        with self._lock:
            return key in self._d

    def get(self, key, make):
        with self._lock:
            if key in self._d:
                self._d.move_to_end(key)
                return self._d[key]
        value = make(key)
        self.put(key, value)
        return value

    def clear(self) -> None:
        with self._lock:
            self._d.clear()

    def put(self, key, value) -> None:
        with self._lock:
            self._d[key] = value
            self._d.move_to_end(key)
            if len(self._d) > self.size:
                self._d.popitem(last=False)


#: Frames of features kept in memory between extraction and matching.
FEATURE_LRU_SIZE = 64
#: Decoded images and depth maps kept per process (~1.2 MB a frame at 640x480): the export
#: stage, the labels of the evaluation and the next run of a matrix on the same pair set
#: read each frame once instead of once per use.
FRAME_CACHE_SIZE = 64
_FRAMES = _LRU(FRAME_CACHE_SIZE)
#: Frames whose prepared metric inputs (cleaned depth, keypoint unprojection) stage 2 keeps.
EVAL_FRAME_CACHE_SIZE = 32


def _frame_key(ps, what: str, f: int) -> tuple:
    return (str(ps.path), ps.config_hash, what, int(f))


def cached_image(ps, f: int) -> np.ndarray:
    """``ps.image(f)`` through the per-process frame cache (callers must not modify it)."""
    return _FRAMES.get(_frame_key(ps, "image", f), lambda k: ps.image(k[3]))


def cached_depth(ps, f: int) -> np.ndarray | None:
    """``ps.depth(f)`` through the per-process frame cache (callers must not modify it)."""
    return _FRAMES.get(_frame_key(ps, "depth", f), lambda k: ps.depth(k[3]))


def cached_depth_stored(ps, f: int) -> np.ndarray | None:
    """``ps.depth_stored(f)`` (float16 as stored) through the per-process frame cache, for stage 2."""
    return _FRAMES.get(_frame_key(ps, "depth_stored", f), lambda k: ps.depth_stored(k[3]))


class _WriteBehind:
    """Finished cache items held back and stored together. An item stored right after a model
    call runs on CPU caches the model has just filled with its own data (~0.6 ms a pair then,
    ~0.2 ms in a run of stores; 25-30 ms less harness per 16 frames and 29 pairs). Items are held
    for at most :data:`WRITE_BEHIND_MS` of model time and :data:`WRITE_BEHIND_ITEMS` items, and
    stored when the stage ends, fails or is interrupted (Ctrl-C), so only a killed process
    (SIGKILL, power loss) loses finished work, at most that much; its rerun computes it again."""

    def __init__(self, store, what: str):
        self.store, self.what, self.items, self.ms = store, what, [], 0.0

    def add(self, key, item, ms: float) -> None:
        self.items.append((key, item, ms))
        self.ms += ms
        if self.ms >= WRITE_BEHIND_MS or len(self.items) >= WRITE_BEHIND_ITEMS:
            self.flush()

    def flush(self) -> None:
        """Store the held items (each complete and flagged done on its own). Items are handed
        over first: a store that fails is not retried by the flush of the failing stage."""
        items, self.items, self.ms = self.items, [], 0.0
        for key, item, ms in items:
            self.store(key, item, ms)
        if items:
            log.debug("stored %d %s in the cache: %s", len(items), self.what, " ".join(str(k) for k, _, _ in items))


#: Model time (ms) and number of finished items stage 1 may hold before storing them
#: (:class:`_WriteBehind`): what a SIGKILL can cost a rerun.
WRITE_BEHIND_MS = 1000.0
WRITE_BEHIND_ITEMS = 16


def _export_features(plan, model, feats_g, todo_frames, stats, progress, lru, existing=None) -> None:
    ps, requires = plan.pairset, frozenset(getattr(plan.baseline_cls, "requires", ()))
    views = _loaded(lambda f: make_view(ps, f, requires), todo_frames, overlap=_overlap_loading(plan, model))

    def store(f, item, ms):
        feats, warm = item
        _write_features(_replace_group(feats_g, str(f), existing), feats, ms, warm, stats.session)
        stats.frames_computed += 1

    pending = _WriteBehind(store, "frames")
    try:
        for n, (f, view) in enumerate(_tqdm(views, progress, total=len(todo_frames),
                                            desc=f"extract {plan.baseline}", unit="frame")):
            feats, ms = _timed(model, model.extract, view)
            stats.extract_calls += 1
            warm = n == 0
            if warm:
                stats.warmup["extract_ms"] = ms
            else:
                stats.extract_ms += ms
            lru.get(f, lambda _k: feats)
            log.debug("extracted frame %d: %d keypoints in %.1f ms%s", f, len(feats), ms,
                      " (warm-up)" if warm else "")
            pending.add(f, (feats, warm), ms)
    finally:
        pending.flush()


def _match_store(matches_g, stats, existing=None) -> _WriteBehind:
    """Where the matches of a stage-1 loop go (:func:`_record_match`): held, then stored."""
    def store(p, item, ms):
        m, warm = item
        _write_matches(matches_g, str(p), m, ms, warm, stats.session, existing)
        stats.pairs_computed += 1

    return _WriteBehind(store, "pairs")


def _record_match(pending: _WriteBehind, p, m, ms, warm, stats) -> None:
    """Account pair p's match time (the first match call of a run is warm-up) and hand its
    matches to the store."""
    stats.match_calls += 1
    if warm:
        stats.warmup["match_ms"] = ms
    else:
        stats.match_ms += ms
    log.debug("matched pair %d: %d matches in %.1f ms%s", p, len(m), ms, " (warm-up)" if warm else "")
    pending.add(p, (m, warm), ms)


def _export_sparse_matches(plan, model, feats_g, matches_g, todo_pairs, stats, progress, lru, existing=None) -> None:
    pf = np.asarray(plan.pairset.pair_frames)
    pending = _match_store(matches_g, stats, existing)
    try:
        for n, p in enumerate(_tqdm(todo_pairs, progress, desc=f"match {plan.baseline}", unit="pair")):
            i0, i1 = (int(x) for x in pf[p])
            f0, f1 = (lru.get(i, lambda k: read_features(_open_group(feats_g, str(k)))) for i in (i0, i1))
            m, ms = _timed(model, model.match, f0, f1)
            _record_match(pending, p, m, ms, n == 0, stats)
    finally:
        pending.flush()


def _pair_views(load, pair_frames: np.ndarray, pairs: list[int], *, overlap: bool | int):
    """Yield (pair, (view0, view1)) for ``pairs`` with each distinct frame loaded once, by
    :func:`_loaded` in the order the pairs first need them; a view is dropped after its last pair."""
    frames = [[int(i) for i in pair_frames[q]] for q in pairs]
    last_use = {f: n for n, fs in enumerate(frames) for f in fs}
    loaded = _loaded(load, list(dict.fromkeys(f for fs in frames for f in fs)), overlap=overlap)
    views: dict[int, object] = {}
    try:
        for n, (q, fs) in enumerate(zip(pairs, frames)):
            for f in fs:
                while f not in views:
                    k, v = next(loaded)
                    views[k] = v
            yield q, (views[fs[0]], views[fs[1]])
            for f in fs:
                if last_use[f] == n:
                    views.pop(f, None)
    finally:
        loaded.close()


def _export_dense_matches(plan, model, matches_g, todo_pairs, stats, progress, existing=None) -> None:
    ps, requires = plan.pairset, frozenset(getattr(plan.baseline_cls, "requires", ()))
    views = _pair_views(lambda f: make_view(ps, f, requires), np.asarray(ps.pair_frames), todo_pairs,
                        overlap=_overlap_loading(plan, model))
    pending = _match_store(matches_g, stats, existing)
    try:
        for n, (p, (v0, v1)) in enumerate(_tqdm(views, progress, total=len(todo_pairs),
                                                desc=f"match {plan.baseline}", unit="pair")):
            m, ms = _timed(model, model.match_pair, v0, v1)
            _record_match(pending, p, m, ms, n == 0, stats)
    finally:
        pending.flush()


# ---------------------------------------------------------------------------------------------
# Stage 2: evaluate from the cache
# ---------------------------------------------------------------------------------------------
PER_PAIR_COLUMNS = (
    ["run_id", "pair_idx", "name0", "name1", "group", "n_kpts0", "n_kpts1", "n_matches"]
    + [epi_metric_name(t) for t in EPI_THRESHOLDS]
    + [reproj_metric_name(t) for t in REPROJ_THRESHOLDS_PX]
    + ["label_precision", "label_recall", "R_err_deg", "t_err_deg", "pose_err_deg", "n_inliers",
       "inlier_ratio", "extract_ms", "match_ms", "estimate_ms"]
)


#: Per-pair columns stored as int64 (counts and the pair index); the others are float64 or str.
PER_PAIR_INT_COLUMNS = ("pair_idx", "n_kpts0", "n_kpts1", "n_matches", "n_inliers")


def per_pair_frame(rows: list[dict]):
    """The per-pair DataFrame of metric rows (dicts keyed by PER_PAIR_COLUMNS), column by column
    (a list of dicts makes pandas infer every cell: ~4x slower)."""
    import pandas as pd

    cols = {c: [r[c] for r in rows] for c in PER_PAIR_COLUMNS}
    for c in PER_PAIR_INT_COLUMNS:
        cols[c] = np.asarray(cols[c], dtype=np.int64)
    return pd.DataFrame(cols, columns=PER_PAIR_COLUMNS)


@dataclass
class PairGT:
    """Ground truth of one pair as the metrics need it."""

    name0: str
    name1: str
    group: str
    K0: np.ndarray
    K1: np.ndarray
    T_0to1: np.ndarray
    size0_wh: tuple[int, int] | None
    size1_wh: tuple[int, int] | None
    depth0: np.ndarray | None


def _pair_gt(ps, p: int, depth0: np.ndarray | None) -> PairGT:
    pair = ps[p]
    size_wh = np.asarray(ps.size_wh)
    return PairGT(str(pair.name0), str(pair.name1), str(pair.group), np.asarray(pair.K0, np.float64),
                  np.asarray(pair.K1, np.float64), np.asarray(pair.T_0to1, np.float64),
                  tuple(int(x) for x in size_wh[pair.idx0]), tuple(int(x) for x in size_wh[pair.idx1]), depth0)


def decode_frame_job(raw: bytes | None, dtype, shape, where: str, load_image=None):
    """(depth, cleaned depth, image) of one frame for stage 2's worker: the depth of a stored chunk
    (None, None without raw bytes) and ``load_image()`` (None without it). Reads no HDF5."""
    depth, clean = decode_depth_job(raw, dtype, shape, where) if raw is not None else (None, None)
    return depth, clean, load_image() if load_image is not None else None


def decode_depth_job(raw: bytes, dtype, shape, where: str = "depth chunk"):
    """(depth in its stored dtype, cleaned depth) of one stored depth chunk; zlib and numpy
    release the GIL, so stage 2 runs it in a worker thread while it scores other pairs."""
    from forestbench.loaders.labels import clean_depth
    from forestbench.loaders.pairset import decode_depth_chunk

    depth = decode_depth_chunk(raw, dtype, shape, stored=True, where=where)
    return depth, clean_depth(depth)


class _FrameData:
    """Per-frame inputs of the metrics, read and prepared once for all the pairs of a frame.

    Each frame is in several pairs (gaps 1..k), and its own part of the metrics does not
    depend on the pair: its depth map (read, cleaned), its image, and for sparse runs its
    cached keypoints, their extract time and their unprojection (``DepthFrame``: depth at
    the keypoints, camera points, KD-tree). Kept for the most recent frames only (pairs
    come in frame order, so a frame's pairs are near each other).

    Depth maps stay in the pair set's dtype (float16 by default): the labels and metrics
    only sample them in float64, so the numbers equal those of ``PairSet.depth``'s float32
    maps without converting every pixel. :meth:`prepare` does all of a frame's work at once
    (with what stage 2's frame decoder decoded for it); the accessors compute whatever was not
    prepared, so a plain serial caller gets the same values.
    """

    def __init__(self, ps, feats_g=None, size: int = EVAL_FRAME_CACHE_SIZE, *, sparse: bool = False,
                 images: bool = False):
        self.ps, self.feats_g, self.sparse, self.images = ps, feats_g, sparse, images
        self._lru = _LRU(size)

    def _items(self, f: int) -> dict:
        return self._lru.get(int(f), lambda _k: {})

    def _item(self, f: int, what: str, make):
        items = self._items(f)
        if what not in items:
            items[what] = make(int(f))
        return items[what]

    def read_depth_chunk(self, f: int):
        """The stored bytes of frame f's depth map (h5py serialises its calls: done in one thread);
        None when it needs no decoding (no depth, already prepared, or decoded by an earlier run of
        this process: the frame cache)."""
        f = int(f)
        if not self.ps.has_depth or "depth" in self._items(f) or _frame_key(self.ps, "depth_stored", f) in _FRAMES:
            return None
        return self.ps.depth_chunk(f)

    def prepare(self, f: int, decoded=None) -> None:
        """Everything of frame f the metrics use: depth and its cleaned copy, the image for the
        colour filter (``decoded``: :func:`decode_frame_job`'s (depth, cleaned depth, image),
        each None where it was not decoded), and for sparse runs the keypoints, their
        ``DepthFrame`` with its KD-tree and the extract time."""
        from forestbench.loaders.labels import clean_depth

        f = int(f)
        items = self._items(f)
        depth, clean, image = decoded if decoded is not None else (None, None, None)
        if self.ps.has_depth and "depth" not in items:
            if depth is not None:
                items["depth"], items["clean_depth"] = depth, clean
                # the next run of a matrix on this pair set reuses it
                _FRAMES.put(_frame_key(self.ps, "depth_stored", f), depth)
            else:
                items["depth"] = cached_depth_stored(self.ps, f)
                items["clean_depth"] = clean_depth(items["depth"])
        if image is not None and "image" not in items:
            items["image"] = image
            _FRAMES.put(_frame_key(self.ps, "image", f), image)
        if self.images:
            self.image(f)
        if self.sparse:
            kpts = self.keypoints(f)
            self.extract_ms(f)
            if self.ps.has_depth:
                _ = self.depth_frame(f, kpts).tree

    def depth(self, f: int):
        return self._item(f, "depth", lambda k: cached_depth_stored(self.ps, k))

    def image(self, f: int):
        return self._item(f, "image", lambda k: cached_image(self.ps, k))

    def clean_depth(self, f: int):
        from forestbench.loaders.labels import clean_depth

        return self._item(f, "clean_depth", lambda k: clean_depth(self.depth(k)))

    def _group(self, f: int):
        return self._item(f, "group", lambda k: _open_group(self.feats_g, str(k)))

    def keypoints(self, f: int) -> np.ndarray:
        """(N, 2) float32 keypoints of frame f from the prediction cache."""
        return self._item(f, "kpts", lambda k: _h5_read(self._group(k), "keypoints", np.float32))

    def extract_ms(self, f: int) -> float:
        """Extraction time of frame f; NaN for a warm-up call."""
        return self._item(f, "extract_ms", lambda k: _ms_attr(self._group(k), "extract_ms"))

    def depth_frame(self, f: int, kpts: np.ndarray):
        """The ``DepthFrame`` of frame f's keypoints ``kpts`` (rebuilt when other keypoints are asked for)."""
        from forestbench.loaders.labels import DepthFrame

        items = self._items(f)
        src, frame = items.get("depth_frame", (None, None))
        if src is None or not (src is kpts or np.array_equal(src, kpts)):
            src, frame = kpts, DepthFrame(kpts, self.clean_depth(f), self.ps.K[int(f)], clean=False)
            items["depth_frame"] = (src, frame)
        return frame


def depth_labels(ps, frames: _FrameData, p: int, kpts0: np.ndarray, kpts1: np.ndarray,
                 reprojection0=None) -> np.ndarray:
    """GT matches0 of pair p for these keypoints: ``PairSet.label``'s computation with its defaults.

    Calls ``loaders.labels.label_depth_frames`` with ``DEFAULT_LABEL_CONF`` directly so the
    depth maps, images and keypoint unprojections of a frame are prepared once for all its
    pairs (tests check the result equals ``ps.label``). reprojection0: frame 0's keypoints
    reprojected into image 1 (``loaders.labels.reproject_frame``), shared with the metrics.
    """
    from forestbench.loaders import DEFAULT_LABEL_CONF
    from forestbench.loaders.labels import label_depth_frames

    c = DEFAULT_LABEL_CONF
    i0, i1 = (int(x) for x in ps.pair_frames[p])
    rgb = c["colour_th"] is not None
    m0, _ = label_depth_frames(frames.depth_frame(i0, np.asarray(kpts0, np.float32)),
                               frames.depth_frame(i1, np.asarray(kpts1, np.float32)), ps.T_0to1[p],
                               image0=frames.image(i0) if rgb else None, image1=frames.image(i1) if rgb else None,
                               pos_th_px=c["pos_th_px"], neg_th_px=c["neg_th_px"], occlusion=c["occlusion"],
                               occlusion_rel_tol=c["occlusion_rel_tol"], colour_th=c["colour_th"], matches1=False,
                               reprojection0=reprojection0)
    return m0


def _reprojected_kpts0(m: Matches, gt: PairGT, frame0=None, kpts0_all: np.ndarray | None = None,
                       reprojection0=None) -> np.ndarray:
    """GT projection of the matches' kpts0 into image 1 (no occlusion test), NaN where undefined.

    With frame 0's ``DepthFrame`` (built from kpts0_all) and sparse matches that index
    those keypoints, its cached unprojection is reused (and its reprojection into image 1,
    reprojection0, when given); otherwise the depth is sampled.
    """
    from forestbench.loaders.labels import project_frame, project_with_depth

    if (frame0 is not None and m.idx0 is not None and kpts0_all is not None
            and np.array_equal(m.kpts0, kpts0_all[m.idx0])):
        return project_frame(frame0, gt.K1, gt.T_0to1, index=m.idx0, size1_wh=gt.size1_wh,
                             reprojection=reprojection0)
    return project_with_depth(m.kpts0, gt.depth0, gt.K0, gt.K1, gt.T_0to1, size1_wh=gt.size1_wh, occlusion=False)


def match_metrics(m: Matches, gt: PairGT, *, gt_matches0: np.ndarray | None = None, frame0=None,
                  kpts0_all: np.ndarray | None = None, reprojection0=None) -> dict:
    """Match counts and precisions of one pair against the GT geometry (no estimation).

    frame0, kpts0_all (optional): frame 0's ``DepthFrame`` and the keypoints it was built
    from, whose unprojection the reprojection metric then reuses (with reprojection0, frame
    0's ``reproject_frame`` into image 1, its reprojection too); the numbers are the same.
    """
    row: dict = {"n_matches": len(m)}
    row.update(precision_at(sym_epipolar_error(m.kpts0, m.kpts1, gt.K0, gt.K1, gt.T_0to1), EPI_THRESHOLDS,
                            epi_metric_name))
    if gt.depth0 is not None:
        # One-way projection without the occlusion test: reprojection precision judges geometry only.
        row.update(reprojection_precision(m.kpts1, _reprojected_kpts0(m, gt, frame0, kpts0_all, reprojection0),
                                          REPROJ_THRESHOLDS_PX))
    else:
        row.update({reproj_metric_name(t): float("nan") for t in REPROJ_THRESHOLDS_PX})
    if gt_matches0 is not None and m.idx0 is not None:
        row["label_precision"], row["label_recall"] = label_precision_recall(m.idx0, m.idx1, gt_matches0)
    else:
        row["label_precision"] = row["label_recall"] = float("nan")
    return row


def pose_metrics(m: Matches, gt: PairGT, *, estimator: str, ransac_th_px: float, seed: int) -> dict:
    """Robust relative pose of one pair (timed: estimate_ms) and its errors against the GT."""
    t0 = time.perf_counter()
    est = estimate_relative_pose(m.kpts0, m.kpts1, gt.K0, gt.K1, method=estimator, th_px=ransac_th_px, seed=seed,
                                 image_size0_wh=gt.size0_wh, image_size1_wh=gt.size1_wh)
    row = {"estimate_ms": (time.perf_counter() - t0) * 1e3}
    row["R_err_deg"], row["t_err_deg"], row["pose_err_deg"] = pose_error(est.R, est.t, gt.T_0to1, est.success)
    row["n_inliers"] = est.n_inliers
    row["inlier_ratio"] = est.inlier_ratio
    return row


def evaluate_pair(m: Matches, gt: PairGT, *, estimator: str, ransac_th_px: float, seed: int,
                  gt_matches0: np.ndarray | None = None, frame0=None, kpts0_all: np.ndarray | None = None) -> dict:
    """Metrics of one pair's matches (pure: no cache, no model). Keys as in PER_PAIR_COLUMNS.

    :func:`match_metrics` and :func:`pose_metrics` together; frame0/kpts0_all as there.
    """
    row = match_metrics(m, gt, gt_matches0=gt_matches0, frame0=frame0, kpts0_all=kpts0_all)
    row.update(pose_metrics(m, gt, estimator=estimator, ransac_th_px=ransac_th_px, seed=seed))
    return row


def _ms_attr(group, key: str) -> float:
    """A timing attribute of a cached item (group or its id); NaN where the item was a warm-up call."""
    if bool(_attr_read(group, "warmup", False, bool)):
        return float("nan")
    return float(_attr_read(group, key, dtype=np.float64))


def _pair_pose_inputs(plan: RunPlan, matches_g, p: int):
    """(matches, GT without its depth map, cache group) of pair p: all its pose estimate needs."""
    g = _open_item(matches_g, str(p)) if _has(matches_g, str(p)) else None
    if g is None or not bool(_attr_read(g, "done", False, bool)):
        raise CacheExistsError(f"{plan.cache_path}: pair {p} is not exported; rerun the export stage")
    return read_matches(g), _pair_gt(plan.pairset, p, None), g


def _pair_metric_row(plan: RunPlan, frames: _FrameData, p: int, m: Matches, gt: PairGT, g) -> dict:
    """Pair p's row without the pose columns: counts, labels, precisions, timings (frames of p
    prepared or computed on demand by ``frames``)."""
    ps = plan.pairset
    i0, i1 = (int(x) for x in ps.pair_frames[p])
    if ps.has_depth:
        gt = replace(gt, depth0=frames.depth(i0))
    sparse = plan.kind == "sparse"
    gt_matches0 = frame0 = k0 = reproj0 = None
    n0 = n1 = len(m)  # a dense matcher's keypoints are its matches
    if sparse:
        k0, k1 = frames.keypoints(i0), frames.keypoints(i1)
        n0, n1 = len(k0), len(k1)
        if ps.has_depth:
            from forestbench.loaders.labels import reproject_frame

            frame0, frame1 = frames.depth_frame(i0, k0), frames.depth_frame(i1, k1)
            reproj0 = reproject_frame(frame0, frame1.K, ps.T_0to1[p], frame1.size_wh)
            gt_matches0 = depth_labels(ps, frames, p, k0, k1, reproj0)
    row = {"run_id": plan.run_id, "pair_idx": p, "name0": gt.name0, "name1": gt.name1, "group": gt.group,
           "n_kpts0": n0, "n_kpts1": n1}
    row.update(match_metrics(m, gt, gt_matches0=gt_matches0, frame0=frame0, kpts0_all=k0, reprojection0=reproj0))
    row["extract_ms"] = frames.extract_ms(i0) + frames.extract_ms(i1) if sparse else 0.0
    row["match_ms"] = _ms_attr(g, "match_ms")
    return row


def _pair_inputs(plan: RunPlan, matches_g, frames: _FrameData, p: int):
    """Everything of pair p but the pose: (row without the pose columns, matches, GT)."""
    m, gt, g = _pair_pose_inputs(plan, matches_g, p)
    return _pair_metric_row(plan, frames, p, m, gt, g), m, gt


#: Distinct frames one chunk of stage 2 touches (at most EVAL_FRAME_CACHE_SIZE, so none is
#: evicted before its chunk's pairs are scored) where stage 2 scores between the estimates: a
#: chunk's labels and metrics run beside the frame decoding, then its pose estimates with the
#: decoding paused.
EVAL_CHUNK_FRAMES = 16


def eval_chunks(pairs: list[int], pair_frames: np.ndarray, max_frames: int | None = None) -> list[list[int]]:
    """Consecutive runs of ``pairs`` touching at most ``max_frames`` distinct frames; every run
    holds at least one pair."""
    max_frames = EVAL_CHUNK_FRAMES if max_frames is None else max_frames
    chunks, cur, seen = [], [], set()
    for p in pairs:
        fr = {int(x) for x in pair_frames[p]}
        if cur and len(seen | fr) > max_frames:
            chunks.append(cur)
            cur, seen = [], set()
        cur.append(p)
        seen |= fr
    if cur:
        chunks.append(cur)
    return chunks


def frame_job_args(ps, frames: _FrameData, f: int, images: bool):
    """Arguments of :func:`decode_frame_job` for frame f (the raw depth chunk is read here, in the
    caller's thread), or None when it needs no decoding (depth prepared or in the frame cache, and
    no image needed or the image in the frame cache)."""
    raw = frames.read_depth_chunk(f)
    image = None
    if images and _frame_key(ps, "image", f) not in _FRAMES:
        image = functools.partial(ps.image, f)
    if raw is None and image is None:
        return None
    info = ps._depth_info
    dtype, shape = (info[0], info[1][1:]) if info is not None else (None, None)
    return raw, dtype, shape, f"{ps.path}: /frames/depth[{f}]", image


class _FrameDecoder:
    """Stage 2's per-frame decoding (depth maps; images for the colour filter when they are no
    longer in the frame cache), done by one worker thread ahead of the pairs that need it.

    :meth:`queue` reads a frame's raw depth chunk (in the caller's thread: h5py serialises its
    calls) and hands the decoding to the worker (zlib and image decoding release the GIL);
    :meth:`take` returns a frame's (depth, cleaned depth, image), decoding it in the caller's
    thread instead when the worker has not started on it (so the caller never waits behind a
    queue: both threads decode at once). :meth:`pause` takes back what the worker has not started
    and waits for the frame it is on; :meth:`resume` queues those again. Every queued frame is
    decoded exactly once.
    """

    def __init__(self, ps, frames: _FrameData, pool, images: bool = False):
        self.ps, self.frames, self.pool, self.images = ps, frames, pool, images
        self._jobs: dict[int, list] = {}  # frame -> [job arguments, future or None while paused]

    def queue(self, frames) -> None:
        for f in dict.fromkeys(int(x) for x in frames):
            if f in self._jobs:
                continue
            args = frame_job_args(self.ps, self.frames, f, self.images)
            if args is not None:
                self._jobs[f] = [args, self.pool.submit(decode_frame_job, *args)]

    def take(self, f: int):
        """(depth, cleaned depth, image) of a queued frame f (None for what it did not need), or
        None when f was not queued."""
        job = self._jobs.pop(int(f), None)
        if job is None:
            return None
        args, fut = job
        if fut is None or fut.cancel():
            return decode_frame_job(*args)
        return fut.result()

    def pause(self) -> None:
        running = []
        for job in self._jobs.values():
            if job[1] is not None and not job[1].cancel():
                running.append(job[1])
            elif job[1] is not None:
                job[1] = None
        for fut in running:
            fut.exception()  # waits; an error is raised by take()

    def resume(self) -> None:
        for job in self._jobs.values():
            if job[1] is None:
                job[1] = self.pool.submit(decode_frame_job, *job[0])


#: Pairs whose metric inputs stage 2's scoring thread may hold ahead of the estimator (bounds memory).
EVAL_AHEAD_PAIRS = 64
#: Python's thread switch interval while the scoring thread runs beside the estimator: when a
#: PoseLib call (which releases the GIL) returns, its thread waits at most about this long for the
#: GIL instead of up to Python's default 5 ms (what sharing the machine costs the estimates
#: besides: docs/running.md, benchmarks/bench_overlap.py).
EVAL_SWITCH_INTERVAL_S = 0.0005


def _prepare_frames(plan, frames: _FrameData, p: int, prepared: set, *, decode_raw: bool = False, take=None):
    """Prepare the frames of pair p not yet in ``prepared`` (:meth:`_FrameData.prepare`) with what
    ``take(f)`` decoded, or decoding here from the raw chunks (decode_raw: :func:`decode_frame_job`,
    GIL-free, for a thread beside the estimator), else through ``PairSet.depth_stored``."""
    for f in (int(x) for x in plan.pairset.pair_frames[p]):
        if f in prepared:
            continue
        if take is not None:
            decoded = take(f)
        else:
            args = frame_job_args(plan.pairset, frames, f, frames.images) if decode_raw else None
            decoded = decode_frame_job(*args) if args is not None else None
        frames.prepare(f, decoded)
        prepared.add(f)


def _inputs_serial(plan, matches_g, frames: _FrameData, pairs):
    """Yield (row, matches, GT) of each pair (:func:`_pair_inputs`), preparing each frame once, in
    this thread."""
    prepared: set[int] = set()
    for q in pairs:
        _prepare_frames(plan, frames, q, prepared)
        yield _pair_inputs(plan, matches_g, frames, q)


def _inputs_in_chunks(plan, matches_g, frames: _FrameData, pairs):
    """:func:`_inputs_serial` where no core is free beside the estimator: chunk by chunk, this thread
    prepares the frames and computes the labels and metrics while a worker decodes the frames of
    this chunk and the next (:class:`_FrameDecoder`); the worker is paused while the caller
    estimates the chunk's poses (between the chunk's first and last yield)."""
    from concurrent.futures import ThreadPoolExecutor

    pf = np.asarray(plan.pairset.pair_frames)
    chunks = eval_chunks(pairs, pf)
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="forestbench-decode") as pool:
        decoder = _FrameDecoder(plan.pairset, frames, pool, images=frames.images)
        for chunk in chunks[:2]:
            decoder.queue(pf[chunk].reshape(-1))
        prepared: set[int] = set()
        for c, chunk in enumerate(chunks):
            inputs = []
            for q in chunk:
                _prepare_frames(plan, frames, q, prepared, take=decoder.take)
                inputs.append(_pair_inputs(plan, matches_g, frames, q))
            decoder.pause()
            yield from inputs
            decoder.resume()
            if c + 2 < len(chunks):
                decoder.queue(pf[chunks[c + 2]].reshape(-1))


def _score_beside_estimator(plan, matches_g, frames: _FrameData, pairs, estimate, bar=None) -> list[dict]:
    """Rows of ``pairs``: this thread estimates the poses (``estimate(m, gt)``: the pose columns)
    while one scoring thread reads each pair's matches for it and then computes the pair's labels
    and metrics (:func:`_pair_metric_row`, decoding GIL-free from raw chunks), so the first
    estimate starts as soon as the first pair is read. For an estimator that leaves a core free
    (PoseLib is single-threaded) and releases the GIL. At most EVAL_AHEAD_PAIRS are held ahead."""
    import queue
    import sys
    import threading

    items: queue.Queue = queue.Queue(maxsize=2 * EVAL_AHEAD_PAIRS)
    stop = threading.Event()

    def put(item) -> bool:
        while not stop.is_set():
            try:
                items.put(item, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        try:
            prepared: set[int] = set()
            for q in pairs:
                m, gt, g = _pair_pose_inputs(plan, matches_g, q)
                if not put(("pose", q, (m, gt))):
                    return
                _prepare_frames(plan, frames, q, prepared, decode_raw=True)
                if not put(("metrics", q, _pair_metric_row(plan, frames, q, m, gt, g))):
                    return
            put(("done", None, None))
        except BaseException as exc:  # handed to the caller, raised there
            put(("error", None, exc))

    metric_rows: dict[int, dict] = {}
    pose_rows: dict[int, dict] = {}
    old_interval = sys.getswitchinterval()
    sys.setswitchinterval(min(old_interval, EVAL_SWITCH_INTERVAL_S))
    worker = threading.Thread(target=produce, name="forestbench-score", daemon=True)
    worker.start()
    try:
        while True:
            kind, q, item = items.get()
            if kind == "done":
                break
            if kind == "error":
                raise item
            if kind == "pose":
                pose_rows[q] = estimate(*item)
                if bar is not None:
                    bar.update(1)
            else:
                metric_rows[q] = item
    finally:
        stop.set()
        worker.join()
        sys.setswitchinterval(old_interval)
    return [{**metric_rows[q], **pose_rows[q]} for q in pairs]


def evaluate(plan: RunPlan, *, progress: bool = True, overlap: bool = True):
    """Stage 2: per-pair metrics (DataFrame) from the cache and the pair set's GT only.

    Every pair's labels and match metrics (:func:`_pair_inputs`, each frame prepared once) and then
    its pose estimate (:func:`pose_metrics`, timed as ``estimate_ms``). Where the estimator leaves a
    core free (PoseLib: one thread; a core other processes keep busy is not free:
    :func:`busy_cores_elsewhere`), a scoring thread reads the matches and computes the labels,
    metrics and decoding while this thread estimates (:func:`_score_beside_estimator`); where no
    core is free, the labels and metrics run in this thread between the estimates, chunk by chunk,
    with a decoder paused during the estimates (:func:`_inputs_in_chunks`), so ``estimate_ms``,
    reported as model time, never shares its cores with the harness (docs/running.md, "Timing and
    the harness overhead"). ``overlap=False`` does everything in this thread: the same table.
    ``df.attrs["scored_beside_estimator"]`` says whether the scoring thread ran.
    """
    import h5py

    from forestbench.loaders import DEFAULT_LABEL_CONF

    ps = plan.pairset
    pairs = plan.pair_indices.tolist()
    sparse = plan.kind == "sparse"
    images = sparse and ps.has_depth and DEFAULT_LABEL_CONF["colour_th"] is not None
    rows = []
    with h5py.File(plan.cache_path, "r") as h5:
        check_header(h5, plan.cache_path, CACHE_KIND, CACHE_SCHEMA_VERSION)
        frames = _FrameData(ps, h5["features"].id if sparse else None, sparse=sparse, images=images)
        matches_g = h5["matches"].id
        estimate = functools.partial(pose_metrics, estimator=plan.estimator, ransac_th_px=plan.ransac_th_px,
                                     seed=plan.seed)
        beside = overlap and cores_free_beside(estimator_cpu_threads(plan.estimator)) > 0
        log.info("evaluating %s: labels and metrics %s", plan.baseline, "beside the estimator (a core is free)"
                 if beside else "between the estimates (no core is free beside the estimator)")
        bar = _tqdm(None, progress, total=len(pairs), desc=f"evaluate {plan.baseline}", unit="pair")
        if beside:
            rows = _score_beside_estimator(plan, matches_g, frames, pairs, estimate, bar)
        else:
            inputs = (_inputs_in_chunks if overlap else _inputs_serial)(plan, matches_g, frames, pairs)
            try:
                for row, m, gt in inputs:
                    row.update(estimate(m, gt))
                    rows.append(row)
                    if bar is not None:
                        bar.update(1)
            finally:
                inputs.close()  # joins the decoder before the file closes
    if bar is not None:
        bar.close()
    df = per_pair_frame(rows)
    df.attrs["scored_beside_estimator"] = beside  # execute_plan moves it to RunResult
    return df


# ---------------------------------------------------------------------------------------------
# Provenance and the public API
# ---------------------------------------------------------------------------------------------
def set_threads(n: int) -> None:
    """Limit torch and OpenCV to n CPU threads (recorded in runs.parquet)."""
    if n < 1:
        raise ConfigError(f"--threads must be >= 1, got {n}")
    import cv2

    cv2.setNumThreads(int(n))
    try:
        import torch
    except ImportError:
        return
    torch.set_num_threads(int(n))


def _git_sha_from_files(start: Path) -> str | None:
    """HEAD's commit read from the ``.git`` folder above ``start`` (loose or packed ref, or a
    detached HEAD); None for anything else (worktrees, missing refs), which asks git itself."""
    import re

    sha = re.compile(r"[0-9a-f]{40}")
    for d in (start, *start.parents):
        git = d / ".git"
        if not git.exists():
            continue
        if not git.is_dir():
            return None
        try:
            head = (git / "HEAD").read_text().strip()
            if sha.fullmatch(head):
                return head
            if not head.startswith("ref: "):
                return None
            ref = head[5:].strip()
            loose = git / ref
            if loose.is_file():
                value = loose.read_text().strip()
                return value if sha.fullmatch(value) else None
            packed = git / "packed-refs"
            if packed.is_file():
                for line in packed.read_text().splitlines():
                    parts = line.split()
                    if len(parts) == 2 and parts[1] == ref and sha.fullmatch(parts[0]):
                        return parts[0]
        except OSError:
            pass
        return None
    return None


def _git_sha() -> str:
    """``git rev-parse HEAD`` of the checkout holding forestbench ("" outside one); read from the
    files when they are plain (a subprocess costs tens of milliseconds on a loaded machine)."""
    import subprocess

    here = Path(__file__).resolve().parent
    fast = _git_sha_from_files(here)
    if fast is not None:
        return fast
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent, capture_output=True,
                             text=True, timeout=5)
        return out.stdout.strip() if out.returncode == 0 else ""
    except (OSError, subprocess.SubprocessError):
        return ""


@functools.lru_cache(maxsize=1)
def _installed_torch_version() -> str:
    """Version of the installed torch without importing it (``torch.__version__``, read from the
    package's version.py; the package metadata scan, ~10-40 ms, only where that file is unusual)."""
    import importlib.util
    import re

    try:
        spec = importlib.util.find_spec("torch")
        if spec is None:
            return ""
        if spec.origin:
            text = (Path(spec.origin).parent / "version.py").read_text()
            found = re.search(r"^__version__\s*=\s*['\"]([^'\"]+)['\"]", text, re.M)
            if found:
                return found.group(1)
    except (OSError, ImportError, ValueError):
        pass
    try:
        from importlib.metadata import version

        return version("torch")
    except Exception:  # noqa: BLE001 - torch is optional for cv2-only baselines
        return ""


def _threads_and_torch() -> tuple[int, str]:
    import sys

    torch = sys.modules.get("torch")
    if torch is not None:
        return int(torch.get_num_threads()), str(torch.__version__)
    torch_version = _installed_torch_version()
    try:
        import cv2

        return int(cv2.getNumThreads()), torch_version
    except ImportError:
        return int(os.cpu_count() or 1), torch_version


def run_row(plan: RunPlan, started_at: str, stats: ExportStats | None = None) -> dict:
    """The runs.parquet row of a run (provenance)."""
    threads, torch_version = _threads_and_torch()
    return {
        "run_id": plan.run_id,
        "baseline": plan.baseline,
        "kind": plan.kind,
        "config_json": canonical_json({k: v for k, v in plan.conf.items() if k not in UNHASHED_CONF_KEYS}),
        "config_hash": plan.run_hash,
        "pairset": str(plan.pairset_path),
        "pairset_name": plan.pairset_path.stem,
        "pairset_hash": str(plan.pairset.config_hash),
        "dataset": plan.dataset,
        "pairset_dataset": str(plan.pairset.dataset),
        "n_pairs": int(len(plan.pair_indices)),
        "weights_sha256": json.dumps(plan.weights_sha256, sort_keys=True),
        "licences": str(getattr(plan.baseline_cls, "licence", "")),
        "estimator": plan.estimator,
        "ransac_th_px": float(plan.ransac_th_px),
        "seed": int(plan.seed),
        "max_keypoints": int(plan.conf.get("max_keypoints", -1) or -1),
        "cache": str(plan.cache_path.relative_to(plan.out_dir)) if plan.cache_path.is_relative_to(plan.out_dir)
        else str(plan.cache_path),
        "forestbench_version": __version__,
        "git_sha": _git_sha(),
        "device": str(plan.conf.get("device", "cpu")),
        "threads": threads,
        "harness_overlap": bool(OVERLAP_HARNESS),
        "torch_version": torch_version,
        "started_at": started_at,
    }


@dataclass
class RunResult:
    run_id: str
    plan: RunPlan
    export: ExportStats
    evaluate_s: float
    per_pair: object  # pandas DataFrame
    summary: object  # pandas DataFrame
    #: Whether stage 2's labels and metrics ran in a thread beside the estimator (how, not what:
    #: the tables are the same either way; runs.parquet's harness_overlap holds the policy).
    scored_beside_estimator: bool = False


def execute_plan(plan: RunPlan, *, overwrite: bool = False, progress: bool = True,
                 baseline_obj=None) -> RunResult:
    """Export (resuming), evaluate and store one planned run."""
    from datetime import datetime, timezone

    from .results import summarise, write_run

    started = datetime.now(timezone.utc).isoformat(timespec="seconds")
    log.info("run %s: %s on %s (%d pairs, %s %.2g px), cache %s", plan.run_id, plan.baseline, plan.pairset_path,
             len(plan.pair_indices), plan.estimator, plan.ransac_th_px, plan.cache_path)
    stats = export_predictions(plan, overwrite=overwrite, progress=progress, baseline_obj=baseline_obj)
    t0 = time.perf_counter()
    per_pair = evaluate(plan, progress=progress)
    # How the evaluation ran is not part of the table (pandas would store attrs in the Parquet file).
    beside = bool(per_pair.attrs.pop("scored_beside_estimator", False))
    summary = summarise(per_pair, plan.run_id, plan.dataset)
    evaluate_s = time.perf_counter() - t0
    write_run(plan.out_dir, run_row(plan, started, stats), per_pair, summary)
    log.info("run %s written to %s", plan.run_id, plan.out_dir)
    return RunResult(plan.run_id, plan, stats, evaluate_s, per_pair, summary, beside)


def run_benchmark_detailed(pairset_path, baseline: str, conf: dict | None = None, estimator: str = "poselib",
                           ransac_th: float | None = None, out_dir="results", overwrite: bool = False, *,
                           max_pairs: int | None = None, pair_stride: int = 1, seed: int = 0,
                           progress: bool = True, baseline_obj=None,
                           source_root: str | Path | None = None, dataset_label: str | None = None) -> RunResult:
    """:func:`run_benchmark` returning the plan, stage statistics and tables as well."""
    plan = plan_run(pairset_path, baseline, conf, estimator, ransac_th, out_dir, max_pairs=max_pairs,
                    pair_stride=pair_stride, seed=seed, source_root=source_root, dataset_label=dataset_label)
    return execute_plan(plan, overwrite=overwrite, progress=progress, baseline_obj=baseline_obj)


def run_benchmark(pairset_path, baseline: str, conf: dict | None = None, estimator: str = "poselib",
                  ransac_th: float | None = None, out_dir="results", overwrite: bool = False, **kw) -> str:
    """Run one baseline on one pair set, store its tables in ``out_dir``; returns the run id.

    conf overrides the baseline's default_conf (unknown keys raise ConfigError);
    ransac_th None uses the paper's threshold of the pair set's dataset. Keyword
    options: max_pairs, pair_stride, seed, progress, source_root, dataset_label.
    """
    return run_benchmark_detailed(pairset_path, baseline, conf, estimator, ransac_th, out_dir, overwrite,
                                  **kw).run_id


# ---------------------------------------------------------------------------------------------
# Matrices
# ---------------------------------------------------------------------------------------------
MATRIX_KEYS = {
    "pairsets": "list of pair-set files (relative to pairset_root, else to the TOML file; $VARS expanded)",
    "baselines": "list of baseline names",
    "max_keypoints": "list of keypoint budgets (one run per budget)",
    "estimators": "list of estimators: poselib, opencv",
    "ransac_th_px": "RANSAC threshold in px; omit for the paper's per-dataset protocol",
    "max_pairs": "evaluate at most this many pairs of each pair set",
    "pair_stride": "evaluate every n-th pair",
    "seed": "RANSAC seed",
    "device": "cpu or cuda[:N]",
    "dataset_label": "dataset name in the tables for every pair set of the matrix (default: each pair set's own)",
}


def load_matrix(path: str | Path) -> dict:
    """Read and validate a matrix TOML (``[matrix]`` table plus optional ``[conf.<baseline>]`` tables)."""
    from .config import read_toml

    return validate_matrix(read_toml(path, "matrix file"), path)


def validate_matrix(data: dict, path: str | Path) -> dict:
    """Check a parsed matrix (TOML tables as dicts) and fill defaults; ``path`` names it in errors."""
    path = Path(path)
    if "matrix" not in data:
        raise InputError("missing the [matrix] table", path, key="matrix")
    unknown_top = sorted(set(data) - {"matrix", "conf"})
    if unknown_top:
        raise InputError(f"unknown tables {unknown_top}; valid: matrix, conf", path)
    m = dict(data["matrix"])
    unknown = sorted(set(m) - set(MATRIX_KEYS))
    if unknown:
        raise InputError(f"unknown keys {unknown}; valid: {', '.join(MATRIX_KEYS)}", path, key="matrix")
    for key in ("pairsets", "baselines"):
        if not isinstance(m.get(key), list) or not m[key]:
            raise InputError("expected a non-empty list", path, key=f"matrix.{key}")
    m.setdefault("max_keypoints", [None])
    m.setdefault("estimators", ["poselib"])
    for key in ("max_keypoints", "estimators"):
        if not isinstance(m[key], list) or not m[key]:
            raise InputError("expected a non-empty list", path, key=f"matrix.{key}")
    bad = [e for e in m["estimators"] if e not in ESTIMATORS]
    if bad:
        raise InputError(f"unknown estimators {bad}; valid: {', '.join(ESTIMATORS)}", path, key="matrix.estimators")
    conf = dict(data.get("conf", {}))
    stray = sorted(set(conf) - set(m["baselines"]))
    if stray:
        raise InputError(f"[conf.*] tables for baselines not in matrix.baselines: {stray}", path, key="conf")
    m["conf"] = conf
    m["_path"] = path
    return m


def _resolve_pairset(entry: str, root: Path, matrix_path: Path) -> Path:
    expanded = os.path.expandvars(os.path.expanduser(entry))
    p = Path(expanded)
    if not p.is_absolute():
        p = root / p
    if not p.exists():
        hint = " (an unset $VARIABLE: see docs/running.md)" if "$" in expanded else ""
        raise InputError(f"pair set {entry!r} -> {p} not found{hint}", matrix_path, key="matrix.pairsets")
    return p


def run_matrix(matrix, out_dir, *, overwrite: bool = False, pairset_root: str | Path | None = None,
               weights_dir: str | None = None, progress: bool = True, skipped: list | None = None) -> list[str]:
    """Run every (pair set x baseline x keypoint budget x estimator) of a matrix; returns the run ids.

    A baseline whose weight files are missing is skipped with a warning naming the
    file (a single run raises instead) and appended to ``skipped`` when given;
    every other error stops the matrix.
    """
    m = load_matrix(matrix) if not isinstance(matrix, dict) else matrix
    mpath = Path(m.get("_path", "matrix.toml"))
    root = Path(pairset_root) if pairset_root is not None else mpath.parent
    pairsets = [_resolve_pairset(e, root, mpath) for e in m["pairsets"]]
    run_ids, overwritten = [], set()
    skipped = skipped if skipped is not None else []
    for ps_path in pairsets:
        ps = _open_pairset(ps_path)
        for baseline in m["baselines"]:
            for budget in m["max_keypoints"]:
                for estimator in m["estimators"]:
                    conf = dict(m["conf"].get(baseline, {}))
                    if budget is not None:
                        conf["max_keypoints"] = int(budget)
                    if weights_dir is not None:
                        conf["weights_dir"] = str(weights_dir)
                    if m.get("device") is not None:
                        conf["device"] = m["device"]
                    try:
                        plan = plan_run(ps_path, baseline, conf, estimator, m.get("ransac_th_px"), out_dir,
                                        max_pairs=m.get("max_pairs"), pair_stride=int(m.get("pair_stride", 1)),
                                        seed=int(m.get("seed", 0)), pairset=ps,
                                        dataset_label=m.get("dataset_label"))
                    except WeightsError as exc:
                        log.warning("SKIPPED %s (max_keypoints=%s): %s", baseline, budget, exc)
                        skipped.append(baseline)
                        continue
                    # Runs that share a cache (e.g. two estimators) must not recompute it twice.
                    fresh = overwrite and plan.cache_path not in overwritten
                    overwritten.add(plan.cache_path)
                    try:
                        run_ids.append(execute_plan(plan, overwrite=fresh, progress=progress).run_id)
                    except WeightsError as exc:
                        # Raised when the model is built: a file the digest step could not know it needs.
                        log.warning("SKIPPED %s (max_keypoints=%s): %s", baseline, budget, exc)
                        skipped.append(baseline)
    if skipped:
        log.warning("skipped for missing weights: %s", ", ".join(sorted(set(skipped))))
    return run_ids
