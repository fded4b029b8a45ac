"""The runner's harness shortcuts store and compute exactly what the plain paths do: low-level HDF5
attributes, the raw depth-chunk decoder, stage 2's labels, metrics and decoding (beside the estimator only
when a core is free, else between the estimates; the same table as doing everything in place), stage 1's
image loading (beside the model only when a core is free), resuming over half-written items, and the
provenance read from files. Other processes' load is taken as none (``busy_cores_elsewhere``) except where
a test says otherwise, so the policies do not depend on what else the test machine runs."""

import shutil
import subprocess
import threading
import time

import h5py
import numpy as np
import pytest
from conftest import build_synth_pairset

from forestbench import runner
from forestbench.errors import SchemaError
from forestbench.results import read_results
from forestbench.runner import run_benchmark_detailed

SIFT = {"max_keypoints": 256}


@pytest.fixture(autouse=True)
def quiet_machine(monkeypatch):
    monkeypatch.setattr(runner, "busy_cores_elsewhere", lambda: 0)


@pytest.fixture(scope="module")
def synth_data(tmp_path_factory):
    """Folder holding the rendered frames (``data/``) and their pair set (``synth.h5``, gaps 1-2)."""
    root = tmp_path_factory.mktemp("synth_harness")
    build_synth_pairset(root, frames=6, dynamic=False, max_gap=2)
    return root


@pytest.fixture(scope="module")
def synth_pairset(synth_data):
    return synth_data / "synth.h5"


@pytest.mark.parametrize("value", [1.5, 0.0, float("nan"), True, False, "3f2a9c01bb7e", "ünï-cödé", "",
                                   np.asarray([640, 480], dtype=np.int64)])
def test_low_level_attributes_equal_h5py(tmp_path, value):
    with h5py.File(tmp_path / "a.h5", "w") as h5:
        h5.create_group("hl").attrs["x"] = value
        runner._attr_write(runner._create_group(h5, "ll"), "x", value)
    with h5py.File(tmp_path / "a.h5", "r") as h5:
        a, b = h5["hl"].attrs.get_id("x"), h5["ll"].attrs.get_id("x")
        assert a.get_type() == b.get_type() and a.dtype == b.dtype and a.shape == b.shape
        assert a.get_space().get_simple_extent_type() == b.get_space().get_simple_extent_type()
        ref, got = h5["hl"].attrs["x"], h5["ll"].attrs["x"]
        assert type(ref) is type(got)
        np.testing.assert_array_equal(got, ref)
        if not isinstance(value, str):
            for dtype in (None, np.float64, bool):
                back = runner._attr_read(h5["ll"].id, "x", dtype=dtype)
                assert type(back) is type(ref)
                np.testing.assert_array_equal(back, ref)
        assert runner._attr_read(h5["ll"], "missing", "default", bool) == "default"
        with pytest.raises(KeyError):
            runner._attr_read(h5["ll"], "missing")


def test_items_written_by_the_high_level_api_read_the_same(tmp_path):
    """Items written by h5py's high-level API (or another tool) read as the low-level writer's do;
    a match table is read by its field names, whatever their order and widths."""
    rng = np.random.default_rng(0)
    k = rng.uniform(0, 300, (50, 2)).astype(np.float32)
    idx = np.arange(10, dtype=np.int64)
    with h5py.File(tmp_path / "c.h5", "w") as h5:
        f = h5.create_group("features/3")
        f.create_dataset("keypoints", data=k)
        f.create_dataset("scores", data=k[:, 0])
        f.create_dataset("descriptors", data=rng.integers(0, 255, (50, 32), dtype=np.uint8))
        f.attrs["image_size_wh"] = np.asarray([320, 240], dtype=np.int64)
        f.attrs["extract_ms"], f.attrs["warmup"], f.attrs["session"], f.attrs["done"] = 12.5, False, "s", True
        table = np.empty(10, runner.MATCH_DTYPE_SPARSE)
        table["kpts0"], table["kpts1"], table["scores"], table["idx0"], table["idx1"] = \
            k[:10], k[10:20], k[:10, 1], idx, idx + 10
        m = h5.create_dataset("matches/7", data=table)
        m.attrs["match_ms"], m.attrs["warmup"], m.attrs["session"], m.attrs["done"] = 3.0, True, "s", True
        # another field order and wider types (written by another tool): read by name
        other = np.empty(10, [("idx1", "<i4"), ("scores", "<f8"), ("kpts1", "<f8", (2,)), ("kpts0", "<f8", (2,)),
                              ("idx0", "<i4")])
        for name in table.dtype.names:
            other[name] = table[name]
        h5.create_dataset("matches/8", data=other)
        h5.create_dataset("matches/9", data=table[["kpts0", "scores"]])  # no kpts1
    with h5py.File(tmp_path / "c.h5", "r") as h5:
        feats = runner.read_features(h5["features/3"])
        np.testing.assert_array_equal(feats.keypoints, k)
        assert feats.descriptors.dtype == np.uint8 and feats.image_size_wh == (320, 240)
        m = runner.read_matches(runner._open_item(h5["matches"], "7"))
        np.testing.assert_array_equal(m.kpts1, k[10:20])
        np.testing.assert_array_equal(m.idx1, idx + 10)
        m8 = runner.read_matches(h5["matches/8"])
        for name in ("kpts0", "kpts1", "scores", "idx0", "idx1"):
            np.testing.assert_array_equal(getattr(m8, name), getattr(m, name))
            assert getattr(m8, name).dtype == getattr(m, name).dtype and getattr(m8, name).flags.c_contiguous
        with pytest.raises(SchemaError, match=r"c\.h5: matches table /matches/9 has no field\(s\) \['kpts1'\]"):
            runner.read_matches(h5["matches/9"])
        assert runner._ms_attr(h5["features/3"], "extract_ms") == 12.5
        assert np.isnan(runner._ms_attr(h5["matches/7"], "match_ms"))  # warm-up
        assert runner._is_done(h5["matches"], "7") and runner._is_done(h5["matches"], "7", {"7"})
        assert not runner._is_done(h5["matches"], "8") and not runner._is_done(h5["matches"], "7", set())
        assert not runner._is_done(h5["matches"], "10") and runner._is_done(h5["features"], "3")


@pytest.mark.parametrize("depth_dtype", ["float16", "float32"])
def test_depth_chunk_decoder_equals_pairset_depth(synth_data, tmp_path, depth_dtype):
    from forestbench.loaders import PairSet, build_tartanair_pairset
    from forestbench.loaders.pairset import decode_depth_chunk

    path = build_tartanair_pairset(synth_data / "data", tmp_path / "ps.h5", max_gap=1, depth_dtype=depth_dtype,
                                   progress=False)
    ps = PairSet.open(path)
    dtype, shape = ps._depth_info[0], ps._depth_info[1][1:]
    assert dtype == np.dtype(depth_dtype)
    for f in range(ps.num_frames):
        raw = ps.depth_chunk(f)
        assert raw is not None
        ref = ps.depth(f)
        assert np.isnan(ref).any() and np.isfinite(ref).any()
        got = decode_depth_chunk(raw, dtype, shape)
        assert got.dtype == ref.dtype == np.float32
        np.testing.assert_array_equal(got.view(np.uint32), ref.view(np.uint32))  # bit for bit, NaNs too
        stored = decode_depth_chunk(raw, dtype, shape, stored=True)
        assert stored.dtype == dtype
        np.testing.assert_array_equal(stored.view(np.uint8), ps.depth_stored(f).view(np.uint8))
        np.testing.assert_array_equal(stored.astype(np.float32).view(np.uint32), ref.view(np.uint32))
    raw = ps.depth_chunk(0)
    ps.close()
    from forestbench.errors import SchemaError

    with pytest.raises(SchemaError, match=r"ps\.h5: /frames/depth\[0\]: corrupt deflate"):
        decode_depth_chunk(raw[:10] + bytes(20), dtype, shape, where=f"{path}: /frames/depth[0]")
    with pytest.raises(SchemaError, match=r"X: holds \d+ bytes, expected"):
        decode_depth_chunk(raw, dtype, (shape[0] + 1, shape[1]), where="X")


def test_depth_chunk_is_none_for_other_layouts(tmp_path, synth_pairset):
    from forestbench.loaders import PairSet

    other = tmp_path / "other.h5"
    shutil.copy(synth_pairset, other)
    with h5py.File(other, "a") as h5:
        d = h5["frames/depth"][()]
        del h5["frames/depth"]
        h5["frames"].create_dataset("depth", data=d, chunks=(1, *d.shape[1:]), compression="gzip")  # no shuffle
    ps = PairSet.open(other)
    assert ps.depth_chunk(0) is None
    np.testing.assert_array_equal(ps.depth_stored(0).astype(np.float32), ps.depth(0))
    ps.close()


def test_eval_chunks_bound_the_frames_of_each_chunk():
    pf = np.array([[0, 1], [0, 2], [1, 2], [1, 3], [2, 3], [2, 4], [3, 4], [5, 9]])
    assert runner.eval_chunks(list(range(8)), pf, max_frames=3) == [[0, 1, 2], [3, 4], [5, 6], [7]]
    assert runner.eval_chunks(list(range(8)), pf, max_frames=4) == [[0, 1, 2, 3, 4], [5, 6], [7]]
    assert runner.eval_chunks([7, 0], pf, max_frames=1) == [[7], [0]]  # one pair even above the bound
    assert runner.eval_chunks(list(range(8)), pf, max_frames=99) == [list(range(8))]
    assert runner.eval_chunks([], pf) == []


@pytest.mark.parametrize("free_core", [False, True, "busy-elsewhere"])
def test_stage2_decoding_beside_the_estimator_only_on_a_free_core(synth_pairset, tmp_path, monkeypatch, free_core):
    """Stage 2 decodes each frame's depth (and, when the frame cache lost them, its image) once, in
    a worker. Beside an estimator that uses every core the worker is paused and the labels and
    metrics run in this thread between the estimates; beside PoseLib on a machine with a core to
    spare, a scoring thread decodes and computes the labels and metrics while this thread
    estimates. Doing everything in this thread gives the same table either way."""
    lock = threading.Lock()
    busy = {"in_flight": 0, "decoded": [], "images": [], "threads": set(), "overlaps": 0, "estimates": 0,
            "scored": [], "metric_threads": set()}
    decode, estimate = runner.decode_depth_job, runner.estimate_relative_pose
    metric_row = runner._pair_metric_row

    def tracked(kind, fn, *args):
        with lock:
            busy["in_flight"] += 1
            busy["threads"].add(threading.get_ident())
        try:
            time.sleep(0.01)  # long enough that an estimate started beside it would be seen
            return fn(*args)
        finally:
            with lock:
                busy["in_flight"] -= 1
                busy[kind].append(args[-1])

    def checked_estimate(*args, **kw):
        busy["estimates"] += 1
        busy["overlaps"] += busy["in_flight"] > 0
        out = estimate(*args, **kw)
        busy["overlaps"] += busy["in_flight"] > 0
        return out

    runner.clear_frame_cache()  # no depth map decoded by an earlier test
    monkeypatch.setattr(runner, "usable_cores", lambda: 2 if free_core else 1)
    if free_core == "busy-elsewhere":  # another process keeps the second core busy: none is free
        monkeypatch.setattr(runner, "busy_cores_elsewhere", lambda: 1)
        free_core = False
    monkeypatch.setattr(runner, "EVAL_CHUNK_FRAMES", 3)  # several chunks on the small pair set
    monkeypatch.setattr(runner, "decode_depth_job", lambda raw, dt, sh, where: tracked("decoded", decode, raw, dt, sh,
                                                                                     where))
    monkeypatch.setattr(runner, "estimate_relative_pose", checked_estimate)

    def tracked_metric_row(plan, frames, p, *args):
        busy["metric_threads"].add(threading.get_ident())
        return tracked("scored", lambda *a: metric_row(*a[:-1]), plan, frames, p, *args, p)

    monkeypatch.setattr(runner, "_pair_metric_row", tracked_metric_row)
    res = run_benchmark_detailed(synth_pairset, "sift-nn", SIFT, out_dir=tmp_path / "decode", progress=False)
    n_frames = len(res.plan.frame_indices)
    assert busy["estimates"] == len(res.plan.pair_indices)
    assert busy["scored"] == res.plan.pair_indices.tolist()  # each pair scored once, in order
    assert res.scored_beside_estimator is bool(free_core) and not res.per_pair.attrs
    assert not read_results(tmp_path / "decode")["per_pair"].attrs  # nothing of how it ran in the Parquet
    main = {threading.get_ident()}
    assert busy["metric_threads"] == main if not free_core else not busy["metric_threads"] & main
    assert sorted(busy["decoded"]) == sorted(set(busy["decoded"])) and len(busy["decoded"]) == n_frames  # once each
    assert busy["threads"] - {threading.get_ident()}  # the worker decoded (this thread may take some itself)
    if not free_core:
        assert busy["overlaps"] == 0

    # Images the frame cache no longer holds are decoded by the worker too, once each.
    from forestbench.loaders import PairSet

    image = PairSet.image
    monkeypatch.setattr(PairSet, "image", lambda ps, f: tracked("images", image, ps, f))
    runner.clear_frame_cache()
    busy["overlaps"] = 0
    again = runner.evaluate(res.plan, progress=False)
    assert sorted(busy["images"]) == sorted(int(f) for f in res.plan.frame_indices)
    assert len(busy["decoded"]) == 2 * n_frames
    if not free_core:
        assert busy["overlaps"] == 0
    assert res.per_pair.drop(columns="estimate_ms").equals(again.drop(columns="estimate_ms"))

    runner.clear_frame_cache()
    plain = runner.evaluate(res.plan, progress=False, overlap=False)  # decoded in place: the same table
    assert len(busy["decoded"]) == 2 * n_frames  # the plain path reads PairSet.depth_stored
    assert res.per_pair.drop(columns="estimate_ms").equals(plain.drop(columns="estimate_ms"))
    cached = runner.evaluate(res.plan, progress=False)  # everything from the frame cache: nothing decoded
    assert len(busy["decoded"]) == 2 * n_frames and len(busy["images"]) == 2 * n_frames
    assert res.per_pair.drop(columns="estimate_ms").equals(cached.drop(columns="estimate_ms"))


def test_strict_timing_runs_no_harness_beside_timed_calls(synth_pairset, tmp_path, monkeypatch):
    """`forestbench run --strict-timing`: with cores free for both stages, the images still load
    between the model's calls and the labels and metrics run in this thread between the estimates;
    runs.parquet records it. The table equals that of a run with the overlap."""
    from forestbench.cli import main as cli

    monkeypatch.setattr(runner, "OVERLAP_HARNESS", True)  # restored after the test
    monkeypatch.setattr(runner, "usable_cores", lambda: 4)
    monkeypatch.setattr(runner, "model_cpu_threads", lambda device: 1)
    threads = {"metrics": set(), "prefetch": []}
    metric_row, loaded = runner._pair_metric_row, runner._loaded

    def tracked_row(*args):
        threads["metrics"].add(threading.get_ident())
        return metric_row(*args)

    def tracked_loaded(load, keys, *, overlap, workers=None):
        threads["prefetch"].append(overlap)
        return loaded(load, keys, overlap=overlap, workers=workers)

    monkeypatch.setattr(runner, "_pair_metric_row", tracked_row)
    monkeypatch.setattr(runner, "_loaded", tracked_loaded)
    args = ["run", "--pairset", str(synth_pairset), "--baseline", "sift-nn", "--max-keypoints", "256", "--no-progress"]
    assert cli(args + ["--out", str(tmp_path / "overlap")]) == 0
    assert threads["prefetch"] == [3] and threading.get_ident() not in threads["metrics"]
    threads["metrics"].clear()
    threads["prefetch"].clear()
    runner.clear_frame_cache()
    assert cli(args + ["--strict-timing", "--out", str(tmp_path / "strict")]) == 0
    assert runner.OVERLAP_HARNESS is False and runner.free_cores("cuda") == 0
    assert threads["prefetch"] == [0] and threads["metrics"] == {threading.get_ident()}
    strict, overlap = read_results(tmp_path / "strict"), read_results(tmp_path / "overlap")
    assert strict["runs"]["harness_overlap"].tolist() == [False]
    assert overlap["runs"]["harness_overlap"].tolist() == [True]
    cols = [c for c in strict["per_pair"].columns if not c.endswith("_ms")]
    assert strict["per_pair"][cols].equals(overlap["per_pair"][cols])


@pytest.mark.parametrize("free_core", [True, False])
def test_stage2_errors_reach_the_caller_and_stop_the_scoring_thread(synth_pairset, tmp_path, monkeypatch, free_core):
    """A pair missing from the cache raises CacheExistsError naming the cache and the pair, whether
    it was read by the scoring thread or in this thread; an error of the estimator stops the scoring
    thread and restores Python's switch interval. Nothing is left running either way."""
    import sys

    from forestbench.errors import CacheExistsError

    res = run_benchmark_detailed(synth_pairset, "sift-nn", SIFT, out_dir=tmp_path, progress=False)
    monkeypatch.setattr(runner, "usable_cores", lambda: 2 if free_core else 1)
    interval = sys.getswitchinterval()
    victim = int(res.plan.pair_indices[3])
    with h5py.File(res.plan.cache_path, "a") as h5:
        h5["matches"][str(victim)].attrs["done"] = False  # as a run killed while writing it leaves it
    with pytest.raises(CacheExistsError, match=rf"pair {victim} is not exported") as ei:
        runner.evaluate(res.plan, progress=False)
    assert res.plan.cache_path.name in str(ei.value)
    with h5py.File(res.plan.cache_path, "a") as h5:
        h5["matches"][str(victim)].attrs["done"] = True
    calls = {"n": 0}
    pose_metrics = runner.pose_metrics

    def failing(*args, **kw):
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("estimator failed")
        return pose_metrics(*args, **kw)

    monkeypatch.setattr(runner, "pose_metrics", failing)
    with pytest.raises(RuntimeError, match="estimator failed"):
        runner.evaluate(res.plan, progress=False)
    assert not [t for t in threading.enumerate() if t.name.startswith("forestbench-")]
    assert sys.getswitchinterval() == interval


def test_frame_decoder_takes_unstarted_frames_itself_and_pauses(synth_pairset):
    """A frame the worker has not started is decoded by the caller; pause() leaves the worker idle and
    resume() hands it the rest; every frame comes back equal to the pair set's own depth and image."""
    from concurrent.futures import ThreadPoolExecutor

    from forestbench.loaders import PairSet

    ps = PairSet.open(synth_pairset)
    runner.clear_frame_cache()
    frames = runner._FrameData(ps)
    gate = threading.Event()
    with ThreadPoolExecutor(max_workers=1) as pool:
        blocker = pool.submit(gate.wait)  # the worker is busy: everything queued stays pending
        dec = runner._FrameDecoder(ps, frames, pool, images=True)
        dec.queue([0, 1, 2, 1])
        assert sorted(dec._jobs) == [0, 1, 2]
        main = threading.get_ident()
        seen = []
        orig = runner.decode_depth_job
        try:
            runner.decode_depth_job = lambda *a: (seen.append(threading.get_ident()), orig(*a))[1]
            got = {1: dec.take(1)}  # pending: decoded here, not waited for
            assert seen == [main]
            dec.pause()  # cancels 0 and 2 (not started)
            assert all(job[1] is None for job in dec._jobs.values())
            gate.set()
            blocker.result()
            dec.resume()
            got[0], got[2] = dec.take(0), dec.take(2)
        finally:
            runner.decode_depth_job = orig
        assert dec.take(0) is None and not dec._jobs  # each frame handed out once
    for f, (depth, _, img) in got.items():
        assert np.array_equal(depth, ps.depth_stored(f), equal_nan=True)
        assert np.array_equal(img, ps.image(f))


@pytest.mark.parametrize("free_core", [False, True])
def test_image_loading_beside_the_model_only_on_a_free_core(synth_pairset, tmp_path, monkeypatch, free_core):
    """A model using every core is timed with no image decoding beside it (the loads run in
    parallel blocks between its calls); with a core free the next frame loads during the call."""
    lock = threading.Lock()
    seen = {"in_flight": 0, "loads": 0, "threads": set(), "overlaps": 0, "calls": 0}
    make_view, timed = runner.make_view, runner._timed

    def tracked_view(*args, **kw):
        with lock:
            seen["in_flight"] += 1
            seen["threads"].add(threading.get_ident())
        try:
            time.sleep(0.02)  # long enough that a model call started beside it is seen
            return make_view(*args, **kw)
        finally:
            with lock:
                seen["in_flight"] -= 1
                seen["loads"] += 1

    def checked_timed(model, fn, *args):
        seen["calls"] += 1
        time.sleep(0.005)  # a prefetch submitted just before the call has started by now
        seen["overlaps"] += seen["in_flight"] > 0
        out = timed(model, fn, *args)
        seen["overlaps"] += seen["in_flight"] > 0
        return out

    monkeypatch.setattr(runner, "usable_cores", lambda: 2)
    monkeypatch.setattr(runner, "model_cpu_threads", lambda device: 1 if free_core else 2)
    monkeypatch.setattr(runner, "make_view", tracked_view)
    monkeypatch.setattr(runner, "_timed", checked_timed)
    runner.clear_frame_cache()
    res = run_benchmark_detailed(synth_pairset, "sift-nn", SIFT, out_dir=tmp_path, progress=False)
    n_frames = len(res.plan.frame_indices)
    assert seen["loads"] == n_frames == res.export.extract_calls
    assert threading.get_ident() not in seen["threads"]  # loaded in worker threads either way
    if free_core:
        assert seen["overlaps"] > 0
    else:
        assert seen["overlaps"] == 0
        assert len(seen["threads"]) == 2  # blocks decoded by one thread per core


@pytest.mark.parametrize("free_core", [False, True])
def test_missing_image_names_the_file_and_keeps_finished_frames(tmp_path, monkeypatch, free_core):
    """An image that vanishes mid-run stops the export with an InputError naming it (whether it was
    being decoded beside the model or in a block between its calls); the frames extracted before it
    stay in the cache and a rerun computes only the rest."""
    from forestbench.errors import InputError
    from forestbench.loaders import PairSet

    pairset = build_synth_pairset(tmp_path, frames=6, dynamic=False, max_gap=1)
    ps = PairSet.open(pairset)
    victim = ps.image_path(4)
    moved = victim.with_name(victim.name + ".away")
    victim.rename(moved)
    monkeypatch.setattr(runner, "usable_cores", lambda: 2)
    monkeypatch.setattr(runner, "model_cpu_threads", lambda device: 1 if free_core else 2)
    runner.clear_frame_cache()
    with pytest.raises(InputError, match=victim.name):
        run_benchmark_detailed(pairset, "sift-nn", SIFT, out_dir=tmp_path / "out", progress=False)
    moved.rename(victim)
    res = run_benchmark_detailed(pairset, "sift-nn", SIFT, out_dir=tmp_path / "out", progress=False)
    assert res.export.frames_cached == 4 and res.export.frames_computed == 2  # frames 0-3 kept


def test_loaded_yields_every_item_in_order():
    keys = list(range(7))
    for overlap, workers in [(True, None), (3, None), (20, None), (False, 1), (False, 3), (False, 8)]:
        assert list(runner._loaded(lambda k: k * k, keys, overlap=overlap, workers=workers)) == \
            [(k, k * k) for k in keys]
        assert list(runner._loaded(lambda k: k, [], overlap=overlap, workers=workers)) == []


@pytest.mark.parametrize("overlap", [True, False])
def test_pair_views_load_each_frame_once(overlap):
    pf = np.array([[0, 1], [0, 2], [1, 2], [2, 3], [5, 5], [3, 4]])
    loads = []

    def load(f):
        loads.append(f)
        return f"view{f}"

    got = list(runner._pair_views(load, pf, [0, 1, 2, 3, 4, 5], overlap=overlap))
    assert got == [(q, (f"view{pf[q][0]}", f"view{pf[q][1]}")) for q in range(6)]
    assert sorted(loads) == [0, 1, 2, 3, 4, 5]  # once each, a frame paired with itself too
    assert list(runner._pair_views(load, pf, [], overlap=overlap)) == []


def test_frame_cache_is_safe_across_threads():
    lru = runner._LRU(4)
    errors = []

    def hammer(seed):
        rng = np.random.default_rng(seed)
        try:
            for k in rng.integers(0, 12, 3000):
                assert lru.get(int(k), lambda key: key * 10) == int(k) * 10
        except Exception as exc:  # noqa: BLE001 - any failure in a thread fails the test
            errors.append(exc)

    import sys

    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # switch threads often: an unlocked OrderedDict fails here (KeyError)
    try:
        threads = [threading.Thread(target=hammer, args=(s,)) for s in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    finally:
        sys.setswitchinterval(interval)
    assert not errors and len(lru._d) <= 4


def test_prefetch_keeps_one_load_per_free_core_in_flight():
    lock, state = threading.Lock(), {"now": 0, "max": 0}

    def load(k):
        with lock:
            state["now"] += 1
            state["max"] = max(state["max"], state["now"])
        time.sleep(0.02)
        with lock:
            state["now"] -= 1
        return k

    got = []
    for k, v in runner._loaded(load, range(8), overlap=3):
        time.sleep(0.03)  # a slow consumer: the loaders run ahead, three at a time
        got.append(v)
    assert got == list(range(8)) and state["max"] == 3


def test_busy_cores_elsewhere_reads_the_runnable_count(tmp_path, monkeypatch):
    """The median runnable count of /proc/loadavg less the reading thread; 0 where it cannot be read;
    free_cores leaves those cores out."""
    monkeypatch.undo()  # the real function, not the quiet-machine stand-in
    fake = tmp_path / "loadavg"
    fake.write_text("3.10 2.05 1.50 3/412 98765\n")
    monkeypatch.setattr(runner, "_LOADAVG", str(fake))
    tasks = tmp_path / "task"
    for tid, state in [(101, "R"), (102, "S"), (103, "R")]:  # this process: two threads runnable
        (tasks / str(tid)).mkdir(parents=True)
        (tasks / str(tid) / "stat").write_text(f"{tid} (py thr (x)) {state} 1 2 3\n")
    monkeypatch.setattr(runner, "_OWN_TASKS", str(tasks))
    assert runner._own_running_threads() == 2
    assert runner.busy_cores_elsewhere() == 1  # 3 runnable, 2 of them ours
    fake.write_text("0.00 0.00 0.00 1/80 1\n")
    assert runner.busy_cores_elsewhere() == 0
    fake.write_text("garbage\n")
    assert runner.busy_cores_elsewhere() == 0
    monkeypatch.setattr(runner, "_LOADAVG", str(tmp_path / "missing"))
    assert runner.busy_cores_elsewhere() == 0
    monkeypatch.setattr(runner, "usable_cores", lambda: 4)
    monkeypatch.setattr(runner, "model_cpu_threads", lambda device: 1 if device == "cuda" else 2)
    monkeypatch.setattr(runner, "busy_cores_elsewhere", lambda: 2)
    assert runner.free_cores("cuda") == 1 and runner.free_cores("cpu") == 0


def test_busy_cores_elsewhere_rechecks_longer_before_saying_busy(monkeypatch):
    """A quick check that says busy is confirmed by a longer one (a kernel thread runnable for a
    millisecond is not a busy core); a quick check that says idle is the answer."""
    monkeypatch.undo()
    calls = []

    def fake(answers):
        def runnable(samples, interval_s):
            calls.append(samples)
            return answers[len(calls) - 1]
        return runnable

    for answers, busy, n_checks in [([0], 0, 1), ([-1], 0, 1), ([1, 0], 0, 2), ([2, 1], 1, 2), ([1, 1], 1, 2)]:
        calls.clear()
        monkeypatch.setattr(runner, "_runnable_elsewhere", fake(answers))
        assert runner.busy_cores_elsewhere() == busy and len(calls) == n_checks, answers
        assert calls[0] < calls[-1] or n_checks == 1  # the second check reads more samples


def test_free_cores_samples_other_processes_only_when_a_core_is_left(monkeypatch):
    """Where the timed call uses every core, nothing is sampled (~1 ms saved between every stage)."""
    sampled = []
    monkeypatch.setattr(runner, "busy_cores_elsewhere", lambda: sampled.append(1) or 0)
    monkeypatch.setattr(runner, "usable_cores", lambda: 2)
    assert runner.cores_free_beside(2) == 0 and runner.cores_free_beside(3) == 0 and not sampled
    assert runner.cores_free_beside(1) == 1 and sampled == [1]
    monkeypatch.setattr(runner, "OVERLAP_HARNESS", False)
    assert runner.cores_free_beside(1) == 0 and sampled == [1]


def test_busy_cores_elsewhere_sees_a_busy_process(monkeypatch):
    import os
    import sys

    monkeypatch.undo()  # the real function

    if not os.path.exists("/proc/loadavg"):
        pytest.skip("no /proc/loadavg on this OS")
    burner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.3)
        assert runner.busy_cores_elsewhere() >= 1
    finally:
        burner.kill()
        burner.wait()


def test_model_threads_and_overlap_policy(monkeypatch):
    import cv2

    assert runner.model_cpu_threads("cuda:0") == 1
    assert runner.model_cpu_threads("cpu") >= cv2.getNumThreads()
    monkeypatch.setattr(runner, "usable_cores", lambda: 4)
    assert runner.free_cores("cuda") == 3
    monkeypatch.setattr(runner, "usable_cores", lambda: 1)
    assert runner.free_cores("cuda") == 0
    assert runner.free_cores("cpu") == 0


def test_half_written_items_are_replaced(synth_pairset, tmp_path):
    first = run_benchmark_detailed(synth_pairset, "sift-nn", SIFT, out_dir=tmp_path, max_pairs=5, progress=False)
    with h5py.File(first.plan.cache_path, "a") as h5:
        del h5["features/1"].attrs["done"]  # as a kill between the datasets and the flag leaves it
        del h5["features/2/descriptors"]  # ... or between two of its datasets
        del h5["features/2"].attrs["done"]
        del h5["matches/2"].attrs["done"]
        del h5["matches/3"].attrs["session"]  # ... or between the table and its attributes
        del h5["matches/3"].attrs["done"]
    again = run_benchmark_detailed(synth_pairset, "sift-nn", SIFT, out_dir=tmp_path, max_pairs=5, progress=False)
    assert again.export.frames_computed == 2 and again.export.pairs_computed == 2
    with h5py.File(first.plan.cache_path, "r") as h5:
        assert h5["matches/3"].attrs["session"] == again.export.session and h5["matches/3"].attrs["done"]
        assert "descriptors" in h5["features/2"] and h5["features/2"].attrs["session"] == again.export.session
        assert h5["matches/4"].attrs["session"] == first.export.session
    timing = ["extract_ms", "match_ms", "estimate_ms"]
    assert again.per_pair.drop(columns=timing).equals(first.per_pair.drop(columns=timing))


def test_provenance_read_from_files_equals_the_tools():
    from importlib.metadata import PackageNotFoundError, version

    git = shutil.which("git")
    if git is not None:
        out = subprocess.run([git, "rev-parse", "HEAD"], cwd=runner.Path(runner.__file__).parent, capture_output=True,
                             text=True)
        if out.returncode == 0:
            assert runner._git_sha() == out.stdout.strip()
    try:
        expected = version("torch")
    except PackageNotFoundError:
        expected = ""
    assert runner._installed_torch_version() == expected


def test_write_behind_holds_at_most_its_bounds_and_never_retries_a_failed_store(monkeypatch):
    """Finished items are stored in runs: when WRITE_BEHIND_ITEMS are held, when they hold
    WRITE_BEHIND_MS of model time (a slow model's item is stored at once), and on flush."""
    monkeypatch.setattr(runner, "WRITE_BEHIND_ITEMS", 3)
    monkeypatch.setattr(runner, "WRITE_BEHIND_MS", 100.0)
    stored = []
    wb = runner._WriteBehind(lambda k, item, ms: stored.append((k, item, ms)), "frames")
    for k in range(5):
        wb.add(k, f"item{k}", 1.0)
    assert [k for k, _, _ in stored] == [0, 1, 2] and stored[0] == (0, "item0", 1.0)
    wb.add(5, "slow", 150.0)  # over the time bound: stored with the two held before it
    assert [k for k, _, _ in stored] == [0, 1, 2, 3, 4, 5]
    wb.add(6, "x", 1.0)
    wb.flush()
    wb.flush()  # nothing held: nothing stored twice
    assert [k for k, _, _ in stored] == [0, 1, 2, 3, 4, 5, 6]

    def failing(k, item, ms):
        if k == 1:
            raise OSError("disk full")
        stored.append((k, item, ms))

    stored.clear()
    wb = runner._WriteBehind(failing, "pairs")
    wb.add(0, "a", 1.0)
    wb.add(1, "b", 1.0)
    with pytest.raises(OSError, match="disk full"):
        wb.add(2, "c", 1.0)
    wb.flush()  # the stage's final flush: the failed run of stores is not tried again
    assert [k for k, _, _ in stored] == [0]


def test_interrupted_export_stores_every_finished_item(synth_pairset, tmp_path):
    """Ctrl-C during an extract call: the frames extracted before it are in the cache (the held
    ones stored on the way out), and the rerun computes only the rest."""
    from forestbench.baselines import get_baseline

    model = get_baseline("sift-nn", **SIFT)
    extract, calls = model.extract, []

    def interrupted(view):
        calls.append(view.name)
        if len(calls) == 4:
            raise KeyboardInterrupt
        return extract(view)

    model.extract = interrupted
    with pytest.raises(KeyboardInterrupt):
        run_benchmark_detailed(synth_pairset, "sift-nn", SIFT, out_dir=tmp_path, progress=False, baseline_obj=model)
    res = run_benchmark_detailed(synth_pairset, "sift-nn", SIFT, out_dir=tmp_path, progress=False)
    assert res.export.frames_cached == 3 and res.export.frames_computed == len(res.plan.frame_indices) - 3


def test_a_pair_without_matches_is_stored_and_scored_as_a_failure(synth_pairset, tmp_path):
    """An empty match table round-trips through the cache (sparse layout, 0 rows) and the pair is
    a pose failure: 0 matches, 0 inliers, infinite pose error; the other pairs are unaffected."""
    from forestbench.baselines import get_baseline
    from forestbench.types import Matches

    model = get_baseline("sift-nn", **SIFT)
    match, calls = model.match, []

    def none_for_the_second(f0, f1):
        calls.append(1)
        m = match(f0, f1)
        if len(calls) != 2:
            return m
        e2, e = np.zeros((0, 2), np.float32), np.zeros(0, np.int64)
        return Matches(e2, e2.copy(), np.zeros(0, np.float32), e, e.copy())

    model.match = none_for_the_second
    res = run_benchmark_detailed(synth_pairset, "sift-nn", SIFT, out_dir=tmp_path, max_pairs=3, progress=False,
                                 baseline_obj=model)
    row = res.per_pair.set_index("pair_idx").loc[1]
    assert row["n_matches"] == 0 and row["n_inliers"] == 0 and np.isinf(row["pose_err_deg"])
    assert (res.per_pair.set_index("pair_idx").loc[[0, 2], "pose_err_deg"] < 10).all()
    with h5py.File(res.plan.cache_path, "r") as h5:
        assert h5["matches/1"].shape == (0,) and h5["matches/1"].dtype == runner.MATCH_DTYPE_SPARSE
        assert h5["matches/1"].attrs["done"]
