"""Kill a run midway (SIGKILL, separate process), rerun it: finished items are kept, tables identical."""

import os
import re
import signal
import subprocess
import sys
import time

import h5py
import pandas as pd

from forestbench.results import read_results
from forestbench.runner import run_benchmark_detailed


def _done_sessions(cache_path, group):
    with h5py.File(cache_path, "r") as h5:
        return {k: str(g.attrs["session"]) for k, g in h5[group].items() if g.attrs.get("done", False)}


def test_kill_and_resume(tartanair_sample, tmp_path):
    from forestbench.loaders import build_tartanair_pairset

    ps_path = build_tartanair_pairset(tartanair_sample, tmp_path / "p000.h5", stride=2, progress=False)
    out = tmp_path / "killed"
    cmd = [sys.executable, "-u", "-m", "forestbench", "-v", "run", "--pairset", str(ps_path), "--baseline",
           "sift-nn", "--max-keypoints", "512", "--max-pairs", "16", "--threads", "1", "--out", str(out),
           "--no-progress"]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env=env)
    stored = 0
    deadline = time.monotonic() + 120
    try:
        for line in proc.stderr:
            found = re.search(r"stored (\d+) frames in the cache", line)
            stored += int(found.group(1)) if found else 0
            if stored >= 5 or time.monotonic() > deadline:
                break
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    assert stored >= 5, "the run never got going"
    assert proc.returncode == -signal.SIGKILL
    assert not (out / "per_pair.parquet").exists()  # killed before the tables were written

    res = run_benchmark_detailed(ps_path, "sift-nn", {"max_keypoints": 512}, out_dir=out, max_pairs=16,
                                 progress=False)
    before = res.export.frames_cached
    assert before >= stored and res.export.frames_computed == res.export.extract_calls == 18 - before
    sessions = _done_sessions(res.plan.cache_path, "features")
    assert len(sessions) == 18
    # the frames finished before the kill keep the killed process's session: they were not recomputed
    assert sum(s != res.export.session for s in sessions.values()) == before
    assert len(set(sessions.values())) == 2

    fresh = run_benchmark_detailed(ps_path, "sift-nn", {"max_keypoints": 512}, out_dir=tmp_path / "fresh",
                                   max_pairs=16, progress=False)
    assert fresh.run_id == res.run_id
    timing = ["extract_ms", "match_ms", "estimate_ms"]
    a = read_results(out)["per_pair"].drop(columns=timing)
    b = read_results(tmp_path / "fresh")["per_pair"].drop(columns=timing)
    pd.testing.assert_frame_equal(a, b)
    sa = read_results(out)["summary"]
    sb = read_results(tmp_path / "fresh")["summary"]
    keep = ~sa["metric"].str.contains("_ms")
    pd.testing.assert_frame_equal(sa[keep].reset_index(drop=True), sb[~sb["metric"].str.contains("_ms")]
                                  .reset_index(drop=True))
