"""Result bundles: the round trip, tampered bundles refused (one line naming the bundle), bundles merged,
and one protocol hash per protocol version across inputs."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import pandas as pd
import pytest

from forestbench.cli import main
from forestbench.core.errors import CacheExistsError, InputError
from forestbench.leaderboard import load_results
from forestbench.leaderboard.bundle import (
    BUNDLE_SCHEMA_VERSION,
    MANIFEST,
    RunFilter,
    open_inputs,
    read_manifest,
    write_bundle,
)
from forestbench.protocols import get_protocol

HASH_A = get_protocol("tartanair-forest-test").protocol_hash()  # the installed protocol's pair list
HASH_B = "b" * 64


def _run(run_id: str, baseline: str, protocol: str = "", phash: str = "", coverage=float("nan")) -> dict:
    return {
        "run_id": run_id,
        "baseline": baseline,
        "config_json": json.dumps({"max_keypoints": 2048}),
        "config_hash": f"cfg-{run_id}",
        "pairset": f"/data/{protocol or 'custom'}.h5",
        "pairset_hash": f"ps-{protocol}",
        "dataset": "tartanair",
        "max_keypoints": 2048,
        "estimator": "poselib",
        "ransac_th_px": 0.5,
        "device": "cpu",
        "threads": 1,
        "torch_version": "2.13.0",
        "forestbench_version": "0.1.0",
        "git_sha": "deadbeef",
        "started_at": "2026-01-01T00:00:00+00:00",
        "licences": "[]",
        "weights_sha256": "{}",
        "protocol": protocol,
        "protocol_version": "1" if protocol else "",
        "protocol_hash": phash,
        "protocol_coverage": coverage,
    }


def write_folder(root: Path, runs: list[dict], auc: dict[str, float]) -> Path:
    """A results folder: runs.parquet, summary rows per run (AUC@10 = ``auc[run_id]``), 3 per-pair rows."""
    root.mkdir(parents=True, exist_ok=True)
    pd.DataFrame(runs).to_parquet(root / "runs.parquet", index=False)
    summary = [
        {"run_id": r, "dataset": "tartanair", "group": "all", "metric": m, "value": v, "n": 3}
        for r, a in auc.items()
        for m, v in (("pose_auc@10deg", a), ("n_pairs", 3.0))
    ]
    pd.DataFrame(summary).to_parquet(root / "summary.parquet", index=False)
    per_pair = [
        {"run_id": r, "pair_idx": k, "group": "g", "pose_err_deg": float(k) + a}
        for r, a in auc.items()
        for k in range(3)
    ]
    pd.DataFrame(per_pair).to_parquet(root / "per_pair.parquet", index=False)
    (root / "plots").mkdir(exist_ok=True)
    for r in auc:
        (root / "plots" / f"traj_{r}_seq.png").write_bytes(b"\x89PNG fake " + r.encode())
    return root


@pytest.fixture()
def folder(tmp_path) -> Path:
    return write_folder(
        tmp_path / "results",
        [
            _run("r1", "sift-nn", "tartanair-forest-test", HASH_A, 1.0),
            _run("r2", "aliked-nn", "tartanair-forest-test", HASH_A, 1.0),
            _run("r3", "orb-nn"),
        ],
        {"r1": 0.25, "r2": 0.5, "r3": 0.125},
    )


def _frames(paths) -> dict[str, pd.DataFrame]:
    with open_inputs([Path(p) for p in paths]) as folders:
        res = load_results(folders)
    return {"runs": res.runs, "summary": res.summary, "per_pair": res.per_pair}


def test_round_trip_keeps_every_row_of_the_chosen_runs(folder, tmp_path):
    info = write_bundle([folder], tmp_path / "b.zip", RunFilter(protocols=("tartanair-forest-test",)))
    assert info.run_ids == ("r1", "r2")
    manifest = read_manifest(info.path)
    assert manifest["schema_version"] == BUNDLE_SCHEMA_VERSION
    assert {r["run_id"]: r["protocol_hash"] for r in manifest["runs"]} == {"r1": HASH_A, "r2": HASH_A}
    assert {f["path"] for f in manifest["files"]} == {
        "runs.parquet",
        "summary.parquet",
        "per_pair.parquet",
        "plots/traj_r1_seq.png",
        "plots/traj_r2_seq.png",
    }
    got, want = _frames([info.path]), _frames([folder])
    for name, df in got.items():
        keep = want[name][want[name]["run_id"].isin(["r1", "r2"])].reset_index(drop=True)
        pd.testing.assert_frame_equal(
            df.sort_values(list(df.columns[:2])).reset_index(drop=True),
            keep.sort_values(list(keep.columns[:2])).reset_index(drop=True),
            check_dtype=False,
        )
    # provenance travels: the whole runs row
    row = got["runs"].set_index("run_id").loc["r1"]
    assert row["git_sha"] == "deadbeef" and row["protocol_coverage"] == 1.0


def test_the_same_runs_give_the_same_bytes(folder, tmp_path, monkeypatch):
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    a = write_bundle([folder], tmp_path / "a.zip", RunFilter(run_ids=("r3",))).path.read_bytes()
    b = write_bundle([folder], tmp_path / "b.zip", RunFilter(run_ids=("r3",))).path.read_bytes()
    assert a == b


def test_filters_and_their_errors(folder, tmp_path):
    assert write_bundle([folder], tmp_path / "all.zip").run_ids == ("r1", "r2", "r3")
    assert write_bundle([folder], tmp_path / "b.zip", RunFilter(baselines=("orb-nn", "sift-nn"))).run_ids == (
        "r1",
        "r3",
    )
    with pytest.raises(InputError, match=r"run ids \['nope'\] are not in runs.parquet"):
        write_bundle([folder], tmp_path / "c.zip", RunFilter(run_ids=("nope",)))
    with pytest.raises(InputError, match="no run of .* matches the filter"):
        write_bundle([folder], tmp_path / "c.zip", RunFilter(protocols=("finnforest-paper",)))
    with pytest.raises(CacheExistsError):
        write_bundle([folder], tmp_path / "all.zip")
    assert not (tmp_path / "c.zip").exists()


def _rewrite(src: Path, dst: Path, change) -> Path:
    """Copy bundle ``src`` to ``dst`` with ``change(name, bytes) -> bytes | None`` (None drops the entry)."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for name in zin.namelist():
            data = change(name, zin.read(name))
            if data is not None:
                zout.writestr(name, data)
    return dst


def _edit_manifest(edit):
    def change(name, data):
        if name != MANIFEST:
            return data
        m = json.loads(data)
        edit(m)
        return json.dumps(m).encode()

    return change


def _other_summary(name, data):
    if name != "summary.parquet":
        return data
    import io

    df = pd.read_parquet(io.BytesIO(data))
    df.loc[df["metric"] == "pose_auc@10deg", "value"] = 0.99
    buf = io.BytesIO()
    df.to_parquet(buf, index=False)
    return buf.getvalue()


def _extra_file(name, data):
    return data


@pytest.mark.parametrize(
    "change, message",
    [
        (_other_summary, r"summary.parquet: sha256 does not match the manifest"),
        (
            _edit_manifest(lambda m: m.update(schema_version=99)),
            r"bundle schema_version 99; .* reads schema_version 1",
        ),
        (_edit_manifest(lambda m: m.update(kind="zip")), r"kind is not 'forestbench-results-bundle'"),
        (
            _edit_manifest(lambda m: m["runs"][0].update(protocol_hash=HASH_B)),
            r"run r1: protocol in the manifest",
        ),
        (
            _edit_manifest(lambda m: m["runs"].pop()),
            r"the manifest's runs \['r1'\] differ from runs.parquet's",
        ),
        (_edit_manifest(lambda m: m["files"].pop(0)), r"files not in the manifest: \['per_pair.parquet'\]"),
        (lambda n, d: None if n == "summary.parquet" else d, r"missing from the zip: \['summary.parquet'\]"),
        (lambda n, d: None if n == MANIFEST else d, r"not a forestbench bundle: no manifest.json"),
    ],
)
def test_a_tampered_bundle_is_refused_naming_it(folder, tmp_path, change, message):
    good = write_bundle([folder], tmp_path / "good.zip", RunFilter(run_ids=("r1", "r2"))).path
    bad = _rewrite(good, tmp_path / "bad.zip", change)
    with pytest.raises(InputError, match=message) as info:
        _frames([folder, bad])
    text = str(info.value)
    assert text.startswith(f"{bad}: ") and "\n" not in text


def test_unsafe_entries_and_non_zip_files_are_refused(folder, tmp_path):
    good = write_bundle([folder], tmp_path / "good.zip", RunFilter(run_ids=("r3",))).path
    with zipfile.ZipFile(_rewrite(good, tmp_path / "slip.zip", lambda n, d: d), "a") as zf:
        zf.writestr("../evil.txt", b"x")
    with pytest.raises(InputError, match=r"unexpected entries \['../evil.txt'\]"):
        read_manifest(tmp_path / "slip.zip")
    assert not (tmp_path / "evil.txt").exists()
    (tmp_path / "notes.zip").write_text("not a zip")
    with pytest.raises(InputError, match="notes.zip: not a forestbench bundle"):
        read_manifest(tmp_path / "notes.zip")


def test_two_bundles_and_a_folder_merge(folder, tmp_path):
    mine = write_bundle([folder], tmp_path / "mine.zip", RunFilter(run_ids=("r1",))).path
    other = write_folder(
        tmp_path / "other",
        [_run("o1", "disk-nn", "tartanair-forest-test", HASH_A, 1.0), _run("r3", "orb-nn")],
        {"o1": 0.75, "r3": 0.125},
    )
    theirs = write_bundle([other], tmp_path / "theirs.zip").path
    got = _frames([mine, theirs, folder])
    assert sorted(got["runs"]["run_id"]) == ["o1", "r1", "r2", "r3"]  # r3 in two inputs: one run
    auc = got["summary"].query("metric == 'pose_auc@10deg'").set_index("run_id")["value"].to_dict()
    assert auc == {"r1": 0.25, "o1": 0.75, "r3": 0.125, "r2": 0.5}


def test_another_protocol_hash_is_refused_naming_the_bundle(folder, tmp_path):
    other = write_folder(
        tmp_path / "other",
        [
            _run("o1", "disk-nn", "tartanair-forest-test", HASH_B, 1.0),
        ],
        {"o1": 0.75},
    )
    theirs = write_bundle([other], tmp_path / "theirs.zip").path
    with pytest.raises(
        InputError, match=r"theirs.zip: run o1: protocol tartanair-forest-test version 1 with hash bbbb"
    ):
        _frames([folder, theirs])
    # a partial pair set carries the canonical hash too (its coverage says how much is there)
    partial = write_folder(
        tmp_path / "partial", [_run("p1", "disk-nn", "tartanair-forest-test", HASH_A, 0.5)], {"p1": 0.5}
    )
    part = write_bundle([partial], tmp_path / "partial.zip").path
    assert "p1" in set(_frames([folder, part])["runs"]["run_id"])
    other = write_folder(
        tmp_path / "other-partial", [_run("p2", "disk-nn", "tartanair-forest-test", HASH_B, 0.5)], {"p2": 0.5}
    )
    with pytest.raises(InputError, match="run p2: protocol tartanair-forest-test"):
        _frames([folder, write_bundle([other], tmp_path / "p2.zip").path])


def test_a_protocol_whose_pairs_come_from_the_download_takes_the_first_inputs_hash(tmp_path):
    # tartanair-forest-vo: gascola's lengths are the download's, so no installed hash exists
    a = write_folder(
        tmp_path / "a", [_run("v1", "forestvo", "tartanair-forest-vo", HASH_B, 1.0)], {"v1": 0.5}
    )
    b = write_folder(
        tmp_path / "b", [_run("v2", "forestvo", "tartanair-forest-vo", "c" * 64, 1.0)], {"v2": 0.5}
    )
    assert len(_frames([a])["runs"]) == 1
    bundle = write_bundle([b], tmp_path / "b.zip").path
    with pytest.raises(InputError, match=rf"{bundle}: run v2: .* but {a} has bbbbbbbbbbbb"):
        _frames([a, bundle])


def test_cli_bundle_then_leaderboard_build(folder, tmp_path, capsys):
    out = tmp_path / "cli.zip"
    assert main(["bundle", str(folder), "--run", "r2", "--out", str(out)]) == 0
    assert "1 runs" in capsys.readouterr().out
    # --no-progress: the error alone on stderr, no bar before it
    assert main(["leaderboard", "build", str(out), "--out", str(tmp_path / "site"), "--no-progress"]) == 0
    md = (tmp_path / "site" / "leaderboard.md").read_text()
    assert "aliked-nn" in md and "sift-nn" not in md
    bad = _rewrite(out, tmp_path / "cli-bad.zip", _other_summary)
    argv = ["leaderboard", "build", str(bad), "--out", str(tmp_path / "site2")]
    assert main([*argv, "--no-progress"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"forestbench: error: {bad}: ") and "\n" not in err
