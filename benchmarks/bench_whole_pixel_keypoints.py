"""Is whole-pixel keypoint localisation what costs disk-lightglue its pose AUC on the TartanAir sample?

    .venv/bin/python benchmarks/bench_whole_pixel_keypoints.py [--out DIR] [--pairs 20]

DISK's keypoints are whole pixels (its NMS maxima, in kornia as in the official code). This runs
aliked-lightglue twice on the first pairs of the sample (../shared/data/tartanair-v1-sample/P000,
1024 keypoints, 1 thread): once as it is (sub-pixel keypoints), once with every ALIKED keypoint
rounded to the nearest pixel before matching, and prints pose AUC@10 and Reproj P@3px of both.
Everything else (pairs, matcher, estimator) is the same, so the difference is what rounding costs.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from forestbench.baselines import aliked
from forestbench.loaders import build_tartanair_pairset
from forestbench.run import run_benchmark_detailed, set_threads

SAMPLE = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "tartanair-v1-sample" / "P000"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=None, metavar="DIR", help="work folder (default: a new temporary one)")
    ap.add_argument("--pairs", type=int, default=20, help="first pairs of the sample (default 20)")
    a = ap.parse_args()
    out = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="bench_whole_px_"))
    (out / "empty").mkdir(parents=True, exist_ok=True)
    ps = build_tartanair_pairset(SAMPLE, out / "p000.h5", progress=False)
    set_threads(1)
    sub_pixel = aliked.aliked_features

    def whole_pixels(model, view, device="cpu"):
        f = sub_pixel(model, view, device)
        f.keypoints[:] = np.round(f.keypoints)
        return f

    try:
        for label, fn in (("sub-pixel", sub_pixel), ("whole pixels", whole_pixels)):
            aliked.aliked_features = fn  # the LightGlue baseline calls it through the module
            res = run_benchmark_detailed(
                ps,
                "aliked-lightglue",
                {"max_keypoints": 1024, "weights_dir": str(out / "empty")},
                out_dir=out / label.replace(" ", "_"),  # separate feature caches
                max_pairs=a.pairs,
                progress=False,
            )
            s = res.summary
            s = s[s["group"] == "all"].set_index("metric")["value"]
            print(
                f"aliked-lightglue, {label:12s}: pose AUC@10 {float(s['pose_auc@10deg']):.3f}, "
                f"Reproj P@3px {float(s['reproj_prec@3px']):.3f}"
            )
    finally:
        aliked.aliked_features = sub_pixel
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
