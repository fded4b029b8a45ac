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


def _check_weights_dir(args) -> None:
    """A --weights-dir that does not exist is an error naming it, before any work (every command)."""
    if getattr(args, "weights_dir", None) is not None:
        from ..baselines.weights import resolve_weights_dir

        resolve_weights_dir(args.weights_dir)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.DEBUG if args.verbose else logging.WARNING if args.quiet else logging.INFO
    logging.basicConfig(level=level, format="%(levelname).1s %(name)s: %(message)s", stream=sys.stderr)
    try:
        _check_weights_dir(args)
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
