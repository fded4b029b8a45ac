"""Coverage of the intervals on a hard data-generating process, and arch as an independent cross-check.

The simulator (forestbench.metrics.coverage) draws benchmarks with heavy-tailed errors
(Student t(3) innovations), failures in bursts, unequal trajectory lengths and a trajectory
effect; its population AUC is checked against the closed form where one exists. Each
coverage test runs 40-150 seeded replications; its tolerance is three binomial standard
deviations (sqrt(c (1 - c) / reps)) below the nominal 95 % or below the coverage the full
benchmark measured, and a contrast shows that the test fails for a scheme that is known to
be wrong on the same data. The full table (400
replications, 1,000 resamples) comes from benchmarks/coverage_table.py (docs/statistics.md).

arch (a test-only dependency, pinned in requirements.lock) checks the Politis-White block
length and the circular block bootstrap; the two-stage scheme is rebuilt from arch's iid
and circular block bootstraps and compared with ours.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from forestbench.core.errors import ForestbenchError, InputError
from forestbench.metrics import bootstrap as bs
from forestbench.metrics import coverage as cov

arch_bootstrap = pytest.importorskip("arch.bootstrap")

CFG = bs.BootstrapConfig(n_resamples=300)
T_DEG = 10.0


def _lower_tolerance(reps: int, level: float = 0.95) -> float:
    """A coverage `level` less three binomial standard deviations of `reps` replications."""
    return level - 3.0 * math.sqrt(level * (1.0 - level) / reps)


def _phi(x: float) -> float:
    return 0.5 * (1.0 + math.erf(x / math.sqrt(2.0)))


def _lognormal_auc(mu: float, s: float, t: float = T_DEG) -> float:
    a = (math.log(t) - mu) / s
    return _phi(a) - math.exp(mu + s * s / 2.0) * _phi(a - s) / t


def _auc_interval(e: np.ndarray, g: np.ndarray, key: str, config=CFG) -> bs.Interval:
    (iv,) = bs.intervals(
        lambda w: bs.weighted_pose_auc(e, w, T_DEG),
        g,
        key,
        config,
        (0.0, 1.0),
        series=bs.auc_scores(e, T_DEG),
    )
    return iv


def _conditional_interval(e: np.ndarray, g: np.ndarray, key: str) -> tuple[float, float]:
    """The scheme of earlier versions below 10 groups: every group block-bootstrapped, groups held fixed."""
    rng = bs.rng_for(key)
    labels = np.unique(g)
    lens = bs.block_lengths(g, bs.auc_scores(e, T_DEG), CFG)
    w = np.hstack(
        [
            bs.circular_block_counts(int((g == lab).sum()), int(L), CFG.n_resamples, rng)
            for lab, L in zip(labels, lens)
        ]
    )
    s = bs.weighted_pose_auc(e, w, T_DEG)
    est = bs.weighted_pose_auc(e, np.ones((1, len(e))), T_DEG)
    lo, hi = bs.widened_interval(s, est, bs.widening(bs.n_units(g, lens), CFG.level), CFG.level)
    return float(lo[0]), float(hi[0])


# ------------------------------------------------------------------ the simulator


def test_population_auc_matches_the_closed_form():
    """Normal innovations, no failures: the log error is normal with variance sigma^2 (1 + traj_sd^2)."""
    p = cov.Process(tail_df=np.inf, burst_enter=0.0, traj_sd=0.5)
    assert cov.population_auc(p) == pytest.approx(_lognormal_auc(p.mu, p.sigma * math.sqrt(1.25)), abs=0.002)
    q = replace(p, burst_enter=0.05, burst_stay=0.5)  # failures (AUC 0) at the stationary rate 0.05 / 0.55
    assert q.failure_rate == pytest.approx(0.05 / 0.55)
    assert cov.population_auc(q) == pytest.approx((1 - q.failure_rate) * cov.population_auc(p), abs=0.002)


def test_simulated_benchmarks_are_hard():
    """Unequal lengths, failures in bursts, heavy tails and a trajectory effect are all there."""
    p = cov.Process(n_groups=40, mean_pairs=200)
    e, g = cov.simulate(p, np.random.default_rng(0))
    sizes = np.bincount(g)
    assert sizes.min() < 0.7 * p.mean_pairs and sizes.max() > 1.3 * p.mean_pairs
    fail = ~np.isfinite(e)
    same = g[1:] == g[:-1]
    after_fail = fail[1:][same & fail[:-1]].mean()
    assert fail.mean() == pytest.approx(p.failure_rate, abs=0.03)
    assert after_fail == pytest.approx(p.burst_stay, abs=0.08)
    z = (np.log(e[~fail]) - p.mu) / p.sigma
    traj = np.array([z[g[~fail] == k].mean() for k in range(p.n_groups)])
    within = z - traj[g[~fail]]
    kurtosis = np.mean(within**4) / np.mean(within**2) ** 2
    assert kurtosis > 3.5  # a normal series has 3
    assert np.std(traj) > 0.3  # traj_sd 0.5; the AR(1) noise alone leaves about 0.2 on a group mean


# ------------------------------------------------------------------ coverage

#: Coverage measured with 3 trajectories by benchmarks/coverage_table.py (94.5 % +- 1.1 %, 400
#: replications); the tests hold the method to its lower end, 93 %.
MEASURED_3_TRAJECTORIES = 0.93


def test_two_stage_intervals_cover_the_population_with_three_trajectories():
    """Three trajectories with a trajectory effect: the population AUC is covered (about 93-95 %);
    the earlier conditional scheme (groups held fixed) covers it far less often."""
    p = cov.Process(n_groups=3)
    truth = cov.population_auc(p)
    rng = np.random.default_rng(21)
    reps, hits, cond = 150, 0, 0
    for r in range(reps):
        e, g = cov.simulate(p, rng)
        iv = _auc_interval(e, g, f"r{r}")
        assert iv.scheme.startswith("two-stage:")
        hits += iv.low <= truth <= iv.high
        lo, hi = _conditional_interval(e, g, f"r{r}")
        cond += lo <= truth <= hi
    assert hits / reps >= _lower_tolerance(reps, MEASURED_3_TRAJECTORIES)
    assert cond / reps < 0.75


def test_nine_and_ten_trajectories_are_treated_alike():
    """No switch of method at 10 groups: the tenth trajectory narrows the interval a little, on average."""
    rng = np.random.default_rng(22)
    widths = {9: [], 10: []}
    hits = {9: 0, 10: 0}
    p10 = cov.Process(n_groups=10, mean_pairs=40)
    truth = cov.population_auc(p10)
    reps = 40
    for r in range(reps):
        e, g = cov.simulate(p10, rng)
        for n_groups in (9, 10):
            sel = g < n_groups
            iv = _auc_interval(e[sel], g[sel], f"r{r}")
            assert iv.scheme.startswith("two-stage:")
            widths[n_groups].append(iv.high - iv.low)
            hits[n_groups] += iv.low <= truth <= iv.high
    ratio = np.mean(widths[10]) / np.mean(widths[9])
    assert 0.85 < ratio < 1.02  # ~ t_9 / t_8 * sqrt(9 / 10) = 0.93; the earlier switch gave ~1.5
    assert min(hits.values()) / reps >= _lower_tolerance(reps)


def test_one_short_trajectory_gets_a_wide_conditional_interval():
    """One trajectory: the interval is conditional on it (scheme blocks) and never claims 0 width."""
    e, g = cov.simulate(cov.Process(n_groups=1, mean_pairs=40, unequal=0.0), np.random.default_rng(3))
    iv = _auc_interval(e, g, "one")
    assert iv.scheme.startswith("blocks:") and iv.high - iv.low > 0.1


# ------------------------------------------------------------------ comparisons with the best


def _auc(v, w):
    return bs.weighted_pose_auc(v, w, T_DEG)


def test_ten_equally_good_runs_are_rarely_marked_worse_than_the_best():
    """Picking the best of 10 equal runs: with per-comparison intervals about half of the
    benchmarks mark one of them worse (the issue measured 61 %); the max-type critical value
    brings the chance of any false mark back to about 5 %."""
    p = cov.Process(n_groups=12, mean_pairs=25)
    rng = np.random.default_rng(23)
    reps, any_max, any_single = 30, 0, 0
    for r in range(reps):
        errors, g = cov.simulate_runs(p, 10, 0.5, rng)
        series = np.column_stack([bs.auc_scores(e, T_DEG) for e in errors])
        res = bs.compare_with_best(list(errors), g, _auc, f"r{r}", CFG, (-1.0, 1.0), series=series)
        assert res.critical > bs.normal_quantile(0.975)  # wider than one comparison's
        any_max += any(d.high < 0 for d in res.differences)
        single = [
            bs.paired_difference(
                e, errors[res.best], g, _auc, f"r{r}", CFG, (-1.0, 1.0), series=series[:, [k, res.best]]
            )
            for k, e in enumerate(errors)
            if k != res.best
        ]
        any_single += any(d.high < 0 for d in single)
    assert any_max / reps <= 0.05 + 3 * math.sqrt(0.05 * 0.95 / reps)
    assert any_single / reps > 0.25


def test_compare_with_best_marks_a_worse_run_and_ties_an_identical_one():
    rng = np.random.default_rng(24)
    e, g = cov.simulate(cov.Process(n_groups=6, mean_pairs=80), rng)
    worse = e * 2.0 + 1.0
    res = bs.compare_with_best([worse, e, e.copy()], g, _auc, "k", CFG, (-1.0, 1.0), names=["w", "a", "b"])
    assert res.best == 1  # the first of the equal best
    d_worse, d_best, d_same = res.differences
    assert d_best == bs.PairedDifference(0.0, 0.0, 0.0, d_best.scheme)
    assert (d_same.diff, d_same.low, d_same.high) == (0.0, 0.0, 0.0) and not d_same.significant
    assert d_worse.diff < -0.05 and d_worse.high < 0 and d_worse.significant
    assert d_worse.diff == pytest.approx(
        float(_auc(worse, np.ones((1, len(e))))[0] - _auc(e, np.ones((1, len(e))))[0])
    )


def test_a_nan_pose_error_is_an_input_error_naming_the_run():
    e = np.full(20, 5.0)
    bad = e.copy()
    bad[7] = np.nan
    g = np.zeros(20)
    with pytest.raises(InputError, match=r"run-b: 1 NaN pose errors \(first at row 7\)"):
        bs.compare_with_best([e, bad], g, _auc, "k", CFG, names=["run-a", "run-b"])
    with pytest.raises(ForestbenchError, match="NaN"):
        bs.weighted_pose_auc(bad, np.ones((1, 20)), T_DEG)


# ------------------------------------------------------------------ arch cross-checks


def test_politis_white_block_length_equals_arch():
    rng = np.random.default_rng(25)
    for rho, n, df in [
        (0.0, 200, np.inf),
        (0.3, 500, np.inf),
        (0.8, 300, 3.0),
        (0.95, 400, np.inf),
        (0.5, 40, 5.0),
    ]:
        series = cov._series(rng, 6, n, cov.Process(rho=rho, tail_df=df))
        for x in series:
            ref = float(arch_bootstrap.optimal_block_length(x)["circular"].iloc[0])
            assert bs.politis_white_block_length(x) == pytest.approx(max(ref, 1.0), rel=1e-9), (rho, n)


def test_politis_white_block_length_is_near_the_ar1_optimum():
    """AR(1) rho: the optimal circular block is (3/2)^(1/3) (2 rho / (1 - rho^2))^(2/3) n^(1/3)."""
    rho, n = 0.5, 2000
    series = cov._series(np.random.default_rng(26), 30, n, cov.Process(rho=rho, tail_df=np.inf))
    theory = 1.5 ** (1 / 3) * (2 * rho / (1 - rho * rho)) ** (2 / 3) * n ** (1 / 3)
    est = np.median([bs.politis_white_block_length(x) for x in series])
    assert est == pytest.approx(theory, rel=0.25)
    # pooled over groups: short trajectories borrow the others' lags
    g = np.repeat(np.arange(30), 60)
    short = series[:, :60].ravel()
    lens = bs.block_lengths(g, short, bs.BootstrapConfig())
    assert (lens == lens[0]).all() and lens[0] >= 3


def test_circular_block_bootstrap_variance_equals_arch():
    """Variance of the resampled mean of one series, blocks of 8: ours and arch's CircularBlockBootstrap.

    3,000 resamples estimate a variance to ~2.6 % (sd); 12 % is over three sd of the difference.
    """
    x = cov._series(np.random.default_rng(27), 1, 400, cov.Process(rho=0.8))[0]
    ours = np.var(
        bs.weighted_mean(x, bs.circular_block_counts(400, 8, 3000, np.random.default_rng(1))), ddof=1
    )
    cbb = arch_bootstrap.CircularBlockBootstrap(8, x, seed=np.random.default_rng(2))
    ref = float(np.asarray(cbb.var(np.mean, reps=3000)).reshape(-1)[0])
    assert ours == pytest.approx(ref, rel=0.12)


def test_two_stage_resampling_equals_one_built_from_arch():
    """Groups drawn by arch's IIDBootstrap, each drawn group resampled by its CircularBlockBootstrap:
    the same variance of the pooled mean as two_stage_weights (unequal groups, a group effect)."""
    rng = np.random.default_rng(28)
    sizes = [30, 50, 80, 45]
    xs = [
        cov._series(rng, 1, m, cov.Process(rho=0.6))[0] + shift
        for m, shift in zip(sizes, [0.0, 1.0, -0.5, 0.3])
    ]
    block = 6
    reps = 1500
    ref = []
    groups_bs = arch_bootstrap.IIDBootstrap(np.arange(len(sizes)), seed=np.random.default_rng(3))
    within = [
        arch_bootstrap.CircularBlockBootstrap(block, x, seed=np.random.default_rng(10 + k))
        for k, x in enumerate(xs)
    ]
    streams = [w.bootstrap(10 * reps) for w in within]
    for (pos, _), _r in zip(groups_bs.bootstrap(reps), range(reps)):
        drawn = [next(streams[int(k)])[0][0] for k in pos[0]]
        ref.append(np.concatenate(drawn).mean())
    g = np.concatenate([np.full(m, k) for k, m in enumerate(sizes)])
    w, _ = bs.two_stage_weights(g, np.full(len(sizes), block), reps, np.random.default_rng(4))
    ours = bs.weighted_mean(np.concatenate(xs), w)
    assert np.var(ours, ddof=1) == pytest.approx(np.var(ref, ddof=1), rel=0.15)


def test_leaderboard_comparison_names_the_run_with_a_nan_pose_error():
    """The leaderboard's "vs best" on a per-pair table with a NaN: an InputError naming the run
    (one line from the CLI), not a ValueError that stops the build."""
    import pandas as pd

    from forestbench.leaderboard.compare import compare_to_best
    from forestbench.leaderboard.results import Results

    n = 40
    e = np.random.default_rng(5).exponential(6.0, n)
    broken = e * 1.5
    broken[3] = np.nan
    per_pair = pd.concat(
        [
            pd.DataFrame(
                {
                    "run_id": r,
                    "pair_idx": np.arange(n),
                    "pose_err_deg": v,
                    "group": np.repeat(["a/Easy/P000", "b/Easy/P001"], n // 2),
                }
            )
            for r, v in (("good", e), ("broken", broken))
        ],
        ignore_index=True,
    )
    runs = pd.DataFrame({"run_id": ["good", "broken"], "pairset_hash": ["ps", "ps"]})
    results = Results(runs=runs, summary=pd.DataFrame(), per_sequence=pd.DataFrame(), per_pair=per_pair)
    with pytest.raises(InputError, match="run broken: 1 NaN pose errors"):
        compare_to_best(results, {"good": 0.5, "broken": 0.3})
