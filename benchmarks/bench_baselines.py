"""Per-baseline extract / match time on CPU at several keypoint budgets.

    python benchmarks/bench_baselines.py                       # every baseline whose weights are present
    python benchmarks/bench_baselines.py --random-weights      # also the rest, with random official-layout weights
    python benchmarks/bench_baselines.py --names sift-nn aliked-nn --keypoints 1024 --repeat 10 --threads 4

Images: two 640x480 frames of ../shared's TartanAir sample when present (frames 0 and 5), else a
synthetic texture and its warp. Warm-up runs are excluded; each timing is the median of --repeat
runs. Thread counts of torch and OpenCV are printed with the results. Random weights give
meaningless matches (and often fewer of them, which makes matchers look faster): compare speeds
across baselines only with real weights.
"""

from __future__ import annotations

import argparse
import json
import logging
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
logger = logging.getLogger("bench_baselines")

#: Baselines benchmarked by default (VO is timed by `forestbench vo bench`).
DEFAULT_NAMES = (
    "sift-nn",
    "orb-nn",
    "disk-nn",
    "aliked-nn",
    "loftr",
    "superpoint-superglue",
    "superpoint-lightglue",
    "disk-lightglue",
    "aliked-lightglue",
)


def _images(size_wh=(640, 480)):
    import cv2

    sample = SHARED / "data" / "tartanair-v1-sample" / "P000" / "image_left"
    paths = [sample / "000000_left.png", sample / "000005_left.png"]
    if all(p.is_file() for p in paths):
        imgs = [cv2.imread(str(p))[:, :, ::-1] for p in paths]
        if imgs[0].shape[1::-1] != tuple(size_wh):
            imgs = [cv2.resize(i, size_wh, interpolation=cv2.INTER_AREA) for i in imgs]
        return [np.ascontiguousarray(i) for i in imgs], "tartanair-v1-sample P000 frames 0,5"
    rng = np.random.default_rng(0)
    w, h = size_wh
    g = sum(cv2.GaussianBlur(rng.normal(size=(h, w)).astype(np.float32), (0, 0), s) * s for s in (1, 3, 8))
    g = ((g - g.min()) / (g.max() - g.min()) * 255).astype(np.uint8)
    img0 = np.repeat(g[..., None], 3, axis=2)
    H = np.array([[0.98, -0.1, 12.0], [0.1, 0.98, -6.0], [0.0, 0.0, 1.0]])
    return [img0, cv2.warpPerspective(img0, H, (w, h))], "synthetic texture + homography warp"


def _write_random_weights(name: str, root: Path) -> None:
    """Random weights in the official file format for ``name``'s default config (only files not in ``root``)."""
    import torch

    from forestbench.baselines import aliked, disk, lightglue, loftr, resolve_baseline

    writers = {
        "aliked-n16.pth": lambda p: aliked.save_random_weights(p, "aliked-n16"),
        "depth-save.pth": disk.save_random_weights,
        "loftr_outdoor.ckpt": loftr.save_random_weights,
        "disk_lightglue.pth": lambda p: lightglue.save_random_weights(p, "disk"),
        "aliked_lightglue.pth": lambda p: lightglue.save_random_weights(p, "aliked"),
        "superpoint_lightglue.pth": lambda p: lightglue.save_random_weights(p, "superpoint"),
    }
    try:
        from forestbench.baselines.superpoint import SuperPoint

        writers["superpoint_v1.pth"] = lambda p: torch.save(SuperPoint().state_dict(), p)
    except ImportError:
        pass
    try:
        from forestbench.baselines.superglue import SuperGlue

        writers["superglue_outdoor.pth"] = lambda p: torch.save(SuperGlue().state_dict(), p)
    except ImportError:
        pass
    cls = resolve_baseline(name)
    for fname in (w.filename for w in cls.required_weights(cls.default_config())):
        if (root / fname).exists():
            continue
        if fname not in writers:
            raise KeyError(f"no random-weight writer for {fname}")
        writers[fname](root / fname)


def _median_ms(fn, repeat: int, sync) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        sync()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times), out


def bench_one(name: str, k: int, images, weights_dir, device: str, repeat: int, warmup: int) -> dict:
    from forestbench.baselines import get_baseline
    from forestbench.core.types import View

    b = get_baseline(name, weights_dir=weights_dir, max_keypoints=k, device=device)
    v0, v1 = View(images[0]), View(images[1])
    if b.kind == "dense":
        for _ in range(warmup):
            b.match_pair(v0, v1)
        match_ms, m = _median_ms(lambda: b.match_pair(v0, v1), repeat, b.synchronize)
        return {
            "baseline": name,
            "max_keypoints": k,
            "n_kpts0": None,
            "n_matches": len(m),
            "extract_ms": None,
            "match_ms": match_ms,
        }
    for _ in range(warmup):
        b.match(b.extract(v0), b.extract(v1))
    extract_ms, f0 = _median_ms(lambda: b.extract(v0), repeat, b.synchronize)
    f1 = b.extract(v1)
    match_ms, m = _median_ms(lambda: b.match(f0, f1), repeat, b.synchronize)
    return {
        "baseline": name,
        "max_keypoints": k,
        "n_kpts0": len(f0),
        "n_matches": len(m),
        "extract_ms": extract_ms,
        "match_ms": match_ms,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, allow_abbrev=False, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--names", nargs="+", default=list(DEFAULT_NAMES), help="baselines to time")
    p.add_argument(
        "--keypoints", nargs="+", type=int, default=[512, 1024, 2048], help="max_keypoints budgets"
    )
    p.add_argument("--weights-dir", default=None, help="weights folder (default: $FORESTBENCH_WEIGHTS, ...)")
    p.add_argument(
        "--random-weights",
        action="store_true",
        help="time baselines whose weights are absent with random weights in the official layout",
    )
    p.add_argument("--repeat", type=int, default=3, help="timed runs per measurement (median reported)")
    p.add_argument("--warmup", type=int, default=1, help="untimed runs first")
    p.add_argument(
        "--threads", type=int, default=None, help="torch and OpenCV threads (default: library default)"
    )
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--size", default="640x480", help="image size WxH")
    p.add_argument("--json", default=None, help="also write the rows to this JSON file")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname).1s %(name)s: %(message)s")

    import cv2
    import torch

    from forestbench.baselines.weights import resolve_weights_dir
    from forestbench.core.errors import WeightsError

    if args.threads:
        torch.set_num_threads(args.threads)
        cv2.setNumThreads(args.threads)
    size = tuple(int(x) for x in args.size.lower().split("x"))
    images, source = _images(size)
    print(
        f"images: {source}, {size[0]}x{size[1]}; device {args.device}; torch threads "
        f"{torch.get_num_threads()}, OpenCV threads {cv2.getNumThreads()}; torch {torch.__version__}; "
        f"median of {args.repeat} after {args.warmup} warm-up"
    )
    real_dir = resolve_weights_dir(args.weights_dir)
    tmp = tempfile.TemporaryDirectory(prefix="fb-bench-weights-")
    rows = []
    for name in args.names:
        weights_dir, note = real_dir, ""
        for k in args.keypoints:
            try:
                row = bench_one(name, k, images, weights_dir, args.device, args.repeat, args.warmup)
            except WeightsError as exc:
                if not args.random_weights or note:
                    print(f"skip {name}: {exc}"[:200])
                    break
                # Every file of this baseline then comes from the random writer, so real and random never mix.
                weights_dir, note = Path(tmp.name) / name, "random weights"
                weights_dir.mkdir(parents=True, exist_ok=True)
                try:
                    _write_random_weights(name, weights_dir)
                except (KeyError, ImportError) as e:
                    print(f"skip {name}: {e}")
                    break
                row = bench_one(name, k, images, weights_dir, args.device, args.repeat, args.warmup)
            except ImportError as exc:
                print(f"skip {name}: {exc}")
                break
            row["weights"] = note or "real"
            rows.append(row)
            ext = "-" if row["extract_ms"] is None else f"{row['extract_ms']:.1f}"
            print(
                f"{name:22s} K={k:5d}  kpts={row['n_kpts0'] if row['n_kpts0'] is not None else '-':>5}  "
                f"matches={row['n_matches']:5d}  extract_ms={ext:>8}  match_ms={row['match_ms']:8.1f}  "
                f"({row['weights']})",
                flush=True,
            )
    if args.json:
        meta = {
            "images": source,
            "size_wh": size,
            "device": args.device,
            "torch_threads": torch.get_num_threads(),
            "cv2_threads": cv2.getNumThreads(),
            "torch_version": torch.__version__,
        }
        Path(args.json).write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
