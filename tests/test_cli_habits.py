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
