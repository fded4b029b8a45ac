"""Harness overhead of the benchmark runner: wall time of a run vs the model compute inside it.

    .venv/bin/python benchmarks/bench_runner.py [--baseline sift-nn] [--pairs 40] [--max-keypoints 2048]
                                                [--threads N] [--strict-timing]

Runs one baseline on a pair set (by default a synthetic forest of 16 frames at 640x480 rendered into a
temporary folder, textured like a forest; --sample: the real TartanAir sample in ../shared, an indoor
low-texture scene where SIFT finds ~120 keypoints, so the model work is tiny and the overhead share
large) into a fresh results folder and prints

* total wall time of run_benchmark (export + evaluate + tables),
* model compute = extract + match (incl. warm-up calls) + robust estimation,
* harness overhead = wall - compute (image/depth reading, HDF5 cache, metrics, labels, Parquet),
  split into export stage / evaluation / rest, with the target of <= 10 %,

and checks that the number of extract calls equals the number of distinct frames (exit 1 if not).
Images are decoded beside the model only when it leaves a core free (--threads below the core
count): otherwise the decoding would slow the model and count as model time. The labels and
metrics run beside PoseLib (single-threaded) where a core is free; --strict-timing runs no
harness work beside any timed call. benchmarks/bench_overlap.py measures what the overlap costs.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SAMPLE = Path(os.environ.get("FORESTBENCH_SHARED", REPO.parent / "shared")) / "data" / "tartanair-v1-sample" / "P000"
TARGET_OVERHEAD = 0.10


def make_pairset(tmp: Path, use_sample: bool, frames: int) -> Path:
    from forestbench.loaders import build_tartanair_pairset

    if use_sample:
        if not SAMPLE.exists():
            raise SystemExit(f"--sample: {SAMPLE} not found")
        return build_tartanair_pairset(SAMPLE, tmp / "sample.h5", max_gap=2, progress=False)
    from forestbench.loaders.synthetic import generate

    generate(tmp / "synth", sequences=1, frames=frames, progress=False)
    return build_tartanair_pairset(tmp / "synth", tmp / "synth.h5", max_gap=2, progress=False)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--baseline", default="sift-nn")
    ap.add_argument("--pairs", type=int, default=40, help="pairs to run (default 40)")
    ap.add_argument("--max-keypoints", type=int, default=2048)
    ap.add_argument("--frames", type=int, default=16, help="synthetic frames (default 16)")
    ap.add_argument("--sample", action="store_true", help="use ../shared's TartanAir sample instead")
    ap.add_argument("--weights-dir", default=None, help="for baselines with weights")
    ap.add_argument("--threads", type=int, default=None,
                    help="CPU threads of the model (OpenCV and torch; default: theirs, every core). Below the "
                         "core count the image decoding runs beside the model on a free core")
    ap.add_argument("--strict-timing", action="store_true",
                    help="no harness work beside any timed call, even on free cores (forestbench run --strict-timing)")
    args = ap.parse_args()

    from forestbench.runner import free_cores, model_cpu_threads, run_benchmark_detailed, set_threads, usable_cores

    if args.threads is not None:
        set_threads(args.threads)
    if args.strict_timing:
        from forestbench.runner import set_strict_timing

        set_strict_timing()

    # One-off import costs of the process are not harness overhead of a run: pay them first
    # (the baseline's own module too: REGISTRY.get imports it).
    import pandas  # noqa: F401
    import poselib  # noqa: F401
    import pyarrow.parquet  # noqa: F401
    import scipy.spatial  # noqa: F401

    import forestbench.loaders.labels  # noqa: F401
    from forestbench.baselines import REGISTRY

    REGISTRY.get(args.baseline)

    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        ps_path = make_pairset(tmp, args.sample, args.frames)
        conf = {"max_keypoints": args.max_keypoints}
        if args.weights_dir:
            conf["weights_dir"] = args.weights_dir
        load_start = os.getloadavg()[0]
        t0 = time.perf_counter()
        res = run_benchmark_detailed(ps_path, args.baseline, conf,
                                     out_dir=tmp / "results", max_pairs=args.pairs, progress=False)
        wall_s = time.perf_counter() - t0
        e = res.export
        warm_ms = sum(e.warmup.values())
        estimate_ms = float(np.nansum(res.per_pair["estimate_ms"]))
        # Building the model (reading weights) is the model's one-off cost, reported apart.
        model_s = (e.extract_ms + e.match_ms + warm_ms + estimate_ms) / 1e3 + e.build_s
        export_overhead_s = e.wall_s - (e.extract_ms + e.match_ms + warm_ms) / 1e3 - e.build_s
        n_frames = len(res.plan.frame_indices)
        overhead = (wall_s - model_s) / wall_s
        print(f"pair set      {ps_path.name}: {len(res.plan.pair_indices)} pairs, {n_frames} distinct frames")
        print(f"baseline      {args.baseline} (max_keypoints {args.max_keypoints})")
        print(f"total wall    {wall_s:8.2f} s")
        print(f"model compute {model_s:8.2f} s  (extract {e.extract_ms / 1e3:.2f} + match {e.match_ms / 1e3:.2f} "
              f"+ warm-up {warm_ms / 1e3:.2f} + estimate {estimate_ms / 1e3:.2f} + model build {e.build_s:.2f})")
        eval_overhead_s = res.evaluate_s - estimate_ms / 1e3
        rest_s = wall_s - model_s - export_overhead_s - eval_overhead_s
        print(f"harness       {wall_s - model_s:8.2f} s  (export stage: image reads, cache writes {export_overhead_s:.2f} "
              f"+ evaluation: depth labels, metrics, summary {eval_overhead_s:.2f} "
              f"+ rest: planning, tables, provenance {rest_s:.2f})")
        device = conf.get("device", "cpu")
        print(f"threads       model {model_cpu_threads(device)} of {usable_cores()} cores: image decoding "
              + (f"beside the model in {free_cores(device)} thread(s) (the cores it leaves free)"
                 if free_cores(device) else "between the model's calls (no core is free beside it)")
              + "; labels and metrics " + ("beside PoseLib (one thread)" if res.per_pair.attrs.get(
                  "scored_beside_estimator") else "between the estimates (no core was free beside PoseLib)"))
        print(f"machine       {os.cpu_count()} CPUs, load average {load_start:.2f} at the start, "
              f"{os.getloadavg()[0]:.2f} at the end (1 min; other processes slow model and harness alike: "
              f"compare ratios at similar load)")
        verdict = "OK" if overhead <= TARGET_OVERHEAD else "ABOVE TARGET"
        print(f"harness overhead {100 * overhead:5.1f} % of wall time "
              f"(target <= {100 * TARGET_OVERHEAD:.0f} %): {verdict}")
        print(f"extract calls {e.extract_calls} for {n_frames} distinct frames: "
              f"{'OK' if e.extract_calls == n_frames else 'MISMATCH'}")
        return 0 if e.extract_calls == n_frames else 1


if __name__ == "__main__":
    sys.exit(main())
