"""FinnForest reader on tiny sequences built here (no real sample is available)."""

from __future__ import annotations

import numpy as np
import pytest

from forestbench.core.errors import ConfigError, ForestbenchError, InputError
from forestbench.loaders.finnforest import (
    build_finnforest_pairset,
    read_gt_file,
    read_sequence,
    read_stereo_yaml,
)
from forestbench.loaders.pairset import PairSet

from helpers import make_finnforest_seq

K_EXPECTED = np.array([[50.0, 0, 31.5], [0, 51.0, 23.5], [0, 0, 1]])


def test_read_sequence_left_and_right(tmp_path):
    seq = make_finnforest_seq(tmp_path / "S01_13Hz", n=4)
    t = read_sequence(seq)
    assert t.name == "S01_13Hz" and len(t) == 4 and t.depth_paths is None and t.size_wh == (64, 48)
    np.testing.assert_allclose(t.K, K_EXPECTED)
    np.testing.assert_allclose(t.T_c2w[2, :3, 3], [0, 0, 1.0])
    assert t.frame_name(1) == "S01_13Hz/000001" and len(t.image_right_paths) == 4
    np.testing.assert_allclose(t.timestamps, np.arange(4) / 13, atol=1e-6)
    r = read_sequence(seq, camera="right")
    # Baseline 200 mm in the YAML -> 0.2 m; the right camera sits at +x of the left one.
    np.testing.assert_allclose(r.T_c2w[0, :3, 3], [0.2, 0, 0])
    assert r.image_paths[0].parent.name.startswith("images_cam3_")


def test_build_finnforest_pairset(tmp_path):
    root = tmp_path / "finn"
    make_finnforest_seq(root / "S01_13Hz", n=4)
    make_finnforest_seq(root / "W07_10Hz", n=3, sep=" ")
    out = build_finnforest_pairset(root, tmp_path / "ff.h5", sequences=["W07_10Hz"], progress=False)
    with PairSet.open(out) as ps:
        assert ps.dataset == "finnforest" and len(ps) == 2 and not ps.has_depth
        assert np.isnan(ps.overlap).all() and ps[0].depth0 is None
        np.testing.assert_allclose(ps[0].T_0to1[:3, 3], [0, 0, -0.5])
        assert ps.view(0).image_right.shape == (48, 64, 3)
        with pytest.raises(ForestbenchError, match="no depth"):
            ps.label(0, np.zeros((1, 2)), np.zeros((1, 2)))
    with pytest.raises(InputError, match=r"not found \(available: \['S01_13Hz', 'W07_10Hz'\]\)"):
        build_finnforest_pairset(root, tmp_path / "x.h5", sequences=["S02_13Hz"], progress=False)


def test_min_overlap_needs_depth(tmp_path):
    from forestbench.loaders import build_pairset

    t = read_sequence(make_finnforest_seq(tmp_path / "S01_13Hz", n=2))
    with pytest.raises(ConfigError, match="needs depth"):
        build_pairset(
            [t], tmp_path / "o.h5", dataset="finnforest", source_root=tmp_path, config={}, min_overlap=0.5
        )


def test_yaml_variants(tmp_path):
    plain = (
        "cameraMatrix1:\n  rows: 3\n  cols: 3\n  data: [50, 0, 31.5, 0, 51, 23.5, 0, 0, 1]\nbaseline: 0.2\n"
    )
    (tmp_path / "a.yaml").write_text(plain)
    c = read_stereo_yaml(tmp_path / "a.yaml")
    np.testing.assert_allclose(c["K_left"], K_EXPECTED)
    assert c["K_right"] is None and c["baseline_m"] == pytest.approx(0.2)
    # MATLAB's IntrinsicMatrix is K transposed; nested keys are searched too.
    matlab = "stereo:\n  IntrinsicMatrix1: [[50, 0, 0], [0, 51, 0], [31.5, 23.5, 1]]\n"
    (tmp_path / "b.yaml").write_text(matlab)
    np.testing.assert_allclose(read_stereo_yaml(tmp_path / "b.yaml")["K_left"], K_EXPECTED)
    proj = (
        "%YAML:1.0\nP1: !!opencv-matrix\n  rows: 3\n  cols: 4\n  dt: d\n"
        "  data: [50, 0, 31.5, 0, 0, 51, 23.5, 0, 0, 0, 1, 0]\n"
        "P2: !!opencv-matrix\n  rows: 3\n  cols: 4\n  dt: d\n"
        "  data: [50, 0, 31.5, -10, 0, 51, 23.5, 0, 0, 0, 1, 0]\n"
    )
    (tmp_path / "c.yaml").write_text(proj)
    c = read_stereo_yaml(tmp_path / "c.yaml")
    np.testing.assert_allclose(c["K_left"], K_EXPECTED)
    assert c["baseline_m"] == pytest.approx(0.2)


@pytest.mark.parametrize(
    "text,match",
    [
        ("K1: [1, 2\n  : nope: [\n", "unreadable YAML"),
        ("foo: 1\nbar: [1, 2]\n", "no left-camera intrinsics"),
        ("K1: [1, 2, 3, 4]\n", "expected a 3x3"),
        ("K1: [[1, 0, 3], [0, 1, 2], [5, 5, 5]]\n", "not an intrinsic matrix"),
    ],
)
def test_unreadable_yaml(tmp_path, text, match):
    seq = make_finnforest_seq(tmp_path / "S01_13Hz", n=2, yaml_text=text)
    with pytest.raises(InputError, match=match) as ei:
        read_sequence(seq)
    assert "stereoParam_cam23.YAML" in str(ei.value)


def test_gt_errors(tmp_path):
    seq = make_finnforest_seq(tmp_path / "S01_13Hz", n=3)
    gt = seq / "GT_S01.txt"
    lines = gt.read_text().splitlines()
    gt.write_text("\n".join(lines[:2]) + "\n")
    with pytest.raises(InputError, match="2 ground-truth lines but 3 images"):
        read_sequence(seq)
    gt.write_text(lines[0] + "\n1 2 3\n")
    with pytest.raises(InputError, match="line 2.*expected 12 columns"):
        read_gt_file(gt)
    gt.write_text(lines[0].replace("0.000000", "nan", 1) + "\n")
    with pytest.raises(InputError, match="line 1.*NaN"):
        read_gt_file(gt)
    gt.write_text("\t".join(["2"] * 12) + "\n")
    with pytest.raises(InputError, match="not a rotation"):
        read_gt_file(gt)
    (seq / "stereoParam_cam23.YAML").unlink()
    with pytest.raises(InputError, match="stereo calibration YAML missing"):
        read_sequence(seq)


def test_timestamps(tmp_path):
    """timestampSecNanoSec_XX.txt (sec nsec) first; times_XX.txt when it is absent; bad lines are errors."""
    from forestbench.loaders.finnforest import read_times

    seq = make_finnforest_seq(tmp_path / "S01_13Hz", n=3)
    ns = seq / "timestampSecNanoSec_S01.txt"
    ns.write_text("1600000000 500000000\n1600000000 576923077\n1600000000 653846154\n")
    assert read_times(seq, 3)[0] == pytest.approx(
        1.6e9 + 0.5
    )  # the dataset's own clock wins over times_XX.txt
    ns.unlink()
    (seq / "times_S01.txt").unlink()
    assert read_sequence(seq).timestamps is None
    ns = seq / "timestampSecNanoSec_S01.txt"
    ns.write_text("1600000000 500000000\n1600000000 576923077\n1600000000 653846154\n")
    np.testing.assert_allclose(read_times(seq, 3) - 1.6e9, [0.5, 0.576923077, 0.653846154], atol=1e-6)
    ns.write_text("1600000000 500000000\n1600000000 400000000\n1600000000 653846154\n")
    with pytest.raises(InputError, match=r"timestampSecNanoSec_S01.txt, line 2: .* not after"):
        read_sequence(seq)
    ns.write_text("1600000000 x\n")
    with pytest.raises(InputError, match=r"line 1: expected 2 numbers"):
        read_sequence(seq)
    ns.write_text("1 0\n2 0\n3 0\n4 0\n")
    with pytest.raises(InputError, match=r"line 4: 4 timestamps for 3 images"):
        read_sequence(seq)
