"""Pair-set build time against just reading + decoding the same files, and label throughput.

Usage: python benchmarks/bench_build.py [TRAJECTORY_OR_ROOT]
Defaults to ../shared/data/tartanair-v1-sample/P000, else renders a small synthetic forest.
Targets: build within 2x of read+decode; depth labels of 2048 x 2048 keypoints below 100 ms.
Single-threaded numbers.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402


def _dataset(tmp: Path, given: str | None) -> Path:
    if given:
        return Path(given)
    sample = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "tartanair-v1-sample" / "P000"
    if sample.is_dir():
        return sample
    from forestbench.loaders.synthetic import generate

    print("(no TartanAir sample: rendering a 40-frame synthetic forest)")
    return generate(tmp / "synth", frames=40, progress=False)[0].parents[2]


def read_decode_s(trajs) -> float:
    import cv2

    t = time.perf_counter()
    for tr in trajs:
        for i in range(len(tr)):
            cv2.imdecode(np.fromfile(tr.image_paths[i], np.uint8), cv2.IMREAD_COLOR)
            if tr.depth_paths:
                np.load(tr.depth_paths[i])
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] + " (single-threaded)")
    ap.add_argument(
        "root",
        nargs="?",
        help="a TartanAir trajectory or dataset root (default: ../shared's "
        "tartanair-v1-sample/P000, else a rendered 40-frame synthetic forest)",
    )
    args = ap.parse_args()
    import cv2

    cv2.setNumThreads(1)
    from forestbench.loaders import PairSet, build_tartanair_pairset, find_trajectories, read_trajectory
    from forestbench.loaders.labels import label_depth

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        root = _dataset(tmp, args.root)
        trajs = [read_trajectory(d) for d in find_trajectories(root)]
        n = sum(len(t) for t in trajs)
        read_decode_s(trajs)  # warm the page cache so both timings read from memory
        t_read = min(read_decode_s(trajs) for _ in range(2))
        t_build = np.inf
        for _ in range(2):
            t = time.perf_counter()
            out = build_tartanair_pairset(root, tmp / "bench.h5", overwrite=True, progress=False)
            t_build = min(t_build, time.perf_counter() - t)
        size_mb = out.stat().st_size / 2**20
        print(f"frames                 {n}")
        print(f"read+decode            {t_read:.3f} s  ({1e3 * t_read / n:.1f} ms/frame)")
        print(
            f"pair-set build         {t_build:.3f} s  ({1e3 * t_build / n:.1f} ms/frame, {size_mb:.1f} MiB)"
        )
        print(f"build / read+decode    {t_build / t_read:.2f}x   (target <= 2x)")

        with PairSet.open(out) as ps:
            p = ps[0]
            d0, d1, im0, im1 = p.depth0, p.depth1, p.image0, p.image1
            h, w = d0.shape
            rng = np.random.default_rng(0)
            for nk in (512, 2048, 8192):
                k0 = rng.uniform(0, [w - 1, h - 1], (nk, 2)).astype(np.float32)
                k1 = rng.uniform(0, [w - 1, h - 1], (nk, 2)).astype(np.float32)
                label_depth(k0, k1, d0, d1, p.K0, p.K1, p.T_0to1, image0=im0, image1=im1)
                reps = 20 if nk <= 2048 else 5
                t = time.perf_counter()
                for _ in range(reps):
                    label_depth(k0, k1, d0, d1, p.K0, p.K1, p.T_0to1, image0=im0, image1=im1)
                dt = (time.perf_counter() - t) / reps
                target = "  (target < 100 ms)" if nk == 2048 else ""
                print(f"labels {nk:>4} x {nk:<4}      {1e3 * dt:.1f} ms/pair  ({1 / dt:.0f} pairs/s){target}")


if __name__ == "__main__":
    main()
