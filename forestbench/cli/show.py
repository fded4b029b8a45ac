"""`forestbench show`: draw runs' cached matches on a pair of a pair set."""

from __future__ import annotations

import argparse
from pathlib import Path

from forestbench.core.errors import ConfigError

from ..show.matches import EPI_TH, REPROJ_TH_PX
from .args import POSITIVE, FloatRange, IntRange, output_file

#: the drawing's width in pixels (a panel needs some; past 16k px a PNG is unreadable in a browser)
DRAWING_WIDTH = IntRange(64, 16384)

DESCRIPTION = """\
Draw one or more runs' matches on pairs of a pair set, read from the runs' caches in RESULTS_DIR
(nothing is recomputed; the RANSAC inlier masks are those stage 2 stored, re-estimated with the
run's estimator, threshold and seed for a run evaluated before they were stored). Each run is one
panel, runs side by side, one row per pair:
both images side by side (stacked when wide), matches as lines coloured

  green   correct: the GT reprojection of keypoint 0 (with the pair set's depth) lies within
          --reproj-th px (default 3) of keypoint 1; on a pair set without depth, the symmetric
          epipolar error is below --epi-th (default 1e-3)
  red     wrong
  yellow  unlabelled: no valid depth under keypoint 0, or it projects outside image 1

RANSAC inliers are drawn solid with a dot at both ends, outliers thinner and faded. The panel's
frame and title take the method's colour (the leaderboard's palette); the title gives the frame
names, gap, overlap, the run's pose error (per_pair.parquet) and its match and inlier counts.

examples:
  forestbench show results --pairset p000.h5 --baseline aliked-lightglue --worst 1 --out worst.png
  forestbench show results --pairset p000.h5 --baseline aliked-lightglue --baseline disk-lightglue \\
      --different 1 --out diff.png
  forestbench show results --pairset p000.h5 --baseline sift-nn --max-keypoints 2048 --pair 12 --out p12.svg
"""


def register(sub) -> None:
    p = sub.add_parser(
        "show",
        help="draw runs' cached matches on pairs (correct/wrong/unlabelled, inliers)",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("results_dir", metavar="RESULTS_DIR", help="results folder of `forestbench run`")
    p.add_argument("--pairset", required=True, metavar="FILE.h5", help="the pair set the runs were made on")
    p.add_argument(
        "--baseline",
        dest="baselines",
        action="append",
        required=True,
        metavar="NAME",
        help="a baseline with a run on the pair set in RESULTS_DIR (repeat to draw runs side by side)",
    )
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--pair", metavar="IDX|NAME", help="pair index, or frame names NAME0 or NAME0:NAME1")
    which.add_argument(
        "--worst", type=POSITIVE, metavar="N", help="the first baseline's N pairs of largest pose error"
    )
    which.add_argument(
        "--best", type=POSITIVE, metavar="N", help="the first baseline's N pairs of smallest pose error"
    )
    which.add_argument(
        "--different",
        type=POSITIVE,
        metavar="N",
        help="the N pairs where the first two baselines' pose errors differ most",
    )
    run = p.add_mutually_exclusive_group()
    run.add_argument(
        "--max-keypoints",
        type=POSITIVE,
        metavar="K",
        help="pick the run of this keypoint budget (several runs)",
    )
    run.add_argument(
        "--run", dest="run_id", metavar="RUN_ID", help="pick the run by its run_id (or a prefix)"
    )
    p.add_argument(
        "--out",
        required=True,
        type=output_file,
        metavar="FILE.png|.svg",
        help="drawing to write (replaced if there)",
    )
    p.add_argument(
        "--width", type=DRAWING_WIDTH, metavar="PX", help="scale the drawing to this width in pixels"
    )
    p.add_argument("--source-root", metavar="DIR", help="image folder when the dataset moved since the build")
    p.add_argument(
        "--reproj-th",
        type=FloatRange(0.0, lo_open=True),
        default=None,
        metavar="PX",
        help="correct within PX (default 3)",
    )
    p.add_argument(
        "--epi-th",
        type=FloatRange(0.0, lo_open=True),
        default=None,
        metavar="TH",
        help="epipolar threshold (default 1e-3)",
    )
    p.set_defaults(func=_show)


def _show(args) -> int:
    # deferred: drawing loads matplotlib, h5py and pandas, kept out of `forestbench --help`
    from ..show.draw import save_figure
    from ..show.figure import show_figure

    out = Path(args.out)
    if out.suffix.lower() not in (".png", ".svg"):
        raise ConfigError(f"--out {out}: write a .png or .svg")
    fig = show_figure(
        args.results_dir,
        args.pairset,
        args.baselines,
        pair=args.pair,
        worst=args.worst,
        best=args.best,
        different=args.different,
        max_keypoints=args.max_keypoints,
        run_id=args.run_id,
        source_root=args.source_root,
        width_px=args.width,
        reproj_th_px=REPROJ_TH_PX if args.reproj_th is None else args.reproj_th,
        epi_th=EPI_TH if args.epi_th is None else args.epi_th,
    )
    save_figure(fig, out)
    print(f"show: {out}")
    return 0
