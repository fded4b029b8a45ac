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

    This is what ``bs.intervals`` does for each benchmark with a fixed block length, except
    that all benchmarks share one set of resamples (drawing them is most of the cost; the
    benchmarks stay independent).
    """
    truth = true_auc()
    lens = bs.block_lengths(groups, None, config)
    weights, draws = bs.two_stage_weights(
        groups, lens, config.n_resamples, bs.rng_for("coverage", config.seed)
    )
    units = bs.n_units(groups, lens)
    ones = np.ones((1, len(groups)))
    samples = np.column_stack([bs.weighted_pose_auc(e, weights, T_DEG) for e in errors])  # one column each
    estimates = np.array([bs.weighted_pose_auc(e, ones, T_DEG)[0] for e in errors])
    factor = bs.variance_factor(samples, draws, units, config.level).factor
    lo, hi = bs.widened_interval(samples, estimates, factor, config.level)
    return float(np.mean((lo <= truth) & (truth <= hi)))


def test_coverage_helper_is_intervals():
    rng = np.random.default_rng(2)
    e = rng.exponential(10.0, 80)
    g = np.repeat(np.arange(4), 20)
    cfg = bs.BootstrapConfig(n_resamples=300, block_len=4)
    (iv,) = bs.intervals(lambda w: bs.weighted_pose_auc(e, w, T_DEG), g, "coverage", cfg)
    assert iv.scheme == "two-stage:4"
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


def test_two_stage_weights_draw_groups_then_blocks():
    rng = np.random.default_rng(0)
    groups = np.repeat(["a", "b", "c"], [4, 6, 9])
    lens = np.array([2, 3, 3])
    w, draws = bs.two_stage_weights(groups, lens, 400, rng)
    assert draws.shape == (400, 3) and (draws.sum(axis=1) == 3).all()  # stage 1: 3 groups with replacement
    assert (draws == 0).any() and (draws >= 2).any()
    for g, m in zip("abc", [4, 6, 9]):  # stage 2: every drawn copy is a full-length block resample
        sel = groups == g
        np.testing.assert_array_equal(w[:, sel].sum(axis=1), draws[:, "abc".index(g)] * m)
    # a group drawn once holds one circular block resample: its counts come in runs of whole blocks
    once = np.flatnonzero(draws[:, 2] == 1)
    assert not (w[once][:, groups == "c"] == 1).all()  # blocks, not the group itself
    # one group: the circular block bootstrap alone, every resample of the group's size
    w1, d1 = bs.two_stage_weights(np.zeros(10), np.array([3]), 50, rng)
    assert (d1 == 1).all() and (w1.sum(axis=1) == 10).all()
    # groups of one pair with blocks of 1: plain resampling of items
    wi, di = bs.two_stage_weights(np.arange(5), np.ones(5, dtype=int), 50, rng)
    np.testing.assert_array_equal(wi, di)


def test_schemes_and_fixed_block_lengths():
    cfg = bs.BootstrapConfig(block_len=4)
    groups = np.repeat(["a", "b", "c"], [2, 12, 40])
    np.testing.assert_array_equal(bs.block_lengths(groups, None, cfg), [1, 3, 4])  # >= 4 blocks per group
    assert bs.scheme(groups, cfg) == "two-stage:1-4"
    assert bs.scheme(np.zeros(200), bs.BootstrapConfig(block_len=20)) == "blocks:20"
    with pytest.raises(ValueError, match="per-pair series"):
        bs.block_lengths(groups, None, bs.BootstrapConfig())  # automatic lengths need the per-pair series


def _tdist_quantile_by_integration(p: float, df: float) -> float:
    """Student's t quantile from its density by quadrature and bisection (independent of scipy.stats)."""
    from scipy.integrate import quad

    c = math.gamma((df + 1) / 2) / (math.sqrt(df * math.pi) * math.gamma(df / 2))

    def cdf(x):
        return 0.5 + quad(lambda u: c * (1 + u * u / df) ** (-(df + 1) / 2), 0.0, x)[0]

    lo, hi = 0.0, 100.0
    for _ in range(60):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if cdf(mid) < p else (lo, mid)
    return (lo + hi) / 2


def test_t_quantiles_and_widening():
    # Student's t table values, and between df 1 and 2 (where a series expansion fails)
    for df, t in [(1, 12.706), (2, 4.303), (4, 2.776), (9, 2.262), (29, 2.045)]:
        assert abs(bs.t_quantile(0.975, df) - t) < 0.001, df
    from scipy import stats

    for df in (1.2, 1.5, 1.8, 3.7):
        assert bs.t_quantile(0.975, df) == pytest.approx(
            _tdist_quantile_by_integration(0.975, df), rel=1e-6
        ), df
        assert bs.t_quantile(0.9, df) == stats.t.ppf(0.9, df)
    assert bs.t_quantile(0.975, np.inf) == pytest.approx(1.959964, abs=1e-6)
    assert abs(bs.normal_quantile(0.975) - 1.959964) < 1e-6
    assert abs(bs.widening(1e6, 0.95) - 1.0) < 1e-4
    assert bs.widening(5, 0.95) == pytest.approx(math.sqrt(5 / 4) * 2.776 / 1.96, rel=0.005)
    assert math.isnan(bs.widening(1, 0.95))


def test_variance_factor_reduces_to_the_one_level_bootstraps():
    """One group: sqrt(K/(K-1)) t_{K-1}/z of K blocks; single-pair groups: the same for G items."""
    rng = np.random.default_rng(4)
    s = rng.standard_normal((500, 1))
    parts = bs.variance_factor(s, np.ones((500, 1)), 12.0, 0.95)
    assert parts.df[0] == 11 and parts.factor[0] == pytest.approx(bs.widening(12, 0.95))
    v = rng.exponential(1.0, 7)
    w, draws = bs.two_stage_weights(np.arange(7), np.ones(7, dtype=int), 2000, rng)
    parts = bs.variance_factor(bs.weighted_mean(v, w), draws, 7.0, 0.95)
    assert parts.df[0] == 6 and parts.within[0] < 1e-20
    assert parts.factor[0] == pytest.approx(bs.widening(7, 0.95), rel=1e-6)


def test_variance_parts_split_within_and_between():
    """The within part is what a block bootstrap with the groups held fixed shows, the population
    variance what a bootstrap of whole groups shows (each corrected for its shrinkage); 2,000
    resamples estimate a variance to about 3 % (sd), so 12 % is four sd."""
    rng = np.random.default_rng(7)
    groups = np.repeat(np.arange(6), 50)
    lens = np.full(6, 5)
    w, draws = bs.two_stage_weights(groups, lens, 2000, rng)
    units = bs.n_units(groups, lens)  # 60 blocks
    noise = rng.standard_normal(300)
    within_only = np.hstack([bs.circular_block_counts(50, 5, 2000, rng) for _ in range(6)])
    whole = np.repeat(rng.multinomial(6, np.full(6, 1 / 6), 2000), 50, axis=1).astype(np.float64)
    for values in (noise, noise + 3.0 * groups):
        parts = bs.variance_factor(bs.weighted_mean(values, w), draws, units, 0.95)
        v_w = np.var(bs.weighted_mean(values, within_only), ddof=1) * units / (units - 6)
        v_g = np.var(bs.weighted_mean(values, whole), ddof=1) * 6 / 5
        assert parts.within[0] == pytest.approx(v_w, rel=0.12)
        assert parts.within[0] + parts.between[0] == pytest.approx(max(v_g, v_w), rel=0.12)
    # groups shifted apart: the between part dominates and rests on G - 1 = 5 degrees of freedom
    assert parts.between[0] > 50 * parts.within[0] and parts.df[0] == 5


# ------------------------------------------------------------------ coverage (known answer)


def test_block_bootstrap_covers_the_true_auc_on_one_correlated_trajectory():
    """1,000 simulated benchmarks of one 600-pair trajectory (AR(1), rho 0.3): default blocks."""
    rng = np.random.default_rng(11)
    n = 600
    errors = np.exp(MU + SIGMA * ar1(rng, 1000, n, 0.3))
    cfg = bs.BootstrapConfig(n_resamples=1000, block_len=20)
    assert bs.scheme(np.zeros(n), cfg) == "blocks:20"
    assert 0.93 <= coverage(errors, np.zeros(n), cfg) <= 0.97
    # the iid bootstrap (blocks of one pair) ignores the correlation: too narrow
    assert coverage(errors, np.zeros(n), replace(cfg, block_len=1)) < 0.88


def test_group_bootstrap_covers_the_true_auc_on_strongly_correlated_trajectories():
    """1,000 simulated benchmarks of 30 trajectories x 20 pairs, strongly correlated within each."""
    rng = np.random.default_rng(12)
    n_traj, m, rho, shared = 30, 20, 0.9, 0.3
    z = ar1(rng, 1000 * n_traj, m, rho).reshape(1000, n_traj, m)
    u = rng.standard_normal((1000, n_traj, 1))  # a per-trajectory difficulty
    errors = np.exp(MU + SIGMA * (math.sqrt(1 - shared) * z + math.sqrt(shared) * u)).reshape(1000, -1)
    groups = np.repeat(np.arange(n_traj), m)
    cfg = bs.BootstrapConfig(n_resamples=1000, block_len=20)
    assert bs.scheme(groups, cfg) == "two-stage:5"
    assert 0.93 <= coverage(errors, groups, cfg) <= 0.97
    assert coverage(errors, np.zeros(n_traj * m), replace(cfg, block_len=1)) < 0.6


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
    cfg = bs.BootstrapConfig(n_resamples=200)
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
    cfg = bs.BootstrapConfig(block_len=2)
    (free,) = bs.intervals(stat, np.zeros(8), "k", cfg)
    (held,) = bs.intervals(stat, np.zeros(8), "k", cfg, limits=(0.0, 1.0))
    assert free.low < 0.0 and held.low == 0.0 and held.high == min(free.high, 1.0)


def test_config_is_checked():
    with pytest.raises(ValueError, match="block_len"):
        bs.BootstrapConfig(block_len=0)
    with pytest.raises(ValueError, match="level"):
        bs.BootstrapConfig(level=1.0)
    assert bs.BootstrapConfig().describe()["block_len"] == bs.BootstrapConfig().block_len


# ------------------------------------------------------------------ summary.parquet


def _per_pair(n_groups: int = 12, per_group: int = 40, seed: int = 0) -> pd.DataFrame:
    from forestbench.run.results import _summary_columns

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
    from forestbench.run.results import SUMMARY_COLUMNS, summarise

    df = _per_pair()
    s = summarise(df, "run", "tartanair")
    assert list(s.columns) == list(SUMMARY_COLUMNS)
    assert {"ci_low", "ci_high", "ci_method"} <= set(s.columns)
    all_ = s[s["group"] == "all"].set_index("metric")
    with_ci = [
        "pose_auc@5deg",
        "pose_auc@10deg",
        "pose_auc@20deg",
        "epi_prec@1e-3",
        "reproj_prec@3px",
        "label_precision",
        "label_recall",
        "inlier_pct",
        "failure_pct",
    ]
    for m in with_ci:
        assert all_.loc[m, "ci_low"] < all_.loc[m, "value"] < all_.loc[m, "ci_high"], m
        assert all_.loc[m, "ci_method"].startswith("two-stage:"), m  # 12 groups
    for m in ["n_pairs", "mean_n_kpts", "mean_n_matches", "median_extract_ms", "median_time_per_pair_ms"]:
        assert (
            np.isnan(all_.loc[m, "ci_low"])
            and np.isnan(all_.loc[m, "ci_high"])
            and all_.loc[m, "ci_method"] == ""
        )
    easy = s[(s["group"] == "Easy") & (s["metric"] == "pose_auc@10deg")].iloc[0]
    assert easy["ci_method"].startswith("two-stage:")  # 6 groups: groups, then blocks inside each
    one = s[(s["group"] == "env0/Hard/P000") & (s["metric"] == "pose_auc@10deg")].iloc[0]
    assert one["ci_method"].startswith("blocks:") and one["ci_low"] < one["value"] < one["ci_high"]
    # the point values are those of pose_auc on the same pairs
    assert all_.loc["pose_auc@10deg", "value"] == pytest.approx(
        pose_auc(df["pose_err_deg"], [10.0])["pose_auc@10deg"]
    )


@pytest.mark.parametrize("n", [0, 1])
def test_summary_of_no_or_one_pair_has_no_interval(n):
    from forestbench.run.results import summarise

    df = _per_pair(n_groups=1, per_group=n)
    s = summarise(df, "run", "tartanair")
    auc = s[(s["group"] == "all") & (s["metric"] == "pose_auc@10deg")].iloc[0]
    assert np.isnan(auc["ci_low"]) and np.isnan(auc["ci_high"]) and auc["ci_method"] == ""
    assert (
        np.isnan(auc["value"])
        if n == 0
        else auc["value"] == pytest.approx(pose_auc(df["pose_err_deg"], [10.0])["pose_auc@10deg"])
    )


def test_summary_is_identical_across_reruns_and_row_order():
    from forestbench.run.results import summarise

    df = _per_pair(seed=3)
    a = summarise(df, "run", "tartanair")
    b = summarise(df.sample(frac=1.0, random_state=1), "run", "tartanair")  # pair_idx restores the order
    pd.testing.assert_frame_equal(a, b)


def test_old_summary_without_interval_columns_still_loads(tmp_path):
    from forestbench.run.results import read_results, summarise, write_run

    old = pd.DataFrame(
        [
            {
                "run_id": "old",
                "dataset": "tartanair",
                "group": "all",
                "metric": "pose_auc@10deg",
                "value": 0.5,
                "n": 10,
            }
        ]
    )
    old.to_parquet(tmp_path / "summary.parquet", index=False)
    df = _per_pair(n_groups=2, per_group=30)
    write_run(
        tmp_path,
        {"run_id": "new", "baseline": "x"},
        df.assign(run_id="new"),
        summarise(df, "new", "tartanair"),
    )
    s = read_results(tmp_path)["summary"]
    kept = s[s["run_id"] == "old"].iloc[0]
    assert kept["value"] == 0.5 and np.isnan(kept["ci_low"]) and np.isnan(kept["ci_high"])
    assert s[(s["run_id"] == "new") & (s["metric"] == "pose_auc@10deg")]["ci_low"].notna().all()
