"""The runner reproduces recorded per-pair tables exactly (every non-timing column, float-exact).

tests/fixtures/runner/*.parquet were written by the runner before its redesign (issue #13,
commit 94d10fb) with ``python tests/test_runner_fixtures.py``; a change of any metric, label,
estimate or keypoint shows up here. Pair sets: (a) the real TartanAir sample (``../shared``,
skipped without it), every 2nd frame, first 10 pairs; (b) a synthetic forest generated from the
explicit arguments below. Baselines: sift-nn and orb-nn (OpenCV), aliked-nn (torch on the CPU,
real weights from ../shared/weights/aliked).

aliked-nn's numbers come from torch's CPU kernels, whose rounding depends on the thread count
(the order of their sums) and may differ on another CPU (other SIMD paths): the fixtures were
recorded on this project's x86-64 machine with 2 torch and OpenCV threads, and the test runs
with 2 (tests elsewhere in the suite change the process's thread count). The OpenCV baselines and
every metric are deterministic.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pandas as pd
import pytest

FIXTURES = Path(__file__).resolve().parent / "fixtures" / "runner"
#: Columns that depend on the machine (times) or on identity (run id) rather than on the numbers.
DROPPED = ["run_id", "extract_ms", "match_ms", "estimate_ms"]
BASELINES = {"sift-nn": {"max_keypoints": 512}, "orb-nn": {"max_keypoints": 512},
             "aliked-nn": {"max_keypoints": 512, "model_name": "aliked-t16"}}
SYNTH_ARGS = dict(sequences=1, frames=6, seed=3, width=320, height=240, progress=False)


#: torch and OpenCV threads the fixtures were recorded with.
THREADS = 2


@pytest.fixture(autouse=True)
def recorded_threads():
    """Run with the recording's thread count; restore the process's afterwards."""
    import cv2
    import torch

    from forestbench.run import set_threads

    before = cv2.getNumThreads(), torch.get_num_threads()
    set_threads(THREADS)
    yield
    cv2.setNumThreads(before[0])
    torch.set_num_threads(before[1])


def build_real(tmp: Path, sample: Path) -> Path:
    from forestbench.loaders import build_tartanair_pairset

    return build_tartanair_pairset(sample, tmp / "p000.h5", stride=2, progress=False)


def build_synthetic(tmp: Path) -> Path:
    from forestbench.loaders import build_tartanair_pairset
    from forestbench.loaders.synthetic import generate

    generate(tmp / "synth", **SYNTH_ARGS)
    return build_tartanair_pairset(tmp / "synth", tmp / "synth.h5", max_gap=2, progress=False)


def per_pair(ps_path: Path, baseline: str, weights_dir: Path, out: Path, max_pairs: int | None) -> pd.DataFrame:
    from forestbench.run import run_benchmark_detailed

    conf = {**BASELINES[baseline], "weights_dir": str(weights_dir)}
    res = run_benchmark_detailed(ps_path, baseline, conf, out_dir=out, max_pairs=max_pairs, progress=False)
    return res.per_pair.drop(columns=DROPPED).reset_index(drop=True)


def _fixture(name: str) -> Path:
    return FIXTURES / f"{name}.parquet"


CASES = [("real", b) for b in BASELINES] + [("synthetic", b) for b in BASELINES]


@pytest.fixture(scope="module")
def pairsets(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fixtures")
    return tmp, {"synthetic": build_synthetic(tmp)}


@pytest.mark.parametrize("which,baseline", CASES)
def test_per_pair_tables_unchanged(which, baseline, pairsets, request, aliked_weights_dir):
    tmp, built = pairsets
    if which not in built:
        built[which] = build_real(tmp, request.getfixturevalue("tartanair_sample"))
    got = per_pair(built[which], baseline, aliked_weights_dir, tmp / f"out-{which}", 10 if which == "real" else None)
    want = pd.read_parquet(_fixture(f"{which}-{baseline}"))
    assert len(want) > 0 and want["n_matches"].sum() > 0
    pd.testing.assert_frame_equal(got, want, check_exact=True)


def record(out_dir: Path) -> None:
    """Write the fixtures with the current code (run once, by hand, before changing the runner)."""
    import tempfile

    from forestbench.run import set_threads

    set_threads(THREADS)
    shared = Path(os.environ.get("FORESTBENCH_SHARED", Path(__file__).resolve().parents[1].parent / "shared"))
    weights = shared / "weights" / "aliked"
    out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        paths = {"real": build_real(tmp, shared / "data" / "tartanair-v1-sample" / "P000"),
                 "synthetic": build_synthetic(tmp)}
        for which, baseline in CASES:
            df = per_pair(paths[which], baseline, weights, tmp / f"out-{which}", 10 if which == "real" else None)
            df.to_parquet(out_dir / f"{which}-{baseline}.parquet", index=False)
            print(which, baseline, len(df), "pairs")


if __name__ == "__main__":
    record(Path(sys.argv[1]) if len(sys.argv) > 1 else FIXTURES)
