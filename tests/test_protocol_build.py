"""`data build --protocol`: exactly the protocol's pairs from trees laid out as the protocol expects."""

from __future__ import annotations

import json
import logging
import shutil

import h5py
import numpy as np
import pytest

from forestbench.cli import main
from forestbench.core.conventions import relative_pose_0to1
from forestbench.core.errors import ConfigError, InputError
from forestbench.loaders import PairSet
from forestbench.loaders.pairset import rebuild_command
from forestbench.loaders.protocol_pairsets import build_protocol_pairset, scan_download
from forestbench.protocols import PAIRSET_ATTRS, TEST_FRAMES_ENV, get_protocol

from protocol_trees import cut_protocols, protocol_K, write_finnforest_tree, write_tartanair_tree


@pytest.fixture(autouse=True)
def _no_test_cut(monkeypatch):
    monkeypatch.delenv(TEST_FRAMES_ENV, raising=False)


def build(root, out, protocol, *args) -> int:
    dataset = get_protocol(protocol).dataset
    return main(["-q", "data", "build", dataset, str(root), "--protocol", protocol, "--out", str(out), *args])


def pair_names(ps: PairSet) -> list[tuple[str, str]]:
    return [(ps.frame_names[a], ps.frame_names[b]) for a, b in ps.pair_frames]


def assert_consecutive_pairs_of_every_camera_trajectory(ps: PairSet, protocol) -> None:
    """One group per camera-trajectory, exactly its (i, i+1) pairs, left never paired with right."""
    counts, all_names = protocol.frame_counts(), pair_names(ps)
    assert ps.groups == protocol.camera_trajectories()
    assert set(ps.frame_groups) == set(counts)
    for group, n in counts.items():
        idx = [k for k, g in enumerate(ps.pair_groups) if g == group]
        assert len(idx) == n - 1, group
        names = [all_names[k] for k in idx]
        assert names == [(f"{group}/{i:06d}", f"{group}/{i + 1:06d}") for i in range(n - 1)]
    for a, b in ps.pair_frames:
        assert ps.frame_groups[a] == ps.frame_groups[b]
        assert ps.frame_names[a].split("/")[3] == ps.frame_names[b].split("/")[3]  # the camera
    assert all_names == protocol.pair_names()


@pytest.mark.slow
def test_val_protocol_at_full_length(tmp_path):
    """The acceptance tree: the six validation trajectories, both cameras, their real lengths (319 to
    847 frames, 5,752 in all), tiny frames: 5,740 pairs, frame count minus one per camera-trajectory."""
    root = write_tartanair_tree(tmp_path / "tartanair", "tartanair-forest-val")
    out = tmp_path / "val.h5"
    assert build(root, out, "tartanair-forest-val") == 0
    p = get_protocol("tartanair-forest-val")
    with PairSet.open(out) as ps:
        assert len(ps) == 5740 and ps.num_frames == 5752 and len(ps.groups) == 12
        assert_consecutive_pairs_of_every_camera_trajectory(ps, p)
        assert ps.protocol == {
            "protocol": "tartanair-forest-val",
            "protocol_version": "1",
            "protocol_hash": p.protocol_hash(),
            "protocol_coverage": 1.0,
            "protocol_pairs_total": 5740,
        }


def test_val_protocol_on_a_short_tree_and_its_poses(tmp_path, monkeypatch):
    cut_protocols(monkeypatch, 4)
    root = write_tartanair_tree(tmp_path / "ta", "tartanair-forest-val", frames=6)  # longer than the cut
    out = tmp_path / "val.h5"
    assert build(root, out, "tartanair-forest-val") == 0
    p = get_protocol("tartanair-forest-val")
    with PairSet.open(out) as ps:
        assert len(ps) == 12 * 3 and ps.has_depth
        assert_consecutive_pairs_of_every_camera_trajectory(ps, p)
        assert ps.protocol["protocol_version"] == "1+test-frames-4"
        # Each pair's pose is that of its own camera's frames (the right camera 0.25 m to the right).
        for k in range(len(ps)):
            a, b = ps.pair_frames[k]
            np.testing.assert_allclose(ps.T_0to1[k], relative_pose_0to1(ps.T_c2w[a], ps.T_c2w[b]), atol=1e-12)
        right = [k for k, n in enumerate(ps.frame_names) if "/right/" in n]
        assert right and all(ps.T_c2w[k][0, 3] == pytest.approx(0.25) for k in right)
        assert all(ps.frame_paths[k].endswith("_right.png") for k in right)


def test_protocol_hash_is_the_same_for_two_roots_and_layouts(tmp_path, monkeypatch):
    cut_protocols(monkeypatch, 3)
    a = write_tartanair_tree(tmp_path / "a" / "tartanair", "tartanair-forest-test", seed=1)
    b = write_tartanair_tree(tmp_path / "elsewhere" / "mirror", "tartanair-forest-test", nested=True, seed=2)
    for root, out in ((a, tmp_path / "a.h5"), (b, tmp_path / "b.h5")):
        assert build(root, out, "tartanair-forest-test") == 0
    with PairSet.open(tmp_path / "a.h5") as pa, PairSet.open(tmp_path / "b.h5") as pb:
        assert pa.protocol == pb.protocol and pa.protocol["protocol_coverage"] == 1.0
        assert pa.frame_names == pb.frame_names and pa.frame_paths != pb.frame_paths
        assert pa.protocol["protocol_hash"] == get_protocol("tartanair-forest-test").protocol_hash()
        assert pa.config_hash != pb.config_hash  # other images: the caches stay apart
    assert "/mirror/seasonsforest/seasonsforest/" in str(
        scan_download("tartanair-forest-test", b).items[0].folder
    )
    for level in sorted(a.glob("*/Easy")):  # a lower-case level ("easy/") is the same trajectory
        level.rename(level.with_name("easy"))
    assert build(a, tmp_path / "lower.h5", "tartanair-forest-test") == 0
    with PairSet.open(tmp_path / "a.h5") as pa, PairSet.open(tmp_path / "lower.h5") as pl:
        assert pl.protocol == pa.protocol and pl.frame_names == pa.frame_names
        assert "/easy/" in pl.frame_paths[0]


def test_missing_trajectory_camera_and_frames_are_one_line(tmp_path, monkeypatch, capsys):
    cut_protocols(monkeypatch, 5)
    root = write_tartanair_tree(
        tmp_path / "ta",
        "tartanair-forest-val",
        omit=["seasonsforest_winter/Hard/P013", "seasonsforest/Easy/P002/right"],
    )
    # A hole in the middle of one camera-trajectory and a depth map missing at the end of another.
    (root / "seasonsforest/Hard/P001/image_left/000002_left.png").unlink()
    (root / "seasonsforest/Easy/P001/depth_right/000004_right_depth.npy").unlink()
    out = tmp_path / "val.h5"
    assert build(root, out, "tartanair-forest-val") == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and not out.exists()
    for gap in (
        "seasonsforest_winter/Hard/P013 (the whole trajectory)",
        "seasonsforest/Easy/P002/right (camera missing: no pose_right.txt)",
        "seasonsforest/Hard/P001/left frames 000002",
        "seasonsforest/Easy/P001/right frames 000004",
        "--allow-partial",
    ):
        assert gap in err[0]
    # 12 camera-trajectories of 4 pairs: 3 lost whole, the hole costs 2 pairs, the last depth map 1.
    assert "33 of 48 pairs present (68.8%)" in err[0]
    assert build(root, out, "tartanair-forest-val", "--allow-partial") == 0
    with PairSet.open(out) as ps:
        assert len(ps) == 33 and ps.protocol["protocol_coverage"] == pytest.approx(33 / 48)
        assert ps.protocol["protocol_hash"] == get_protocol("tartanair-forest-val").protocol_hash()
        hole = [n for n in pair_names(ps) if n[0].startswith("seasonsforest/Hard/P001/left/")]
        assert [n[0][-6:] for n in hole] == ["000000", "000003"]  # (1, 2) and (2, 3) are gone
        assert ps.config["missing"] and ps.config["allow_partial"] is True
        assert "--protocol tartanair-forest-val --allow-partial" in rebuild_command(ps._h5, out)
    assert main(["data", "info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "protocol        tartanair-forest-val v1+test-frames-5, coverage 0.6875 (33 of 48 pairs)" in text
    assert f"protocol_hash   {get_protocol('tartanair-forest-val').protocol_hash()}" in text


def test_many_holes_are_each_named(tmp_path):
    """A camera-trajectory with six runs of missing frames: the line names every one (a lone frame as
    one number, a run as first-last), so the user knows all that is left to download."""
    from forestbench.loaders.protocol_pairsets import CameraTrajectory, Download

    present = np.ones(40, bool)
    for a, b in ((2, 2), (5, 7), (10, 10), (20, 24), (30, 30), (39, 39)):
        present[a : b + 1] = False
    item = CameraTrajectory("seasonsforest/Easy/P001", "left", tmp_path, present)
    dl = Download(get_protocol("tartanair-forest-val"), tmp_path, [item], with_depth=False)
    assert item.missing_ranges()[-1] == (39, 39)
    assert dl.gaps() == [
        "seasonsforest/Easy/P001/left frames 000002, 000005-000007, 000010, 000020-000024, 000030, 000039"
    ]
    # Pairs lost: (1,2) (2,3), (4,5)..(7,8), (9,10) (10,11), (19,20)..(24,25), (29,30) (30,31), (38,39).
    assert dl.pairs_present == 39 - (2 + 4 + 2 + 6 + 2 + 1)


def test_nothing_of_the_protocol_is_refused_even_partial(tmp_path, monkeypatch):
    cut_protocols(monkeypatch, 3)
    root = write_tartanair_tree(tmp_path / "ta", "tartanair-forest-test")  # another split's trajectories
    with pytest.raises(InputError, match="no pair of it is present"):
        build_protocol_pairset(root, tmp_path / "x.h5", "tartanair-forest-val", allow_partial=True)


def test_options_that_choose_pairs_are_refused_with_a_protocol(tmp_path, capsys):
    root = tmp_path / "ta"
    root.mkdir()
    out = str(tmp_path / "x.h5")
    for extra in (["--stride", "2"], ["--max-gap", "3"], ["--scene", "gascola"], ["--min-overlap", "0.5"]):
        assert build(root, out, "tartanair-forest-val", *extra) == 1
        err = capsys.readouterr().err
        assert f"leave out {extra[0]}" in err and len(err.strip().splitlines()) == 1
    assert build(root, out, "finnforest-paper", "--sequence", "S01_13Hz") == 1
    assert "leave out --sequence" in capsys.readouterr().err
    args = [
        "-q",
        "data",
        "build",
        "finnforest",
        str(root),
        "--protocol",
        "tartanair-forest-val",
        "--out",
        out,
    ]
    assert main(args) == 1
    assert "use `forestbench data build tartanair`" in capsys.readouterr().err.replace("build it with", "use")
    assert main(["-q", "data", "build", "tartanair", str(root), "--out", out, "--allow-partial"]) == 1
    assert "--allow-partial applies to a --protocol build" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="did you mean 'tartanair-forest-val'"):
        build_protocol_pairset(root, out, "tartanair-forest-vall")


def test_full_length_trajectories_take_the_download_length(tmp_path):
    """tartanair-forest-vo's gascola sequences have no listed length: the pose file gives it, and the
    hash covers it; absent, the build cannot say its coverage and refuses even --allow-partial."""
    frames = {"gascola/Easy/P008": 7, "gascola/Hard/P009": 4}
    p = get_protocol("tartanair-forest-vo")
    root = write_tartanair_tree(tmp_path / "ta", p.name, frames={t: frames.get(t, 3) for t in p.trajectories})
    dl = scan_download(p, root)
    assert dl.frame_counts() == {"gascola/Easy/P008/left": 7, "gascola/Hard/P009/left": 4}
    assert not dl.complete and "seasonsforest/Easy/P011/left frames 000003-000388" in dl.gaps()
    out = build_protocol_pairset(root, tmp_path / "vo.h5", p, allow_partial=True, progress=False)
    with PairSet.open(out) as ps:
        assert (
            ps.groups[:2] == ["gascola/Easy/P008/left", "gascola/Hard/P009/left"] and len(ps) == 6 + 3 + 4 * 2
        )
        assert ps.protocol["protocol_hash"] == p.protocol_hash(dl.frame_counts())
        assert ps.protocol["protocol_pairs_total"] == 6 + 3 + 388 + 299 + 461 + 733
    shutil.rmtree(root / "gascola/Hard/P009")
    with pytest.raises(InputError, match="gascola/Hard/P009 has no length in the protocol"):
        build_protocol_pairset(root, tmp_path / "vo2.h5", p, allow_partial=True)


@pytest.mark.slow
def test_finnforest_paper_gives_9999_pairs_with_the_known_poses_and_the_yaml_K(tmp_path):
    """Three sequences of 3,400 tiny frames (longer than the protocol's 000000-003333) whose GT files
    chain known relative poses: 9,999 pairs, T_0to1 equal to them (1e-9), K the YAML's."""
    K = protocol_K() + np.array([[0.2, 0, -0.3], [0, 0.1, 0.4], [0, 0, 0]])  # within the 0.5 px tolerance
    rel = write_finnforest_tree(tmp_path / "finn", extra_frames=66, K=K)
    out = tmp_path / "finn.h5"
    assert build(tmp_path / "finn", out, "finnforest-paper") == 0
    with PairSet.open(out) as ps:
        assert len(ps) == 9999 and ps.num_frames == 3 * 3334 and ps.dataset == "finnforest"
        assert ps.groups == ["S01_13Hz/left", "S02_13Hz/left", "W07_10Hz/left"]
        assert pair_names(ps) == get_protocol("finnforest-paper").pair_names()
        for k, seq in enumerate(ps.groups):
            got = ps.T_0to1[k * 3333 : (k + 1) * 3333]
            np.testing.assert_allclose(got, rel[seq.split("/")[0]][:3333], rtol=0, atol=1e-9)
        np.testing.assert_allclose(ps.K, np.broadcast_to(K, ps.K.shape), rtol=0, atol=1e-12)
        assert ps.protocol["protocol_coverage"] == 1.0 and ps.protocol["protocol_pairs_total"] == 9999


def test_finnforest_K_far_from_the_protocol_is_one_warning_line(tmp_path, monkeypatch, caplog):
    cut_protocols(monkeypatch, 4)
    K = protocol_K() + np.array([[0.0, 0, 2.0], [0, 0, 0], [0, 0, 0]])  # cx 2 px off
    rel = write_finnforest_tree(tmp_path / "finn", K=K, omit=["W07_10Hz"])
    (tmp_path / "finn" / "W07_10Hz").mkdir()  # a folder without GT: not a sequence
    with caplog.at_level(logging.WARNING, logger="forestbench.loaders.protocol_pairsets"):
        with pytest.raises(InputError, match=r"W07_10Hz \(the whole trajectory\)"):
            build_protocol_pairset(tmp_path / "finn", tmp_path / "f.h5", "finnforest-paper", progress=False)
        write_finnforest_tree(tmp_path / "finn", K=K)
        out = build_protocol_pairset(tmp_path / "finn", tmp_path / "f.h5", "finnforest-paper", progress=False)
    warnings = [
        r.getMessage() for r in caplog.records if "differs from protocol finnforest-paper" in r.message
    ]
    assert len(warnings) == 3 and all("by up to 2.000 px (> 0.5 px)" in w for w in warnings)
    with PairSet.open(out) as ps:
        np.testing.assert_allclose(ps.K[0], K)
        np.testing.assert_allclose(ps.T_0to1[:3], rel["S01_13Hz"][:3], atol=1e-9)
        assert ps.info()["protocol"] == "finnforest-paper"


def test_pairset_attrs_and_none_for_other_pair_sets(tmp_path, monkeypatch, capsys):
    cut_protocols(monkeypatch, 3)
    write_finnforest_tree(tmp_path / "finn")
    out = tmp_path / "f.h5"
    assert build(tmp_path / "finn", out, "finnforest-paper") == 0
    capsys.readouterr()
    with h5py.File(out, "r") as h5:
        assert set(PAIRSET_ATTRS) <= set(h5.attrs)
        assert isinstance(h5.attrs["protocol_coverage"], float | np.floating)
    assert main(["data", "info", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["protocol"] == "finnforest-paper" and info["protocol_pairs_total"] == 6
    assert info["config"]["protocol"]["ransac_th_px"] == 1.0
    plain = tmp_path / "plain.h5"
    assert main(["-q", "data", "build", "finnforest", str(tmp_path / "finn"), "--out", str(plain)]) == 0
    with PairSet.open(plain) as ps:
        assert ps.protocol["protocol"] == "" and np.isnan(ps.protocol["protocol_coverage"])
        assert ps.frame_names[0] == "S01_13Hz/000000"  # a free-form build keeps its names


def _train_and_val_pairsets(tmp_path, monkeypatch) -> dict:
    """The [data] table of the paper's splits: tartanair-forest-train (one of its 21 trajectories
    missing, built --allow-partial) and tartanair-forest-val, 3 frames per camera-trajectory."""
    cut_protocols(monkeypatch, 3)
    root = tmp_path / "tartanair"
    write_tartanair_tree(root, "tartanair-forest-train", omit=["seasonsforest/Easy/P003"])
    write_tartanair_tree(root, "tartanair-forest-val")
    for name, extra in (("train", ["--allow-partial"]), ("val", [])):
        assert build(root, tmp_path / f"{name}.h5", f"tartanair-forest-{name}", *extra) == 0
    data = {"kind": "depth", "pairset": str(tmp_path / "train.h5"), "val_pairset": str(tmp_path / "val.h5")}
    data.update(protocol="tartanair-forest-train", val_protocol="tartanair-forest-val", cache=False)
    return data


def test_forestglue_training_accepts_the_train_and_val_protocols(tmp_path, monkeypatch, caplog):
    """`--set data.protocol=tartanair-forest-train data.val_protocol=tartanair-forest-val`: the depth
    pair sets must be those protocols' (the paper's splits); another pair set is refused naming it."""
    from forestbench.train.forestglue.config import load_config
    from forestbench.train.forestglue.data import build_datasets

    data = _train_and_val_pairsets(tmp_path, monkeypatch)
    with caplog.at_level(logging.WARNING, logger="forestbench.loaders.protocol_pairsets"):
        train, _, pose_val = build_datasets(load_config(None, {"data": data}), extractor=None, out=tmp_path)
    assert len(train) == 20 * 2 * 2 and len(pose_val) == 12 * 2
    assert "holds 95.2 % of protocol tartanair-forest-train's pairs" in caplog.text
    swapped = {**data, "pairset": data["val_pairset"]}
    with pytest.raises(
        ConfigError, match=r"data.pairset: .*val.h5 was built with protocol tartanair-forest-val, not"
    ):
        build_datasets(load_config(None, {"data": swapped}), extractor=None, out=tmp_path)
    with pytest.raises(
        ConfigError, match="--protocol tartanair-forest-train --out NEW.h5` and set data.pairset"
    ):
        build_datasets(load_config(None, {"data": swapped}), extractor=None, out=tmp_path)
    with pytest.raises(ConfigError, match="did you mean 'tartanair-forest-val'"):
        build_datasets(
            load_config(None, {"data": {**data, "val_protocol": "tartanair-forest-vl"}}), None, tmp_path
        )
    monkeypatch.setenv(TEST_FRAMES_ENV, "4")  # another pair list than the one the files were built with
    with pytest.raises(ConfigError, match="differs from this forestbench's version 1\\+test-frames-4") as ei:
        build_datasets(load_config(None, {"data": data}), extractor=None, out=tmp_path)
    assert f"--protocol tartanair-forest-val --out {tmp_path / 'val.h5'} --overwrite`" in str(ei.value)


def test_forestglue_refinement_checks_the_protocols_too(tmp_path, monkeypatch, caplog):
    """`forestbench train forestglue-refine` (the paper's refined tables) reads the same data.protocol /
    data.val_protocol: the splits are accepted, a swapped pair set is refused naming its key, and a
    protocol without its pair set is refused when the config is read."""
    from types import SimpleNamespace

    from forestbench.train.forestglue import refine as rf

    data = _train_and_val_pairsets(tmp_path, monkeypatch)
    key = {"extractor": {"extractor": "none"}, "weights_sha256": {}}  # nothing is extracted
    refine, extractor = {"mix_homography": 0.0}, SimpleNamespace(hash="none", features_key=lambda: key)
    with caplog.at_level(logging.WARNING, logger="forestbench.loaders.protocol_pairsets"):
        pairs = rf.RefinePairs(rf.load_config(None, {"data": data, "refine": refine}), extractor, tmp_path)
    try:
        assert pairs.sizes == {"depth": 20 * 2 * 2} and len(pairs.val) == 12 * 2
    finally:
        pairs.close()
    assert "data.pairset: " in caplog.text and "tartanair-forest-train's pairs" in caplog.text
    swapped = {**data, "val_pairset": data["pairset"]}
    with pytest.raises(ConfigError, match=r"data.val_pairset: .*train.h5 was built with protocol"):
        rf.RefinePairs(rf.load_config(None, {"data": swapped, "refine": refine}), extractor, tmp_path)
    with pytest.raises(ConfigError, match="data.val_protocol names the protocol of data.val_pairset"):
        rf.load_config(None, {"data": {**data, "val_pairset": "", "pairset": ""}, "refine": refine})
