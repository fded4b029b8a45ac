"""Kill a run during its export (SIGKILL, separate process), rerun it: every item the killed process
stored is kept, at most the one in flight is computed again, and the tables are identical."""

import os
import re
import signal
import subprocess
import sys
import time

import h5py
import pandas as pd

from forestbench.run import run_benchmark_detailed
from forestbench.run.results import read_results


def _done_sessions(cache_path, group):
    with h5py.File(cache_path, "r") as h5:
        return {k: str(g.attrs["session"]) for k, g in h5[group].items() if g.attrs.get("done", False)}


def _kill_after_stored(cmd, n_stored: int) -> tuple[set, set]:
    """Run cmd, SIGKILL it once it logged n_stored stored frames; (frames extracted, frames stored)
    as its log says (extracted: the model call returned; stored: the item is flagged done)."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env=env)
    extracted, stored = set(), set()
    deadline = time.monotonic() + 120
    try:
        for line in proc.stderr:
            if found := re.search(r"extracted frame (\d+)", line):
                extracted.add(int(found.group(1)))
            if found := re.search(r"stored frame (\d+)", line):
                stored.add(int(found.group(1)))
            if len(stored) >= n_stored or time.monotonic() > deadline:
                break
        proc.send_signal(signal.SIGKILL)
        rest = proc.stderr.read()  # what it logged before the signal arrived
    finally:
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    extracted |= {int(x) for x in re.findall(r"extracted frame (\d+)", rest)}
    stored |= {int(x) for x in re.findall(r"stored frame (\d+)", rest)}
    return extracted, stored


def test_kill_and_resume(tartanair_sample, tmp_path):
    from forestbench.loaders import build_tartanair_pairset

    ps_path = build_tartanair_pairset(tartanair_sample, tmp_path / "p000.h5", stride=2, progress=False)
    out = tmp_path / "killed"
    cmd = [
        sys.executable,
        "-u",
        "-m",
        "forestbench",
        "-v",
        "run",
        "--pairset",
        str(ps_path),
        "--baseline",
        "sift-nn",
        "--max-keypoints",
        "512",
        "--max-pairs",
        "16",
        "--threads",
        "1",
        "--out",
        str(out),
        "--no-progress",
    ]
    extracted, stored = _kill_after_stored(cmd, 5)
    assert len(stored) >= 5, "the run never got going"
    assert not (out / "per_pair.parquet").exists()  # killed before the tables were written

    res = run_benchmark_detailed(
        ps_path, "sift-nn", {"max_keypoints": 512}, out_dir=out, max_pairs=16, progress=False
    )
    sessions = _done_sessions(res.plan.features_path, "features")
    kept = {int(k) for k, s in sessions.items() if s != res.export.session}  # done by the killed process
    assert stored <= kept <= extracted  # a logged store is on disk; only a finished call can be
    assert len(extracted - kept) <= 1  # at most the item in flight is computed again
    assert res.export.frames_cached == len(kept)
    assert res.export.frames_computed == res.export.extract_calls == 18 - len(kept)
    assert len(sessions) == 18 and len(set(sessions.values())) == 2

    fresh = run_benchmark_detailed(
        ps_path, "sift-nn", {"max_keypoints": 512}, out_dir=tmp_path / "fresh", max_pairs=16, progress=False
    )
    assert fresh.run_id == res.run_id
    timing = ["extract_ms", "match_ms", "estimate_ms"]
    a = read_results(out)["per_pair"].drop(columns=timing)
    b = read_results(tmp_path / "fresh")["per_pair"].drop(columns=timing)
    pd.testing.assert_frame_equal(a, b)
    sa = read_results(out)["summary"]
    sb = read_results(tmp_path / "fresh")["summary"]
    keep = ~sa["metric"].str.contains("_ms")
    pd.testing.assert_frame_equal(
        sa[keep].reset_index(drop=True), sb[~sb["metric"].str.contains("_ms")].reset_index(drop=True)
    )
