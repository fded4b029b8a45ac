"""TartanAir reader: layouts, poses, depth and every bad input of issue 2 section 7."""

from __future__ import annotations

import numpy as np
import pytest

from forestbench.core.conventions import ned_to_cv, pose7_to_T
from forestbench.core.errors import InputError
from forestbench.loaders.frames import read_depth, read_image, read_pose_file
from forestbench.loaders.tartanair import find_trajectories, read_trajectory

from helpers import make_tartanair_traj


def test_read_trajectory_fields(tmp_path):
    root = make_tartanair_traj(tmp_path / "forest" / "Easy" / "P001", n=3, right=True)
    t = read_trajectory(root)
    assert t.name == "forest/Easy/P001" and len(t) == 3 and t.size_wh == (64, 48)
    assert t.frame_name(2) == "forest/Easy/P001/000002"
    assert t.T_c2w.shape == (3, 4, 4) and t.T_c2w.dtype == np.float64
    np.testing.assert_allclose(t.T_c2w, ned_to_cv(t.T_c2w_ned))
    # Flying along NED x (north) is flying along OpenCV z (forward) for an unrotated camera.
    np.testing.assert_allclose(t.T_c2w[1, :3, 3], [0, 0, 0.1], atol=1e-9)
    assert [p.name for p in t.image_right_paths] == [
        "000000_right.png",
        "000001_right.png",
        "000002_right.png",
    ]
    r = read_trajectory(root, camera="right")
    assert r.camera == "right" and r.image_paths[0].name == "000000_right.png" and r.depth_paths is None
    np.testing.assert_allclose(r.T_c2w[0, :3, 3], [0.25, 0, 0])  # NED east = OpenCV x


def test_find_trajectories_layouts(tmp_path):
    for rel in ["gascola/Easy/P000", "gascola/Easy/P002", "gascola/Hard/P005", "winter/winter/Hard/P009"]:
        make_tartanair_traj(tmp_path / "root" / rel, n=2)
    (tmp_path / "root" / "README.txt").write_text("not a trajectory")
    names = [p.relative_to(tmp_path / "root").as_posix() for p in find_trajectories(tmp_path / "root")]
    assert names == ["gascola/Easy/P000", "gascola/Easy/P002", "gascola/Hard/P005", "winter/winter/Hard/P009"]
    assert read_trajectory(tmp_path / "root/winter/winter/Hard/P009").name == "winter/Hard/P009"
    sel = find_trajectories(tmp_path / "root", ["gascola/easy", "winter/Hard/P009"])
    assert [p.name for p in sel] == ["P000", "P002", "P009"]
    env = find_trajectories(tmp_path / "root/gascola")
    assert [read_trajectory(p).name for p in env] == [
        "gascola/Easy/P000",
        "gascola/Easy/P002",
        "gascola/Hard/P005",
    ]
    single = find_trajectories(tmp_path / "root/gascola/Hard/P005")
    assert single == [tmp_path / "root/gascola/Hard/P005"]
    with pytest.raises(InputError, match="matches no trajectory"):
        find_trajectories(tmp_path / "root", ["seasonsforest"])
    with pytest.raises(InputError, match="no TartanAir trajectory"):
        find_trajectories(tmp_path / "root" / "gascola" / "Easy" / "P000" / "image_left")


def test_read_depth_masks_invalid(tmp_path):
    d = np.array([[1.0, 0.0, -1.0], [np.inf, 1e4, 999.0]], np.float32)
    np.save(tmp_path / "d.npy", d)
    out = read_depth(tmp_path / "d.npy")
    assert out.dtype == np.float32
    np.testing.assert_array_equal(np.isnan(out), [[False, True, True], [True, True, False]])


def test_pose_file_ok(tmp_path):
    p = tmp_path / "pose.txt"
    p.write_text("# comment\n1 2 3 0 0 0 1\n\n4 5 6 0 0 1 0\n")
    np.testing.assert_allclose(read_pose_file(p), [[1, 2, 3, 0, 0, 0, 1], [4, 5, 6, 0, 0, 1, 0]])
    np.testing.assert_allclose(pose7_to_T(read_pose_file(p))[1, :3, :3], np.diag([-1, -1, 1]), atol=1e-12)


@pytest.mark.parametrize(
    "text,match,line",
    [
        ("1 2 3 0 0 0 1\n1 2 3 0 0 1\n", "expected 7 columns.*found 6", 2),
        ("1 2 3 0 0 0 1 9\n", "found 8", 1),
        ("1 2 3 0 0 0 1\n1 nan 3 0 0 0 1\n", "NaN", 2),
        ("1 2 x 0 0 0 1\n", "expected 7 numbers", 1),
        ("1 2 3 0 0 0 2\n", "norm", 1),
    ],
)
def test_pose_file_errors_name_file_and_line(tmp_path, text, match, line):
    p = tmp_path / "pose_left.txt"
    p.write_text(text)
    with pytest.raises(InputError, match=match) as ei:
        read_pose_file(p)
    assert ei.value.line == line and str(p) in str(ei.value) and f"line {line}" in str(ei.value)


def test_missing_image_for_pose_line(tmp_path):
    root = make_tartanair_traj(tmp_path / "P000", n=4)
    (root / "image_left" / "000002_left.png").unlink()
    with pytest.raises(InputError, match="000002_left.png missing for pose line 3"):
        read_trajectory(root)


def test_missing_depth_for_pose_line(tmp_path):
    root = make_tartanair_traj(tmp_path / "P000", n=4)
    (root / "depth_left" / "000003_left_depth.npy").unlink()
    with pytest.raises(InputError, match="000003_left_depth.npy missing for pose line 4"):
        read_trajectory(root)


def test_more_pose_lines_than_images(tmp_path):
    root = make_tartanair_traj(tmp_path / "P000", n=3)
    with open(root / "pose_left.txt", "a") as f:
        f.write("0 0 0 0 0 0 1\n")
    with pytest.raises(InputError, match="000003_left.png missing for pose line 4"):
        read_trajectory(root)


def test_fewer_pose_lines_than_images(tmp_path):
    root = make_tartanair_traj(tmp_path / "P000", n=3)
    lines = (root / "pose_left.txt").read_text().splitlines()
    (root / "pose_left.txt").write_text("\n".join(lines[:2]) + "\n")
    with pytest.raises(InputError, match="3 images in image_left/ but 2 pose lines"):
        read_trajectory(root)


@pytest.mark.parametrize("direct_rgb", [True, False], ids=["IMREAD_COLOR_RGB", "cvtColor-fallback"])
def test_read_image_is_rgb_of_every_stored_layout(tmp_path, monkeypatch, direct_rgb):
    """RGB uint8 (H, W, 3), C-contiguous, equal to OpenCV's BGR decode flipped, for colour, grey,
    RGBA and 16-bit PNGs and a JPEG; both the direct-RGB decode and the older OpenCV fallback."""
    import cv2

    if not direct_rgb:
        monkeypatch.delattr(cv2, "IMREAD_COLOR_RGB", raising=False)
    elif not hasattr(cv2, "IMREAD_COLOR_RGB"):
        pytest.skip("OpenCV < 4.10 has no IMREAD_COLOR_RGB")
    rng = np.random.default_rng(3)
    bgr = rng.integers(0, 256, (21, 34, 3), dtype=np.uint8)
    stored = {
        "colour.png": bgr,
        "grey.png": bgr[..., 0],
        "rgba.png": np.dstack([bgr, bgr[..., :1]]),
        "deep.png": bgr.astype(np.uint16) * 257,
        "photo.jpg": bgr,
    }
    for name, data in stored.items():
        path = tmp_path / name
        assert cv2.imwrite(str(path), data)
        img = read_image(path)
        assert img.dtype == np.uint8 and img.shape == (21, 34, 3) and img.flags.c_contiguous, name
        np.testing.assert_array_equal(img, cv2.imread(str(path), cv2.IMREAD_COLOR)[..., ::-1], err_msg=name)
    # The colour PNG is lossless: its RGB decode is the written BGR array reversed.
    np.testing.assert_array_equal(read_image(tmp_path / "colour.png"), bgr[..., ::-1])


def test_truncated_png_is_refused(tmp_path):
    root = make_tartanair_traj(tmp_path / "P000", n=2)
    p = root / "image_left" / "000001_left.png"
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="truncated|cannot decode") as ei:
        read_image(p)
    assert str(p) in str(ei.value)


def test_depth_of_wrong_shape(tmp_path):
    np.save(tmp_path / "d.npy", np.ones((10, 12), np.float32))
    with pytest.raises(InputError, match=r"shape \(10, 12\), expected \(48, 64\)"):
        read_depth(tmp_path / "d.npy", expected_shape=(48, 64))
    np.save(tmp_path / "e.npy", np.ones((2, 3, 4), np.float32))
    with pytest.raises(InputError, match="2-D"):
        read_depth(tmp_path / "e.npy")


def test_real_sample_reads(tartanair_sample):
    t = read_trajectory(tartanair_sample)
    assert len(t) == 60 and t.name == "P000" and t.size_wh == (640, 480) and t.depth_paths is not None
    d = read_depth(t.depth_paths[0], expected_shape=(480, 640))
    assert np.isfinite(d).mean() > 0.5


def test_symlinked_trajectory_folders_are_built_as_laid_out(tmp_path, capsys):
    """Datasets on another disk are linked in: ROOT/hospital/Easy/P000 -> /elsewhere/P000."""
    import os

    from forestbench.cli import main
    from forestbench.loaders.pairset import PairSet

    elsewhere = tmp_path / "other_disk"
    make_tartanair_traj(elsewhere / "P000", n=3)
    make_tartanair_traj(elsewhere / "winter" / "Hard" / "P001", n=2, seed=3)
    root = tmp_path / "root"
    (root / "hospital" / "Easy").mkdir(parents=True)
    os.symlink(elsewhere / "P000", root / "hospital" / "Easy" / "P000")  # a trajectory folder
    os.symlink(elsewhere / "winter", root / "winter")  # a whole environment
    out = tmp_path / "ps.h5"
    assert main(["-q", "data", "build", "tartanair", str(root), "--out", str(out)]) == 0, (
        capsys.readouterr().err
    )
    with PairSet.open(out) as ps:
        assert ps.source_root == root
        assert ps.frame_paths[0] == "hospital/Easy/P000/image_left/000000_left.png"
        assert ps.frame_paths[-1] == "winter/Hard/P001/image_left/000001_left.png"
        assert ps.groups == ["hospital/Easy/P000", "winter/Hard/P001"] and len(ps) == 3
        assert ps.image(0).shape == (48, 64, 3)
        ps.verify()


def test_frames_outside_the_root_are_refused(tmp_path):
    from forestbench.loaders import build_pairset

    t = read_trajectory(make_tartanair_traj(tmp_path / "outside" / "Easy" / "P000", n=2))
    (tmp_path / "root").mkdir()
    with pytest.raises(InputError, match="outside the dataset root"):
        build_pairset(
            [t],
            tmp_path / "o.h5",
            dataset="tartanair",
            source_root=tmp_path / "root",
            config={},
            progress=False,
        )
    # ``..`` is collapsed before the check: a path that climbs out of the root stays refused.
    climbing = read_trajectory(tmp_path / "root" / ".." / "outside" / "Easy" / "P000")
    with pytest.raises(InputError, match="outside the dataset root"):
        build_pairset(
            [climbing],
            tmp_path / "o.h5",
            dataset="tartanair",
            source_root=tmp_path / "root",
            config={},
            progress=False,
        )
