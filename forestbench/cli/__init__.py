"""The ``forestbench`` command line.

Each command group lives in its own module of this package and exposes
``register(subparsers)``. Project modules are imported at the top of each
command module; a module that loads a heavy library (torch, pandas, ...: the
HEAVY set of tests/test_imports.py) is imported inside its handler with a
``# deferred:`` comment, so that ``forestbench --help`` and ``forestbench
baselines`` load no model (numpy and the runner, VO and loader modules do load).
Errors that a user can cause (ForestbenchError) print as one line and exit with
code 1.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import signal
import sys
import traceback

from forestbench.core.errors import ForestbenchError

from .. import __version__
from ..baselines.weights import resolve_weights_dir
from ..core import stopping
from ..core.memory import tune_allocator

# Command groups in the order --help lists them.
GROUPS = (
    "data",
    "protocols",
    "baselines",
    "new_baseline",
    "weights",
    "run",
    "show",
    "leaderboard",
    "bundle",
    "reproduce",
    "vo",
    "train",
    "demo",
)


#: The namespace attribute naming the innermost (sub)command parser that read the arguments.
_PARSER_ATTR = "_forestbench_parser"


class Parser(argparse.ArgumentParser):
    """An ArgumentParser without prefix abbreviations (``--max-keypoint`` is an error, not
    ``--max-keypoints``); ``add_subparsers`` makes every subcommand's parser one too. An argument no
    parser knows is reported with the usage of the subcommand it was given to, not the top level's."""

    def __init__(self, *args, **kwargs):
        kwargs["allow_abbrev"] = False
        super().__init__(*args, **kwargs)

    def parse_known_args(self, args=None, namespace=None):
        namespace = argparse.Namespace() if namespace is None else namespace
        setattr(namespace, _PARSER_ATTR, self)  # a subcommand's parser, running inside, replaces it
        return super().parse_known_args(args, namespace)

    def parse_args(self, args=None, namespace=None):
        namespace, extras = self.parse_known_args(args, namespace)
        innermost = getattr(namespace, _PARSER_ATTR, self)
        delattr(namespace, _PARSER_ATTR)
        if extras:
            innermost.error(f"unrecognized arguments: {' '.join(extras)}")
        for action in innermost._actions:  # no value given on the command line is an empty string
            value = getattr(namespace, action.dest, None)
            if value != action.default and (value == "" or (isinstance(value, list) and "" in value)):
                name = action.option_strings[0] if action.option_strings else action.metavar or action.dest
                innermost.error(f"argument {name}: expected a value, got an empty string")
        return namespace


def _subparsers(parser: argparse.ArgumentParser):
    """Every parser below ``parser`` (subcommands, their subcommands, ...)."""
    for action in parser._actions:  # argparse keeps no public list of them
        if isinstance(action, argparse._SubParsersAction):
            for sub in dict.fromkeys(action.choices.values()):
                yield sub
                yield from _subparsers(sub)


def _add_log_flags(p: argparse.ArgumentParser, default) -> None:
    p.add_argument("-v", "--verbose", action="store_true", default=default, help="debug logging")
    p.add_argument("-q", "--quiet", action="store_true", default=default, help="warnings and errors only")


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="forestbench",
        description=(
            "Benchmark feature matching and visual odometry in forests.\n"
            "Typical flow: `data synth|build` -> `run` -> `leaderboard build`; `vo run|eval|bench` for VO."
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"forestbench {__version__}")
    _add_log_flags(parser, False)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in GROUPS:
        importlib.import_module(f"{__name__}.{name}").register(sub)
    for p in _subparsers(parser):  # -v/-q after the subcommand too; SUPPRESS keeps a value given before it
        _add_log_flags(p, argparse.SUPPRESS)
    return parser


class OwnInfoOnly(logging.Filter):
    """Below WARNING, only forestbench's own records: third-party INFO lines (numexpr's thread
    count, evo's "Trajectory saved") are not the user's business; --verbose shows everything."""

    def filter(self, record: logging.LogRecord) -> bool:
        return (
            record.levelno >= logging.WARNING
            or record.name == "forestbench"
            or record.name.startswith("forestbench.")
        )


def configure_logging(verbose: bool = False, quiet: bool = False) -> None:
    """The CLI's logging: one letter, the logger, the message, on stderr (a no-op when logging is set up
    already)."""
    level = logging.DEBUG if verbose else logging.WARNING if quiet else logging.INFO
    handler = logging.StreamHandler(sys.stderr)
    if not verbose:
        handler.addFilter(OwnInfoOnly())
    logging.basicConfig(level=level, format="%(levelname).1s %(name)s: %(message)s", handlers=[handler])


def _check_weights_dir(args) -> None:
    """A --weights-dir that does not exist is an error naming it, before any work (every command)."""
    if getattr(args, "weights_dir", None) is not None:
        resolve_weights_dir(args.weights_dir)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    configure_logging(args.verbose, args.quiet)
    if args.quiet and hasattr(args, "no_progress"):  # -q: warnings and errors only, so no progress bars
        args.no_progress = True
    stopping.install()  # SIGTERM as Ctrl-C: an export stops once the item in flight is stored
    try:
        tune_allocator()  # before any model runs: glibc keeps freed buffers (forestbench/core/memory.py)
        _check_weights_dir(args)
        rc = args.func(args)
    except ForestbenchError as exc:
        if args.verbose and exc.__cause__ is not None:  # e.g. the traceback of an outside baseline's error
            traceback.print_exception(exc.__cause__)
        print(f"forestbench: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as exc:
        stopped = exc if isinstance(exc, stopping.Stopped) else stopping.Stopped(signal.SIGINT)
        after = f" after storing {stopped.where}" if stopped.where else ""
        note = getattr(args, "stop_note", "")
        print(
            f"forestbench: stopped by {signal.Signals(stopped.signum).name}{after}"
            + (f"; {note}" if note else ""),
            file=sys.stderr,
        )
        return stopped.exit_code
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
