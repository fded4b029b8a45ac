"""The named protocols: the shipped files, the canonical pair list and its hash, the test-only cut."""

from __future__ import annotations

import hashlib
import json

import pytest

from forestbench.cli import main
from forestbench.core.errors import ConfigError, InputError
from forestbench.protocols import (
    TEST_FRAMES_ENV,
    get_protocol,
    list_protocols,
    load_protocol,
    pairs_hash,
)

SIX = (
    "finnforest-paper",
    "tartanair-forest-test",
    "tartanair-forest-train",
    "tartanair-forest-val",
    "tartanair-forest-vo",
    "tartanair-forest-vo200",
)


@pytest.fixture(autouse=True)
def _no_test_cut(monkeypatch):
    monkeypatch.delenv(TEST_FRAMES_ENV, raising=False)


def test_the_six_protocols_are_shipped_with_their_sources():
    protocols = list_protocols()
    assert tuple(p.name for p in protocols) == SIX
    for p in protocols:
        assert p.version == "1" and p.source and p.title and p.test_frames is None
        assert "github.com/AerialRoboticsGroup/forest-vo" in p.source or "paper" in p.source
    assert "our choice" not in get_protocol("tartanair-forest-vo200").source  # it says forestbench's
    assert "forestbench's choice" in get_protocol("tartanair-forest-vo200").source


def test_the_paper_splits_as_read_from_the_release():
    """Trajectories, cameras, thresholds and budgets of each split (counts checked by hand against the
    release's lists: its validation pair list has 5,740 pairs, its FinnForest list 9,999)."""
    test = get_protocol("tartanair-forest-test")
    assert list(test.trajectories) == [
        "seasonsforest/Easy/P007",
        "seasonsforest/Easy/P010",
        "seasonsforest/Easy/P011",
        "seasonsforest/Hard/P002",
        "seasonsforest/Hard/P004",
        "seasonsforest_winter/Easy/P008",
        "seasonsforest_winter/Hard/P014",
    ]
    assert not any(t.startswith("gascola") for t in test.trajectories)
    assert test.cameras == ("left", "right") and test.ransac_th_px == 0.5 and test.max_keypoints == 2048
    assert test.keypoint_budget("forestglue") == 512 and test.keypoint_budget("sift-nn") == 2048
    assert len(test.camera_trajectories()) == 14
    # 459 + 459 + 389 + 320 + 324 + 399 + 480 = 2,830 frames per camera; 7 pairs fewer per camera.
    assert test.pairs_total() == 2 * (2830 - 7) == 5646
    val = get_protocol("tartanair-forest-val")
    assert len(val.trajectories) == 6 and val.pairs_total() == 5740
    train = get_protocol("tartanair-forest-train")
    assert len(train.trajectories) == 21 and train.cameras == ("left", "right")
    # The three TartanAir matching splits are disjoint and together the 34 forest trajectories.
    sets = [set(p.trajectories) for p in (test, val, train)]
    assert not (sets[0] & sets[1] or sets[0] & sets[2] or sets[1] & sets[2])
    assert len(sets[0] | sets[1] | sets[2]) == 34
    finn = get_protocol("finnforest-paper")
    assert finn.dataset == "finnforest" and finn.cameras == ("left",) and finn.ransac_th_px == 1.0
    assert dict(finn.trajectories) == {"S01_13Hz": 3334, "S02_13Hz": 3334, "W07_10Hz": 3334}
    assert finn.pairs_total() == 9999
    assert finn.intrinsics == pytest.approx(
        {"fx": 1056.6287421208997, "fy": 1056.9497022783046, "cx": 952.1135175072209, "cy": 592.824593628865}
    )
    vo, vo200 = get_protocol("tartanair-forest-vo"), get_protocol("tartanair-forest-vo200")
    assert list(vo.trajectories) == list(vo200.trajectories) and vo.cameras == ("left",)
    assert vo.task == vo200.task == "vo" and set(vo200.trajectories.values()) == {200}
    assert vo.trajectories["gascola/Easy/P008"] is None and vo.has_all_frames


def test_canonical_pair_list_and_hash():
    p = get_protocol("finnforest-paper")
    pairs = p.pair_names()
    assert pairs[0] == ("S01_13Hz/left/000000", "S01_13Hz/left/000001")
    assert pairs[3332] == ("S01_13Hz/left/003332", "S01_13Hz/left/003333")
    assert pairs[3333] == ("S02_13Hz/left/000000", "S02_13Hz/left/000001")
    text = "".join(f"{a} {b}\n" for a, b in pairs).encode()
    assert p.protocol_hash() == pairs_hash(pairs) == hashlib.sha256(text).hexdigest()
    val = get_protocol("tartanair-forest-val")
    names = val.pair_names()
    assert names[0] == ("seasonsforest/Easy/P001/left/000000", "seasonsforest/Easy/P001/left/000001")
    assert names[318] == ("seasonsforest/Easy/P001/right/000000", "seasonsforest/Easy/P001/right/000001")
    assert all(a.rsplit("/", 1)[0] == b.rsplit("/", 1)[0] for a, b in names)  # never left with right
    assert len(val.frame_names()) == 5752
    # The hash is of the list: one changed pair changes it, the protocol's own fields do not enter it.
    assert pairs_hash(names[:-1]) != val.protocol_hash()
    assert pairs_hash([]) == hashlib.sha256(b"").hexdigest()


#: Version 1 of each shipped protocol: its hash and (RANSAC threshold, keypoint budget, ForestGlue's).
#: A number reported against "v1" keeps its meaning only if v1 never changes: a test failing here means
#: a protocol file was edited; give it a new version instead (docs/protocols.md, "Citing a protocol").
#: The vo hash is that of gascola Easy P008 / Hard P009 at 500 / 400 frames (their length is the data's).
HASH_V1 = {
    "finnforest-paper": "eb93738e97521b5def1f510f9ce00ecc6ce4d06095c505ed3ed7109bb6818f6e",
    "tartanair-forest-test": "412b2b7b019b75bed37e966bb15d709caede0dcb3bd7dc71f2849118953cf530",
    "tartanair-forest-train": "cc1ae8afd51fc180ad3c20d1cedd360ba195a5a7c1e7cd926884ecc97d1d1135",
    "tartanair-forest-val": "d1fc95c1ab840dc4238fb19088d4280c3437e3d388dbabc167fffc27baa161fa",
    "tartanair-forest-vo": "b5c447b051ce542d46d3dc2034121ead69ec2fe77aac19f481ff73545883b96c",
    "tartanair-forest-vo200": "0957330fd3c14888f60e7897ad4b565d3567821ed5147d2fca48959b43e90c8a",
}
SETTINGS_V1 = {
    "finnforest-paper": (1.0, 2048, 512),
    "tartanair-forest-test": (0.5, 2048, 512),
    "tartanair-forest-train": (0.5, 2048, 512),
    "tartanair-forest-val": (0.5, 2048, 512),
    "tartanair-forest-vo": (0.5, 2048, 2048),  # no ForestGlue rows: one budget
    "tartanair-forest-vo200": (0.5, 2048, 2048),
}


def test_version_1_of_each_protocol_is_what_it_was():
    gascola = {"gascola/Easy/P008": 500, "gascola/Hard/P009": 400}
    for p in list_protocols():
        assert p.version == "1"
        got = (p.protocol_hash(gascola), (p.ransac_th_px, p.max_keypoints, p.keypoint_budget("forestglue")))
        assert got == (HASH_V1[p.name], SETTINGS_V1[p.name]), f"{p.name} v1 changed: give it a new version"


def test_a_full_length_trajectory_takes_the_download_count():
    vo = get_protocol("tartanair-forest-vo")
    with pytest.raises(ConfigError, match=r"gascola/Easy/P008 has frame count 'all'"):
        vo.pair_names()
    counts = {"gascola/Easy/P008": 10, "gascola/Hard/P009/left": 12}
    assert vo.pairs_total(counts) == 9 + 11 + 388 + 299 + 461 + 733
    assert vo.protocol_hash(counts) != vo.protocol_hash({**counts, "gascola/Easy/P008": 11})


def test_unknown_protocol_is_one_line_with_a_hint(capsys):
    with pytest.raises(ConfigError, match=r"unknown protocol 'tartanair-forest-tst' \(did you mean "):
        get_protocol("tartanair-forest-tst")
    assert main(["protocols", "finnforest-papr"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "did you mean 'finnforest-paper'" in err[0]


def test_the_test_only_cut(monkeypatch):
    monkeypatch.setenv(TEST_FRAMES_ENV, "3")
    p = get_protocol("tartanair-forest-val")
    assert p.version == "1+test-frames-3" and p.test_frames == 3
    assert set(p.trajectories.values()) == {3} and p.pairs_total() == 12 * 2
    assert get_protocol("tartanair-forest-vo").pairs_total() == 6 * 2  # "all" is cut too
    monkeypatch.setenv(TEST_FRAMES_ENV, "1")
    with pytest.raises(ConfigError, match=TEST_FRAMES_ENV):
        get_protocol("tartanair-forest-val")


def test_cli_lists_all_six(capsys):
    assert main(["protocols"]) == 0
    out = capsys.readouterr().out
    for name in SIX:
        assert name in out
    for word in ("dataset", "cameras", "pairing", "frames", "RANSAC", "source:", "keypoints 2048"):
        assert word in out
    assert main(["protocols", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["name"] for r in rows] == list(SIX)
    val = next(r for r in rows if r["name"] == "tartanair-forest-val")
    assert val["pairs_total"] == 5740 and val["protocol_hash"] == get_protocol(val["name"]).protocol_hash()
    assert main(["protocols", "tartanair-forest-vo"]) == 0
    out = capsys.readouterr().out
    assert "gascola/Easy/P008" in out and "all" in out and "protocol_hash   from the data" in out


GOOD = """\
name = "{name}"
version = "1"
dataset = "tartanair"
task = "matching"
title = "t"
source = "s"
cameras = ["right", "left"]
pairing = "consecutive"
ransac_th_px = 0.5
max_keypoints = 100
[trajectories]
"b/Easy/P001" = 3
"a/Hard/P000" = 2
"""


def test_load_protocol_checks_the_file(tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text(GOOD.format(name="mine"))
    p = load_protocol(path)
    assert p.cameras == ("left", "right") and list(p.trajectories) == ["a/Hard/P000", "b/Easy/P001"]
    assert p.pair_names()[0] == ("a/Hard/P000/left/000000", "a/Hard/P000/left/000001")
    bad = {
        GOOD.format(name="other"): "differs from the file name",
        "extra = 1\n" + GOOD.format(name="mine"): "unknown keys",
        GOOD.format(name="mine").replace('"b/Easy/P001" = 3', '"b/Easy/P001" = 1'): "frame count >= 2",
        GOOD.format(name="mine").replace('"b/Easy/P001"', '"b/../P001"'): "plain folder names",
        GOOD.format(name="mine").replace('dataset = "tartanair"', 'dataset = "kitti"'): "one of",
        GOOD.format(name="mine").replace('["right", "left"]', '["left", "left"]'): "distinct cameras",
        GOOD.format(name="mine").replace("max_keypoints = 100\n", ""): "lacks 'max_keypoints'",
        GOOD.format(name="mine").replace("ransac_th_px = 0.5", "ransac_th_px = -1"): "positive threshold",
        GOOD.format(name="mine").replace('version = "1"', "version = 1"): "version string",
    }
    for text, match in bad.items():
        path.write_text(text)
        with pytest.raises(InputError, match=match) as ei:
            load_protocol(path)
        assert str(path) in str(ei.value)
