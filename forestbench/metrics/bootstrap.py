"""Bootstrap confidence intervals and paired comparisons for per-pair metrics (numpy, scipy.special).

Consecutive pairs of one trajectory share frames and scenery, so their errors are
correlated; resampling single pairs (the iid bootstrap) then gives intervals that are far
too narrow. Resampling therefore keeps correlated pairs together (docs/statistics.md), at
both levels of the data:

- **two-stage** (two or more groups, i.e. trajectories): a resample draws as many groups as
  there are, with replacement, and then resamples the pairs of every drawn group by the
  circular block bootstrap; the variance it shows is split into a between-group and a
  within-group part, and the interval uses Student's t with G - 1 degrees of freedom when
  the groups differ by more than their pairs' noise (else those of the blocks), so it is for
  the population of trajectories and widens as the number of groups falls, with no switch
  at any number of groups (:func:`variance_factor`);
- **blocks** (one group): the circular block bootstrap of that group alone; the interval
  is then conditional on this one trajectory.

Block lengths come from the data: the Politis-White rule (:func:`politis_white_block_length`)
on the per-pair contributions, autocovariances pooled over the groups (:func:`block_lengths`);
a fixed ``block_len`` overrides it. :func:`compare_with_best` compares several runs with the
best of them, accounting for the best being picked from the same data (max-type intervals).

A resample is represented by the multiplicity of every pair, a ``(B, n)`` weight matrix,
so every statistic is a weighted sum (a matrix product) and methods evaluated on the same
pairs are resampled identically for a paired comparison. Intervals are percentile
intervals of ``n_resamples`` resamples from a generator seeded by ``seed`` and a key (the
summary group), so reruns give identical intervals.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace

import numpy as np
from scipy import special

from forestbench.core.errors import InputError

#: Fewest sequences for which the VO tables give a bootstrap interval of a mean over sequences.
VO_MIN_SEQUENCES = 5
#: With a fixed block_len, every group is cut into at least this many blocks
#: (shorter blocks for short groups).
MIN_BLOCKS_PER_GROUP = 4
# Upper bound on the elements of one weight chunk (keeps memory flat for large pair sets).
_CHUNK_ELEMENTS = 1 << 22


@dataclass(frozen=True)
class BootstrapConfig:
    """How intervals are computed; the defaults are what summary.parquet uses."""

    n_resamples: int = 2000  # resamples per interval
    block_len: int | None = None  # pairs per block within a group; None: Politis-White per group
    level: float = 0.95  # coverage of the interval
    seed: int = 0  # base seed; each interval also seeds with its key

    def __post_init__(self) -> None:
        if self.n_resamples < 2 or (self.block_len is not None and self.block_len < 1):
            raise ValueError(f"bootstrap: n_resamples must be >= 2 and block_len None or >= 1, got {self}")
        if not 0.0 < self.level < 1.0:
            raise ValueError(f"bootstrap: level must be in (0, 1), got {self.level}")

    def describe(self) -> dict:
        """The configuration as a JSON-ready dict (for runs.parquet or a report)."""
        return {"method": "two-stage percentile bootstrap, t-widened (docs/statistics.md)", **asdict(self)}


@dataclass(frozen=True)
class Interval:
    low: float
    high: float
    scheme: str  # "two-stage:<len>", "blocks:<len>", "items" or "" when there is none


@dataclass(frozen=True)
class PairedDifference:
    """Statistic of A minus statistic of B on the same pairs, with its bootstrap interval."""

    diff: float
    low: float
    high: float
    scheme: str

    @property
    def significant(self) -> bool:
        """True when the interval excludes 0 (a tie of identical inputs has interval [0, 0])."""
        return bool(self.low > 0.0 or self.high < 0.0)


NO_INTERVAL = Interval(float("nan"), float("nan"), "")


def rng_for(key: str, seed: int = 0) -> np.random.Generator:
    """A generator seeded by ``seed`` and a stable hash of ``key`` (independent of call order)."""
    return np.random.default_rng([int(seed), zlib.crc32(str(key).encode("utf-8"))])


def check_finite_errors(errors: np.ndarray, name: str) -> np.ndarray:
    """``errors`` as float64; InputError naming ``name`` (e.g. the run) when one is NaN.

    A failed pose estimate is stored as inf; a NaN is a broken per-pair table.
    """
    e = np.asarray(errors, dtype=np.float64)
    bad = np.flatnonzero(np.isnan(e))
    if len(bad):
        raise InputError(
            f"{len(bad)} NaN pose errors (first at row {int(bad[0])}); a failed estimate is inf, "
            f"so the per-pair table is broken: re-evaluate the run",
            name,
        )
    return e


# ---------------------------------------------------------------------------------------------
# Block length (Politis & White 2004, corrected by Patton, Politis & White 2009)
# ---------------------------------------------------------------------------------------------


def _flat_top(t: np.ndarray) -> np.ndarray:
    """The trapezoidal flat-top lag window: 1 up to |t| = 1/2, falling linearly to 0 at |t| = 1."""
    a = np.abs(t)
    return np.where(a <= 0.5, 1.0, np.where(a <= 1.0, 2.0 * (1.0 - a), 0.0))


def _autocovariances(pieces: list[np.ndarray], max_lag: int) -> tuple[np.ndarray, int]:
    """Autocovariances at lags 0..max_lag pooled over series, and the series' total length.

    Each series is demeaned by its own mean."""
    n = sum(len(p) for p in pieces)
    acov = np.zeros(max_lag + 1)
    for p in pieces:
        c = p - p.mean()
        for k in range(min(max_lag, len(c) - 1) + 1):
            acov[k] += float(c[: len(c) - k] @ c[k:])
    return acov / max(n, 1), n


def _pw_ratio(pieces: list[np.ndarray]) -> float:
    """(2 G^2 / D)^(1/3) of the Politis-White rule from series sharing one dependence (0: none found)."""
    pieces = [p[np.isfinite(p)] for p in pieces]
    pieces = [p for p in pieces if len(p) >= 2]
    n = sum(len(p) for p in pieces)
    if n < 4:
        return 0.0
    k_n = max(5, int(math.ceil(math.sqrt(math.log10(n)))))
    max_lag = min(max(len(p) for p in pieces) - 1, int(math.ceil(math.sqrt(n))) + k_n)
    acov, n = _autocovariances(pieces, max_lag)
    if not acov[0] > 1e-300 or max_lag < 1:
        return 0.0
    small = np.abs(acov[1:] / acov[0]) < 2.0 * math.sqrt(math.log10(n) / n)  # small[j]: lag j + 1
    m = max_lag
    for lag in range(1, max_lag + 1):  # the first lag m >= 1 that starts k_n insignificant ones in a row
        if small[lag - 1 : lag - 1 + k_n].all():
            m = lag
            break
    big_m = min(2 * m, max_lag)
    k = np.arange(1, big_m + 1)
    w = _flat_top(k / big_m)
    g0 = acov[0] + 2.0 * float(np.sum(w * acov[k]))  # long-run variance
    g = 2.0 * float(np.sum(w * k * acov[k]))
    if not g0 > 0:
        return np.inf  # the lags cancel the variance: as long as allowed
    return (2.0 * g * g / (4.0 / 3.0 * g0 * g0)) ** (1.0 / 3.0)


def _pw_length(ratio: float, m: int) -> float:
    """ratio * m^(1/3) kept in [1, ceil(min(3 sqrt(m), m / 3))] (the rule's own bounds)."""
    b_max = float(math.ceil(min(3.0 * math.sqrt(m), m / 3.0))) if m >= 3 else 1.0
    return float(min(max(ratio * m ** (1.0 / 3.0), 1.0), max(b_max, 1.0)))


def politis_white_block_length(x: np.ndarray) -> float:
    """Estimated optimal block length of the circular block bootstrap for the mean of series ``x``.

    The rule (Politis & White 2004, corrected by Patton, Politis & White 2009):
    b = (2 G^2 / D)^(1/3) n^(1/3) with G = sum_k w(k/M) |k| R(k), D = 4/3 g(0)^2,
    g(0) = sum_k w(k/M) R(k) (R the sample autocovariances, w the flat-top window) and
    M = 2 m, m >= 1 the first lag that starts K_N = max(5, sqrt(log10 n)) insignificant
    autocorrelations in a row (|rho| < 2 sqrt(log10(n) / n); as Patton's reference code and
    arch count it); b is kept in
    [1, ceil(min(3 sqrt(n), n / 3))]. NaN values are left out; a constant or very short series gives 1.
    """
    v = np.asarray(x, dtype=np.float64).reshape(-1)
    v = v[np.isfinite(v)]
    return _pw_length(_pw_ratio([v]), len(v)) if len(v) >= 4 else 1.0


def block_lengths(
    groups: np.ndarray, series: np.ndarray | None, config: BootstrapConfig = BootstrapConfig()
) -> np.ndarray:
    """(G,) block length of every group (groups in ``np.unique`` order).

    Fixed ``config.block_len``: that length, or m // 4 for a group of m < 4 block lengths.
    Automatic: the Politis-White rule with the autocovariances pooled over the groups (one
    dependence along every trajectory, so a short trajectory borrows the others' lags), at
    each group's own length m; the largest over the columns of ``series`` (n,) or (n, k)
    (each group's pairs in their order), rounded up.
    """
    labels, inv = np.unique(np.asarray(groups), return_inverse=True)
    inv = inv.reshape(-1)
    sizes = np.bincount(inv, minlength=len(labels))
    if config.block_len is not None:
        return np.array([max(1, min(config.block_len, int(m) // MIN_BLOCKS_PER_GROUP)) for m in sizes])
    if series is None or len(series) != len(inv):
        raise ValueError(f"block_lengths: automatic block lengths need a per-pair series of {len(inv)} rows")
    s = np.asarray(series, dtype=np.float64)
    s = s.reshape(len(s), -1)
    members = [np.flatnonzero(inv == g) for g in range(len(labels))]
    ratios = [_pw_ratio([s[idx, c] for idx in members]) for c in range(s.shape[1])]
    return np.array([max(int(math.ceil(_pw_length(r, int(m)) - 1e-9)) for r in ratios) for m in sizes])


# ---------------------------------------------------------------------------------------------
# Resampling: (B, n) multiplicities
# ---------------------------------------------------------------------------------------------


def circular_block_counts(m: int, block_len: int, n_resamples: int, rng: np.random.Generator) -> np.ndarray:
    """(n_resamples, m) multiplicities of a circular block bootstrap of m ordered items.

    Each resample draws ceil(m / block_len) block starts; the blocks (the last one cut so that
    the resample has m items) wrap around the end. Counts are built from +1/-1 marks at the
    block ends and a cumulative sum, so the cost is O(n_resamples * m).
    """
    n_blocks = -(-m // block_len)
    starts = rng.integers(0, m, size=(n_resamples, n_blocks))
    lens = np.full(n_blocks, block_len)
    lens[-1] = m - block_len * (n_blocks - 1)
    ends = starts + lens  # exclusive; beyond m the block wraps to the front
    row = (np.arange(n_resamples) * (m + 1))[:, None]
    wraps = ends > m
    marks = np.concatenate(
        [
            (starts + row).ravel(),
            (np.minimum(ends, m) + row).ravel(),
            (row + 0 * starts)[wraps],
            (ends - m + row)[wraps],
        ]
    )
    signs = np.concatenate(
        [np.ones(starts.size), -np.ones(starts.size), np.ones(int(wraps.sum())), -np.ones(int(wraps.sum()))]
    )
    diff = np.bincount(marks, weights=signs, minlength=n_resamples * (m + 1)).reshape(n_resamples, m + 1)
    return np.cumsum(diff[:, :m], axis=1)


def _scheme_name(n_groups: int, lens: np.ndarray) -> str:
    lo, hi = int(np.min(lens)), int(np.max(lens))
    kind = "blocks" if n_groups == 1 else "two-stage"
    return f"{kind}:{lo}" if lo == hi else f"{kind}:{lo}-{hi}"


def scheme(
    groups: np.ndarray, config: BootstrapConfig = BootstrapConfig(), series: np.ndarray | None = None
) -> str:
    """``"blocks:<len>"`` (one group) or ``"two-stage:<len>"``.

    ``<len>`` is ``<min>-<max>`` when the groups' block lengths differ."""
    groups = np.asarray(groups)
    lens = block_lengths(groups, series, config)
    return _scheme_name(len(lens), lens)


def two_stage_weights(
    groups: np.ndarray, lens: np.ndarray, n_resamples: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """((n_resamples, n) multiplicity of every pair, (n_resamples, G) times each group was drawn).

    Stage 1 draws G groups with replacement; stage 2 resamples every drawn copy of a group by
    its own circular block bootstrap (blocks of ``lens[g]``). One group: the block bootstrap.
    groups: (n,) label of every pair, pairs of a group in their temporal order.
    """
    labels, inv = np.unique(np.asarray(groups), return_inverse=True)
    inv = inv.reshape(-1)
    n_groups = len(labels)
    if n_groups == 1:
        draws = np.ones((n_resamples, 1), dtype=np.int64)
    else:
        picks = (
            rng.integers(0, n_groups, size=(n_resamples, n_groups))
            + (np.arange(n_resamples) * n_groups)[:, None]
        )
        draws = np.bincount(picks.ravel(), minlength=n_resamples * n_groups).reshape(n_resamples, n_groups)
    w = np.zeros((n_resamples, len(inv)), dtype=np.float64)
    for g in range(n_groups):
        pos = np.flatnonzero(inv == g)
        c = draws[:, g]
        total = int(c.sum())
        if total == 0:
            continue
        copies = circular_block_counts(len(pos), int(lens[g]), total, rng)  # one row per drawn copy
        drawn = np.flatnonzero(c)
        w[np.ix_(drawn, pos)] = np.add.reduceat(
            copies, np.concatenate([[0], np.cumsum(c[drawn])[:-1]]), axis=0
        )
    return w, draws


# ---------------------------------------------------------------------------------------------
# Weighted statistics: weights (B, n) -> (B,)
# ---------------------------------------------------------------------------------------------


def _weighted_sums(weights: np.ndarray, values: np.ndarray) -> np.ndarray:
    """(b, n) x (n, k) -> (b, k) in one thread with a fixed summation order.

    Not ``@``: a multi-threaded BLAS may sum in another order on another machine (intervals
    must be identical across reruns) and crawls on a loaded machine.
    """
    return np.einsum("bn,nk->bk", weights, values, optimize=False)


def weighted_mean(values: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """NaN-aware mean of each resample (NaN values are left out, as in the summary).

    values: (n,) or (n, k) for k metrics at once; returns (b,) or (b, k).
    """
    v = np.asarray(values, dtype=np.float64)
    cols = v[:, None] if v.ndim == 1 else v
    ok = np.isfinite(cols)
    k = cols.shape[1]
    both = _weighted_sums(
        weights, np.hstack([np.where(ok, cols, 0.0), ok.astype(np.float64)])
    )  # sums, counts
    num, den = both[:, :k], both[:, k:]
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)
    return out[:, 0] if v.ndim == 1 else out


def weighted_pose_auc(errors: np.ndarray, weights: np.ndarray, thresholds_deg) -> np.ndarray:
    """``pose_auc`` (forestbench.metrics.pose) of each resample, without sorting the resamples.

    The trapezoid AUC of the recall curve up to T equals
    ``(sum_j max(0, T - e_j) + max_{e_j < T} e_j / 2) / (n T)``: the area under the recall
    step function plus, on every segment below T, half a recall step (1/n); those segments
    telescope to the largest error below T. A pair drawn twice counts twice (its weight).
    thresholds_deg: one threshold (returns (b,)) or several (returns (b, k)).
    A NaN error is an InputError (a failed estimate is inf).
    """
    scalar = np.ndim(thresholds_deg) == 0
    t = np.atleast_1d(np.asarray(thresholds_deg, dtype=np.float64))
    e = check_finite_errors(np.asarray(errors, dtype=np.float64).reshape(-1), "weighted_pose_auc")
    area = _weighted_sums(weights, np.where(e[:, None] < t, t - e[:, None], 0.0))  # (b, k)
    # largest drawn error below each T: walk down from the largest error below T until every
    # resample has found a drawn pair (a few steps: most pairs are drawn in most resamples)
    order = np.argsort(e, kind="stable")
    e_sorted = e[order]
    top = np.zeros_like(area)
    for k, c in enumerate(np.searchsorted(e_sorted, t, side="left")):
        todo = np.ones(len(weights), dtype=bool)
        for j in range(c - 1, -1, -1):
            hit = todo & (weights[:, order[j]] > 0)
            top[hit, k] = e_sorted[j]
            todo &= ~hit
            if not todo.any():
                break
    n = weights.sum(axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(n > 0, (area + top / 2.0) / (np.where(n > 0, n, 1.0) * t), np.nan)
    return out[:, 0] if scalar else out


def auc_scores(errors: np.ndarray, thresholds_deg) -> np.ndarray:
    """(n, k) per-pair contribution ``max(0, 1 - e / T)`` to the AUC at each threshold (its linear part).

    The AUC is the mean of these plus a term of order 1/n; their autocorrelation sets the block length.
    """
    e = np.asarray(errors, dtype=np.float64).reshape(-1, 1)
    t = np.atleast_1d(np.asarray(thresholds_deg, dtype=np.float64))[None, :]
    return np.where(e < t, 1.0 - e / t, 0.0)


# ---------------------------------------------------------------------------------------------
# Intervals
# ---------------------------------------------------------------------------------------------

Statistic = Callable[[np.ndarray], np.ndarray]  # weights (b, n) -> (b, k) or (b,)


def influence(statistic: Statistic, n: int) -> np.ndarray:
    """(n, k) empirical influence of every pair: (n + 1) times the change when it is counted twice.

    For a (NaN-aware) mean this is exactly the pair's deviation from the mean (scaled by the
    share of pairs with a value); it is the series whose autocorrelation sets the block length
    when a caller gives none. Costs n evaluations of the statistic (in chunks).
    """
    base = np.asarray(statistic(np.ones((1, n))), dtype=np.float64).reshape(1, -1)
    rows = max(1, _CHUNK_ELEMENTS // max(1, n))
    out = []
    for start in range(0, n, rows):
        idx = np.arange(start, min(n, start + rows))
        w = np.ones((len(idx), n))
        w[np.arange(len(idx)), idx] = 2.0
        out.append(np.asarray(statistic(w), dtype=np.float64).reshape(len(idx), -1))
    infl = (n + 1) * (np.concatenate(out, axis=0) - base) if n else np.zeros((0, base.shape[1]))
    return np.where(np.isfinite(infl), infl, 0.0)


def bootstrap_samples(
    statistic: Statistic,
    groups: np.ndarray,
    key: str,
    config: BootstrapConfig = BootstrapConfig(),
    series: np.ndarray | None = None,
    lens: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """((n_resamples, k) statistic of every resample, (n_resamples, G) group draws)."""
    groups = np.asarray(groups)
    lens = block_lengths(groups, series, config) if lens is None else lens
    rng = rng_for(key, config.seed)
    per_chunk = max(1, _CHUNK_ELEMENTS // max(1, len(groups)))
    out, draws, done = [], [], 0
    while done < config.n_resamples:
        b = min(per_chunk, config.n_resamples - done)
        w, c = two_stage_weights(groups, lens, b, rng)
        out.append(np.asarray(statistic(w), dtype=np.float64).reshape(b, -1))
        draws.append(c)
        done += b
    return np.concatenate(out, axis=0), np.concatenate(draws, axis=0)


def percentile_interval(samples: np.ndarray, level: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    """Per column of (B, k) samples: the (1-level)/2 and (1+level)/2 quantiles of the finite ones.

    NaN for a column where fewer than half of the resamples are finite (e.g. no pair with a value).
    """
    s = np.asarray(samples, dtype=np.float64)
    s = s.reshape(len(s), -1)
    ok = np.isfinite(s)
    lo = np.full(s.shape[1], np.nan)
    hi = np.full(s.shape[1], np.nan)
    a = (1.0 - level) / 2.0
    for k in range(s.shape[1]):
        if ok[:, k].sum() * 2 >= len(s) and len(s):
            lo[k], hi[k] = np.quantile(s[ok[:, k], k], [a, 1.0 - a])
    return lo, hi


def n_units(groups: np.ndarray, lens: np.ndarray) -> float:
    """Blocks a resample draws in all: sum over groups of m / block length."""
    sizes = np.unique(np.asarray(groups), return_counts=True)[1]
    return float(np.sum(sizes / np.asarray(lens, dtype=np.float64)))


def t_quantile(p: float, df: float) -> float:
    """Quantile p of Student's t with df degrees of freedom; the normal's for df = inf.

    scipy.special.stdtrit, the function behind scipy.stats.t.ppf (scipy.stats itself takes
    seconds to import on a loaded machine).
    """
    return normal_quantile(p) if not np.isfinite(df) else float(special.stdtrit(df, p))


def normal_quantile(p: float) -> float:
    """Quantile p of the standard normal (scipy.special.ndtri, behind scipy.stats.norm.ppf)."""
    return float(special.ndtri(p))


def widening(k: float, level: float) -> float:
    """Factor by which the resamples are spread around the estimate for k independent units.

    The bootstrap variance of a mean of k units is (k-1)/k of the unbiased one, and the
    variance itself is estimated from k units, so the interval uses t_{k-1} instead of the
    normal quantile: sqrt(k / (k-1)) * t_{k-1} / z. It tends to 1 for many units.
    """
    if k <= 1.0:
        return float("nan")
    p = (1.0 + level) / 2.0
    return float(np.sqrt(k / (k - 1.0)) * t_quantile(p, k - 1.0) / normal_quantile(p))


@dataclass(frozen=True)
class VarianceParts:
    """The resamples' variance split into its parts (per statistic column), and the interval's factor."""

    total: np.ndarray  # variance of the two-stage resamples
    within: np.ndarray  # within-group (block) part, corrected for the number of blocks
    between: np.ndarray  # between-group part of the population variance (0 for one group)
    df: np.ndarray  # Satterthwaite degrees of freedom of within + between
    factor: np.ndarray  # sqrt((within + between) / total) * t_df / z


def _least_squares_rss(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, int]:
    """(residual sum of squares of each column of y (b, k) fitted on x (b, g), rank of x).

    Through the (g, g) normal equations built with einsum: no multi-threaded BLAS on the
    (b, g) matrices (it crawls on a loaded machine and may sum in another order elsewhere).
    """
    xtx = np.einsum("bi,bj->ij", x, x, optimize=False)
    xty = np.einsum("bi,bk->ik", x, y, optimize=False)
    coef, _, rank, _ = np.linalg.lstsq(xtx, xty, rcond=None)
    resid = y - np.einsum("bi,ik->bk", x, coef, optimize=False)
    return np.einsum("bk,bk->k", resid, resid, optimize=False), int(rank)


def variance_factor(samples: np.ndarray, draws: np.ndarray, units: float, level: float) -> VarianceParts:
    """How far to spread two-stage resamples so that the interval is for the population of groups.

    The resamples' variance is split by a least-squares fit of each resample's statistic on
    how often each group was drawn: the residual is the within-group (block) part V_w, the
    fit (less its overfitting) the group bootstrap's part V_g. A group bootstrap's variance of
    a mean over G groups is (G-1)/G of the unbiased one and holds both parts, so
    V_cr = V_g G / (G-1) estimates the population variance; V_w, corrected by K / (K - G)
    for the blocks' own shrinkage (K blocks in all), estimates the within part alone.
    The interval's variance is V = max(V_cr, V_w): when V_cr is larger (groups differ by more
    than their pairs' noise) it rests on G group totals and the t quantile has G - 1 degrees
    of freedom; otherwise on the blocks, K - G. units: K.
    With one group this is the block bootstrap's sqrt(K / (K-1)) t_{K-1} / z; with groups of
    one pair each (iid items) the group bootstrap's sqrt(G / (G-1)) t_{G-1} / z.
    """
    s = np.asarray(samples, dtype=np.float64)
    s = s.reshape(len(s), -1)
    c = np.asarray(draws, dtype=np.float64)
    n_groups = c.shape[1]
    k = s.shape[1]
    total, within, between, df, factor = (np.full(k, np.nan) for _ in range(5))
    p = (1.0 + level) / 2.0
    finite = np.isfinite(s)
    full = finite.all(axis=0)
    rss_full = np.zeros(k)
    if n_groups > 1 and full.any():  # one least-squares fit for every column without a NaN resample
        rss_full[full], rank_full = _least_squares_rss(c, s[:, full])
    for j in range(k):
        ok = finite[:, j]
        y = s[ok, j]
        if len(y) < max(3, n_groups + 2):
            continue
        v_tot = float(np.var(y, ddof=1))
        if n_groups == 1:
            v_res, v_fit = v_tot, 0.0
        else:
            if full[j]:
                rss, rank = float(rss_full[j]), int(rank_full)
            else:
                rss_j, rank = _least_squares_rss(c[ok], y[:, None])
                rss = float(rss_j[0])
            # the constant sum of draws is in the span of c: rank - 1 fitted directions beyond the mean
            v_res = rss / max(1, len(y) - rank)
            v_fit = max(0.0, (v_tot * (len(y) - 1) - rss - (rank - 1) * v_res) / (len(y) - 1))
        if n_groups == 1 and units < 2.0:
            continue  # one block of one group: nothing varies between independent units
        spare = units - n_groups  # blocks beyond one per group
        v_w = v_res * units / spare if spare >= 1 else v_res
        nu_w = spare if spare >= 1 else np.inf
        v_cr = v_fit * n_groups / (n_groups - 1) if n_groups > 1 else 0.0
        v_b = max(0.0, v_cr - v_w)  # between-group part; v_w + v_b = v_cr when positive
        v = v_w + v_b
        total[j], within[j], between[j] = v_tot, v_w, v_b
        if not v_tot > 0:
            df[j], factor[j] = np.inf, 1.0  # every resample equal (e.g. a run compared with itself)
            continue
        # v (= v_cr) then rests on G group totals: G - 1 degrees of freedom; else on the blocks
        df[j] = n_groups - 1 if v_b > 0 else nu_w
        if df[j] < 1.0:  # fewer than 2 units of information: no interval
            continue
        factor[j] = math.sqrt(v / v_tot) * t_quantile(p, df[j]) / normal_quantile(p)
    return VarianceParts(total, within, between, df, factor)


def widened_interval(
    samples: np.ndarray, estimate: np.ndarray, factor, level: float = 0.95
) -> tuple[np.ndarray, np.ndarray]:
    """Percentile interval of (B, k) resamples spread around the (k,) estimate.

    ``factor`` (scalar or (k,)) scales each resample's distance from the estimate."""
    estimate = np.asarray(estimate, dtype=np.float64).reshape(1, -1)
    samples = np.asarray(samples, dtype=np.float64).reshape(len(samples), -1)
    f = np.asarray(factor, dtype=np.float64).reshape(1, -1)
    with np.errstate(invalid="ignore"):
        return percentile_interval(estimate + f * (samples - estimate), level)


def intervals(
    statistic: Statistic,
    groups: np.ndarray,
    key: str,
    config: BootstrapConfig = BootstrapConfig(),
    limits=None,
    series: np.ndarray | None = None,
) -> list[Interval]:
    """One Interval per column of ``statistic``: the widened percentile interval (docs/statistics.md).

    limits: (low, high), scalars or one per column: the range of the statistic (e.g. 0 and 1
    for an AUC); the widening may not carry an interval beyond it. series: (n,) or (n, k)
    per-pair values whose autocorrelation sets the block lengths (e.g. :func:`auc_scores`);
    None: the statistic's :func:`influence`. NaN (no interval) for fewer than 2 pairs or
    fewer than 2 independent units.
    """
    groups = np.asarray(groups)
    estimate = np.asarray(statistic(np.ones((1, len(groups)))), dtype=np.float64).reshape(1, -1)
    if len(groups) < 2:
        return [NO_INTERVAL] * estimate.shape[1]
    if series is None and config.block_len is None:
        series = influence(statistic, len(groups))
    lens = block_lengths(groups, series, config)
    samples, draws = bootstrap_samples(statistic, groups, key, config, lens=lens)
    parts = variance_factor(samples, draws, n_units(groups, lens), config.level)
    lo, hi = widened_interval(samples, estimate, parts.factor, config.level)
    if limits is not None:
        lo, hi = np.clip(lo, limits[0], limits[1]), np.clip(hi, limits[0], limits[1])
    name = _scheme_name(len(lens), lens)
    return [
        Interval(float(a), float(b), name) if np.isfinite(a) and np.isfinite(b) else NO_INTERVAL
        for a, b in zip(lo, hi)
    ]


def mean_interval(
    values: Sequence[float],
    key: str,
    config: BootstrapConfig = BootstrapConfig(),
    min_items: int = VO_MIN_SEQUENCES,
    limits=(0.0, np.inf),
) -> tuple[float, Interval]:
    """Mean of independent items (e.g. VO sequences) and its iid bootstrap interval.

    No interval (NaN) with fewer than ``min_items`` finite values. limits: the range of the
    values (errors: non-negative).
    """
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    v = v[np.isfinite(v)]
    if not len(v):
        return float("nan"), NO_INTERVAL
    mean = float(v.mean())
    if len(v) < min_items:
        return mean, NO_INTERVAL
    iid = replace(config, block_len=1)  # every item its own group: plain resampling of items
    (iv,) = intervals(lambda w: weighted_mean(v, w), np.arange(len(v)), key, iid, limits)
    return mean, Interval(iv.low, iv.high, "items" if iv.scheme else "")


def paired_difference(
    values_a: np.ndarray,
    values_b: np.ndarray,
    groups: np.ndarray,
    statistic: Callable[[np.ndarray, np.ndarray], np.ndarray],
    key: str,
    config: BootstrapConfig = BootstrapConfig(),
    limits=None,
    series: np.ndarray | None = None,
) -> PairedDifference:
    """``statistic(A) - statistic(B)`` over the same pairs, resampled together (one comparison).

    values_a, values_b: (n,) per-pair values of two methods on the same pairs, in the same
    order as ``groups``. statistic(values, weights (b, n)) -> (b,), e.g.
    ``lambda v, w: weighted_pose_auc(v, w, 10.0)``; limits: the range of the difference
    (e.g. (-1, 1) for an AUC); series: as in :func:`intervals` (e.g. the difference of the
    two runs' :func:`auc_scores`). For runs against the best of several, use :func:`compare_with_best`.
    """
    a = np.asarray(values_a, dtype=np.float64)
    b = np.asarray(values_b, dtype=np.float64)
    groups = np.asarray(groups)
    if a.shape != b.shape or a.shape != groups.shape:
        raise ValueError(f"paired_difference: shapes differ ({a.shape}, {b.shape}, groups {groups.shape})")
    ones = np.ones((1, len(a)))
    diff = float((statistic(a, ones) - statistic(b, ones))[0]) if len(a) else float("nan")
    (iv,) = intervals(lambda w: statistic(a, w) - statistic(b, w), groups, key, config, limits, series)
    return PairedDifference(diff, iv.low, iv.high, iv.scheme)


@dataclass(frozen=True)
class BestComparison:
    """Every run against the best of them, with intervals that hold for all comparisons at once."""

    best: int  # index of the best run (highest statistic; the first of equal ones)
    differences: list  # PairedDifference of run k minus the best, one per run (the best's is 0, [0, 0])
    critical: float  # the simultaneous (max-type) quantile used instead of the normal one


def compare_with_best(
    values: Sequence[np.ndarray],
    groups: np.ndarray,
    statistic: Callable[[np.ndarray, np.ndarray], np.ndarray],
    key: str,
    config: BootstrapConfig = BootstrapConfig(),
    limits=None,
    names: Sequence[str] | None = None,
    series: np.ndarray | None = None,
    best: int | None = None,
) -> BestComparison:
    """Compare R runs on the same pairs with the best of them, accounting for picking the best.

    values: R arrays (n,) of per-pair values (e.g. pose errors) in the order of ``groups``;
    statistic(values, weights (b, n)) -> (b,), higher is better. All runs are resampled
    together (two-stage, as :func:`intervals`). Because the best is the maximum of the same
    noisy values, its differences from the others are compared with a max-type
    (Tukey-style) critical value: the ``level`` quantile, over the resamples, of the largest
    studentised deviation of all R (R - 1) / 2 differences. So with R equally good runs, the
    chance that *any* of them is marked different from the best is at most about 1 - level,
    whichever run came out best. Intervals are symmetric: diff +- critical * factor * sd.
    names: one per run, for errors (a NaN pose error names its run). series: (n,) or (n, k)
    per-pair values that set the block lengths (e.g. every run's :func:`auc_scores`); None:
    the runs' statistics' :func:`influence` (n evaluations). best: the index of the best run
    when the caller has chosen it already (e.g. from the summary values), else the argmax.
    """
    names = [f"run {k}" for k in range(len(values))] if names is None else list(names)
    groups = np.asarray(groups)
    vals = [check_finite_errors(v, str(name)) for v, name in zip(values, names)]
    for v, name in zip(vals, names):
        if v.shape != groups.shape:
            raise InputError(
                f"{v.shape[0] if v.ndim else 0} per-pair values for {groups.shape[0]} pairs", str(name)
            )
    r = len(vals)
    ones = np.ones((1, len(groups)))
    est = np.array([float(np.asarray(statistic(v, ones)).reshape(-1)[0]) for v in vals])
    if best is None:
        best = int(np.argmax(np.where(np.isfinite(est), est, -np.inf))) if r else 0
    if r < 2 or len(groups) < 2:
        none = [
            PairedDifference(0.0, 0.0, 0.0, "")
            if k == best
            else PairedDifference(float(est[k] - est[best]), np.nan, np.nan, "")
            for k in range(r)
        ]
        return BestComparison(best, none, float("nan"))

    def stat_all(w):
        return np.column_stack([np.asarray(statistic(v, w), dtype=np.float64).reshape(len(w)) for v in vals])

    if config.block_len is None and series is None:
        series = influence(stat_all, len(groups))
    lens = block_lengths(groups, series, config)
    samples, draws = bootstrap_samples(stat_all, groups, key, config, lens=lens)
    ia, ib = np.triu_indices(r, 1)
    d_est = est[ia] - est[ib]
    d_star = samples[:, ia] - samples[:, ib]
    parts = variance_factor(d_star, draws, n_units(groups, lens), config.level)
    raw = np.sqrt(parts.total)
    sd = raw * parts.factor  # the resamples' sd, widened to the population's
    live = np.isfinite(sd) & (sd > 0)
    if live.any():
        dev = np.abs(d_star[:, live] - d_est[live]) / raw[live]
        crit = float(np.quantile(np.nanmax(dev, axis=1), config.level))
    else:
        crit = float("nan")
    name = _scheme_name(len(lens), lens)
    out = []
    for k in range(r):
        if k == best:
            out.append(PairedDifference(0.0, 0.0, 0.0, name))
            continue
        j = int(np.flatnonzero((ia == min(k, best)) & (ib == max(k, best)))[0])
        sign = 1.0 if k < best else -1.0  # column j holds min - max
        diff = sign * float(d_est[j]) + 0.0  # + 0.0: an exact tie is 0.0, not -0.0
        if parts.total[j] == 0:
            lo = hi = diff
        elif live[j]:
            lo, hi = diff - crit * sd[j], diff + crit * sd[j]
        else:
            lo = hi = float("nan")
        if limits is not None and np.isfinite(lo):
            lo, hi = float(np.clip(lo, *limits)), float(np.clip(hi, *limits))
        out.append(PairedDifference(diff, float(lo), float(hi), name if np.isfinite(lo) else ""))
    return BestComparison(best, out, crit)
