"""The runner's stages on a small synthetic forest: stage 1 on a subset and into another file,
resuming over interrupted and half-written items, failures that name their cause, stage 2 in
worker processes and provenance."""

import subprocess

import h5py
import numpy as np
import pandas as pd
import pytest

from forestbench.run import evaluate, export_predictions, plan_run, run_benchmark_detailed
from forestbench.run.predictions import FEATURES_KIND, MATCH_DTYPE_SPARSE, done_items, read_cache

from helpers import build_synth_pairset

SIFT = {"max_keypoints": 256}
TIMING = ["extract_ms", "match_ms", "estimate_ms"]


@pytest.fixture(scope="module")
def synth_pairset(tmp_path_factory):
    return build_synth_pairset(tmp_path_factory.mktemp("synth_stages"), frames=6, dynamic=False, max_gap=2)


def test_export_a_subset_into_another_file_then_the_rest(synth_pairset, tmp_path):
    """Stage 1 on chosen frames and pairs into a file of the caller's: only those are computed;
    finishing the rest there and evaluating from it gives the table of a plain run."""
    plan = plan_run(synth_pairset, "sift-nn", SIFT, out_dir=tmp_path / "a")
    other, other_features = tmp_path / "elsewhere.h5", tmp_path / "elsewhere-features.h5"
    frames = [int(f) for f in plan.frame_indices[:3]]
    pf = np.asarray(plan.pairset.pair_frames)
    pairs = [int(p) for p in plan.pair_indices if set(pf[p]) <= set(frames)]
    part = export_predictions(
        plan, frames=frames, pairs=pairs, cache_path=other, features_path=other_features, progress=False
    )
    assert part.extract_calls == 3 and part.match_calls == len(pairs) > 0
    assert not plan.cache_path.exists() and not plan.features_path.exists()
    with read_cache(other) as store, read_cache(other_features, FEATURES_KIND) as features:
        assert done_items(features.items) == set(frames) and done_items(store.items) == set(pairs)
    rest = export_predictions(plan, cache_path=other, features_path=other_features, progress=False)
    assert rest.frames_cached == 3 and rest.pairs_cached == len(pairs)
    assert rest.extract_calls == len(plan.frame_indices) - 3
    got = evaluate(plan, cache_path=other, features_path=other_features, progress=False).drop(columns=TIMING)
    ref = run_benchmark_detailed(synth_pairset, "sift-nn", SIFT, out_dir=tmp_path / "b", progress=False)
    pd.testing.assert_frame_equal(got, ref.per_pair.drop(columns=TIMING), check_exact=True)


def test_a_pair_before_its_frames_is_refused(synth_pairset, tmp_path):
    from forestbench.core.errors import CacheExistsError

    plan = plan_run(synth_pairset, "sift-nn", SIFT, out_dir=tmp_path)
    export_predictions(plan, frames=[1], pairs=[], progress=False)  # the features cache, without frame 0
    assert not plan.cache_path.exists()  # pairs=[]: the matches cache is not touched
    with pytest.raises(CacheExistsError, match=r"features/.*\.h5: frame 0 is not exported"):
        export_predictions(plan, frames=[], pairs=[0], progress=False)
    with pytest.raises(CacheExistsError, match="pair 0 is not exported"):
        evaluate(plan, progress=False)


def test_workers_give_the_same_table(synth_pairset, tmp_path):
    res = run_benchmark_detailed(synth_pairset, "sift-nn", SIFT, out_dir=tmp_path, progress=False)
    two = evaluate(res.plan, progress=False, workers=2)
    pd.testing.assert_frame_equal(
        two.drop(columns=["estimate_ms"]), res.per_pair.drop(columns=["estimate_ms"]), check_exact=True
    )


def test_half_written_items_are_replaced(synth_pairset, tmp_path):
    first = run_benchmark_detailed(
        synth_pairset, "sift-nn", SIFT, out_dir=tmp_path, max_pairs=5, progress=False
    )
    with h5py.File(first.plan.features_path, "a") as h5:
        del h5["features/1"].attrs["done"]  # as a kill between the datasets and the flag leaves it
        del h5["features/2/descriptors"]  # ... or between two of its datasets
        del h5["features/2"].attrs["done"]
    with h5py.File(first.plan.cache_path, "a") as h5:
        del h5["matches/2"].attrs["done"]
        del h5["matches/3"].attrs["session"]  # ... or between the table and its attributes
        del h5["matches/3"].attrs["done"]
    (tmp_path / "runs.parquet").unlink()  # else the rerun reuses the stored tables
    again = run_benchmark_detailed(
        synth_pairset, "sift-nn", SIFT, out_dir=tmp_path, max_pairs=5, progress=False
    )
    assert again.export.frames_computed == 2 and again.export.pairs_computed == 2
    with h5py.File(first.plan.cache_path, "r") as h5, h5py.File(first.plan.features_path, "r") as fh5:
        assert h5["matches/3"].attrs["session"] == again.export.session and h5["matches/3"].attrs["done"]
        assert (
            "descriptors" in fh5["features/2"] and fh5["features/2"].attrs["session"] == again.export.session
        )
        assert h5["matches/4"].attrs["session"] == first.export.session
    assert again.per_pair.drop(columns=TIMING).equals(first.per_pair.drop(columns=TIMING))


def test_interrupted_export_keeps_every_finished_item(synth_pairset, tmp_path):
    """Ctrl-C during the 4th extract call: the 3 frames before it are in the cache, the rerun
    computes only the rest."""
    from forestbench.baselines import get_baseline

    model = get_baseline("sift-nn", **SIFT)
    extract, calls = model.extract, []

    def interrupted(view):
        calls.append(view.name)
        if len(calls) == 4:
            raise KeyboardInterrupt
        return extract(view)

    model.extract = interrupted
    with pytest.raises(KeyboardInterrupt):
        run_benchmark_detailed(
            synth_pairset, "sift-nn", SIFT, out_dir=tmp_path, progress=False, baseline_obj=model
        )
    res = run_benchmark_detailed(synth_pairset, "sift-nn", SIFT, out_dir=tmp_path, progress=False)
    assert res.export.frames_cached == 3 and res.export.frames_computed == len(res.plan.frame_indices) - 3


def test_a_pair_without_matches_is_stored_and_scored_as_a_failure(synth_pairset, tmp_path):
    from forestbench.baselines import get_baseline
    from forestbench.core.types import Matches

    model = get_baseline("sift-nn", **SIFT)
    match, calls = model.match, []

    def none_for_the_second(f0, f1):
        calls.append(1)
        if len(calls) != 2:
            return match(f0, f1)
        e2, e = np.zeros((0, 2), np.float32), np.zeros(0, np.int64)
        return Matches(e2, e2.copy(), np.zeros(0, np.float32), e, e.copy())

    model.match = none_for_the_second
    res = run_benchmark_detailed(
        synth_pairset, "sift-nn", SIFT, out_dir=tmp_path, max_pairs=3, progress=False, baseline_obj=model
    )
    row = res.per_pair.set_index("pair_idx").loc[1]
    assert row["n_matches"] == 0 and row["n_inliers"] == 0 and np.isinf(row["pose_err_deg"])
    assert (res.per_pair.set_index("pair_idx").loc[[0, 2], "pose_err_deg"] < 10).all()
    with h5py.File(res.plan.cache_path, "r") as h5:
        assert h5["matches/1"].shape == (0,) and h5["matches/1"].dtype == MATCH_DTYPE_SPARSE


def test_missing_image_names_the_file_and_keeps_finished_frames(tmp_path):
    from forestbench.core.errors import InputError
    from forestbench.loaders import PairSet

    pairset = build_synth_pairset(tmp_path, frames=6, dynamic=False, max_gap=1)
    victim = PairSet.open(pairset).image_path(4)
    moved = victim.with_name(victim.name + ".away")
    victim.rename(moved)
    with pytest.raises(InputError, match=victim.name):
        run_benchmark_detailed(pairset, "sift-nn", SIFT, out_dir=tmp_path / "out", progress=False)
    moved.rename(victim)
    res = run_benchmark_detailed(pairset, "sift-nn", SIFT, out_dir=tmp_path / "out", progress=False)
    assert res.export.frames_cached == 4 and res.export.frames_computed == 2  # frames 0-3 kept


def test_the_cli_runs_at_a_fixed_default_thread_count_and_records_it(synth_pairset, tmp_path):
    """No --threads: DEFAULT_THREADS (1), not the process's or every core; runs.parquet says so."""
    import torch

    from forestbench.cli import main
    from forestbench.run.provenance import DEFAULT_THREADS
    from forestbench.run.results import read_results

    cmd = [
        "run",
        "--pairset",
        str(synth_pairset),
        "--baseline",
        "orb-nn",
        "--max-keypoints",
        "64",
        "--max-pairs",
        "2",
        "--no-progress",
        "--out",
        str(tmp_path),
    ]
    torch.set_num_threads(2)
    assert main(cmd) == 0 and torch.get_num_threads() == DEFAULT_THREADS == 1
    assert read_results(tmp_path)["runs"]["threads"].tolist() == [1]
    assert (
        main(cmd + ["--threads", "2"]) == 0
    )  # the threads are not in the run id: its stored tables are kept
    assert read_results(tmp_path)["runs"]["threads"].tolist() == [1]
    assert main(cmd + ["--threads", "2", "--overwrite"]) == 0
    assert read_results(tmp_path)["runs"]["threads"].tolist() == [2]  # the same run, replaced


def test_provenance_equals_the_tools():
    import shutil
    from importlib.metadata import version
    from pathlib import Path

    from forestbench.run import provenance

    git = shutil.which("git")
    if git is not None:
        out = subprocess.run(
            [git, "rev-parse", "HEAD"], cwd=Path(provenance.__file__).parent, capture_output=True, text=True
        )
        if out.returncode == 0:
            assert provenance.git_sha() == out.stdout.strip()
    assert provenance.package_version("numpy") == version("numpy")
    assert provenance.package_version("no-such-distribution-xyz") == ""
