"""Bootstrap intervals and paired comparisons (forestbench/metrics/bootstrap.py, results.summarise).

The coverage tests simulate benchmarks whose true pose AUC is known in closed form: per-pair
pose errors are log-normal, exp(mu + s z), with z a standard normal that is correlated along a
trajectory (AR(1)) and, for several trajectories, between the pairs of one trajectory. For
e = exp(mu + s z) the AUC of the recall curve up to T is E[max(0, 1 - e/T)] =
Phi(a) - exp(mu + s^2/2) Phi(a - s) / T with a = (ln T - mu) / s.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pandas as pd
import pytest

from forestbench.metrics import bootstrap as bs
from forestbench.metrics.pose import pose_auc

MU, SIGMA, T_DEG = math.log(6.0), 1.0, 10.0


def _phi(x: float) -> float:
    return 0.5 * (1.0 + math.erf(x / math.sqrt(2.0)))


def true_auc(mu: float = MU, s: float = SIGMA, t: float = T_DEG) -> float:
    a = (math.log(t) - mu) / s
    return _phi(a) - math.exp(mu + s * s / 2.0) * _phi(a - s) / t


def ar1(rng: np.random.Generator, rows: int, n: int, rho: float) -> np.ndarray:
    """(rows, n) stationary AR(1) series with unit variance and lag-1 correlation rho."""
    z = np.empty((rows, n))
    z[:, 0] = rng.standard_normal(rows)
    eps = rng.standard_normal((rows, n)) * math.sqrt(1.0 - rho * rho)
    for t in range(1, n):
        z[:, t] = rho * z[:, t - 1] + eps[:, t]
    return z


def coverage(errors: np.ndarray, groups: np.ndarray, config: bs.BootstrapConfig) -> float:
    """Fraction of simulated benchmarks (rows of errors) whose AUC@10deg interval holds the true AUC.

    This is what ``bs.intervals`` does for each benchmark, except that all benchmarks share one
    set of resamples (drawing them is most of the cost; the benchmarks stay independent).
    """
    truth = true_auc()
    weights = bs.resample_weights(groups, config.n_resamples, bs.rng_for("coverage"), config)
    factor = bs.widening(bs.n_units(groups, config), config.level)
    ones = np.ones((1, len(groups)))
    hits = 0
    for e in errors:
        lo, hi = bs.widened_interval(bs.weighted_pose_auc(e, weights, T_DEG), bs.weighted_pose_auc(e, ones, T_DEG),
                                     factor, config.level)
        hits += lo[0] <= truth <= hi[0]
    return hits / len(errors)


def test_coverage_helper_is_intervals():
    rng = np.random.default_rng(2)
    e = rng.exponential(10.0, 80)
    g = np.repeat(np.arange(4), 20)
    cfg = replace(bs.DEFAULT_CONFIG, n_resamples=300)
    (iv,) = bs.intervals(lambda w: bs.weighted_pose_auc(e, w, T_DEG), g, "coverage", cfg)
    truth = true_auc()
    assert coverage(e[None], g, cfg) == float(iv.low <= truth <= iv.high)


# ------------------------------------------------------------------ statistics

def test_true_auc_formula_matches_monte_carlo():
    e = np.exp(MU + SIGMA * np.random.default_rng(0).standard_normal(400_000))
    assert abs(pose_auc(e, [T_DEG])["pose_auc@10deg"] - true_auc()) < 0.003


def test_weighted_pose_auc_equals_pose_auc_of_the_resample():
    rng = np.random.default_rng(1)
    for trial in range(100):
        n = int(rng.integers(1, 25))
        e = rng.exponential(8.0, n)
        e[rng.random(n) < 0.2] = np.inf
        if trial % 4 == 0:
            e[: min(3, n)] = 10.0  # errors exactly at a threshold
        w = rng.integers(0, 3, (4, n)).astype(np.float64)
        got = bs.weighted_pose_auc(e, w, [5.0, 10.0, 20.0])
        for r in range(4):
            drawn = np.repeat(e, w[r].astype(int))
            if not len(drawn):
                assert np.isnan(got[r]).all()
                continue
            ref = pose_auc(drawn, [5.0, 10.0, 20.0])
            np.testing.assert_allclose(got[r], list(ref.values()), rtol=0, atol=1e-12)


def test_weighted_mean_by_hand():
    v = np.array([1.0, np.nan, 3.0, 4.0])
    w = np.array([[1, 1, 1, 1], [0, 1, 0, 0], [2, 0, 0, 1]], dtype=np.float64)
    np.testing.assert_allclose(bs.weighted_mean(v, w), [8 / 3, np.nan, 2.0])
    np.testing.assert_allclose(bs.weighted_mean(np.c_[v, 2 * v], w)[:, 1], [16 / 3, np.nan, 4.0])


def test_circular_blocks_are_contiguous_and_wrap():
    rng = np.random.default_rng(3)
    starts = np.random.default_rng(3).integers(0, 7, size=(5, 3))  # the draws the function makes
    counts = bs.circular_block_counts(7, 3, 5, rng)
    for r in range(5):
        idx = ((starts[r][:, None] + np.arange(3)).ravel()[:7]) % 7
        np.testing.assert_array_equal(counts[r], np.bincount(idx, minlength=7))
    assert (counts.sum(axis=1) == 7).all()
    # a block as long as the group, from any start, is the whole group once
    assert (bs.circular_block_counts(6, 6, 20, rng) == 1).all()


def test_resample_weights_groups_and_blocks():
    cfg = bs.BootstrapConfig(min_groups=3, block_len=4)
    rng = np.random.default_rng(0)
    groups = np.repeat(["a", "b", "c"], [2, 3, 5])
    w = bs.resample_weights(groups, 50, rng, cfg)
    for g in "abc":  # whole groups: one multiplicity per group
        assert (w[:, groups == g] == w[:, groups == g][:, :1]).all()
    np.testing.assert_array_equal(w[:, [0, 2, 5]].sum(axis=1), 3)  # 3 groups drawn per resample
    assert bs.scheme(groups, cfg) == "groups"
    few = replace(cfg, min_groups=4)  # 3 < 4 groups: blocks inside each group, sizes kept
    w = bs.resample_weights(groups, 50, rng, few)
    for g in "abc":
        assert (w[:, groups == g].sum(axis=1) == (groups == g).sum()).all()
    assert bs.scheme(groups, few) == "blocks:1"  # every group cut into >= 4 blocks
    assert bs.scheme(np.zeros(200), bs.DEFAULT_CONFIG) == f"blocks:{bs.DEFAULT_CONFIG.block_len}"


def test_t_quantiles_and_widening():
    # Student's t table values
    for df, t in [(1, 12.706), (2, 4.303), (4, 2.776), (9, 2.262), (29, 2.045)]:
        assert abs(bs.t_quantile(0.975, df) - t) < 0.01, df
    assert abs(bs.normal_quantile(0.975) - 1.959964) < 1e-6
    assert abs(bs.widening(1e6, 0.95) - 1.0) < 1e-4
    assert bs.widening(5, 0.95) == pytest.approx(math.sqrt(5 / 4) * 2.776 / 1.96, rel=0.005)
    assert math.isnan(bs.widening(1, 0.95))


# ------------------------------------------------------------------ coverage (known answer)

def test_block_bootstrap_covers_the_true_auc_on_one_correlated_trajectory():
    """1,000 simulated benchmarks of one 600-pair trajectory (AR(1), rho 0.3): default blocks."""
    rng = np.random.default_rng(11)
    n = 600
    errors = np.exp(MU + SIGMA * ar1(rng, 1000, n, 0.3))
    cfg = replace(bs.DEFAULT_CONFIG, n_resamples=1000)
    assert bs.scheme(np.zeros(n), cfg) == "blocks:20"
    assert 0.93 <= coverage(errors, np.zeros(n), cfg) <= 0.97
    # the iid bootstrap (every pair its own group) ignores the correlation: too narrow
    assert coverage(errors, np.arange(n), replace(cfg, min_groups=1)) < 0.88


def test_group_bootstrap_covers_the_true_auc_on_strongly_correlated_trajectories():
    """1,000 simulated benchmarks of 30 trajectories x 20 pairs, strongly correlated within each."""
    rng = np.random.default_rng(12)
    n_traj, m, rho, shared = 30, 20, 0.9, 0.3
    z = ar1(rng, 1000 * n_traj, m, rho).reshape(1000, n_traj, m)
    u = rng.standard_normal((1000, n_traj, 1))  # a per-trajectory difficulty
    errors = np.exp(MU + SIGMA * (math.sqrt(1 - shared) * z + math.sqrt(shared) * u)).reshape(1000, -1)
    groups = np.repeat(np.arange(n_traj), m)
    cfg = replace(bs.DEFAULT_CONFIG, n_resamples=1000)
    assert bs.scheme(groups, cfg) == "groups"
    assert 0.93 <= coverage(errors, groups, cfg) <= 0.97
    assert coverage(errors, np.arange(n_traj * m), replace(cfg, min_groups=1)) < 0.6


# ------------------------------------------------------------------ paired comparisons

def _auc10(v, w):
    return bs.weighted_pose_auc(v, w, 10.0)


def test_same_method_twice_is_never_different():
    rng = np.random.default_rng(5)
    groups = np.repeat(np.arange(12), 25)
    for k in range(20):
        e = rng.exponential(12.0, len(groups))
        e[rng.random(len(groups)) < 0.1] = np.inf
        d = bs.paired_difference(e, e.copy(), groups, _auc10, f"k{k}")
        assert (d.diff, d.low, d.high) == (0.0, 0.0, 0.0)
        assert not d.significant


def test_clearly_different_methods_are_different():
    rng = np.random.default_rng(6)
    groups = np.repeat(np.arange(3), 100)  # few groups: blocks inside each
    e = np.exp(MU + SIGMA * ar1(rng, 1, 300, 0.5)[0])
    worse = e * 1.5 + rng.exponential(1.0, 300)  # every pair worse
    d = bs.paired_difference(e, worse, groups, _auc10, "all")
    assert d.diff > 0.05 and d.low > 0 and d.significant
    d2 = bs.paired_difference(worse, e, groups, _auc10, "all")
    assert d2.high < 0 and d2.significant


def test_same_method_with_noise_is_rarely_different():
    """Two noisy runs of one method (same distribution): marked different in about 5 % of benchmarks."""
    rng = np.random.default_rng(8)
    groups = np.repeat(np.arange(15), 20)
    cfg = replace(bs.DEFAULT_CONFIG, n_resamples=200)
    flagged = 0
    for k in range(200):
        base = ar1(rng, 1, 300, 0.8)[0]
        a = np.exp(MU + SIGMA * (base + 0.3 * rng.standard_normal(300)))
        b = np.exp(MU + SIGMA * (base + 0.3 * rng.standard_normal(300)))
        flagged += bs.paired_difference(a, b, groups, _auc10, f"k{k}", cfg).significant
    assert flagged / 200 <= 0.10


def test_intervals_are_identical_across_reruns_and_keyed():
    rng = np.random.default_rng(9)
    e = rng.exponential(10.0, 120)
    g = np.repeat(np.arange(4), 30)
    a = bs.intervals(lambda w: bs.weighted_pose_auc(e, w, [5.0, 10.0]), g, "all")
    b = bs.intervals(lambda w: bs.weighted_pose_auc(e, w, [5.0, 10.0]), g, "all")
    assert a == b
    c = bs.intervals(lambda w: bs.weighted_pose_auc(e, w, [5.0, 10.0]), g, "Easy")
    assert c != a  # another key draws other resamples


def test_mean_interval_needs_five_items():
    mean, iv = bs.mean_interval([1.0, 2.0, 3.0, 4.0], "ate")
    assert mean == 2.5 and math.isnan(iv.low) and iv.scheme == ""
    vals = [1.0, 2.0, 3.0, 4.0, 10.0, float("nan")]
    mean, iv = bs.mean_interval(vals, "ate")
    assert mean == 4.0 and iv.scheme == "items"
    assert iv.low < 4.0 < iv.high
    assert bs.mean_interval(vals, "ate") == (mean, iv)


def test_widened_intervals_stay_in_the_metric_range():
    """Few units widen a lot (t with few degrees of freedom); an AUC interval still stays in [0, 1]."""
    e = np.array([0.5, 30.0, 40.0, 50.0, 35.0, 45.0, 60.0, 33.0])  # 8 pairs: blocks of 2, 4 units
    stat = lambda w: bs.weighted_pose_auc(e, w, 10.0)  # noqa: E731
    (free,) = bs.intervals(stat, np.zeros(8), "k")
    (held,) = bs.intervals(stat, np.zeros(8), "k", limits=(0.0, 1.0))
    assert free.low < 0.0 and held.low == 0.0 and held.high == min(free.high, 1.0)


def test_config_is_checked():
    with pytest.raises(ValueError, match="block_len"):
        bs.BootstrapConfig(block_len=0)
    with pytest.raises(ValueError, match="level"):
        bs.BootstrapConfig(level=1.0)
    assert bs.DEFAULT_CONFIG.describe()["block_len"] == bs.DEFAULT_CONFIG.block_len


# ------------------------------------------------------------------ summary.parquet

def _per_pair(n_groups: int = 12, per_group: int = 40, seed: int = 0) -> pd.DataFrame:
    from forestbench.results import _summary_columns

    rng = np.random.default_rng(seed)
    n = n_groups * per_group
    df = pd.DataFrame({c: rng.random(n) for c in _summary_columns()})
    err = rng.exponential(10.0, n)
    err[::9] = np.inf
    df["pose_err_deg"] = err
    df["extract_ms"] = rng.random(n) * 10
    df["label_precision"] = np.where(rng.random(n) < 0.3, np.nan, df["label_precision"])
    df["pair_idx"] = np.arange(n)
    df["group"] = [f"env{i // per_group}/{'Easy' if (i // per_group) % 2 else 'Hard'}/P000" for i in range(n)]
    return df


def test_summary_has_intervals_for_pair_averages_only():
    from forestbench.results import SUMMARY_COLUMNS, summarise

    df = _per_pair()
    s = summarise(df, "run", "tartanair")
    assert list(s.columns) == list(SUMMARY_COLUMNS)
    assert {"ci_low", "ci_high", "ci_method"} <= set(s.columns)
    all_ = s[s["group"] == "all"].set_index("metric")
    with_ci = ["pose_auc@5deg", "pose_auc@10deg", "pose_auc@20deg", "epi_prec@1e-3", "reproj_prec@3px",
               "label_precision", "label_recall", "inlier_pct", "failure_pct"]
    for m in with_ci:
        assert all_.loc[m, "ci_low"] < all_.loc[m, "value"] < all_.loc[m, "ci_high"], m
        assert all_.loc[m, "ci_method"] == "groups", m  # 12 groups >= min_groups
    for m in ["n_pairs", "mean_n_kpts", "mean_n_matches", "median_extract_ms", "median_time_per_pair_ms"]:
        assert np.isnan(all_.loc[m, "ci_low"]) and np.isnan(all_.loc[m, "ci_high"]) and all_.loc[m, "ci_method"] == ""
    easy = s[(s["group"] == "Easy") & (s["metric"] == "pose_auc@10deg")].iloc[0]
    assert easy["ci_method"] == "blocks:10"  # 6 groups of 40 pairs: blocks of 40 // 4 inside each
    one = s[(s["group"] == "env0/Hard/P000") & (s["metric"] == "pose_auc@10deg")].iloc[0]
    assert one["ci_method"] == "blocks:10" and one["ci_low"] < one["value"] < one["ci_high"]
    # the point values are those of pose_auc on the same pairs
    assert all_.loc["pose_auc@10deg", "value"] == pytest.approx(pose_auc(df["pose_err_deg"], [10.0])["pose_auc@10deg"])


@pytest.mark.parametrize("n", [0, 1])
def test_summary_of_no_or_one_pair_has_no_interval(n):
    from forestbench.results import summarise

    df = _per_pair(n_groups=1, per_group=n)
    s = summarise(df, "run", "tartanair")
    auc = s[(s["group"] == "all") & (s["metric"] == "pose_auc@10deg")].iloc[0]
    assert np.isnan(auc["ci_low"]) and np.isnan(auc["ci_high"]) and auc["ci_method"] == ""
    assert (np.isnan(auc["value"]) if n == 0 else auc["value"] == pytest.approx(
        pose_auc(df["pose_err_deg"], [10.0])["pose_auc@10deg"]))


def test_summary_is_identical_across_reruns_and_row_order():
    from forestbench.results import summarise

    df = _per_pair(seed=3)
    a = summarise(df, "run", "tartanair")
    b = summarise(df.sample(frac=1.0, random_state=1), "run", "tartanair")  # pair_idx restores the order
    pd.testing.assert_frame_equal(a, b)


def test_old_summary_without_interval_columns_still_loads(tmp_path):
    from forestbench.results import read_results, summarise, write_run

    old = pd.DataFrame([{"run_id": "old", "dataset": "tartanair", "group": "all", "metric": "pose_auc@10deg",
                         "value": 0.5, "n": 10}])
    old.to_parquet(tmp_path / "summary.parquet", index=False)
    df = _per_pair(n_groups=2, per_group=30)
    write_run(tmp_path, {"run_id": "new", "baseline": "x"}, df.assign(run_id="new"), summarise(df, "new", "tartanair"))
    s = read_results(tmp_path)["summary"]
    kept = s[s["run_id"] == "old"].iloc[0]
    assert kept["value"] == 0.5 and np.isnan(kept["ci_low"]) and np.isnan(kept["ci_high"])
    assert s[(s["run_id"] == "new") & (s["metric"] == "pose_auc@10deg")]["ci_low"].notna().all()
