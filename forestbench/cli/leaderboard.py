"""`forestbench leaderboard build`: publish results as Markdown, a static HTML page and plots."""

from __future__ import annotations

import argparse

from .args import add_long_command_flags, output_dir

DESCRIPTION = """\
Build a leaderboard site from one or more results folders (written by `forestbench run` and
`forestbench vo bench`) and bundles (`forestbench bundle`). Reads runs.parquet, summary.parquet
and per_sequence.parquet from each folder (any may be missing; a run found in two inputs is shown
once) and the trajectory PNGs under RESULTS_DIR/plots/. A bundle is verified before it is read:
its manifest, schema version and the sha256 of every file must match, else the build stops with
one line naming it; so does any input whose runs of a protocol version carry another protocol
hash than the installed protocol's (or the first input's, for a protocol whose lengths come from
the download). Writes into SITE_DIR:

  leaderboard.md   tables in the paper's shape (pose AUC, precision, VO RPE/kitti/ATE), each
                   ranked by its primary metric (AUC@10, P@1e-3) and naming its pair set
  index.html       one static page: sortable tables with row details (the command that
                   reproduces a row), provenance per run, no network resources
  plots/           PNG + SVG: precision vs threshold, AUC vs keypoint budget, AUC vs threshold,
                   accuracy vs runtime (log time), VO ATE, and the copied trajectory plots
                   (--no-plots leaves it empty; both pages then say so)
  data/            every table as CSV and copies of the Parquet files
  pairs/           per run a gallery of its worst, median and best pairs (matches drawn from
                   the run's caches, linked as "pairs" from its table rows) and per pair set a
                   comparison of the best run with each other run on the pairs where their pose
                   errors differ most; drawings are reused while a run is unchanged (--no-pairs
                   skips them; runs whose cache or pair set is not on disk get none)

The paper's published numbers appear as rows labelled "reported in the paper" (their hardware
is the paper's), beside measured rows only when those are on the paper's scenes, else in one
"reported in the paper" part; --no-reported leaves them out. No metric is recomputed: every measured number
is read unchanged from the Parquet tables.
"""


def register(sub) -> None:
    p = sub.add_parser(
        "leaderboard",
        help="build the leaderboard site (Markdown, HTML, plots) from results",
        description="Publish benchmark results as a leaderboard.",
    )
    lsub = p.add_subparsers(dest="action", metavar="ACTION")
    lsub.required = True
    b = lsub.add_parser(
        "build",
        help="build leaderboard.md, index.html and plots from RESULTS (folders or bundles)...",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    b.add_argument(
        "results_dirs",
        nargs="+",
        metavar="RESULTS",
        help="results folder(s) with *.parquet tables (and plots/*.png), or bundles (.zip)",
    )
    b.add_argument(
        "--out",
        required=True,
        type=output_dir,
        metavar="SITE_DIR",
        help="site folder to write (new, empty, or made by an earlier build; rebuilt in full)",
    )
    b.add_argument(
        "--no-reported",
        dest="reported",
        action="store_false",
        help="leave out the rows reported in the paper",
    )
    b.add_argument(
        "--no-pairs",
        dest="pairs",
        action="store_false",
        help="skip the pair galleries and comparison pages (pairs/)",
    )
    b.add_argument(
        "--no-plots",
        dest="plots",
        action="store_false",
        help="draw no plots and copy no trajectory PNGs (plots/ stays empty; the pages say so)",
    )
    add_long_command_flags(
        b, "threads pyarrow reads the Parquet tables with (default: pyarrow's, every core)"
    )
    b.set_defaults(func=_build)


def _build(args) -> int:
    from pathlib import Path

    # deferred: the leaderboard loads pandas and pyarrow, kept out of `forestbench --help`
    from ..leaderboard import build_site
    from ..show.site import build_pair_pages, gallery_links

    if args.threads is not None:
        import pyarrow  # deferred: pyarrow loads only when a leaderboard is built

        pyarrow.set_cpu_count(args.threads)
    progress = not (args.no_progress or getattr(args, "quiet", False))
    dirs = [Path(d) for d in args.results_dirs]
    links = gallery_links(dirs) if args.pairs else None
    index = build_site(
        dirs, Path(args.out), reported=args.reported, pair_pages=links, progress=progress, plots=args.plots
    )
    if args.pairs:
        stats = build_pair_pages(dirs, Path(args.out), progress=progress)
        print(f"pairs: {stats['pages']} pages, {stats['drawn']} drawn, {stats['reused']} reused")
    print(f"leaderboard: {index}  (and {index.parent / 'leaderboard.md'})")
    return 0
