"""benchmarks/bench_train.py: the final line's numbers and the pass rule, from a hand-made table."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pandas as pd
import pytest

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_train.py"
_spec = importlib.util.spec_from_file_location("bench_train", _PATH)
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)


def _table(values: dict) -> pd.DataFrame:
    """values: {(split, method): (ap, max_recall, failure_rate)}."""
    rows = []
    for (split, method), (ap, rec, fail) in values.items():
        for metric, v in (("ap", ap), ("max_recall", rec), ("failure_rate", fail)):
            rows.append({"split": split, "method": method, "metric": metric, "value": v})
    return pd.DataFrame(rows)


VALUES = {
    ("hard_a", "forestglue"): (0.70, 0.80, 0.10),
    ("hard_a", "step0"): (0.60, 0.74, 0.10),
    ("hard_a", "mnn_similarity"): (0.55, 0.72, 0.20),
    ("hard_a", "mnn_ratio"): (0.62, 0.72, 0.20),
    ("hard_b", "forestglue"): (0.66, 0.78, 0.05),
    ("hard_b", "step0"): (0.61, 0.70, 0.05),
    ("hard_b", "mnn_similarity"): (0.58, 0.71, 0.05),
    ("hard_b", "mnn_ratio"): (0.60, 0.71, 0.05),
    ("easy", "forestglue"): (0.90, 0.97, 0.0),
    ("easy", "step0"): (0.93, 0.97, 0.0),
    ("easy", "mnn_similarity"): (0.92, 0.98, 0.0),
    ("easy", "mnn_ratio"): (0.91, 0.98, 0.0),
}


def test_gains_by_hand():
    g = bench.gains(_table(VALUES))
    # draw A: 0.70 - max(0.60, 0.55, 0.62) = 0.08; draw B: 0.66 - 0.61 = 0.05 -> the smaller
    assert g["ap_gain"] == pytest.approx(0.05)
    # max recall against MNN: 0.80 - 0.72 = 0.08, 0.78 - 0.71 = 0.07
    assert g["max_recall_gain"] == pytest.approx(0.07)
    assert g["forestglue_ap"] == pytest.approx(0.68) and g["best_control_ap"] == pytest.approx(0.615)
    assert g["saturated_ap_gain"] == pytest.approx(0.90 - 0.93)
    assert g["failure_ok"] and g["passed"]


def test_pass_needs_every_condition():
    worse = dict(VALUES)
    worse[("hard_b", "forestglue")] = (0.66, 0.78, 0.06)  # more homography failures than MNN
    g = bench.gains(_table(worse))
    assert not g["failure_ok"] and not g["passed"]
    small = dict(VALUES)
    small[("hard_b", "forestglue")] = (0.64, 0.78, 0.05)  # gain 0.03 on one draw
    assert bench.gains(_table(small))["ap_gain"] == pytest.approx(0.03)
    assert not bench.gains(_table(small))["passed"]
