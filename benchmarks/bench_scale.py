"""Scaling: the cost per frame, pair and row stays flat from a small synthetic forest to one 25x larger.

    python benchmarks/bench_scale.py                  # 8 and 200 frames at 320x240
    python benchmarks/bench_scale.py --quick          # 4 and 100 frames at 160x120: a quick check
    python benchmarks/bench_scale.py --frames 12 --size 640x480 --threads 2

Renders two synthetic trajectories (one sequence each, the small one of --frames frames, the large
one of 25x as many) into a temporary folder, then for each, in this process:

* ``data build``: the pair set (gaps 1-2, depth and overlaps): seconds per frame;
* ``run``: sift-nn at 512 keypoints, export and evaluation: seconds per pair;
* ``leaderboard build``: the site of that results folder: seconds per per-pair row;

each with its CPU time (user + system, ``getrusage``: what the machine's load hardly changes),
its wall time and the peak RSS of the stage (``forestbench.core.memory.PeakRss``). The whole
pipeline runs once on the small forest first, untimed, so that one-off costs (imports, first
calls) are not counted. Exits 1 when a stage's CPU time per unit grows by more than 20 % from the
small forest to the large one (fixed costs only make the large one look cheaper).
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

GROWTH = 25
MAX_GROWTH_PCT = 20.0


def cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def timed(fn):
    """fn()'s result, CPU seconds, wall seconds and peak RSS (MiB)."""
    from forestbench.core.memory import PeakRss

    with PeakRss() as peak:
        c0, t0 = cpu_s(), time.perf_counter()
        out = fn()
        c1, t1 = cpu_s(), time.perf_counter()
    return out, c1 - c0, t1 - t0, peak.mb


def pipeline(data: Path, work: Path) -> dict:
    """The three stages on one rendered forest; {stage: (units, cpu s, wall s, peak MiB)}."""
    from forestbench.leaderboard import build_site
    from forestbench.loaders import build_tartanair_pairset
    from forestbench.run import run_benchmark_detailed

    n_frames = len(list(data.rglob("image_left/*.png")))
    ps, *build = timed(lambda: build_tartanair_pairset(data, work / "ps.h5", max_gap=2, progress=False))
    res, *run = timed(
        lambda: run_benchmark_detailed(
            ps, "sift-nn", {"max_keypoints": 512}, out_dir=work / "results", progress=False
        )
    )
    n_pairs = len(res.plan.pair_indices)
    _, *board = timed(lambda: build_site([work / "results"], work / "site"))
    return {
        "data build": ("frame", n_frames, *build),
        "run": ("pair", n_pairs, *run),
        "leaderboard build": ("per-pair row", n_pairs, *board),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, allow_abbrev=False, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--frames", type=int, default=None, help="frames of the small forest (default 8; quick 4)")
    p.add_argument("--size", default=None, help="image size WxH (default 320x240; quick 160x120)")
    p.add_argument("--threads", type=int, default=1, help="torch and OpenCV threads (default 1)")
    p.add_argument("--quick", action="store_true", help="4 and 100 frames at 160x120")
    args = p.parse_args(argv)
    frames = args.frames or (4 if args.quick else 8)
    w, h = (int(x) for x in (args.size or ("160x120" if args.quick else "320x240")).split("x"))

    from forestbench.core.memory import tune_allocator
    from forestbench.loaders.synthetic import generate
    from forestbench.run import set_threads

    allocator = tune_allocator()
    set_threads(args.threads)
    sizes = {"small": frames, "large": GROWTH * frames}
    print(
        f"synthetic forests of {sizes['small']} and {sizes['large']} frames at {w}x{h}; "
        f"{args.threads} thread(s); allocator {allocator}; {os.cpu_count()} cores, "
        f"load average {os.getloadavg()[0]:.1f}"
    )
    results = {}
    with tempfile.TemporaryDirectory(prefix="fb-bench-scale-") as tmp:
        tmp = Path(tmp)
        for name, n in sizes.items():
            t0 = time.perf_counter()
            generate(tmp / name / "data", sequences=1, frames=n, width=w, height=h, progress=False)
            print(f"rendered {name} ({n} frames) in {time.perf_counter() - t0:.1f} s", flush=True)
        os.sync()  # the rendered frames' writeback must not run during a measured stage
        pipeline(tmp / "small" / "data", tmp / "warm-up")
        for name in sizes:
            results[name] = pipeline(tmp / name / "data", tmp / name / "work")
    print(
        f"\n{'stage':18s} {'size':6s} {'units':>6s}  {'CPU s/unit':>10s}  {'wall s/unit':>11s}  "
        f"{'peak RSS MiB':>12s}"
    )
    failed = []
    for stage in results["small"]:
        for name in sizes:
            unit, n, cpu, wall, peak = results[name][stage]
            print(
                f"{stage:18s} {name:6s} {n:6d}  {cpu / n:10.4f}  {wall / n:11.4f}  {peak:12.0f}  (per {unit})"
            )
        small, large = (results[k][stage][2] / results[k][stage][1] for k in sizes)
        growth = 100.0 * (large / small - 1.0)
        ok = growth <= MAX_GROWTH_PCT
        failed += [stage] * (not ok)
        print(
            f"{'':18s} CPU per unit {growth:+.1f} % from small to large (limit +{MAX_GROWTH_PCT:g} %): "
            f"{'ok' if ok else 'FAILED'}"
        )
    print("\nscaling: " + ("linear" if not failed else "grows faster than linear in " + ", ".join(failed)))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
