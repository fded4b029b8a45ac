"""`forestbench data ...` end to end through the CLI entry point."""

from __future__ import annotations

import json

import numpy as np

from forestbench.cli import main

from helpers import make_finnforest_seq, make_tartanair_traj


def test_build_info_and_errors(tmp_path, capsys):
    root = make_tartanair_traj(tmp_path / "ds" / "forest" / "Easy" / "P000", n=3).parents[2]
    out = tmp_path / "ps.h5"
    assert main(["-q", "data", "build", "tartanair", str(root), "--out", str(out), "--scene", "forest"]) == 0
    text = capsys.readouterr().out
    assert "pairs           2" in text and "config_hash" in text
    assert main(["data", "info", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["frames"] == 3 and info["pairs"] == 2 and info["schema_version"] == 1
    assert info["source_root"] == str(root.resolve()) and info["dataset"] == "tartanair"
    # An existing output is refused with one line and exit code 1.
    assert main(["-q", "data", "build", "tartanair", str(root), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "exists; pass --overwrite" in err and len(err.strip().splitlines()) == 1
    assert (
        main(
            [
                "-q",
                "data",
                "build",
                "tartanair",
                str(root),
                "--out",
                str(out),
                "--overwrite",
                "--stride",
                "2",
                "--depth-dtype",
                "float32",
            ]
        )
        == 0
    )
    capsys.readouterr()
    assert main(["data", "info", str(out), "--json", "--verify"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["pairs"] == 1 and info["depth_dtype"] == "float32"
    (root / "forest/Easy/P000/pose_left.txt").write_text("1 2 3\n")
    assert main(["-q", "data", "build", "tartanair", str(root), "--out", str(tmp_path / "b.h5")]) == 1
    assert "line 1" in capsys.readouterr().err


def test_build_finnforest_cli(tmp_path, capsys):
    seq = make_finnforest_seq(tmp_path / "S01_13Hz", n=3)
    out = tmp_path / "ff.h5"
    assert (
        main(
            ["-q", "data", "build", "finnforest", str(tmp_path), "--out", str(out), "--sequence", "S01_13Hz"]
        )
        == 0
    )
    assert "n/a (no depth)" in capsys.readouterr().out
    assert seq.is_dir()


def test_synth_then_build(tmp_path, capsys):
    synth = tmp_path / "synth"
    assert main(["-q", "data", "synth", str(synth), "--frames", "3", "--width", "96", "--height", "72"]) == 0
    capsys.readouterr()
    out = tmp_path / "s.h5"
    assert main(["-q", "data", "build", "tartanair", str(synth), "--out", str(out)]) == 0
    from forestbench.loaders.pairset import PairSet

    with PairSet.open(out) as ps:
        assert len(ps) == 2 and ps.frame_names[0].endswith("/Easy/P000/000000")
        np.testing.assert_allclose(ps.K[0], [[48, 0, 48], [0, 48, 36], [0, 0, 1]])  # from synth.json
        assert ps.overlap[0] > 0.3
