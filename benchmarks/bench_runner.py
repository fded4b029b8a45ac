"""Harness overhead of the benchmark runner: wall time of a run vs the model compute inside it.

    .venv/bin/python benchmarks/bench_runner.py [--baselines sift-nn aliked-nn] [--pairs 40]
        [--max-keypoints 2048] [--frames 16] [--threads N] [--repeat 3] [--workers 1] [--sample]

For each baseline, runs it on a pair set (default: a synthetic forest of --frames frames at 640x480,
gaps 1-2, rendered into a temporary folder; --sample: ../shared's real TartanAir sample) into a
fresh results folder --repeat times and prints, per run and as the median:

* wall: run_benchmark's wall time (export + evaluate + tables),
* model: extract + match (warm-up calls included) + robust estimation + building the model,
* harness = wall - model (image reading, HDF5 cache, labels, metrics, Parquet), split into the
  export stage, the evaluation and the rest, beside the targets (<= 15 % for sift-nn and <= 3 %
  for aliked-nn on 2 CPU cores). A run's share includes its fixed cost (start-up, file opens,
  summary, Parquet) divided by its pairs; the targets are per pair, which
  ``bench_baselines.py --harness`` measures as the slope between runs of two sizes
  (:func:`marginal`),
* the same share in CPU time (user + system, every thread of the process): the process's CPU time
  during the run against the CPU time inside the model calls, the estimates and the model's build
  (the runner's timed functions wrapped for the run). Other processes on the machine inflate wall
  times; CPU time much less, so on a loaded machine this is the figure to read.

Before each run's clock starts the script hands the heap the previous run left back to the kernel
(``forestbench.core.memory.reset_peak_rss``, which the run itself does first to measure its own
peak RSS): a run in a fresh process, as a CLI run, has nothing to hand back, while a run that follows
another in one process (a matrix) pays for it once (printed as "trim", not counted in the harness).

Exits 1 if a run's extract calls differ from its number of distinct frames. Weights of aliked-nn
come from $FORESTBENCH_WEIGHTS, else ../shared/weights; a baseline without them is skipped.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("FORESTBENCH_SHARED", REPO.parent / "shared"))
SAMPLE = SHARED / "data" / "tartanair-v1-sample" / "P000"
TARGETS_PCT = {"sift-nn": 15.0, "aliked-nn": 3.0}


def make_pairset(tmp: Path, use_sample: bool, frames: int) -> Path:
    from forestbench.loaders import build_tartanair_pairset

    if use_sample:
        if not SAMPLE.exists():
            raise SystemExit(f"--sample: {SAMPLE} not found")
        return build_tartanair_pairset(SAMPLE, tmp / "sample.h5", max_gap=2, progress=False)
    from forestbench.loaders.synthetic import generate

    generate(tmp / "synth", sequences=1, frames=frames, progress=False)
    path = build_tartanair_pairset(tmp / "synth", tmp / "synth.h5", max_gap=2, progress=False)
    os.sync()  # the rendered frames' writeback must not run during the first measured run
    return path


@contextlib.contextmanager
def model_cpu_ms():
    """Yield a one-item list that collects the process's CPU ms spent inside the model: the timed
    calls (``export._timed``), building the model and the robust estimates (what ``estimate_ms``
    times), each wrapped for the block."""
    from forestbench.run import export, pairs

    spent = [0.0]

    def wrapped(fn):
        def call(*a, **kw):
            c0 = time.process_time()
            try:
                return fn(*a, **kw)
            finally:
                spent[0] += (time.process_time() - c0) * 1e3

        return call

    names = [(export, "_timed"), (export, "_build_baseline"), (pairs, "estimate_relative_pose")]
    originals = [getattr(mod, name) for mod, name in names]
    for (mod, name), fn in zip(names, originals):
        setattr(mod, name, wrapped(fn))
    try:
        yield spent
    finally:
        for (mod, name), fn in zip(names, originals):
            setattr(mod, name, fn)


def measure_run(ps_path: Path, baseline: str, conf: dict, out_dir: Path, args) -> dict:
    """One run into a fresh results folder; its times in ms (wall, and CPU time as cpu_*)."""
    from forestbench.core.memory import reset_peak_rss
    from forestbench.run import run_benchmark_detailed

    t0 = time.perf_counter()
    reset_peak_rss()
    trim = (time.perf_counter() - t0) * 1e3
    with model_cpu_ms() as model_cpu:
        t0, c0 = time.perf_counter(), time.process_time()
        res = run_benchmark_detailed(
            ps_path,
            baseline,
            conf,
            out_dir=out_dir,
            max_pairs=args.pairs,
            progress=False,
            workers=args.workers,
        )
        wall, cpu = (time.perf_counter() - t0) * 1e3, (time.process_time() - c0) * 1e3
    e = res.export
    stage1_model = e.extract_ms + e.match_ms + sum(e.warmup.values())
    estimate = float(np.nansum(res.per_pair["estimate_ms"]))
    model = stage1_model + estimate + e.build_s * 1e3
    export_h = e.wall_s * 1e3 - stage1_model - e.build_s * 1e3
    eval_h = res.evaluate_s * 1e3 - estimate
    return {
        "wall": wall,
        "model": model,
        "harness": wall - model,
        "export": export_h,
        "eval": eval_h,
        "rest": wall - model - export_h - eval_h,
        "pct": 100 * (wall - model) / wall,
        "trim": trim,
        "cpu": cpu,
        "cpu_model": model_cpu[0],
        "cpu_harness": cpu - model_cpu[0],
        "cpu_pct": 100 * (cpu - model_cpu[0]) / cpu,
        "extract_calls": e.extract_calls,
        "n_frames": len(res.plan.frame_indices),
        "n_pairs": len(res.plan.pair_indices),
        "load": os.getloadavg()[0],
    }


#: The times of a run (measure_run's keys, ms) that marginal() splits into a cost per pair and per run.
TIMES = ("wall", "model", "harness", "cpu", "cpu_model", "cpu_harness")


def pairs_within(ps_path: Path, frames: int) -> int:
    """How many leading pairs of the pair set use only its first ``frames`` frames (its pairs come in
    frame order, so ``max_pairs`` of that many runs those frames alone)."""
    import h5py

    with h5py.File(ps_path, "r") as h5:
        idx = h5["pairs/idx"][()]
    inside = idx.max(axis=1) < frames
    return int(np.argmin(inside)) if not inside.all() else len(idx)


def marginal(small: dict, large: dict) -> dict:
    """Each time of two runs of different sizes (measure_run's dicts) as a line over pairs:
    ``per_pair[k]`` the slope (ms a pair, what one more pair costs) and ``per_run[k]`` the intercept
    (ms a run whatever its size: start-up, opening files, summary, Parquet); ``pct`` and ``cpu_pct``
    the harness share of the marginal wall and CPU time a pair, the figure a per-pair target judges."""
    dn = large["n_pairs"] - small["n_pairs"]
    if dn <= 0:
        raise ValueError(f"the larger run has {large['n_pairs']} pairs, not more than {small['n_pairs']}")
    per_pair = {k: (large[k] - small[k]) / dn for k in TIMES}
    per_run = {k: small[k] - per_pair[k] * small["n_pairs"] for k in TIMES}
    return {
        "per_pair": per_pair,
        "per_run": per_run,
        "pct": 100 * per_pair["harness"] / per_pair["wall"],
        "cpu_pct": 100 * per_pair["cpu_harness"] / per_pair["cpu"],
        "n_pairs": (small["n_pairs"], large["n_pairs"]),
    }


def import_once(baselines) -> None:
    """Pay the process's one-off import costs (tables, estimator, KD-tree, the baselines' modules)
    before the first measured run: they are not the harness overhead of a run."""
    import pandas  # noqa: F401
    import poselib  # noqa: F401
    import pyarrow.parquet  # noqa: F401
    import scipy.spatial  # noqa: F401
    import torch  # noqa: F401 - every run sets torch's threads (run.set_threads): 1.6 s on first import

    import forestbench.loaders.labels  # noqa: F401
    from forestbench.baselines import REGISTRY

    for name in baselines:
        REGISTRY.get(name)


def bench_baseline(ps_path: Path, baseline: str, args, tmp: Path) -> bool:
    """Measure one baseline; prints its lines; False when its extract calls != distinct frames."""
    conf = {"max_keypoints": args.max_keypoints, "weights_dir": args.weights_dir}
    try:
        from forestbench.run import plan_run

        plan_run(ps_path, baseline, conf, out_dir=tmp / "probe")
    except Exception as exc:  # noqa: BLE001 - missing weights: say so and go on
        print(f"{baseline}: skipped ({exc})")
        return True
    runs = [measure_run(ps_path, baseline, conf, tmp / f"{baseline}-{k}", args) for k in range(args.repeat)]
    for k, r in enumerate(runs):
        print(
            f"{baseline} run {k + 1}: wall {r['wall']:7.0f} ms, model {r['model']:7.0f} ms, harness "
            f"{r['harness']:6.0f} ms = export {r['export']:5.0f} + evaluate {r['eval']:5.0f} + rest "
            f"{r['rest']:5.0f} ({r['pct']:4.1f} %); CPU time {r['cpu']:7.0f} ms, model "
            f"{r['cpu_model']:7.0f} ms, "
            f"harness {r['cpu_harness']:6.0f} ms ({r['cpu_pct']:4.1f} %); trim {r['trim']:4.0f} ms; "
            f"load average {r['load']:.1f}"
        )
    med = float(np.median([r["pct"] for r in runs]))
    med_cpu = float(np.median([r["cpu_pct"] for r in runs]))
    target = TARGETS_PCT.get(baseline)
    verdict = (
        ""
        if target is None
        else f" (target <= {target:.0f} % a pair: {'OK' if med <= target else 'ABOVE'} for this run, its "
        f"fixed cost included; bench_baselines.py --harness measures the cost per pair)"
    )
    r = runs[0]
    print(
        f"{baseline}: {r['n_pairs']} pairs, {r['n_frames']} frames: "
        f"harness overhead {med:.1f} % of wall time ({med_cpu:.1f} % of CPU time), median of "
        f"{len(runs)}{verdict}"
    )
    ok = all(x["extract_calls"] == x["n_frames"] for x in runs)
    print(
        f"{baseline}: extract calls {r['extract_calls']} for {r['n_frames']} distinct frames: "
        f"{'OK' if ok else 'MISMATCH'}"
    )
    return ok


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, allow_abbrev=False, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--baselines", nargs="+", default=["sift-nn", "aliked-nn"])
    ap.add_argument("--pairs", type=int, default=40, help="pairs to run (default 40)")
    ap.add_argument("--max-keypoints", type=int, default=2048)
    ap.add_argument("--frames", type=int, default=16, help="synthetic frames (default 16)")
    ap.add_argument("--sample", action="store_true", help="use ../shared's TartanAir sample instead")
    ap.add_argument("--weights-dir", default=os.environ.get("FORESTBENCH_WEIGHTS", str(SHARED / "weights")))
    ap.add_argument(
        "--threads", type=int, default=None, help="CPU threads of OpenCV and torch (default: theirs)"
    )
    ap.add_argument("--workers", type=int, default=1, help="stage 2 worker processes (default 1)")
    ap.add_argument("--repeat", type=int, default=3, help="runs per baseline; the verdict takes the median")
    args = ap.parse_args()
    if args.threads is not None:
        from forestbench.run import set_threads

        set_threads(args.threads)
    import_once(args.baselines)
    print(f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} at the start")
    with tempfile.TemporaryDirectory(prefix="bench_runner-") as d:
        tmp = Path(d)
        ps_path = make_pairset(tmp, args.sample, args.frames)
        ok = [bench_baseline(ps_path, b, args, tmp) for b in args.baselines]
    return 0 if all(ok) else 1


if __name__ == "__main__":
    sys.exit(main())
