"""benchmarks/bench_runner.py's split of a run's times into a cost per pair and a cost per run, on
hand-computed numbers (the per-pair harness target judges the slope, not one run's share)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import h5py
import numpy as np
import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_runner.py"


def _bench_runner():
    spec = importlib.util.spec_from_file_location("bench_runner", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _run(n_pairs: int, per_pair: dict, per_run: dict) -> dict:
    return {"n_pairs": n_pairs, **{k: per_run[k] + per_pair[k] * n_pairs for k in per_pair}}


def test_marginal_splits_slope_and_intercept():
    br = _bench_runner()
    # by hand: a pair costs 100 ms of wall (90 model + 10 harness) and 80 ms of CPU (72 + 8); a run
    # costs 300 ms of harness whatever its size (wall), 200 ms CPU, and no model time.
    per_pair = {
        "wall": 100.0,
        "model": 90.0,
        "harness": 10.0,
        "cpu": 80.0,
        "cpu_model": 72.0,
        "cpu_harness": 8.0,
    }
    per_run = {
        "wall": 300.0,
        "model": 0.0,
        "harness": 300.0,
        "cpu": 200.0,
        "cpu_model": 0.0,
        "cpu_harness": 200.0,
    }
    small, large = _run(29, per_pair, per_run), _run(125, per_pair, per_run)
    m = br.marginal(small, large)
    for k in br.TIMES:
        assert m["per_pair"][k] == pytest.approx(per_pair[k])
        assert m["per_run"][k] == pytest.approx(per_run[k])
    assert m["pct"] == pytest.approx(10.0) and m["cpu_pct"] == pytest.approx(10.0)
    # the small run's own share counts the fixed cost: (300 + 290) / (300 + 2900)
    assert 100 * small["harness"] / small["wall"] == pytest.approx(100 * 590 / 3200)
    assert m["n_pairs"] == (29, 125)
    with pytest.raises(ValueError, match="has 29 pairs, not more than 125"):
        br.marginal(large, small)


def test_pairs_within_counts_the_leading_pairs_of_the_first_frames(tmp_path):
    br = _bench_runner()
    path = tmp_path / "ps.h5"
    idx = np.array([[0, 1], [0, 2], [1, 2], [1, 3], [2, 3], [2, 4], [3, 4]])
    with h5py.File(path, "w") as h5:
        h5["pairs/idx"] = idx
    assert br.pairs_within(path, 3) == 3  # (0,1) (0,2) (1,2): frames 0-2 only
    assert br.pairs_within(path, 4) == 5
    assert br.pairs_within(path, 5) == 7  # every pair
    assert br.pairs_within(path, 1) == 0
