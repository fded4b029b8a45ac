"""Stage 1: run the baseline and fill the prediction caches (``predictions``), resuming a killed run.

Every distinct frame of the selected pairs is extracted once per extractor config (the features
cache is shared by the baselines and configs that have it), every pair matched once. Each model
call is timed alone (``synchronize()`` before and after it) and its item is stored and flagged
done before the loop calls the model again, so a killed run loses at most the item in flight.
The first extract and the first match call of an export are warm-up (lazy initialisation): their
times are stored but left out of the timing columns.

Images are read between the model's calls (a block of ``READ_BLOCK`` at once, one thread per
core), so nothing of the harness runs beside a timed call, on a CPU or a GPU.
"""

from __future__ import annotations

import logging
import os
import time
import uuid
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from forestbench import baselines
from forestbench.core.errors import BaselineError, CacheExistsError, ForestbenchError
from forestbench.core.resize import native_features, native_matches, resize_view
from forestbench.core.stopping import finishing_items, stop_if_requested
from forestbench.core.types import Features, Matches, View

from .predictions import (
    FEATURES_KIND,
    done_items,
    open_cache,
    read_cache,
    read_features,
    write_features,
    write_matches,
)

log = logging.getLogger(__name__)

#: Views read in one go, in parallel, between the model's calls.
READ_BLOCK = 16
#: Frames whose features stay in memory between extraction and matching (pairs come in frame order).
FEATURES_IN_MEMORY = 64


@dataclass
class ExportStats:
    """What stage 1 did in this call. Times are milliseconds of model compute (warm-up calls apart)."""

    session: str = ""  # stored on every item this call wrote
    frames_cached: int = 0
    frames_computed: int = 0
    pairs_cached: int = 0
    pairs_computed: int = 0
    extract_calls: int = 0
    match_calls: int = 0
    extract_ms: float = 0.0
    match_ms: float = 0.0
    wall_s: float = 0.0
    build_s: float = 0.0  # building the model (loading weights)
    warmup: dict = field(default_factory=dict)  # {"extract_ms": ..., "match_ms": ...} of the warm-up calls


def export_predictions(
    plan,
    *,
    frames=None,
    pairs=None,
    cache_path: str | Path | None = None,
    features_path: str | Path | None = None,
    overwrite: bool = False,
    overwrite_features: bool | None = None,
    progress: bool = True,
    baseline_obj=None,
) -> ExportStats:
    """Stage 1: compute and store every planned item not yet done in the caches; returns what it did.

    A sparse run extracts into its features cache (``plan.features_path``, shared by every config
    with its extractor config), then matches into its matches cache (``plan.cache_path``).
    frames, pairs: restrict the export to these frame / pair indices (None: all of the plan's; []
    skips that cache; a sparse pair needs its frames done). cache_path, features_path: write these
    files instead (the same header and config check). overwrite: recompute the matches cache;
    overwrite_features (default: overwrite) the features cache. baseline_obj: a built model to use.
    """
    stats = ExportStats(session=uuid.uuid4().hex[:12])
    t_start = time.perf_counter()
    model = _Model(plan, stats, baseline_obj)
    kept: OrderedDict = OrderedDict()
    fpath = Path(features_path) if features_path is not None else plan.features_path
    if plan.kind == "sparse" and (frames is None or len(frames)):
        frames = [int(f) for f in (plan.frame_indices if frames is None else frames)]
        fresh = overwrite if overwrite_features is None else overwrite_features
        kept = _export_features(plan, model, frames, fpath, fresh, stats, progress)
    if pairs is None or len(pairs):
        pairs = [int(p) for p in (plan.pair_indices if pairs is None else pairs)]
        path = Path(cache_path) if cache_path is not None else plan.cache_path
        _export_matches(plan, model, pairs, path, fpath, kept, overwrite, stats, progress)
    stats.wall_s = time.perf_counter() - t_start
    return stats


class _Model:
    """The baseline, built on first use (a run whose items are all cached builds none), and before a
    cache is created (``before_creating``): a weight file the model refuses leaves no empty cache."""

    def __init__(self, plan, stats: ExportStats, built=None):
        self.plan, self.stats, self.built = plan, stats, built

    def get(self):
        self.built = self.built or _build_baseline(self.plan, self.stats)
        return self.built

    def before_creating(self, path: Path, overwrite: bool) -> None:
        if overwrite or not path.exists():
            self.get()


def _export_features(
    plan, model: _Model, frames: list[int], path: Path, overwrite: bool, stats: ExportStats, progress: bool
) -> OrderedDict:
    model.before_creating(path, overwrite)
    with open_cache(path, plan.features_config, overwrite=overwrite, kind=FEATURES_KIND) as store:
        done = done_items(store.items)
        todo = [f for f in frames if f not in done]
        stats.frames_cached = len(frames) - len(todo)
        log.info(
            "%s on %s: features of %d frames: %d from the shared features cache %s, computing %d",
            plan.baseline,
            plan.pairset_path.name,
            len(frames),
            stats.frames_cached,
            path.name,
            len(todo),
        )
        if not todo:
            return OrderedDict()
        built = model.get()
        with finishing_items():  # SIGTERM, Ctrl-C: stop once the item in flight is stored
            return _extract_frames(plan, built, store, todo, stats, progress)


def _export_matches(
    plan,
    model: _Model,
    pairs: list[int],
    path: Path,
    features_path: Path | None,
    kept: OrderedDict,
    overwrite: bool,
    stats: ExportStats,
    progress: bool,
) -> None:
    model.before_creating(path, overwrite)
    with open_cache(path, plan.cache_config, overwrite=overwrite) as store:
        done = done_items(store.items)
        todo = [p for p in pairs if p not in done]
        stats.pairs_cached = len(pairs) - len(todo)
        log.info(
            "%s on %s: %d/%d pairs cached in %s; computing %d pairs",
            plan.baseline,
            plan.pairset_path.name,
            stats.pairs_cached,
            len(pairs),
            path.name,
            len(todo),
        )
        if not todo:
            return
        built = model.get()
        with finishing_items():  # SIGTERM, Ctrl-C: stop once the item in flight is stored
            if plan.kind != "sparse":
                _match_dense(plan, built, store, todo, stats, progress)
                return
            with read_cache(features_path, FEATURES_KIND) as features:
                _match_sparse(plan, built, store, features, todo, kept, stats, progress)


def _outside(plan) -> bool:
    """Whether the plan's baseline comes from outside forestbench (its exceptions are its own)."""
    return plan.source is not None and plan.source.origin != "registered"


def _failed(plan, what: str, exc: Exception) -> BaselineError:
    return BaselineError(f"baseline {plan.baseline!r} raised {what}: {type(exc).__name__}: {exc}")


def _build_baseline(plan, stats: ExportStats):
    t0 = time.perf_counter()
    try:
        model = baselines.get_baseline(plan.baseline, **plan.conf)
    except Exception as exc:  # noqa: BLE001 - an outside baseline's failure is one line naming it
        if isinstance(exc, ForestbenchError) or not _outside(plan):
            raise
        raise _failed(plan, "while it was built", exc) from exc
    stats.build_s = time.perf_counter() - t0
    log.info("built %s in %.2f s (device %s)", plan.baseline, stats.build_s, plan.conf.get("device"))
    return model


def _timed(model, fn, *args):
    """fn(*args) and its time in ms, the model's device synchronised on both sides."""
    model.synchronize()
    t0 = time.perf_counter()
    out = fn(*args)
    model.synchronize()
    return out, (time.perf_counter() - t0) * 1e3


#: What each model call must return, and how many keypoints each index of a Matches may reach.
_RETURNS = {"extract": Features, "match": Matches, "match_pair": Matches}


def _call(plan, model, call: str, what: str, *args):
    """``model.<call>(*args)`` timed (:func:`_timed`), its time as the model reports it; an outside
    baseline's exception or wrong return value is a BaselineError naming it, the call and the item
    (nothing of the item is stored)."""
    try:
        out, ms = _timed(model, getattr(model, call), *args)
    except Exception as exc:  # noqa: BLE001 - an outside baseline's failure is one line naming it
        if isinstance(exc, ForestbenchError) or not _outside(plan):
            raise
        raise _failed(plan, f"in {call} on {what}", exc) from exc
    if not isinstance(out, _RETURNS[call]):
        raise BaselineError(
            f"baseline {plan.baseline!r}: {call} on {what} returned {type(out).__name__}, expected "
            f"forestbench.core.types.{_RETURNS[call].__name__}"
        )
    if call == "match" and out.idx0 is not None:
        for idx, f, side in ((out.idx0, args[0], 0), (out.idx1, args[1], 1)):
            if len(idx) and (idx.min() < 0 or idx.max() >= len(f)):
                raise BaselineError(
                    f"baseline {plan.baseline!r}: match on {what} returned idx{side} outside "
                    f"0..{len(f) - 1} (image {side} has {len(f)} keypoints)"
                )
    return out, model.reported_ms(call, ms)


def _pair_text(plan, p: int) -> str:
    i0, i1 = (int(i) for i in np.asarray(plan.pairset.pair_frames)[p])
    return f"pair {p} ({plan.pairset.frame_names[i0]}, {plan.pairset.frame_names[i1]})"


def _account(stats: ExportStats, what: str, ms: float, first: bool) -> None:
    setattr(stats, f"{what}_calls", getattr(stats, f"{what}_calls") + 1)
    if first:
        stats.warmup[f"{what}_ms"] = ms
    else:
        setattr(stats, f"{what}_ms", getattr(stats, f"{what}_ms") + ms)


def make_view(ps, frame_idx: int, requires=frozenset(), resize_long_side: int | None = None) -> View:
    """The View of a frame with only the inputs the baseline needs (depth, right image), resized
    when its long side exceeds ``resize_long_side`` (:func:`resize_view`)."""
    return _read_view(ps, int(frame_idx), requires, resize_long_side)[0]


def _read_view(ps, frame_idx: int, requires, resize_long_side: int | None) -> tuple[View, np.ndarray]:
    """(:func:`make_view`, the frame's image at native size): the features cache stores the colours
    at the keypoints from the native image, which a resized view no longer holds."""
    view = View(
        image=ps.image(frame_idx),
        K=np.asarray(ps.K[frame_idx], dtype=np.float64).copy(),
        depth=ps.depth(frame_idx) if "depth" in requires else None,
        image_right=ps.image_right(frame_idx) if "image_right" in requires else None,
        name=ps.frame_names[frame_idx],
    )
    return resize_view(view, resize_long_side), view.image


def _views(plan, frames: list[int]):
    """Yield (frame, View, native image) in order, read READ_BLOCK at a time between the caller's model
    calls (module docstring); a failed read is raised after the views before it."""
    ps, requires = plan.pairset, frozenset(getattr(plan.baseline_cls, "requires", ()))
    with ThreadPoolExecutor(max_workers=usable_cores(), thread_name_prefix="forestbench-read") as pool:
        for b in range(0, len(frames), READ_BLOCK):
            part = frames[b : b + READ_BLOCK]
            futures = [pool.submit(_read_view, ps, f, requires, plan.resize_long_side) for f in part]
            wait(futures)
            yield from ((f, *fut.result()) for f, fut in zip(part, futures))


def usable_cores() -> int:
    """Threads for the untimed readers: the cores this process may run on (its affinity mask where
    the OS has one), capped by OpenCV's thread count, so ``--threads N`` (and a Ray task's
    ``--cpus-per-task``, which sets it) bounds them too."""
    import cv2

    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return max(1, min(cores, cv2.getNumThreads() or cores))


def _keep(kept: OrderedDict, f: int, feats) -> None:
    kept[f] = feats
    kept.move_to_end(f)
    if len(kept) > FEATURES_IN_MEMORY:
        kept.popitem(last=False)


def _extract_frames(plan, model, store, frames: list[int], stats: ExportStats, progress: bool) -> OrderedDict:
    """Extract and store every frame; returns the features of the last FEATURES_IN_MEMORY of them."""
    kept: OrderedDict = OrderedDict()
    views = tqdm(
        _views(plan, frames),
        total=len(frames),
        desc=f"extract {plan.baseline}",
        unit="frame",
        disable=not progress,
    )
    sizes = plan.pairset.size_wh
    for n, (f, view, image) in enumerate(views):
        feats, ms = _call(plan, model, "extract", f"frame {f} ({view.name})", view)
        feats = native_features(feats, view, sizes[f])
        _account(stats, "extract", ms, n == 0)
        log.debug("extracted frame %d: %d keypoints in %.1f ms", f, len(feats), ms)
        write_features(store, f, feats, ms, image=image, warmup=n == 0, session=stats.session)
        stats.frames_computed += 1
        log.debug("stored frame %d", f)  # the resume test reads these two lines: call returned / item on disk
        stop_if_requested(f"frame {f} in {store.path}")
        _keep(kept, f, feats)
    return kept


def _features(features, kept: OrderedDict, f: int):
    if f not in kept:
        item = features.get(f)
        if item is None:
            raise CacheExistsError(
                f"{features.path}: frame {f} is not exported; export its frames before its pairs"
            )
        _keep(kept, f, read_features(item))
    return kept[f]


def _store_match(store, p: int, m, ms: float, n: int, stats: ExportStats) -> None:
    _account(stats, "match", ms, n == 0)
    log.debug("matched pair %d: %d matches in %.1f ms", p, len(m), ms)
    write_matches(store, p, m, ms, warmup=n == 0, session=stats.session)
    stats.pairs_computed += 1
    log.debug("stored pair %d", p)
    stop_if_requested(f"pair {p} in {store.path}")


def _match_sparse(
    plan, model, store, features, pairs: list[int], kept: OrderedDict, stats: ExportStats, progress: bool
) -> None:
    pf = np.asarray(plan.pairset.pair_frames)
    for n, p in enumerate(tqdm(pairs, desc=f"match {plan.baseline}", unit="pair", disable=not progress)):
        f0, f1 = (_features(features, kept, int(i)) for i in pf[p])
        m, ms = _call(plan, model, "match", _pair_text(plan, p), f0, f1)
        _store_match(store, p, m, ms, n, stats)


def _match_dense(plan, model, store, pairs: list[int], stats: ExportStats, progress: bool) -> None:
    """match_pair on each pair's two views; each distinct frame is read once, dropped after its last pair."""
    frames = np.asarray(plan.pairset.pair_frames)[pairs].tolist()  # [[i0, i1], ...] of the pairs
    last_use = {f: n for n, fs in enumerate(frames) for f in fs}  # keys in first-use order: the read order
    loaded, views = _views(plan, list(last_use)), {}
    for n, (p, fs) in enumerate(
        tqdm(list(zip(pairs, frames)), desc=f"match {plan.baseline}", unit="pair", disable=not progress)
    ):
        while not all(f in views for f in fs):
            k, v, _ = next(loaded)
            views[k] = v
        pair_views = (views[fs[0]], views[fs[1]])
        m, ms = _call(plan, model, "match_pair", _pair_text(plan, p), *pair_views)
        m = native_matches(m, pair_views, [plan.pairset.size_wh[f] for f in fs])
        _store_match(store, p, m, ms, n, stats)
        for f in fs:
            if last_use[f] == n:
                views.pop(f, None)
