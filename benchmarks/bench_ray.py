"""Wall time of the demo matrix serially and with `--engine ray` on 2 local workers, as a ratio.

    python benchmarks/bench_ray.py [--frames 12] [--workers 2] [--shard-pairs 8] [--budgets 512 1024]

The pair set is the synthetic forest (one static and one dynamic trajectory of --frames frames,
320x240) built into a temporary folder; the matrix is the demo's always-available part (sift-nn,
orb-nn at two keypoint budgets). The Ray run starts a local instance with --workers CPUs (one
thread per task) and stops it; its own overhead is printed apart: start-up (ray.init) and the
driver's shard merges. Both runs start from empty caches; the tables are compared (timing columns
aside) so the ratio is of the same work.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def build(root: Path, frames: int) -> Path:
    from forestbench.loaders import build_tartanair_pairset
    from forestbench.loaders.synthetic import generate

    generate(root / "data", sequences=1, frames=frames, width=320, height=240, progress=False)
    generate(root / "data", sequences=1, frames=frames, width=320, height=240, dynamic=True, progress=False)
    return build_tartanair_pairset(root / "data", root / "synth.h5", progress=False)


def same_tables(a: Path, b: Path) -> bool:
    import pandas as pd

    drop = {
        "runs": ["started_at", "threads", "engine", "export_hosts"],
        "per_pair": ["extract_ms", "match_ms", "estimate_ms"],
        "summary": [],
    }
    for table, cols in drop.items():
        x, y = (pd.read_parquet(d / f"{table}.parquet") for d in (a, b))
        x, y = (df.drop(columns=[c for c in cols if c in df.columns]) for df in (x, y))
        if table == "summary":
            x, y = (df[~df["metric"].str.endswith("_ms")] for df in (x, y))
        key = [c for c in ("run_id", "pair_idx", "group", "metric") if c in x.columns]
        x, y = (df.sort_values(key).reset_index(drop=True) for df in (x, y))
        if not x.equals(y):
            return False
    return True


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, allow_abbrev=False, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--frames", type=int, default=12, help="frames per trajectory")
    ap.add_argument("--workers", type=int, default=2, help="CPUs of the local Ray instance")
    ap.add_argument("--shard-pairs", type=int, default=8, help="--shard-pairs of the Ray run")
    ap.add_argument("--budgets", type=int, nargs="+", default=[512, 1024], help="keypoint budgets")
    args = ap.parse_args(argv)
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    from forestbench.distributed.engine import EngineOptions, run_matrix_ray
    from forestbench.run import run_matrix

    with tempfile.TemporaryDirectory(prefix="fbbr", dir="/tmp") as tmp:
        root = Path(tmp)
        ps = build(root, args.frames)
        matrix = root / "matrix.toml"
        matrix.write_text(
            f'[matrix]\npairsets = ["{ps}"]\nbaselines = ["sift-nn", "orb-nn"]\n'
            f'max_keypoints = {args.budgets}\ndataset_label = "synthforest"\n'
        )
        t0 = time.perf_counter()
        run_matrix(matrix, root / "serial", progress=False)
        serial_s = time.perf_counter() - t0
        os.environ.setdefault("RAY_TMPDIR", tmp)
        opts = EngineOptions(address="local", shard_pairs=args.shard_pairs, num_cpus=args.workers)
        report = run_matrix_ray(matrix, root / "ray", progress=False, options=opts)
        same = same_tables(root / "serial", root / "ray")
    work_s = report.wall_s - report.startup_s - report.merge_s
    print(f"demo matrix (sift-nn, orb-nn x {args.budgets}), {2 * args.frames} frames, {os.cpu_count()} cores")
    print(f"  serial                   {serial_s:8.2f} s")
    print(
        f"  ray, {args.workers} local workers     {report.wall_s:8.2f} s   ratio ray/serial "
        f"{report.wall_s / serial_s:.2f}   ({len(report.exports)} export tasks)"
    )
    print(f"    engine start-up        {report.startup_s:8.2f} s")
    print(f"    shard merges           {report.merge_s:8.2f} s")
    print(f"    tasks and the rest     {work_s:8.2f} s   ratio to serial {work_s / serial_s:.2f}")
    print(f"  identical tables (timing and host columns aside): {same}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
