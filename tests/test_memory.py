"""The process's memory (forestbench/core/memory.py): the allocator setting is active and recorded, it
changes no result, the peak RSS of a run is its own, and ``resize_long_side`` keeps every metric in
the original image's pixels.

No timing is asserted: the allocator's effect is checked by counting minor page faults of a
malloc/free loop, which the load of the machine does not change.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from forestbench.core import memory
from forestbench.core.errors import ConfigError, InputError
from forestbench.core.geometry import apply_affine, resize_matrix, resized_size_wh, sample_image
from forestbench.core.resize import native_features, native_matches, resize_view
from forestbench.core.types import View
from forestbench.run import run_benchmark_detailed
from forestbench.run.matrix import validate_matrix
from forestbench.run.plan import plan_run
from forestbench.run.results import read_table

from helpers import build_synth_pairset

REPO = Path(__file__).resolve().parents[1]
GLIBC = memory._glibc() is not None
needs_glibc = pytest.mark.skipif(not GLIBC, reason="the allocator setting is glibc's")
needs_proc = pytest.mark.skipif(not Path("/proc/self/clear_refs").exists(), reason="Linux /proc only")

#: Minor faults of five malloc(64 MiB) / touch / free rounds, in a fresh process.
FAULTS_SCRIPT = """
import ctypes, json, resource, sys
from forestbench.core.memory import tune_allocator
setting = tune_allocator()
libc = ctypes.CDLL(None)
libc.malloc.restype = ctypes.c_void_p
n = 64 << 20
def round_trip():
    p = libc.malloc(ctypes.c_size_t(n))
    ctypes.memset(p, 1, n)
    libc.free(ctypes.c_void_p(p))
round_trip()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(5):
    round_trip()
faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 5
print(json.dumps({"setting": setting, "faults": faults}))
"""


def _python(code: str, env: dict) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", code], env={**os.environ, **env}, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


@needs_glibc
def test_tuned_allocator_reuses_freed_buffers_instead_of_faulting_them_in_again():
    tuned = _python(FAULTS_SCRIPT, {memory.ALLOCATOR_ENV: "tuned"})
    default = _python(FAULTS_SCRIPT, {memory.ALLOCATOR_ENV: "default"})
    assert tuned["setting"] == "glibc:M_MMAP_MAX=0,M_TRIM_THRESHOLD=-1"
    assert default["setting"].startswith("glibc:default")
    # glibc's default maps a 64 MiB request afresh each time (16,384 pages of 4 KiB, fewer with huge
    # pages); tuned, the freed block is reused and no page is faulted in again.
    assert default["faults"] > 100
    assert tuned["faults"] * 10 < default["faults"]


@needs_glibc
def test_default_setting_names_the_glibc_variables_set_in_the_environment():
    code = (
        "import json; from forestbench.core.memory import tune_allocator; print(json.dumps(tune_allocator()))"
    )
    env = {memory.ALLOCATOR_ENV: "default", "MALLOC_ARENA_MAX": "2"}
    assert _python(code, env) == "glibc:default;env MALLOC_ARENA_MAX=2"


def test_an_unknown_allocator_choice_is_an_error_naming_the_variable(monkeypatch):
    monkeypatch.setenv(memory.ALLOCATOR_ENV, "jemalloc")
    memory.tune_allocator.cache_clear()
    try:
        with pytest.raises(ConfigError, match="FORESTBENCH_ALLOCATOR='jemalloc'"):
            memory.tune_allocator()
    finally:
        memory.tune_allocator.cache_clear()


@needs_proc
def test_peak_rss_of_a_block_is_its_own_not_an_earlier_blocks():
    with memory.PeakRss() as big:
        block = bytearray(400 << 20)  # zero-filled pages: touched
        block[::4096] = b"\x01" * len(block[::4096])
        del block
    with memory.PeakRss() as small:
        pass
    assert big.mb >= 400
    assert small.mb < big.mb - 300  # the freed 400 MiB were handed back before the reset


@pytest.fixture(scope="module")
def synth_pairset(tmp_path_factory):
    return build_synth_pairset(tmp_path_factory.mktemp("synth_mem"), frames=5, dynamic=False, max_gap=2)


def _cli_run(pairset: Path, out: Path, baseline: str, env: dict, *extra: str) -> None:
    cmd = [
        sys.executable,
        "-m",
        "forestbench",
        "-q",
        "run",
        "--pairset",
        str(pairset),
        "--baseline",
        baseline,
    ]
    cmd += ["--max-keypoints", "512", "--out", str(out), "--no-progress", *extra]
    out_ = subprocess.run(cmd, env={**os.environ, **env}, capture_output=True, text=True, timeout=600)
    assert out_.returncode == 0, out_.stderr


@needs_glibc
@pytest.mark.parametrize(
    "baseline, extra", [("sift-nn", ()), ("aliked-nn", ("--set", "model_name=aliked-t16"))]
)
def test_the_allocator_changes_no_result_and_each_run_records_it(
    baseline, extra, synth_pairset, aliked_weights_dir, tmp_path
):
    """One command in two fresh processes, glibc's default and tuned: equal per-pair tables.

    Exact equality is meant: both processes run on this machine, at one thread, on the same inputs,
    and the setting only changes where freed buffers go, not what is computed (no reference value
    from another machine is involved). The timing columns are dropped."""
    tables = {}
    for choice in memory.ALLOCATOR_CHOICES:
        out = tmp_path / choice
        _cli_run(synth_pairset, out, baseline, {memory.ALLOCATOR_ENV: choice}, *extra)
        runs = read_table(out, "runs")
        assert (
            runs["allocator"]
            .iloc[0]
            .startswith("glibc:" + ("M_MMAP_MAX=0" if choice == "tuned" else "default"))
        )
        assert runs["peak_rss_mb"].iloc[0] > 50  # an interpreter with numpy, OpenCV and torch loaded
        tables[choice] = read_table(out, "per_pair").drop(columns=["extract_ms", "match_ms", "estimate_ms"])
    assert len(tables["tuned"]) > 0
    pd.testing.assert_frame_equal(tables["tuned"], tables["default"], check_exact=True)


# ---------------------------------------------------------------------------------------------
# resize_long_side
# ---------------------------------------------------------------------------------------------
def test_resized_size_keeps_the_aspect_and_never_enlarges():
    assert resized_size_wh((2016, 1200), 1008) == (1008, 600)
    assert resized_size_wh((480, 640), 320) == (240, 320)
    assert resized_size_wh((640, 480), 1024) == (640, 480)
    assert resized_size_wh((640, 480), None) == (640, 480)
    assert resized_size_wh((1001, 3), 100) == (100, 1)  # the short side keeps at least one pixel


def test_resize_matrix_maps_pixel_centres_as_cv2_resize_samples_them():
    # Halving: pixel 0 of the half image covers pixels 0 and 1 of the original, so its centre 0 is
    # the original's 0.5; pixel 3 covers 6 and 7: centre 6.5.
    A = resize_matrix((640, 480), (320, 240))
    back = apply_affine(np.linalg.inv(A), np.array([[0.0, 0.0], [3.0, 2.0]]))
    np.testing.assert_allclose(back, [[0.5, 0.5], [6.5, 4.5]])
    # Intrinsics: the principal point at the centre of the image stays at the centre.
    K = np.array([[320.0, 0, 319.5], [0, 320.0, 239.5], [0, 0, 1]])
    np.testing.assert_allclose(A @ K, [[160.0, 0, 159.5], [0, 160.0, 119.5], [0, 0, 1]])


def _texture(h: int, w: int, seed: int = 0) -> np.ndarray:
    import cv2

    rng = np.random.default_rng(seed)
    g = sum(cv2.GaussianBlur(rng.normal(size=(h, w)).astype(np.float32), (0, 0), s) * s for s in (1, 2, 4))
    g = ((g - g.min()) / (g.max() - g.min()) * 255).astype(np.uint8)
    return np.repeat(g[..., None], 3, axis=2)


def test_features_of_a_resized_view_come_back_in_the_original_pixels():
    """An image upscaled 2x by pixel repetition, resized back to its size, is the image itself; its
    SIFT keypoints mapped back must be the small image's keypoints at (x + 0.5) * 2 - 0.5."""
    from forestbench.baselines import get_baseline

    small = _texture(120, 160)
    big = np.repeat(np.repeat(small, 2, axis=0), 2, axis=1)
    K = np.array([[100.0, 0, 159.5], [0, 100.0, 119.5], [0, 0, 1]])
    view = resize_view(View(big, K, name="f"), 160)
    assert view.image.shape == small.shape and np.array_equal(view.image, small)
    np.testing.assert_allclose(view.K, [[50.0, 0, 79.5], [0, 50.0, 59.5], [0, 0, 1]])
    sift = get_baseline("sift-nn", max_keypoints=256)
    feats = sift.extract(view)
    native = native_features(feats, view, (320, 240))
    assert native.image_size_wh == (320, 240) and len(native) == len(feats) > 50
    np.testing.assert_allclose(native.keypoints, (feats.keypoints + 0.5) * 2 - 0.5, atol=1e-4)
    np.testing.assert_array_equal(native.descriptors, feats.descriptors)
    # A view that was not resized is passed through untouched.
    assert native_features(feats, View(small), (160, 120)) is feats
    m = sift.match(feats, feats)
    back = native_matches(m, (view, View(small)), ((320, 240), (160, 120)))
    np.testing.assert_allclose(back.kpts0, (m.kpts0 + 0.5) * 2 - 0.5, atol=1e-4)
    np.testing.assert_array_equal(back.kpts1, m.kpts1)


def test_a_resized_run_scores_in_the_original_pixels_and_is_recorded(synth_pairset, tmp_path):
    import h5py

    native = run_benchmark_detailed(
        synth_pairset, "sift-nn", {"max_keypoints": 512}, out_dir=tmp_path, progress=False
    )
    half = run_benchmark_detailed(
        synth_pairset,
        "sift-nn",
        {"max_keypoints": 512},
        out_dir=tmp_path,
        progress=False,
        resize_long_side=160,
    )
    assert half.run_id != native.run_id and half.plan.features_path != native.plan.features_path
    assert "resize_long_side" not in native.plan.cache_config  # a native run's names are unchanged
    with h5py.File(half.plan.features_path, "r") as h5:
        kpts = np.concatenate([h5[f"features/{f}/keypoints"][()] for f in half.plan.frame_indices])
        assert tuple(h5["features/0"].attrs["image_size_wh"]) == (320, 240)
        # The colours the labels filter by come from the native image at the native keypoints.
        f = int(half.plan.frame_indices[1])
        g = h5[f"features/{f}"]
        np.testing.assert_array_equal(
            g["colours"][()], sample_image(half.plan.pairset.image(f), g["keypoints"][()]).astype(np.uint8)
        )
    assert kpts[:, 0].max() > 200 and kpts[:, 1].max() > 150  # beyond the 160x120 image the model saw
    # Metrics in native pixels: reprojection precision about the native run's. Keypoints left in the
    # half-size image's pixels would land about a factor 2 off and score near 0.
    p_native = native.per_pair["reproj_prec@3px"].mean()
    p_half = half.per_pair["reproj_prec@3px"].mean()
    assert p_native > 0.5 and p_half > 0.6 * p_native
    runs = read_table(tmp_path, "runs").set_index("run_id")
    assert (
        runs.loc[half.run_id, "resize_long_side"] == 160 and runs.loc[native.run_id, "resize_long_side"] == 0
    )


def test_resize_long_side_is_checked(synth_pairset, tmp_path):
    with pytest.raises(ConfigError, match="resize_long_side must be an integer >= 16"):
        plan_run(synth_pairset, "sift-nn", out_dir=tmp_path, resize_long_side=8)
    m = {"matrix": {"pairsets": ["x.h5"], "baselines": ["sift-nn"], "resize_long_side": "640"}}
    with pytest.raises(InputError, match="matrix.resize_long_side"):
        validate_matrix(m, tmp_path / "m.toml")
