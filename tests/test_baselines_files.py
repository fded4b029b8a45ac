"""Methods outside Python: `data export` writes hloc's layout, `--baseline files:DIR` scores their files."""

from __future__ import annotations

import json
import logging
import shutil
import subprocess
import sys

import h5py
import numpy as np
import pandas as pd
import pytest

from forestbench.cli import main
from forestbench.core.errors import CacheExistsError, ConfigError, InputError
from forestbench.core.hloc import find_pair, names_to_pair
from forestbench.loaders import PairSet
from forestbench.loaders.hloc_export import export_hloc
from forestbench.run import plan_run, run_benchmark_detailed, run_matrix

from helpers import build_synth_pairset

#: A matcher outside the repository (cv2, h5py and numpy only): SIFT + mutual NN written as hloc
#: writes it (float16 keypoints and scores, int16 matches0), every odd pair stored the other way
#: round; argv: IMAGES PAIRS OUT [line of a pair to leave out].
HLOC_LIKE = r"""
import sys
from pathlib import Path

import cv2
import h5py
import numpy as np

images, pairs_file, out = Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3])
skip = int(sys.argv[4]) if len(sys.argv) > 4 else -1
pairs = [line.split() for line in pairs_file.read_text().splitlines()]
sift = cv2.SIFT_create(nfeatures=200)
desc = {}
out.mkdir(parents=True, exist_ok=True)
with h5py.File(out / "features.h5", "w") as h5:
    for n in sorted({n for p in pairs for n in p}):
        kps, d = sift.detectAndCompute(cv2.imread(str(images / n), cv2.IMREAD_GRAYSCALE), None)
        desc[n] = d
        g = h5.create_group(n)
        g.create_dataset("keypoints", data=np.array([k.pt for k in kps], np.float16))
        g.create_dataset("scores", data=np.array([k.response for k in kps], np.float16))
with h5py.File(out / "matches.h5", "w") as h5:
    for i, (a, b) in enumerate(pairs):
        if i == skip:
            continue
        if i % 2:
            a, b = b, a
        dist = np.linalg.norm(desc[a][:, None] - desc[b][None], axis=2)
        nn01, nn10 = dist.argmin(1), dist.argmin(0)
        m0 = np.where(nn10[nn01] == np.arange(len(nn01)), nn01, -1).astype(np.int16)
        g = h5.create_group(a.replace("/", "-") + "/" + b.replace("/", "-"))
        g.create_dataset("matches0", data=m0)
        g.create_dataset("matching_scores0", data=np.where(m0 >= 0, 0.5, 0.0).astype(np.float16))
"""


@pytest.fixture(scope="module")
def pairset(tmp_path_factory):
    return build_synth_pairset(tmp_path_factory.mktemp("files_ps"), frames=5)


@pytest.fixture(scope="module")
def exported(pairset, tmp_path_factory):
    """The pair set exported, and a folder of results the outside script wrote, pair 3 left out."""
    root = tmp_path_factory.mktemp("files")
    export_hloc(pairset, root / "images", root / "pairs.txt", progress=False)
    (root / "hloc_like.py").write_text(HLOC_LIKE)
    cmd = [sys.executable, str(root / "hloc_like.py"), str(root / "images"), str(root / "pairs.txt")]
    subprocess.run([*cmd, str(root / "results"), "3"], check=True, timeout=300)
    return root


def written_counts(results):
    """{image: keypoints} and {pair key: matches} as the outside script wrote them."""
    kpts, matches = {}, {}

    def count(key, item):
        if key.endswith("/keypoints"):
            kpts[key.rsplit("/", 1)[0]] = len(item)
        elif key.endswith("/matches0"):
            matches[key.rsplit("/", 1)[0]] = int((item[()] >= 0).sum())

    for name in ("features.h5", "matches.h5"):
        with h5py.File(results / name) as h5:
            h5.visititems(count)
    return kpts, matches


def test_export_writes_the_images_as_stored_and_the_pairs(pairset, exported, tmp_path):
    ps = PairSet.open(pairset)
    lines = (exported / "pairs.txt").read_text().splitlines()
    assert len(lines) == len(ps)
    for line, (a, b) in zip(lines, ps.pair_frames):
        assert line == f"{ps.frame_names[a]}.png {ps.frame_names[b]}.png"
    for f in np.unique(ps.pair_frames):
        exported_image = exported / "images" / f"{ps.frame_names[f]}.png"
        assert exported_image.read_bytes() == ps.image_path(f).read_bytes()
    # a rerun keeps every image; a changed image is refused without --overwrite
    again = export_hloc(pairset, exported / "images", tmp_path / "p.txt", progress=False)
    assert again == {"images": 0, "kept": len(np.unique(ps.pair_frames)), "pairs": len(ps)}
    victim = exported / "images" / f"{ps.frame_names[0]}.png"
    original = victim.read_bytes()
    victim.write_bytes(b"not a png")
    try:
        with pytest.raises(CacheExistsError, match="exists with other content"):
            export_hloc(pairset, exported / "images", tmp_path / "q.txt", progress=False)
    finally:
        victim.write_bytes(original)
    # the CLI: a selection of pairs, as `forestbench run` selects them
    out = tmp_path / "cli"
    assert (
        main(
            [
                "data",
                "export",
                str(pairset),
                "--images",
                str(out / "img"),
                "--pairs",
                str(out / "pairs.txt"),
                "--max-pairs",
                "2",
                "--pair-stride",
                "3",
                "--no-progress",
            ]
        )
        == 0
    )
    assert (out / "pairs.txt").read_text().splitlines() == [lines[0], lines[3]]


def test_export_refuses_an_image_that_changed_since_the_build(tmp_path):
    ps_path = build_synth_pairset(tmp_path / "ps", frames=3, dynamic=False)
    ps = PairSet.open(ps_path)
    img = ps.image_path(1)
    img.write_bytes(img.read_bytes() + b"\0")
    with pytest.raises(InputError, match="sha1 differs .* changed since the pair set was built"):
        export_hloc(ps_path, tmp_path / "images", tmp_path / "pairs.txt", progress=False)
    assert not (tmp_path / "pairs.txt").exists()


def test_the_files_are_scored_exactly_and_a_missing_pair_is_a_failure(pairset, exported, tmp_path, caplog):
    results = exported / "results"
    kpts, matches = written_counts(results)
    with caplog.at_level(logging.WARNING):
        res = run_benchmark_detailed(pairset, f"files:{results}", out_dir=tmp_path, progress=False)
    said = [r.getMessage() for r in caplog.records if "absent from matches.h5" in r.getMessage()]
    ps = res.plan.pairset
    assert len(said) == 1 and f"1 of {len(ps)} pairs" in said[0] and "000003.png" in said[0]
    pp = res.per_pair.set_index("pair_idx")
    assert len(pp) == len(ps) == 8  # the missing pair is a row, never dropped
    with h5py.File(results / "matches.h5") as h5:
        for p, (a, b) in enumerate(ps.pair_frames):
            n0, n1 = f"{ps.frame_names[a]}.png", f"{ps.frame_names[b]}.png"
            assert (pp.loc[p, "n_kpts0"], pp.loc[p, "n_kpts1"]) == (kpts[n0], kpts[n1])
            key, flipped = find_pair(h5, n0, n1)
            assert flipped == bool(p % 2) or key is None
            assert pp.loc[p, "n_matches"] == (0 if key is None else matches[key])
    assert pp.loc[3, "n_matches"] == 0 and np.isinf(pp.loc[3, "pose_err_deg"])
    assert np.isfinite(pp.drop(index=3)["pose_err_deg"]).all()
    # a pair stored the other way round: kpts0 are image 0's keypoints at idx0
    with h5py.File(res.plan.cache_path) as c, h5py.File(results / "features.h5") as f:
        t = c["matches/1"][()]
        k0 = f[f"{ps.frame_names[ps.pair_frames[1][0]]}.png/keypoints"][()].astype(np.float32)
        assert len(t) and np.array_equal(t["kpts0"], k0[t["idx0"]])
    assert pp["match_ms"].isna().all() and pp["extract_ms"].isna().all()  # no method.toml: time n/a
    runs = pd.read_parquet(tmp_path / "runs.parquet").iloc[0]
    assert runs["baseline"] == "results" and runs["baseline_source"] == f"files:{results}"
    assert json.loads(runs["baseline_sha256"]).keys() == {"features.h5", "matches.h5"}


def test_method_toml_names_the_row_and_the_files_enter_the_run_id(pairset, exported, tmp_path):
    results = tmp_path / "mine"
    shutil.copytree(exported / "results", results)
    base = plan_run(pairset, f"files:{exported / 'results'}", out_dir=tmp_path)
    moved = plan_run(pairset, f"files:{results}", out_dir=tmp_path)
    assert moved.run_id == base.run_id  # the same files in another folder are the same run
    (results / "method.toml").write_text('name = "sift-cpp"\nversion = "2.1"\ntime_per_pair_ms = 12.5\n')
    res = run_benchmark_detailed(pairset, f"files:{results}", out_dir=tmp_path, progress=False)
    assert res.run_id != base.run_id
    row = pd.read_parquet(tmp_path / "runs.parquet").set_index("run_id").loc[res.run_id]
    assert (row["baseline"], row["baseline_version"]) == ("sift-cpp", "2.1")
    summary = res.summary[(res.summary["group"] == "all")].set_index("metric")["value"]
    assert summary["median_time_per_pair_ms"] == 12.5
    with h5py.File(results / "matches.h5", "a") as h5:  # one match fewer: another run
        key = names_to_pair(
            *[f"{PairSet.open(pairset).frame_names[i]}.png" for i in PairSet.open(pairset).pair_frames[0]]
        )
        m0 = h5[key]["matches0"]
        m0[np.flatnonzero(m0[()] >= 0)[0]] = -1
    assert plan_run(pairset, f"files:{results}", out_dir=tmp_path).run_id != res.run_id
    (results / "method.toml").write_text('nme = "x"\n')
    with pytest.raises(InputError, match=r"method.toml: unknown keys \['nme'\] \(did you mean 'name'\?\)"):
        plan_run(pairset, f"files:{results}", out_dir=tmp_path)


def test_max_keypoints_does_not_apply(pairset, exported, tmp_path):
    with pytest.raises(ConfigError, match="scored as they are; max_keypoints \\(512\\) does not apply"):
        run_benchmark_detailed(
            pairset, f"files:{exported / 'results'}", {"max_keypoints": 512}, out_dir=tmp_path, progress=False
        )


def _broken(exported, tmp_path, edit) -> str:
    results = tmp_path / "broken"
    shutil.copytree(exported / "results", results)
    with h5py.File(results / "features.h5", "a") as f, h5py.File(results / "matches.h5", "a") as m:
        edit(f, m)
    return f"files:{results}"


def _first(h5, suffix):
    found = []
    h5.visit(lambda k: found.append(k) if k.endswith(suffix) else None)
    return sorted(found)[0]


@pytest.mark.parametrize(
    "edit, words",
    [
        (
            lambda f, m: f[_first(f, "/keypoints")].__setitem__((0, 0), 5000.0),
            ["features.h5", "keypoints outside the 320x240 image", "(first (5000,"],
        ),
        (
            lambda f, m: (lambda k: (f.__delitem__(k), f.create_dataset(k, data=np.zeros((4, 2), np.int32))))(
                _first(f, "/keypoints")
            ),
            ["features.h5", "dtype int32", "expected (N, 2) float"],
        ),
        (
            lambda f, m: (
                lambda k: (f.__delitem__(k), f.create_dataset(k, data=np.zeros((4, 3), np.float32)))
            )(_first(f, "/keypoints")),
            ["shape (4, 3)"],
        ),
        (
            lambda f, m: (lambda k: (m.__delitem__(k), m.create_dataset(k, data=np.zeros(3, np.float32))))(
                _first(m, "/matches0")
            ),
            ["matches.h5", "matches0", "expected (", "int, one entry per keypoint"],
        ),
        (
            lambda f, m: m[_first(m, "/matches0")].__setitem__(0, 30000),
            ["matches.h5", "indices outside -1..", "first 30000"],
        ),
        (
            lambda f, m: f.__delitem__(_first(f, "/keypoints").rsplit("/", 1)[0]),
            ["features.h5", "no keypoints for 1 of the", "write every image of the pairs file"],
        ),
    ],
)
def test_bad_files_are_one_line_naming_pair_and_dataset(pairset, exported, tmp_path, edit, words, capsys):
    name = _broken(exported, tmp_path, edit)
    assert (
        main(
            [
                "run",
                "--pairset",
                str(pairset),
                "--baseline",
                name,
                "--out",
                str(tmp_path / "o"),
                "--no-progress",
            ]
        )
        == 1
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and all(w in err[0] for w in words), err
    assert "pair " in err[0] or "image " in err[0] or "no keypoints" in err[0]


def test_a_matrix_takes_files_relative_to_its_toml(pairset, exported, tmp_path):
    (tmp_path / "m.toml").write_text(
        f'[matrix]\npairsets = ["{pairset}"]\nbaselines = ["files:{exported / "results"}", "sift-nn"]\n'
        f"max_keypoints = [128, 256]\n"
    )
    ids = run_matrix(tmp_path / "m.toml", tmp_path / "out", progress=False)
    runs = pd.read_parquet(tmp_path / "out" / "runs.parquet")
    assert len(ids) == 3 and sorted(runs["baseline"]) == ["results", "sift-nn", "sift-nn"]  # files: once
    rel = tmp_path / "sub"
    shutil.copytree(exported / "results", rel / "res")
    (rel / "m.toml").write_text(f'[matrix]\npairsets = ["{pairset}"]\nbaselines = ["files:res"]\n')
    assert run_matrix(rel / "m.toml", tmp_path / "out", progress=False)[0] in set(ids)  # same files, same run
