"""The command line as people type it: no prefix abbreviations, -q/-v on either side of the
subcommand, "did you mean" for unknown names and keys, no leftover no-op flags."""

from __future__ import annotations

import argparse

import pytest

from forestbench.cli import _subparsers, build_parser
from forestbench.core.errors import ConfigError, InputError, did_you_mean

RUN = ["run", "--pairset", "p.h5", "--baseline", "sift-nn", "--out", "r"]


def _every_parser():
    root = build_parser()
    return [root, *_subparsers(root)]


def test_every_parser_refuses_abbreviations():
    parsers = _every_parser()
    assert len(parsers) > 15 and all(not p.allow_abbrev for p in parsers)


@pytest.mark.parametrize(
    "argv",
    [
        RUN + ["--max-keypoint", "512"],  # was silently taken as --max-keypoints
        ["vo", "eval", "gt.txt", "est.txt", "--sca"],
        ["data", "info", "p.h5", "--pair"],
    ],
)
def test_a_prefix_of_a_flag_is_an_error(argv, capsys):
    with pytest.raises(SystemExit) as info:
        build_parser().parse_args(argv)
    assert info.value.code == 2
    assert "unrecognized arguments" in capsys.readouterr().err


def test_an_exact_flag_still_parses():
    assert build_parser().parse_args(RUN + ["--max-keypoints", "512"]).max_keypoints == 512


@pytest.mark.parametrize(
    "argv, verbose, quiet",
    [
        (RUN, False, False),
        (["-q"] + RUN, False, True),
        (RUN + ["-q"], False, True),
        (["-v"] + RUN, True, False),
        (RUN + ["--verbose"], True, False),
        (["vo", "eval", "gt.txt", "est.txt", "-q"], False, True),
        (["-v", "vo", "eval", "gt.txt", "est.txt"], True, False),
    ],
)
def test_log_flags_before_or_after_the_subcommand(argv, verbose, quiet):
    args = build_parser().parse_args(argv)
    assert (args.verbose, args.quiet) == (verbose, quiet)


def test_every_subcommand_accepts_the_log_flags():
    for p in _every_parser():
        flags = {s for a in p._actions for s in a.option_strings}
        assert {"-q", "-v", "--quiet", "--verbose"} <= flags, p.prog


def test_strict_timing_is_gone(capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args(RUN + ["--strict-timing"])
    assert "unrecognized arguments: --strict-timing" in capsys.readouterr().err


def test_did_you_mean():
    assert did_you_mean("sift-n", ["sift-nn", "orb-nn"]) == " (did you mean 'sift-nn'?)"
    assert did_you_mean("zzz", ["sift-nn", "orb-nn"]) == ""
    assert (
        did_you_mean(["max_keypoint", "zzz"], ["max_keypoints", "seed"])
        == " (did you mean 'max_keypoints' for 'max_keypoint'?)"
    )


def test_unknown_baseline_and_config_keys_suggest_the_close_one(tmp_path):
    from forestbench.baselines import REGISTRY, get_baseline
    from forestbench.run import validate_matrix

    with pytest.raises(
        ConfigError, match=r"unknown baseline 'aliked-n' \(did you mean 'aliked-nn'\?\); valid: "
    ):
        REGISTRY.entry("aliked-n")
    with pytest.raises(
        ConfigError, match=r"unknown config key 'max_keypoint' \(did you mean 'max_keypoints'\?\)"
    ):
        get_baseline("sift-nn", max_keypoint=5)
    with pytest.raises(
        InputError,
        match=r"unknown keys \['baseline'\] \(did you mean 'baselines' for 'baseline'\?\)|"
        r"unknown keys \['baseline'\] \(did you mean 'baselines'\?\)",
    ):
        validate_matrix({"matrix": {"pairsets": ["a.h5"], "baseline": ["sift-nn"]}}, tmp_path / "m.toml")


def test_vo_matrix_keys_suggest_too(tmp_path):
    from forestbench.vo.bench import load_matrix

    path = tmp_path / "vo.toml"
    path.write_text(
        '[[method]]\nname = "a"\nmethod = "geometric"\nbaseline = "orb-nn"\n'
        '[[sequence]]\nname = "s"\npaht = "x"\n'
    )
    with pytest.raises(InputError, match=r"unknown keys \['paht'\] \(did you mean 'path'\?\)"):
        load_matrix(path)


def test_parser_class_is_what_subparsers_use():
    for p in _every_parser():
        assert isinstance(p, argparse.ArgumentParser) and type(p).__name__ == "Parser"


@pytest.mark.parametrize(
    "argv, usage",
    [
        (RUN + ["--max-keypoint", "512"], "usage: forestbench run "),
        (["vo", "eval", "gt.txt", "est.txt", "--sca"], "usage: forestbench vo eval "),
        (
            ["data", "build", "tartanair", "root", "--out", "p.h5", "--strid", "2"],
            "usage: forestbench data build ",
        ),
    ],
)
def test_a_typo_in_a_subcommand_flag_prints_that_subcommands_usage(argv, usage, capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args(argv)
    err = capsys.readouterr().err
    assert err.startswith(usage) and "unrecognized arguments:" in err, err


#: every command that runs long (a model over frames, a build over a dataset, a site with plots)
LONG_COMMANDS = (
    "run",
    "data build tartanair",
    "data build finnforest",
    "data synth",
    "data info",
    "vo run",
    "vo bench",
    "train forestvo",
    "train forestglue",
    "train forestglue-refine",
    "leaderboard build",
    "demo",
    "reproduce paper",
)


@pytest.mark.parametrize("command", LONG_COMMANDS)
def test_every_long_command_takes_threads_and_no_progress(command):
    argv = command.split()
    parser = build_parser()
    for word in argv:  # down the tree to the command's parser
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        parser = sub.choices[word]
    flags = {s for a in parser._actions for s in a.option_strings}
    assert {"--threads", "--no-progress"} <= flags, command


def test_threads_help_says_where_the_count_is_recorded():
    """vo run writes no runs.parquet; its --threads help must not say so (vo bench and run do write one)."""
    helps = {}
    for p in _every_parser():
        for a in p._actions:
            if "--threads" in a.option_strings:
                helps[p.prog] = a.help
    assert (
        "runs.parquet" not in helps["forestbench vo run"] and "EST_timing.json" in helps["forestbench vo run"]
    )
    assert "recorded in runs.parquet" in helps["forestbench vo bench"]
    assert "recorded in runs.parquet" in helps["forestbench run"]


@pytest.fixture(scope="module")
def tiny_pairset(tmp_path_factory):
    from helpers import build_synth_pairset

    return build_synth_pairset(tmp_path_factory.mktemp("habits"), frames=3, dynamic=False)


SUMMARY_HEADER = (
    "run",
    "baseline",
    "pair set",
    "budget",
    "estimator",
    "pairs",
    "pose_auc@5deg",
    "pose_auc@10deg",
    "pose_auc@20deg",
    "mean_n_kpts",
    "mean_n_matches",
    "inlier_pct",
    "median_time_per_pair_ms",
)


def test_a_matrix_prints_the_summary_table_a_single_run_prints(tiny_pairset, tmp_path, capsys):
    """One header, then a row per run with the run id, what ran and the "all" group's values."""
    from forestbench.cli import main

    (tmp_path / "m.toml").write_text(
        f'[matrix]\npairsets = ["{tiny_pairset}"]\nbaselines = ["orb-nn", "sift-nn"]\n'
        'max_keypoints = [64]\nestimators = ["poselib"]\n'
    )
    assert main(["-q", "run", "--matrix", str(tmp_path / "m.toml"), "--out", str(tmp_path / "r")]) == 0
    lines = capsys.readouterr().out.splitlines()
    header = next(i for i, line in enumerate(lines) if line.split() and line.split()[0] == "run")
    assert tuple(lines[header].replace("pair set", "pair_set").split()) == tuple(
        h.replace("pair set", "pair_set") for h in SUMMARY_HEADER
    )
    rows = [line.split() for line in lines[header + 1 :]]
    assert [r[1] for r in rows] == ["orb-nn", "sift-nn"] and all(r[2] == tiny_pairset.name for r in rows)
    assert all(r[3:6] == ["64", "poselib", "2"] for r in rows) and all(
        len(r) == len(SUMMARY_HEADER) for r in rows
    )
    single = ["-q", "run", "--pairset", str(tiny_pairset), "--baseline", "orb-nn", "--max-keypoints", "64"]
    assert main([*single, "--out", str(tmp_path / "r")]) == 0  # the matrix's run, reused
    out = capsys.readouterr().out.splitlines()
    assert out[1] == lines[header] and out[2] == lines[header + 1], (out, lines)


def test_minus_q_turns_the_progress_bars_off(tiny_pairset, tmp_path, capsys):
    from forestbench.cli import main

    argv = ["-q", "run", "--pairset", str(tiny_pairset), "--baseline", "orb-nn", "--max-keypoints", "32"]
    assert main([*argv, "--out", str(tmp_path / "r")]) == 0
    assert capsys.readouterr().err == ""
