"""Every flag of every command fed a wrong type, zero, a negative, an empty or a huge value.

The walk covers the whole parser tree (`forestbench --help` and below), so a command added later is
fuzzed too. Two levels:

* parsing, for every (sub)command: each flag that takes a number states its range (cli/args.py), and
  each bad value is either accepted by that range or a usage error (exit 2) naming the flag;
* running, for the commands of RUNNABLE on tiny real inputs: every value the parser accepts (the
  ends of each range, an empty and a nonsense string for text flags) ends with exit 0, or exit 1 and
  one line "forestbench: error: ...", never a traceback.
"""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from forestbench.cli import _subparsers, build_parser, main
from forestbench.cli.args import INT_MAX, FloatRange, IntRange

#: what each number flag is fed at parse time: wrong type, empty, zero, negative, huge, not finite
BAD_NUMBERS = ("abc", "", "0", "-1", "1e30", str(10**20), "nan")
#: what each text flag (and positional) is fed when its command runs: empty, nonsense, an existing
#: file where a folder may be meant and an existing folder where a file may be meant (test_accepted_values
#: makes both in its folder, the working directory of the run)
BAD_TEXT = ("", "zzz", "a_file", "a_folder")


ROOT = build_parser()  # argparse keeps no state between parses: one tree serves every case


def _leaves():
    """(command words, parser) of every parser that runs a command (has no subcommands)."""
    root = ROOT
    out = []

    def walk(parser, words):
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs:
            out.append((tuple(words), parser))
        for action in subs:
            for name, sub in action.choices.items():
                walk(sub, [*words, name])

    walk(root, [])
    return out


LEAVES = _leaves()
LOG_FLAGS = {"-h", "--help", "-v", "--verbose", "-q", "--quiet"}


def _flags(parser):
    """The flags of a parser that take a value (the log flags and --help apart)."""
    return [
        a
        for a in parser._actions
        if a.option_strings
        and not set(a.option_strings) & LOG_FLAGS
        and a.nargs != 0
        and not isinstance(a, argparse._VersionAction)
    ]


def _required_argv(parser) -> list[str]:
    """Placeholder values for a parser's positionals, required flags and required exclusive groups."""
    argv = []
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction) or a.option_strings and not a.required:
            continue
        value = a.choices[0] if a.choices else "x"
        argv += ([a.option_strings[0]] if a.option_strings else []) + [str(value)]
    for group in parser._mutually_exclusive_groups:
        if group.required:
            a = group._group_actions[0]
            argv += [a.option_strings[0], "x"]
    return argv


def test_the_walk_reaches_every_command():
    commands = {" ".join(words) for words, _ in LEAVES}
    assert {
        "run",
        "vo run",
        "vo eval",
        "vo bench",
        "data info",
        "data build tartanair",
        "leaderboard build",
    } <= (commands)
    assert {"train forestvo", "demo", "data synth", "baselines", "weights fetch"} <= commands
    assert len(LEAVES) == len({id(p) for _, p in LEAVES})


def test_every_number_flag_states_its_range():
    """A flag with type=int or type=float takes 0, negatives and 10**20: it must say what it accepts."""
    root = ROOT
    bare = [
        f"{p.prog} {a.option_strings[0] if a.option_strings else a.dest}"
        for p in [root, *_subparsers(root)]
        for a in p._actions
        if a.type in (int, float)
    ]
    assert not bare, f"use forestbench.cli.args.IntRange / FloatRange for: {bare}"


@pytest.mark.parametrize("words, parser", LEAVES, ids=[" ".join(w) or "forestbench" for w, _ in LEAVES])
def test_bad_numbers_are_usage_errors_naming_the_flag(words, parser, capsys):
    base = [*words, *_required_argv(parser)]
    for action in _flags(parser):
        if not isinstance(action.type, (IntRange, FloatRange)):
            continue
        flag = action.option_strings[0]
        for value in BAD_NUMBERS:
            try:
                action.type(value)
                accepted = True
            except argparse.ArgumentTypeError:
                accepted = False
            if accepted:
                ROOT.parse_args([*base, flag, value])
                continue
            with pytest.raises(SystemExit) as exc:
                ROOT.parse_args([*base, flag, value])
            err = capsys.readouterr().err
            assert exc.value.code == 2, (flag, value)
            assert f"argument {flag}" in err and "expected" in err and f"usage: {parser.prog}" in err, err


def test_ranges_refuse_the_issue_cases():
    p = ROOT
    for argv in (
        ["run", "--pairset", "p.h5", "--baseline", "sift-nn", "--out", "r", "--max-keypoints", "0"],
        ["run", "--pairset", "p.h5", "--baseline", "sift-nn", "--out", "r", "--pair-stride", "0"],
        ["vo", "run", "--sequence", "s", "--method", "geometric", "--out", "e.txt", "--ransac-th", "-1"],
        ["data", "synth", "out", "--width", "0"],
    ):
        with pytest.raises(SystemExit) as exc:
            p.parse_args(argv)
        assert exc.value.code == 2


# -- running ------------------------------------------------------------------------------------------
def _range_ends(t) -> list[str]:
    """The smallest and largest values a range type accepts (the largest only where it is not INT_MAX:
    a budget of 2**31 - 1 keypoints is legal but makes no test input)."""
    if isinstance(t, IntRange):
        return [str(t.lo)] + ([str(t.hi)] if t.hi != INT_MAX else [])
    low = t.lo + 1e-6 if t.lo_open else t.lo
    return [repr(low)] + ([repr(t.hi)] if np.isfinite(t.hi) else [])


def _values(action) -> list[str]:
    if action.choices:
        return []  # argparse refuses anything else
    if isinstance(action.type, (IntRange, FloatRange)):
        return _range_ends(action.type)
    return list(BAD_TEXT)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """Tiny real inputs: a 3-frame synthetic sequence (96x72), its pair set, GT/EST pose files, a
    results folder with one run, a run matrix and a VO matrix."""
    from forestbench.loaders.synthetic import generate

    from helpers import build_synth_pairset

    root = tmp_path_factory.mktemp("fuzz")
    ps = build_synth_pairset(root / "ps", frames=3, dynamic=False)
    seq = generate(root / "seq", sequences=1, frames=3, width=96, height=72, progress=False)[0]
    gt = seq / "pose_left.txt"
    (root / "matrix.toml").write_text(
        f'[matrix]\npairsets = ["{ps}"]\nbaselines = ["orb-nn"]\n'
        'max_keypoints = [64]\nestimators = ["poselib"]\n'
    )
    (root / "vo.toml").write_text(
        '[bench]\nmax_frames = 3\n[[method]]\nname = "orb"\nmethod = "geometric"\nbaseline = "orb-nn"\n'
        f'set = {{ max_keypoints = 64 }}\n[[sequence]]\nname = "s"\npath = "{seq}"\n'
    )
    assert main(["-q", "run", "--pairset", str(ps), "--baseline", "orb-nn", "--max-keypoints", "64",
                 "--out", str(root / "results"), "--no-progress"]) == 0  # fmt: skip
    return {"root": root, "ps": ps, "seq": seq, "gt": gt}


def _runnable(i, tmp) -> dict:
    """Commands run by the fuzz, each with arguments that succeed, on the inputs of ``inputs``."""
    out = str(tmp / "out")
    return {
        "run": ["run", "--pairset", str(i["ps"]), "--baseline", "orb-nn", "--max-keypoints", "64",
                "--max-pairs", "1", "--out", out],
        "data info": ["data", "info", str(i["ps"])],
        "data build tartanair": ["data", "build", "tartanair", str(i["seq"]), "--out", str(tmp / "b.h5")],
        "data synth": ["data", "synth", out, "--frames", "2", "--width", "16", "--height", "16"],
        "vo eval": ["vo", "eval", str(i["gt"]), str(i["gt"])],
        "vo run": ["vo", "run", "--sequence", str(i["seq"]), "--method", "geometric", "--baseline", "orb-nn",
                   "--set", "max_keypoints=64", "--out", str(tmp / "est.txt")],
        "vo bench": ["vo", "bench", "--matrix", str(i["root"] / "vo.toml"), "--out", out],
        "leaderboard build": ["leaderboard", "build", str(i["root"] / "results"), "--out", out],
        "baselines": ["baselines"],
        "weights list": ["weights", "list", "--no-sha"],
    }  # fmt: skip


#: flags the run fuzz leaves out, and why
NOT_RUN = {
    "--threads": "its top (1024 threads on this machine's cores) is legal and only slow",
    "--workers": "as --threads",
    "--cpus-per-task": "as --threads (and --engine ray only)",
    "--address": "--engine ray only (tests/test_ray_connect.py)",
    "--connect-timeout": "--engine ray only",
    "--wait-nodes": "--engine ray only",
    "--shard-pairs": "--engine ray only",
    "--gpus-per-task": "--engine ray only",
    "--max-retries": "--engine ray only",
    "--frames": "data synth: its top renders for hours",
    "--sequences": "as --frames",
    "--width": "data synth: its top (8192 px) is legal and only slow",
    "--height": "as --width",
    "--colour-cost": "its top reads every pair of the set (the set has 2)",
}


RUN_COMMANDS = [
    "run", "data info", "data build tartanair", "data synth", "vo eval", "vo run", "vo bench",
    "leaderboard build", "baselines", "weights list",
]  # fmt: skip


@pytest.mark.slow
@pytest.mark.parametrize("command", RUN_COMMANDS)
def test_accepted_values_end_in_one_line(command, inputs, tmp_path, capsys, restore_process, monkeypatch):
    """Each case changes one value of a command line that succeeds (its positionals are given first,
    right after the command's words), run in an empty folder holding a_file and a_folder/."""
    argv = _runnable(inputs, tmp_path)[command]
    work = tmp_path / "cwd"
    (work / "a_folder").mkdir(parents=True)
    (work / "a_file").write_text("x")
    monkeypatch.chdir(work)
    words = command.split()
    parser = dict((" ".join(w), p) for w, p in LEAVES)[command]
    overwrite = (
        ["--overwrite"] if "--overwrite" in {s for a in parser._actions for s in a.option_strings} else []
    )
    cases = [(a.option_strings[0], v) for a in _flags(parser) if a.option_strings[0] not in NOT_RUN
             for v in _values(a)]  # fmt: skip
    n_positionals = len([a for a in parser._actions if not a.option_strings])
    cases += [(len(words) + k, v) for k in range(n_positionals) for v in BAD_TEXT]
    assert main(["-q", *argv, *overwrite]) == 0, "the unchanged command line must succeed"
    failures = []
    for where, value in cases:
        case = _with(argv, where, value) + overwrite
        capsys.readouterr()
        try:
            rc = main(["-q", *case])
        except SystemExit as exc:  # a usage error: argparse's own message
            rc = exc.code
        except Exception as exc:  # what the fuzz looks for
            failures.append(f"{' '.join(case)}: {type(exc).__name__}: {exc}")
            continue
        err = capsys.readouterr().err.strip().splitlines()
        if rc == 1 and not (len(err) == 1 and err[0].startswith("forestbench: error: ")):
            failures.append(f"{' '.join(case)}: exit 1 with {err}")
        elif rc not in (0, 1, 2):
            failures.append(f"{' '.join(case)}: exit {rc}")
    assert not failures, "\n".join(failures)


def _with(argv: list[str], where: str | int, value: str) -> list[str]:
    """``argv`` with a flag's value replaced (or ``flag value`` added), or the word at an index."""
    argv = list(argv)
    if isinstance(where, int):
        argv[where] = value
    elif where in argv:
        argv[argv.index(where) + 1] = value
    else:
        argv += [where, value]
    return argv
