"""Bootstrap confidence intervals and paired comparisons for per-pair metrics (pure numpy).

Consecutive pairs of one trajectory share frames and scenery, so their errors are
correlated; resampling single pairs (the iid bootstrap) then gives intervals that are far
too narrow. Resampling therefore keeps correlated pairs together (docs/statistics.md):

- ``"groups"``: when the pairs come from at least ``min_groups`` groups (trajectories), a
  resample draws whole groups with replacement (the cluster bootstrap);
- ``"blocks"``: otherwise each group is resampled on its own by the circular block
  bootstrap: contiguous runs of ``block_len`` pairs (in pair order, wrapping at the end of
  the group) are drawn with replacement and concatenated up to the group's length.

A resample is represented by the multiplicity of every pair, a ``(B, n)`` weight matrix,
so every statistic is a weighted sum (a matrix product) and two methods evaluated on the
same pairs are resampled identically for a paired comparison. Intervals are percentile
intervals of ``n_resamples`` resamples from a generator seeded by ``seed`` and a key (the
summary group), so reruns give identical intervals.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace

import numpy as np

#: Fewest sequences for which the VO tables give a bootstrap interval of a mean over sequences.
VO_MIN_SEQUENCES = 5
#: Every group is cut into at least this many blocks (shorter blocks for short groups).
MIN_BLOCKS_PER_GROUP = 4
# Upper bound on the elements of one weight chunk (keeps memory flat for large pair sets).
_CHUNK_ELEMENTS = 1 << 22


@dataclass(frozen=True)
class BootstrapConfig:
    """How intervals are computed; the defaults are what summary.parquet uses."""

    n_resamples: int = 2000  # resamples per interval
    block_len: int = 20  # pairs per block when resampling within groups ("blocks")
    min_groups: int = 10  # at least this many groups: resample whole groups ("groups")
    level: float = 0.95  # coverage of the interval
    seed: int = 0  # base seed; each interval also seeds with its key

    def __post_init__(self) -> None:
        if self.n_resamples < 1 or self.block_len < 1 or self.min_groups < 1:
            raise ValueError(f"bootstrap: n_resamples, block_len and min_groups must be >= 1, got {self}")
        if not 0.0 < self.level < 1.0:
            raise ValueError(f"bootstrap: level must be in (0, 1), got {self.level}")

    def describe(self) -> dict:
        """The configuration as a JSON-ready dict (for runs.parquet or a report)."""
        return {"method": "percentile bootstrap, t-widened (docs/statistics.md)", **asdict(self)}


DEFAULT_CONFIG = BootstrapConfig()


@dataclass(frozen=True)
class Interval:
    low: float
    high: float
    scheme: str  # "groups", "blocks:<len>" or "" when there is none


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
    marks = np.concatenate([(starts + row).ravel(), (np.minimum(ends, m) + row).ravel(),
                            (row + 0 * starts)[wraps], (ends - m + row)[wraps]])
    signs = np.concatenate([np.ones(starts.size), -np.ones(starts.size),
                            np.ones(int(wraps.sum())), -np.ones(int(wraps.sum()))])
    diff = np.bincount(marks, weights=signs, minlength=n_resamples * (m + 1)).reshape(n_resamples, m + 1)
    return np.cumsum(diff[:, :m], axis=1)


def group_block_len(m: int, block_len: int) -> int:
    """The block length used for a group of m pairs: block_len, or m // 4 for a short group."""
    return max(1, min(block_len, m // MIN_BLOCKS_PER_GROUP))


def scheme(groups: np.ndarray, config: BootstrapConfig = DEFAULT_CONFIG) -> str:
    """``"groups"`` or ``"blocks:<len>"`` (``"blocks:<min>-<max>"`` when short groups shorten it)."""
    _, sizes = np.unique(np.asarray(groups), return_counts=True)
    if len(sizes) >= config.min_groups:
        return "groups"
    lens = sorted({group_block_len(int(m), config.block_len) for m in sizes})
    return f"blocks:{lens[0]}" if len(lens) == 1 else f"blocks:{lens[0]}-{lens[-1]}"


def resample_weights(groups: np.ndarray, n_resamples: int, rng: np.random.Generator,
                     config: BootstrapConfig = DEFAULT_CONFIG) -> np.ndarray:
    """(n_resamples, n) multiplicity of every pair in each resample.

    groups: (n,) group label of every pair, pairs of a group in their temporal order.
    """
    labels, inv = np.unique(np.asarray(groups), return_inverse=True)
    inv = inv.reshape(-1)
    n_groups = len(labels)
    if n_groups >= config.min_groups:
        draws = rng.integers(0, n_groups, size=(n_resamples, n_groups))
        flat = draws + (np.arange(n_resamples) * n_groups)[:, None]
        counts = np.bincount(flat.ravel(), minlength=n_resamples * n_groups).reshape(n_resamples, n_groups)
        return counts[:, inv].astype(np.float64)
    w = np.empty((n_resamples, len(inv)), dtype=np.float64)
    for g in range(n_groups):
        pos = np.flatnonzero(inv == g)
        w[:, pos] = circular_block_counts(len(pos), group_block_len(len(pos), config.block_len), n_resamples, rng)
    return w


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
    both = _weighted_sums(weights, np.hstack([np.where(ok, cols, 0.0), ok.astype(np.float64)]))  # sums, counts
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
    """
    scalar = np.ndim(thresholds_deg) == 0
    t = np.atleast_1d(np.asarray(thresholds_deg, dtype=np.float64))
    e = np.asarray(errors, dtype=np.float64).reshape(-1)
    if np.isnan(e).any():  # as pose_auc: a failed estimate is inf, a NaN is a bug upstream
        raise ValueError("weighted_pose_auc: NaN pose error (use inf for a failed estimate)")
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


# ---------------------------------------------------------------------------------------------
# Intervals
# ---------------------------------------------------------------------------------------------

Statistic = Callable[[np.ndarray], np.ndarray]  # weights (b, n) -> (b, k) or (b,)


def bootstrap_samples(statistic: Statistic, groups: np.ndarray, key: str,
                      config: BootstrapConfig = DEFAULT_CONFIG) -> np.ndarray:
    """(n_resamples, k) statistic of every resample (k = 1 for a scalar statistic)."""
    groups = np.asarray(groups)
    rng = rng_for(key, config.seed)
    per_chunk = max(1, _CHUNK_ELEMENTS // max(1, len(groups)))
    out, done = [], 0
    while done < config.n_resamples:
        b = min(per_chunk, config.n_resamples - done)
        w = resample_weights(groups, b, rng, config)
        out.append(np.asarray(statistic(w), dtype=np.float64).reshape(b, -1))
        done += b
    return np.concatenate(out, axis=0)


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


def n_units(groups: np.ndarray, config: BootstrapConfig = DEFAULT_CONFIG) -> float:
    """Independent units a resample draws: the groups, or the blocks (sum of m / block length)."""
    _, sizes = np.unique(np.asarray(groups), return_counts=True)
    if len(sizes) >= config.min_groups:
        return float(len(sizes))
    return float(sum(m / group_block_len(int(m), config.block_len) for m in sizes))


def t_quantile(p: float, df: float) -> float:
    """Quantile p of Student's t with df degrees of freedom (exact for df 1, 2; Cornish-Fisher above)."""
    if df <= 1.0:
        return float(np.tan(np.pi * (p - 0.5)))
    if df <= 2.0:
        return float((2 * p - 1) * np.sqrt(2.0 / (4 * p * (1 - p))))
    z = normal_quantile(p)
    return float(z + (z**3 + z) / (4 * df) + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * df**2)
                 + (3 * z**7 + 19 * z**5 + 17 * z**3 - 15 * z) / (384 * df**3))


def normal_quantile(p: float) -> float:
    """Quantile p of the standard normal (bisection on erf; exact to 1e-12)."""
    from math import erf, sqrt

    lo, hi = -40.0, 40.0
    for _ in range(100):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if 0.5 * (1 + erf(mid / sqrt(2))) < p else (lo, mid)
    return (lo + hi) / 2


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


def widened_interval(samples: np.ndarray, estimate: np.ndarray, factor: float,
                     level: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    """Percentile interval of (B, k) resamples spread by ``factor`` around the (k,) estimate."""
    estimate = np.asarray(estimate, dtype=np.float64).reshape(1, -1)
    samples = np.asarray(samples, dtype=np.float64).reshape(len(samples), -1)
    return percentile_interval(estimate + factor * (samples - estimate), level)


def intervals(statistic: Statistic, groups: np.ndarray, key: str,
              config: BootstrapConfig = DEFAULT_CONFIG, limits=None) -> list[Interval]:
    """One Interval per column of ``statistic``: the widened percentile interval (docs/statistics.md).

    limits: (low, high), scalars or one per column: the range of the statistic (e.g. 0 and 1
    for an AUC); the widening may not carry an interval beyond it. NaN (no interval) for fewer
    than 2 pairs or fewer than 2 independent units.
    """
    groups = np.asarray(groups)
    estimate = np.asarray(statistic(np.ones((1, len(groups)))), dtype=np.float64).reshape(1, -1)
    factor = widening(n_units(groups, config), config.level) if len(groups) >= 2 else float("nan")
    if not np.isfinite(factor):
        return [NO_INTERVAL] * estimate.shape[1]
    lo, hi = widened_interval(bootstrap_samples(statistic, groups, key, config), estimate, factor, config.level)
    if limits is not None:
        lo, hi = np.clip(lo, limits[0], limits[1]), np.clip(hi, limits[0], limits[1])
    name = scheme(groups, config)
    return [Interval(float(a), float(b), name if np.isfinite(a) else "") for a, b in zip(lo, hi)]


def mean_interval(values: Sequence[float], key: str, config: BootstrapConfig = DEFAULT_CONFIG,
                  min_items: int = VO_MIN_SEQUENCES, limits=(0.0, np.inf)) -> tuple[float, Interval]:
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
    iid = replace(config, min_groups=1)  # every item its own group: plain resampling of items
    (iv,) = intervals(lambda w: weighted_mean(v, w), np.arange(len(v)), key, iid, limits)
    return mean, Interval(iv.low, iv.high, "items" if iv.scheme else "")


def paired_difference(values_a: np.ndarray, values_b: np.ndarray, groups: np.ndarray,
                      statistic: Callable[[np.ndarray, np.ndarray], np.ndarray], key: str,
                      config: BootstrapConfig = DEFAULT_CONFIG, limits=None) -> PairedDifference:
    """``statistic(A) - statistic(B)`` over the same pairs, resampled together.

    values_a, values_b: (n,) per-pair values of two methods on the same pairs, in the same
    order as ``groups``. statistic(values, weights (b, n)) -> (b,), e.g.
    ``lambda v, w: weighted_pose_auc(v, w, 10.0)``; limits: the range of the difference
    (e.g. (-1, 1) for an AUC).
    """
    a = np.asarray(values_a, dtype=np.float64)
    b = np.asarray(values_b, dtype=np.float64)
    groups = np.asarray(groups)
    if a.shape != b.shape or a.shape != groups.shape:
        raise ValueError(f"paired_difference: shapes differ ({a.shape}, {b.shape}, groups {groups.shape})")
    ones = np.ones((1, len(a)))
    diff = float((statistic(a, ones) - statistic(b, ones))[0]) if len(a) else float("nan")
    (iv,) = intervals(lambda w: statistic(a, w) - statistic(b, w), groups, key, config, limits)
    return PairedDifference(diff, iv.low, iv.high, iv.scheme)
