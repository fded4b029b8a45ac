"""Frames/s of each VO method on CPU and the share of time per stage (read, extract, match, pose).

    python benchmarks/bench_vo.py [--frames 20] [--sequence DIR] [--checkpoint F] [--threads 1]

Sequences: a synthetic forest rendered into a temporary folder (320x240) and, when present,
the real TartanAir sample (../shared/data/tartanair-v1-sample/P000). Methods: geometric VO with
sift-nn (and aliked-nn when its weights are found), and ForestVO (sift-nn + the paper-size pose
transformer; random weights unless --checkpoint, which does not change its speed).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, allow_abbrev=False, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--frames", type=int, default=20, help="frames per sequence")
    ap.add_argument("--sequence", action="append", default=[], help="extra TartanAir-layout folder(s)")
    ap.add_argument("--checkpoint", default=None, help="pose transformer checkpoint for forestvo")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    args = ap.parse_args(argv)

    import os

    import torch

    torch.set_num_threads(args.threads)
    shared_weights = REPO.parent / "shared" / "weights"
    if "FORESTBENCH_WEIGHTS" not in os.environ and shared_weights.is_dir():
        os.environ["FORESTBENCH_WEIGHTS"] = str(shared_weights)  # as `make bench` does
    from forestbench import vo
    from forestbench.baselines import get_baseline
    from forestbench.core.errors import ForestbenchError

    tmp = tempfile.TemporaryDirectory()
    seqs = []
    try:
        from forestbench.loaders.synthetic import generate

        seqs += generate(Path(tmp.name), frames=args.frames, width=320, height=240, seed=0, progress=False)
    except ImportError as exc:
        print(f"synthetic forest generator unavailable ({exc}); skipping it")
    real = REPO.parent / "shared" / "data" / "tartanair-v1-sample" / "P000"
    if real.is_dir():
        seqs.append(real)
    seqs += [Path(s) for s in args.sequence]

    methods = [("geometric", "sift-nn"), ("geometric", "aliked-nn"), ("forestvo", "sift-nn")]
    print(
        f"{'method':<22}{'sequence':<28}{'frames':>7}{'fps':>8}{'read':>7}{'extract':>9}{'match':>7}{'pose':>7}"
    )
    for seq_dir in seqs:
        seq = vo.read_sequence(seq_dir, max_frames=args.frames)
        for method, matcher in methods:
            try:
                if method == "geometric":
                    T, tim = vo.run_sequence(seq, method, matcher, {"max_keypoints": 1024}, progress=False)
                else:
                    b = get_baseline(
                        "forestvo", matcher=matcher, checkpoint=args.checkpoint, max_keypoints=1024
                    )
                    T, tim = vo.track_forestvo(b, vo.LazyViews(seq), seq.T_c2w_ned[0], progress=False)
            except (ForestbenchError, ImportError) as exc:
                print(f"{method + '/' + matcher:<22}{seq.name:<28} skipped: {str(exc).splitlines()[0][:90]}")
                continue
            sh = tim.stage_shares()
            print(
                f"{method + '/' + matcher:<22}{seq.name[-27:]:<28}{tim.frames:>7}{tim.fps:>8.2f}"
                f"{sh['load']:>7.0%}{sh['extract']:>9.0%}{sh['match']:>7.0%}{sh['pose']:>7.0%}"
            )
    print(
        f"(CPU, {args.threads} torch thread(s); fps counts extract+match+pose, shares include image reading)"
    )
    tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
