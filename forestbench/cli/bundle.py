"""`forestbench bundle`: chosen runs of results folders in one zip that `leaderboard build` merges."""

from __future__ import annotations

import argparse
from pathlib import Path

DESCRIPTION = """\
Pack chosen runs of one or more results folders (written by `forestbench run`, `vo bench` or
`reproduce paper`) into one zip that travels: their rows of runs.parquet (provenance: config,
weights sha256, versions, git sha, hardware, and the protocol name, version, hash and coverage of
the pair set), summary.parquet, per_pair.parquet, per_sequence.parquet, their trajectory plots,
and manifest.json (bundle schema version, the runs with their protocol, the sha256 of every file).

`forestbench leaderboard build` takes bundles beside results folders and merges them; it refuses,
in one line naming the bundle, a bundle whose manifest, schema version or checksums do not match,
and runs whose protocol hash differs from the installed protocol's (or, for a protocol whose
lengths come from the download, from the first input's runs of that protocol version): the same
protocol name over other pairs. A community leaderboard is a folder of bundles:
`forestbench leaderboard build bundles/*.zip --out site`.

Without a filter every run is packed; filters of different kinds must all match, one kind
repeated matches any of its values.

examples:
  forestbench bundle results --out mine.zip
  forestbench bundle results --protocol tartanair-forest-test --out tartanair-test.zip
  forestbench bundle results --run 3f2a9c01d4e5 --run 77aa01b2c3d4 --out two-runs.zip
"""


def register(sub) -> None:
    p = sub.add_parser(
        "bundle",
        help="pack chosen runs (tables, provenance, protocol) into a zip for `leaderboard build`",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("results_dirs", nargs="+", metavar="RESULTS_DIR", help="results folder(s)")
    p.add_argument("--out", required=True, metavar="BUNDLE.zip", help="the bundle to write")
    p.add_argument("--run", dest="run_ids", action="append", default=[], metavar="RUN_ID", help="a run id")
    p.add_argument("--baseline", dest="baselines", action="append", default=[], metavar="NAME")
    p.add_argument("--dataset", dest="datasets", action="append", default=[], metavar="NAME")
    p.add_argument(
        "--protocol",
        dest="protocols",
        action="append",
        default=[],
        metavar="NAME",
        help="runs on pair sets of this protocol (`forestbench protocols` lists them)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing BUNDLE.zip")
    p.set_defaults(func=_bundle)


def _bundle(args) -> int:
    # deferred: the leaderboard loads pandas and pyarrow, kept out of `forestbench --help`
    from ..leaderboard.bundle import RunFilter, write_bundle

    runs = RunFilter(tuple(args.run_ids), tuple(args.baselines), tuple(args.datasets), tuple(args.protocols))
    info = write_bundle([Path(d) for d in args.results_dirs], Path(args.out), runs, overwrite=args.overwrite)
    print(f"bundle {info.path}: {len(info.run_ids)} runs, {len(info.manifest['files'])} files")
    return 0
