"""Per-frame render time of the synthetic forest generator (target: < 1 s at 640x480 on one core).

    .venv/bin/python benchmarks/bench_synth.py [--frames 10] [--width 640 --height 480] [--dynamic]
                                               [--preset easy|hard]

Prints the scene build time, then per frame the ray casting, shading, motion blur (presets
with motion_blur) and falling-leaf time (--dynamic or a preset with leaves), and the
median/max over the frames, as wall time and as this process's CPU time (the fair number on a
shared machine). File writing is not included: it is PNG/.npy encoding, the same for any renderer.
"""

from __future__ import annotations

import argparse
import os
import time

# One core, as the speed target says; must be set before numpy loads its BLAS.
for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import numpy as np  # noqa: E402

from forestbench.loaders import _synth_render as R  # noqa: E402
from forestbench.loaders import synthetic as S  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, allow_abbrev=False, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--frames", type=int, default=10, help="frames to render (default 10)")
    ap.add_argument("--width", type=int, default=640, help="image width in pixels (default 640)")
    ap.add_argument("--height", type=int, default=480, help="image height in pixels (default 480)")
    ap.add_argument("--seed", type=int, default=0, help="scene seed (default 0)")
    ap.add_argument("--dynamic", action="store_true", help="also draw falling leaves")
    ap.add_argument(
        "--preset", choices=sorted(S.PRESETS), default=None, help="difficulty preset (default none)"
    )
    a = ap.parse_args()

    t = time.perf_counter()
    seq = S.make_sequence(
        a.seed, 0, frames=a.frames, dynamic=a.dynamic, width=a.width, height=a.height, preset=a.preset
    )
    build = time.perf_counter() - t
    print(f"preset: {a.preset or 'none (default generator)'}")
    sc = seq.scene
    print(
        f"scene: {len(sc.trunk_len)} trunks, {len(sc.ell_center)} foliage blobs, "
        f"{0 if seq.particles is None else len(seq.particles.radius)} leaves; built in {build:.3f} s"
    )
    uv = R.pixel_grid(seq.size_wh)
    totals, cpus = [], []
    for i in range(a.frames):
        T = seq.camera_pose(i)
        c0 = time.process_time()
        t0 = time.perf_counter()
        d, tt, kind, idx = R.cast(sc, T, seq.K, seq.size_wh, uv, grid=True)
        t1 = time.perf_counter()
        rgb = R.shade(sc, T[:3, 3], d, tt, kind, idx, float(seq.K[0, 0]), i).reshape(a.height, a.width, 3)
        depth = (
            np.where(np.isfinite(tt), tt, R.SKY_RENDER_DEPTH_M).astype(np.float32).reshape(a.height, a.width)
        )
        t2 = time.perf_counter()
        if seq.motion_blur > 0.0 and a.frames > 1:
            ends = [seq.subframe_pose(i, s * 0.5 * seq.motion_blur) for s in (-1.0, 1.0)]
            rgb = S._motion_blur(rgb, depth, T, ends, seq.K)
        t3 = time.perf_counter()
        if seq.particles is not None:
            S._draw_leaves(rgb, depth, seq.particles, i, T, seq.K)
        t4 = time.perf_counter()
        totals.append(t4 - t0)
        cpus.append(time.process_time() - c0)
        print(
            f"frame {i:3d}: cast {1e3 * (t1 - t0):6.1f} ms  shade {1e3 * (t2 - t1):6.1f} ms  blur "
            f"{1e3 * (t3 - t2):5.1f} ms  leaves {1e3 * (t4 - t3):5.1f} ms  total {1e3 * (t4 - t0):6.1f} ms  "
            f"(cpu {1e3 * cpus[-1]:6.1f} ms)"
        )
    tot, cpu = np.array(totals), np.array(cpus)
    verdict = "OK" if np.median(cpu) < 1.0 else "SLOWER than the 1 s target"
    print(
        f"{a.width}x{a.height}: median {1e3 * np.median(tot):.1f} ms/frame, max {1e3 * tot.max():.1f} ms "
        f"wall; median {1e3 * np.median(cpu):.1f} ms/frame CPU time ({verdict}; "
        f"on a busy machine the wall time is longer than the CPU time)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
