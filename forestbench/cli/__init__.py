"""The ``forestbench`` command line.

Each command group lives in its own module of this package and exposes
``register(subparsers)``; handlers import heavy libraries lazily so that
``forestbench --help`` and ``forestbench baselines`` stay fast. Errors that a
user can cause (ForestbenchError) print as one line and exit with code 1.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from ..errors import ForestbenchError

# Command groups in the order --help lists them.
GROUPS = ("data", "baselines", "weights", "run", "leaderboard", "vo", "train", "demo")


def build_parser() -> argparse.ArgumentParser:
    from .. import __version__

    parser = argparse.ArgumentParser(
        prog="forestbench",
        description=(
            "Benchmark feature matching and visual odometry in forests.\n"
            "Typical flow: `data synth|build` -> `run` -> `leaderboard build`; `vo run|eval|bench` for VO."
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"forestbench {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    parser.add_argument("-q", "--quiet", action="store_true", help="warnings and errors only")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in GROUPS:
        importlib.import_module(f"{__name__}.{name}").register(sub)
    return parser


class OwnInfoOnly(logging.Filter):
    """Below WARNING, only forestbench's own records: third-party INFO lines (numexpr's thread
    count, evo's "Trajectory saved") are not the user's business; --verbose shows everything."""

    def filter(self, record: logging.LogRecord) -> bool:
        return record.levelno >= logging.WARNING or record.name == "forestbench" or record.name.startswith(
            "forestbench.")


def configure_logging(verbose: bool = False, quiet: bool = False) -> None:
    """The CLI's logging: one letter, the logger, the message, on stderr (a no-op when logging is set up already)."""
    level = logging.DEBUG if verbose else logging.WARNING if quiet else logging.INFO
    handler = logging.StreamHandler(sys.stderr)
    if not verbose:
        handler.addFilter(OwnInfoOnly())
    logging.basicConfig(level=level, format="%(levelname).1s %(name)s: %(message)s", handlers=[handler])


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    configure_logging(args.verbose, args.quiet)
    try:
        rc = args.func(args)
    except ForestbenchError as exc:
        print(f"forestbench: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("forestbench: interrupted; finished work is kept and a rerun resumes", file=sys.stderr)
        return 130
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
