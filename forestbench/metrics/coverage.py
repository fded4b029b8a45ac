"""Simulated benchmarks whose population pose AUC is known, to measure how often intervals cover it.

Used by tests/test_statistics_coverage.py (few replications, in CI) and
benchmarks/coverage_table.py (the table in docs/statistics.md). A benchmark is a set of
trajectories (groups) of unequal length; along each, the log pose error follows a stationary
AR(1) series with Student-t innovations (heavy tails), shifted by a per-trajectory effect
(some trajectories are harder than others), and pose estimation fails (error inf) in bursts
(a two-state Markov chain). The population AUC is that of the marginal distribution of one
pair, computed once by a large Monte Carlo sample (:func:`population_auc`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np


@dataclass(frozen=True)
class Process:
    """The data-generating process of one simulated benchmark (the defaults are the hard case)."""

    n_groups: int = 3  # trajectories
    mean_pairs: int = 60  # average pairs per trajectory
    unequal: float = 0.5  # trajectory lengths uniform in mean_pairs * [1 - unequal, 1 + unequal]
    rho: float = 0.8  # lag-1 correlation of the log error along a trajectory (AR(1))
    tail_df: float = 3.0  # degrees of freedom of the Student-t innovations (inf: normal)
    traj_sd: float = 0.5  # sd of the per-trajectory effect on the (unit-variance) log error
    burst_enter: float = 0.03  # chance that a working pair is followed by a failure
    burst_stay: float = 0.7  # chance that a failure is followed by another (bursts of ~3.3 pairs)
    mu: float = math.log(6.0)  # log error scale (deg): median error exp(mu)
    sigma: float = 1.0  # sd of the log error within a trajectory

    @property
    def failure_rate(self) -> float:
        """Stationary share of failed pairs."""
        return self.burst_enter / (self.burst_enter + 1.0 - self.burst_stay) if self.burst_enter > 0 else 0.0


def _innovations(rng: np.random.Generator, shape, tail_df: float) -> np.ndarray:
    """Unit-variance innovations: Student t with tail_df > 2 degrees of freedom, or normal."""
    if not np.isfinite(tail_df):
        return rng.standard_normal(shape)
    return rng.standard_t(tail_df, shape) * math.sqrt((tail_df - 2.0) / tail_df)


def _series(rng: np.random.Generator, rows: int, n: int, p: Process, burn: int = 30) -> np.ndarray:
    """(rows, n) stationary AR(1) series of unit variance with p's innovations (burn-in dropped)."""
    eps = _innovations(rng, (rows, n + burn), p.tail_df) * math.sqrt(1.0 - p.rho * p.rho)
    z = np.empty_like(eps)
    z[:, 0] = _innovations(rng, rows, p.tail_df)
    for t in range(1, n + burn):
        z[:, t] = p.rho * z[:, t - 1] + eps[:, t]
    return z[:, burn:]


def _failures(rng: np.random.Generator, rows: int, n: int, p: Process) -> np.ndarray:
    """(rows, n) bool: the failure bursts (a stationary two-state Markov chain)."""
    fail = np.zeros((rows, n), dtype=bool)
    if p.burst_enter <= 0:
        return fail
    u = rng.random((rows, n))
    fail[:, 0] = u[:, 0] < p.failure_rate
    for t in range(1, n):
        fail[:, t] = np.where(fail[:, t - 1], u[:, t] < p.burst_stay, u[:, t] < p.burst_enter)
    return fail


def group_sizes(p: Process, rng: np.random.Generator) -> np.ndarray:
    """Pairs per trajectory: uniform in mean_pairs * [1 - unequal, 1 + unequal], at least 2."""
    lo, hi = p.mean_pairs * (1.0 - p.unequal), p.mean_pairs * (1.0 + p.unequal)
    return np.maximum(2, np.round(rng.uniform(lo, hi, p.n_groups))).astype(np.int64)


def simulate(p: Process, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """One benchmark: ((n,) pose errors in degrees, inf for a failure; (n,) trajectory of each pair)."""
    sizes = group_sizes(p, rng)
    errors, groups = [], []
    for g, m in enumerate(sizes):
        z = _series(rng, 1, int(m), p)[0] + p.traj_sd * rng.standard_normal()
        e = np.exp(p.mu + p.sigma * z)
        e[_failures(rng, 1, int(m), p)[0]] = np.inf
        errors.append(e)
        groups.append(np.full(int(m), g))
    return np.concatenate(errors), np.concatenate(groups)


def simulate_runs(
    p: Process, n_runs: int, run_noise: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Equally good runs on one benchmark: ((n_runs, n) errors, (n,) groups).

    The runs share the benchmark's pairs (its log-error series and failures) and each adds its
    own noise of sd ``run_noise`` to the log error, so every run has the same population AUC.
    """
    e, groups = simulate(p, rng)
    noise = np.exp(p.sigma * run_noise * rng.standard_normal((n_runs, len(e))))
    return e[None, :] * noise, groups


@lru_cache(maxsize=32)
def population_auc(p: Process, threshold_deg: float = 10.0, n: int = 2_000_000, seed: int = 12345) -> float:
    """AUC@threshold of one pair's marginal error distribution: (1 - failure rate) E[max(0, 1 - e/T)].

    Monte Carlo over n draws of the stationary series and the trajectory effect (sd about 3e-4).
    """
    rng = np.random.default_rng(seed)
    z = _series(rng, n // 1000, 1000, p).ravel() + p.traj_sd * rng.standard_normal(n)
    e = np.exp(p.mu + p.sigma * z)
    return float((1.0 - p.failure_rate) * np.mean(np.maximum(0.0, 1.0 - e / threshold_deg)))
