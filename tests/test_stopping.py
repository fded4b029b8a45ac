"""SIGTERM (how Slurm, `timeout` and CI stop a job) and Ctrl-C: an export stops once the item in
flight is stored, the CLI says so in one line with rc 143 / 130, and a rerun resumes."""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time

import h5py
import pytest

from forestbench.core import stopping
from forestbench.run import done_items, run_benchmark_detailed

from helpers import REPO, build_synth_pairset

SIFT = {"max_keypoints": 256}


@pytest.fixture(scope="module")
def pairset(tmp_path_factory):
    return build_synth_pairset(tmp_path_factory.mktemp("stopping"), frames=4, dynamic=False)


@pytest.fixture
def handlers():
    """The CLI's handlers for the test; the previous ones back afterwards."""
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    stopping.install()
    yield
    for s, h in old.items():
        signal.signal(s, h)


def _model_signalling_at(call: int, times: int = 1):
    """sift-nn whose ``call``-th extract sends SIGTERM to this process ``times`` times mid-call."""
    from forestbench.baselines import get_baseline

    model = get_baseline("sift-nn", **SIFT)
    extract, calls = model.extract, []

    def extract_and_signal(view):
        calls.append(view.name)
        if len(calls) == call:
            for _ in range(times):
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(0.05)  # the handler runs here, inside the model's call
        return extract(view)

    model.extract = extract_and_signal
    return model


def _done_frames(plan) -> int:
    with h5py.File(plan.features_path, "r") as h5:
        return len(done_items(h5["features"]))


def test_sigterm_during_an_extract_stops_after_that_frame_is_stored(pairset, tmp_path, handlers):
    with pytest.raises(stopping.Stopped) as info:
        run_benchmark_detailed(
            pairset, "sift-nn", SIFT, out_dir=tmp_path, progress=False, baseline_obj=_model_signalling_at(3)
        )
    assert info.value.signum == signal.SIGTERM and info.value.exit_code == 143
    assert re.fullmatch(r"frame \d+ in .*\.h5", info.value.where)
    assert not (tmp_path / "runs.parquet").exists()  # stage 2 never ran
    res = run_benchmark_detailed(pairset, "sift-nn", SIFT, out_dir=tmp_path, progress=False)
    assert res.export.frames_cached == 3  # the frame in flight was finished and kept
    assert res.export.frames_computed == len(res.plan.frame_indices) - 3


def test_a_second_signal_stops_at_once(pairset, tmp_path, handlers):
    with pytest.raises(stopping.Stopped) as info:
        run_benchmark_detailed(
            pairset,
            "sift-nn",
            SIFT,
            out_dir=tmp_path,
            progress=False,
            baseline_obj=_model_signalling_at(3, times=2),
        )
    assert info.value.where == ""  # raised inside the call: the frame in flight is lost
    res = run_benchmark_detailed(pairset, "sift-nn", SIFT, out_dir=tmp_path, progress=False)
    assert res.export.frames_cached == 2


def test_outside_an_export_a_signal_stops_at_once(handlers):
    with pytest.raises(stopping.Stopped) as info:
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)
    assert info.value.signum == signal.SIGTERM and isinstance(info.value, KeyboardInterrupt)


def _done_in_copy(path, scratch) -> int:
    """Frames done in a cache another process is writing, read from a copy (0 when unreadable)."""
    copy = scratch / "copy.h5"
    try:
        shutil.copyfile(path, copy)
        with h5py.File(copy, "r") as h5:
            return len(done_items(h5["features"]))
    except (OSError, KeyError):
        return 0


def test_cli_sigterm_rc_143_one_line_and_the_rerun_resumes(pairset, tmp_path, aliked_weights_dir):
    """aliked-nn (the package's official weights, about a second per frame on one thread): SIGTERM
    once a frame is stored; the frame in flight is finished, so the rerun finds at least two frames
    cached."""
    out = tmp_path / "results"
    cmd = [
        sys.executable,
        "-m",
        "forestbench",
        "run",
        "--pairset",
        str(pairset),
        "--baseline",
        "aliked-nn",
        "--weights-dir",
        str(aliked_weights_dir.parent),
        "--threads",
        "1",
        "--out",
        str(out),
        "--no-progress",
    ]
    proc = subprocess.Popen(cmd + ["-q"], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 240
    while proc.poll() is None and time.monotonic() < deadline:
        caches = (
            list((out / "cache" / "features").glob("*.h5")) if (out / "cache" / "features").is_dir() else []
        )
        if caches and _done_in_copy(caches[0], tmp_path):
            break
        time.sleep(0.02)
    assert proc.poll() is None, "the run ended before a frame was seen stored:\n" + proc.stderr.read()
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 143, stderr
    assert stderr.splitlines() == [stderr.strip()], stderr
    assert re.fullmatch(
        r"forestbench: stopped by SIGTERM after storing (frame|pair) \d+ in \S+\.h5; every stored "
        r"cache item and written table is kept; run the same command again to resume",
        stderr.strip(),
    )
    rerun = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr
    cached = re.search(r"computed, (\d+) frames and (\d+) pairs from the caches\)", rerun.stdout)
    assert cached and int(cached[1]) >= 2, rerun.stdout
