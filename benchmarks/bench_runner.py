"""Harness overhead of the benchmark runner: wall time of a run vs the model compute inside it.

    .venv/bin/python benchmarks/bench_runner.py [--baseline sift-nn] [--pairs 40] [--max-keypoints 2048]
                                                [--threads N] [--strict-timing] [--repeat 3]

Runs one baseline on a pair set (by default a synthetic forest of 16 frames at 640x480 rendered into a
temporary folder, textured like a forest; --sample: the real TartanAir sample in ../shared, an indoor
low-texture scene where SIFT finds ~120 keypoints, so the model work is tiny and the overhead share
large) into a fresh results folder and prints

* total wall time of run_benchmark (export + evaluate + tables),
* model compute = extract + match (incl. warm-up calls) + robust estimation,
* harness overhead = wall - compute (image/depth reading, HDF5 cache, metrics, labels, Parquet),
  split into export stage / evaluation / rest, with the target of <= 10 %,

for each of --repeat runs (one after the other, each decoding its images again into a fresh results
folder; the verdict takes the median: one run on a shared VM varies by a point or two), and checks
that the number of extract calls equals the number of distinct frames (exit 1 if not).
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
    ap.add_argument("--repeat", type=int, default=3,
                    help="runs to measure, one after the other in this process, each from a cold frame cache "
                         "into a fresh results folder; the verdict takes their median (default 3)")
    ap.add_argument("--strict-timing", action="store_true",
                    help="no harness work beside any timed call, even on free cores (forestbench run --strict-timing)")
    args = ap.parse_args()
    if args.repeat < 1:
        ap.error("--repeat must be >= 1")

    from forestbench.runner import free_cores, model_cpu_threads, set_threads, usable_cores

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
        # The frames just written would otherwise be written back to disk during the first run,
        # by kernel threads taking CPU from the model (its extract calls were ~40 % slower).
        os.sync()
        conf = {"max_keypoints": args.max_keypoints}
        if args.weights_dir:
            conf["weights_dir"] = args.weights_dir
        runs = [measure_run(ps_path, args, conf, tmp / f"results-{k}") for k in range(args.repeat)]
    r = runs[0]
    print(f"pair set      {ps_path.name}: {r['n_pairs']} pairs, {r['n_frames']} distinct frames")
    print(f"baseline      {args.baseline} (max_keypoints {args.max_keypoints})")
    device = conf.get("device", "cpu")
    free = free_cores(device)
    print(f"threads       model {model_cpu_threads(device)} of {usable_cores()} cores: image decoding "
          + (f"beside the model in {free} thread(s) (the cores it leaves free)"
             if free else "between the model's calls (no core is free beside it)"))
    print("parts         model = extract + match + warm-up (first calls) + estimate + model build; harness = "
          "export stage (image reads, cache writes) + evaluation (depth labels, metrics, summary) + rest "
          "(planning, tables, provenance); all in ms")
    for k, r in enumerate(runs):
        label = f"run {k + 1}/{len(runs)}" if len(runs) > 1 else "run"
        print(f"{label:<13} wall {r['wall_ms']:5.0f} = model {r['model_ms']:5.0f} ({r['extract_ms']:.0f} + "
              f"{r['match_ms']:.0f} + {r['warmup_ms']:.0f} + {r['estimate_ms']:.0f} + {r['build_ms']:.0f}) + harness "
              f"{r['harness_ms']:4.0f} ({r['export_ms']:.0f} + {r['eval_ms']:.0f} + {r['rest_ms']:.0f}): "
              f"{r['overhead_pct']:4.1f} %; labels and metrics "
              + ("beside PoseLib" if r["beside"] else "between the estimates (no core was free beside PoseLib)")
              + f"; load {r['load_start']:.2f}")
    print(f"machine       {os.cpu_count()} CPUs (load: 1-min average as each run began; other processes slow "
          f"model and harness alike: compare ratios at similar load)")
    overhead = float(np.median([r["overhead_pct"] for r in runs]))
    spread = (f" (median of {len(runs)} runs, {min(r['overhead_pct'] for r in runs):.1f}-"
              f"{max(r['overhead_pct'] for r in runs):.1f} %)" if len(runs) > 1 else "")
    verdict = "OK" if overhead <= 100 * TARGET_OVERHEAD else "ABOVE TARGET"
    print(f"harness overhead {overhead:5.1f} % of wall time{spread} (target <= {100 * TARGET_OVERHEAD:.0f} %): "
          f"{verdict}")
    bad = [r for r in runs if r["extract_calls"] != r["n_frames"]]
    print(f"extract calls {r['extract_calls']} for {r['n_frames']} distinct frames"
          + (f" in each of {len(runs)} runs" if len(runs) > 1 else "") + f": {'MISMATCH' if bad else 'OK'}")
    return 1 if bad else 0


def measure_run(ps_path: Path, args, conf: dict, out_dir: Path) -> dict:
    """One run of the baseline into a fresh results folder, from a cold frame cache; its times (ms)."""
    from forestbench import runner

    # Every run decodes its images, as the first run of a process does (the frame cache would
    # otherwise serve the repeats' images and hide the decoding).
    runner.clear_frame_cache()
    load_start = os.getloadavg()[0]
    t0 = time.perf_counter()
    res = runner.run_benchmark_detailed(ps_path, args.baseline, conf, out_dir=out_dir, max_pairs=args.pairs,
                                        progress=False)
    wall_ms = (time.perf_counter() - t0) * 1e3
    e = res.export
    warm_ms = sum(e.warmup.values())
    estimate_ms = float(np.nansum(res.per_pair["estimate_ms"]))
    # Building the model (reading weights) is the model's one-off cost, reported apart.
    model_ms = e.extract_ms + e.match_ms + warm_ms + estimate_ms + e.build_s * 1e3
    export_ms = e.wall_s * 1e3 - (e.extract_ms + e.match_ms + warm_ms) - e.build_s * 1e3
    eval_ms = res.evaluate_s * 1e3 - estimate_ms
    return {"n_pairs": len(res.plan.pair_indices), "n_frames": len(res.plan.frame_indices),
            "extract_calls": e.extract_calls, "wall_ms": wall_ms, "model_ms": model_ms,
            "extract_ms": e.extract_ms, "match_ms": e.match_ms, "warmup_ms": warm_ms,
            "estimate_ms": estimate_ms, "build_ms": e.build_s * 1e3, "harness_ms": wall_ms - model_ms,
            "export_ms": export_ms, "eval_ms": eval_ms, "rest_ms": wall_ms - model_ms - export_ms - eval_ms,
            "beside": res.scored_beside_estimator, "load_start": load_start,
            "overhead_pct": 100 * (wall_ms - model_ms) / wall_ms}


if __name__ == "__main__":
    sys.exit(main())
