"""Measured coverage of forestbench's bootstrap intervals (the tables in docs/statistics.md).

Simulated benchmarks (forestbench.metrics.coverage: heavy-tailed errors, failures in bursts,
unequal trajectory lengths, a trajectory effect) whose population AUC@10deg is known. For
each case, the share of simulated benchmarks whose 95 % interval holds it, with its binomial
standard error, and the mean interval width. Then the false-mark rate of "vs best" with 10
equally good runs, per comparison and with the max-type critical value.

    python benchmarks/coverage_table.py [--reps 400] [--resamples 1000] [--quick]

Not a speed benchmark, so `make bench` does not run it.

About 30 minutes on the shared 2-core development machine at the defaults; --quick (60 replications)
in a few.
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import replace

import numpy as np

from forestbench.metrics import bootstrap as bs
from forestbench.metrics import coverage as cov

T_DEG = 10.0


def _interval(e, g, key, config):
    (iv,) = bs.intervals(
        lambda w: bs.weighted_pose_auc(e, w, T_DEG),
        g,
        key,
        config,
        (0.0, 1.0),
        series=bs.auc_scores(e, T_DEG),
    )
    return iv


def coverage_row(label: str, p: cov.Process, reps: int, config, seed: int) -> str:
    truth = cov.population_auc(p)
    rng = np.random.default_rng(seed)
    hits, widths, schemes = 0, [], set()
    t0 = time.perf_counter()
    for r in range(reps):
        e, g = cov.simulate(p, rng)
        iv = _interval(e, g, f"rep{r}", config)
        hits += iv.low <= truth <= iv.high
        widths.append(iv.high - iv.low)
        schemes.add(iv.scheme.split(":")[0])
    c = hits / reps
    se = math.sqrt(max(c * (1 - c), 1e-12) / reps)
    return (
        f"| {label} | {p.n_groups} | {p.mean_pairs} | {p.rho:g} | {p.traj_sd:g} | "
        f"{'normal' if not np.isfinite(p.tail_df) else f't({p.tail_df:g})'} | "
        f"{'yes' if p.burst_enter > 0 else 'no'} | {c:.1%} ± {se:.1%} | {np.nanmean(widths):.3f} | "
        f"{'/'.join(sorted(schemes))} | {time.perf_counter() - t0:.0f} s |"
    )


def false_marks_row(label: str, p: cov.Process, reps: int, config, seed: int) -> str:
    rng = np.random.default_rng(seed)

    def auc(v, w):
        return bs.weighted_pose_auc(v, w, T_DEG)

    any_single = any_max = n_single = n_max = 0
    for r in range(reps):
        errors, g = cov.simulate_runs(p, 10, 0.5, rng)
        series = np.column_stack([bs.auc_scores(e, T_DEG) for e in errors])
        res = bs.compare_with_best(list(errors), g, auc, f"rep{r}", config, (-1.0, 1.0), series=series)
        m = sum(d.high < 0 for d in res.differences)
        any_max, n_max = any_max + (m > 0), n_max + m
        m = sum(
            bs.paired_difference(
                e, errors[res.best], g, auc, f"rep{r}", config, (-1.0, 1.0), series=series[:, [k, res.best]]
            ).high
            < 0
            for k, e in enumerate(errors)
            if k != res.best
        )
        any_single, n_single = any_single + (m > 0), n_single + m
    return (
        f"| {label} | {p.n_groups} x {p.mean_pairs} | {any_single / reps:.1%} | {n_single / reps:.2f} | "
        f"{any_max / reps:.1%} | {n_max / reps:.2f} |"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reps", type=int, default=400, help="simulated benchmarks per case (default 400)")
    ap.add_argument(
        "--resamples", type=int, default=1000, help="bootstrap resamples per interval (default 1000)"
    )
    ap.add_argument("--quick", action="store_true", help="60 replications per case")
    args = ap.parse_args()
    reps = 60 if args.quick else args.reps
    auto = bs.BootstrapConfig(n_resamples=args.resamples)
    fixed = replace(auto, block_len=20)
    hard = cov.Process()
    print(
        f"coverage of 95 % intervals for the population AUC@10deg, {reps} simulated benchmarks per row, "
        f"{args.resamples} resamples each\n"
    )
    print(
        "| case | trajectories | pairs each (mean) | AR(1) rho | trajectory effect sd | innovations | "
        "failure bursts | coverage ± se | mean width | scheme | time |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for k, n_groups in enumerate([1, 2, 3, 5, 9, 10, 20, 30]):
        p = replace(hard, n_groups=n_groups, traj_sd=0.0 if n_groups == 1 else hard.traj_sd)
        print(coverage_row("hard", p, reps, auto, 100 + k), flush=True)
    for k, n_groups in enumerate([3, 10]):
        print(
            coverage_row(
                "hard, no trajectory effect",
                replace(hard, n_groups=n_groups, traj_sd=0.0),
                reps,
                auto,
                200 + k,
            ),
            flush=True,
        )
    simple = cov.Process(n_groups=1, unequal=0.0, tail_df=np.inf, traj_sd=0.0, burst_enter=0.0)
    for k, (m, rho) in enumerate([(16, 0.8), (300, 0.95), (300, 0.8), (600, 0.3)]):
        p = replace(simple, mean_pairs=m, rho=rho)
        print(coverage_row("one trajectory, automatic blocks", p, reps, auto, 300 + k), flush=True)
        print(coverage_row("one trajectory, block_len = 20", p, reps, fixed, 300 + k), flush=True)
    print(
        "\n'vs best' with 10 equally good runs (every mark is false), "
        f"{max(reps // 2, 30)} simulated benchmarks per row\n"
    )
    print(
        "| case | trajectories x pairs | per comparison: benchmarks with a false mark "
        "| false marks per benchmark | max-type: benchmarks with a false mark | false marks per benchmark |"
    )
    print("|---|---|---|---|---|---|")
    for k, (n_groups, m) in enumerate([(12, 25), (3, 100)]):
        p = replace(hard, n_groups=n_groups, mean_pairs=m)
        print(false_marks_row("hard", p, max(reps // 2, 30), auto, 400 + k), flush=True)


if __name__ == "__main__":
    main()
