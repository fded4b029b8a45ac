"""PNG plots of the leaderboard (matplotlib, Agg canvas, imported lazily).

Each function reads values that are already in the tables (summary.parquet, per_sequence.parquet,
the paper's csv) and draws them; none computes a metric. Measured values with a bootstrap
interval (summary ``ci_low``/``ci_high``) get error bars or a band; reported points have none.
Each returns the plots it wrote as ``(anchor table id, title, path relative to the site)``;
nothing is written when there is nothing to draw.
"""

from __future__ import annotations

import logging
import re
import shutil
from pathlib import Path

import pandas as pd

from .reported import ReportedValue
from .results import Results
from .tables import AUC_THRESHOLDS_MAIN, EPI_THRESHOLDS, _dataset_key, _isna, _slug, datasets

log = logging.getLogger(__name__)

PlotRef = tuple[str, str, str]
AUC_THRESHOLDS_ALL = ("1", "2.5", "5", "7.5", "10", "15", "20")


def _figure(ncols: int = 1, width: float = 6.4, height: float = 4.2):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width * ncols, height), dpi=100, layout="constrained")
    axes = [fig.add_subplot(1, ncols, i + 1) for i in range(ncols)]
    return fig, axes


def _save(fig, site: Path, rel: str) -> str:
    path = site / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    # metadata off so the same results give byte-identical files
    fig.savefig(path, format="png", metadata={"Software": None})
    return rel


def _run_label(results: Results, run_id: str) -> str:
    info = results.run_info(run_id)
    name = info.get("baseline")
    name = run_id if _isna(name) else str(name)
    budget = info.get("max_keypoints")
    return name if _isna(budget) or float(budget) < 0 else f"{name} ({int(float(budget))} kp)"


def _metrics_by_run(results: Results, dkey: str) -> dict[str, dict[str, float]]:
    return _by_run(results, dkey, "value")


def _by_run(results: Results, dkey: str, column: str) -> dict[str, dict[str, float]]:
    """run_id -> {metric: the summary column (value, ci_low or ci_high) of group "all"}, NaN where missing."""
    df = results.summary
    df = df[(df["dataset"].map(_dataset_key) == dkey) & (df["group"] == "all")]
    out: dict[str, dict[str, float]] = {}
    for run_id, metric, v in zip(df["run_id"], df["metric"], df[column]):
        out.setdefault(run_id, {})[metric] = float(v) if not _isna(v) else float("nan")
    return out


def _yerr(ys, lows, highs):
    """Asymmetric error-bar lengths (2, k); 0 where a point has no interval."""
    import numpy as np

    ys, lo, hi = (np.asarray(a, dtype=float) for a in (ys, lows, highs))
    return np.nan_to_num(np.vstack([ys - lo, hi - ys]), nan=0.0).clip(min=0.0)


def precision_vs_threshold(results: Results, reported: list[ReportedValue], site: Path) -> list[PlotRef]:
    refs = []
    xs = [float(t) for t in EPI_THRESHOLDS]
    for dkey, dname in datasets(results, reported):
        fig, (ax,) = _figure()
        drawn = 0
        lows, highs = _by_run(results, dkey, "ci_low"), _by_run(results, dkey, "ci_high")
        for run_id, met in _metrics_by_run(results, dkey).items():
            names = [f"epi_prec@{t}" for t in EPI_THRESHOLDS]
            ys = [met.get(m, float("nan")) for m in names]
            if all(pd.isna(ys)):
                continue
            yerr = _yerr(ys, [lows[run_id].get(m, float("nan")) for m in names],
                         [highs[run_id].get(m, float("nan")) for m in names])
            ax.errorbar(xs, ys, yerr=yerr, marker="o", capsize=2, label=_run_label(results, run_id))
            drawn += 1
        rep: dict[str, dict[str, float]] = {}
        for v in reported:
            if v.table == "refined_precision" and _dataset_key(v.dataset) == dkey and v.metric.startswith("epi_prec@"):
                rep.setdefault(f"{v.method} ({v.training}) [paper]", {})[v.metric] = v.value
        for label, met in rep.items():
            ax.plot(xs, [met.get(f"epi_prec@{t}", float("nan")) for t in EPI_THRESHOLDS],
                    linestyle="--", marker="x", alpha=0.7, label=label)
            drawn += 1
        if drawn:
            ax.set(xscale="log", xlabel="epipolar threshold (normalised coordinates)", ylabel="precision",
                   title=f"{dname}: precision vs epipolar threshold", ylim=(0, 1.02))
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=7)
            refs.append((f"precision-{_slug(dkey)}", f"{dname}: precision vs epipolar threshold",
                         _save(fig, site, f"plots/precision_vs_threshold_{_slug(dkey)}.png")))
    return refs


def _series_by_baseline(results: Results, met_by_run: dict[str, dict[str, float]], y: str, x: str | None,
                        bounds: tuple[dict, dict] | None = None):
    """{baseline label: sorted [(x, y, y_low, y_high)]}; x is the run's keypoint budget (x=None) or a metric.

    bounds: (ci_low, ci_high) by run (``_by_run``); without, the bounds are NaN.
    """
    series: dict[str, list[tuple[float, float, float, float]]] = {}
    for run_id, met in met_by_run.items():
        info = results.run_info(run_id)
        xv = info.get("max_keypoints") if x is None else met.get(x)
        yv = met.get(y)
        if _isna(xv) or _isna(yv) or (x is None and float(xv) < 0):  # budget -1: no cap, no x position
            continue
        name = info.get("baseline")
        label = run_id if _isna(name) else str(name)
        est = info.get("estimator")
        label = label if _isna(est) else f"{label} / {est}"
        lo, hi = ((float("nan"), float("nan")) if bounds is None
                  else (bounds[0].get(run_id, {}).get(y, float("nan")), bounds[1].get(run_id, {}).get(y, float("nan"))))
        series.setdefault(label, []).append((float(xv), float(yv), lo, hi))
    return {k: sorted(v) for k, v in series.items()}


def _reported_points(reported: list[ReportedValue], dkey: str, metric: str):
    pts = []
    for v in reported:
        if (v.table in ("pretrained_pose", "refined_pose") and _dataset_key(v.dataset) == dkey
                and v.metric == metric and v.keypoints):
            pts.append((float(v.keypoints), v.value, f"{v.method} ({v.training}) [paper]"))
    return pts


def _budget_ticks(ax, budgets: list[float]) -> None:
    """Label the log axis at the budgets that occur (512, 1024, 2048) instead of powers of ten."""
    ticks = sorted(set(budgets))
    if ticks:
        ax.set_xticks(ticks, [f"{t:g}" for t in ticks], fontsize=7)
        ax.minorticks_off()


_REPORTED_MARKERS = ("D", "s", "^", "v", "P", "X", "*", "h")


def _scatter_reported(ax, points) -> None:
    """Hollow markers, one shape per reported method, named in the legend (not annotated on the axes)."""
    shapes: dict[str, str] = {}
    for x, yv, label in points:
        first = label not in shapes
        shapes.setdefault(label, _REPORTED_MARKERS[len(shapes) % len(_REPORTED_MARKERS)])
        ax.scatter([x], [yv], marker=shapes[label], facecolors="none", edgecolors="dimgray",
                   label=label if first else None)


def auc_vs_budget(results: Results, reported: list[ReportedValue], site: Path) -> list[PlotRef]:
    refs = []
    for dkey, dname in datasets(results, reported):
        met = _metrics_by_run(results, dkey)
        bounds = (_by_run(results, dkey, "ci_low"), _by_run(results, dkey, "ci_high"))
        fig, axes = _figure(ncols=3, width=4.4, height=4.6)
        drawn = 0
        for ax, th in zip(axes, AUC_THRESHOLDS_MAIN):
            metric = f"pose_auc@{th}deg"
            for label, pts in _series_by_baseline(results, met, metric, None, bounds).items():
                ys = [p[1] for p in pts]
                ax.errorbar([p[0] for p in pts], ys, yerr=_yerr(ys, [p[2] for p in pts], [p[3] for p in pts]),
                            marker="o", capsize=2, label=label)
                drawn += 1
            rep_pts = _reported_points(reported, dkey, metric)
            _scatter_reported(ax, rep_pts)
            ax.set(xscale="log", xlabel="keypoint budget", ylabel=f"pose AUC@{th}°", ylim=(0, 1))
            _budget_ticks(ax, [p[0] for pts in _series_by_baseline(results, met, metric, None).values() for p in pts]
                          + [p[0] for p in rep_pts])
            ax.grid(True, alpha=0.3)
        if drawn:
            for ax in axes:
                if ax.get_legend_handles_labels()[0]:
                    ax.legend(fontsize=6)
                    break
            fig.suptitle(f"{dname}: pose AUC vs keypoint budget (bars: 95 % interval; hollow: reported in the paper)")
            refs.append((f"pose-{_slug(dkey)}", f"{dname}: pose AUC vs keypoint budget",
                         _save(fig, site, f"plots/auc_vs_keypoints_{_slug(dkey)}.png")))
    return refs


def time_vs_keypoints(results: Results, reported: list[ReportedValue], site: Path) -> list[PlotRef]:
    refs = []
    for dkey, dname in datasets(results, reported):
        series = _series_by_baseline(results, _metrics_by_run(results, dkey), "median_time_per_pair_ms", "mean_n_kpts")
        if not series:
            continue
        fig, (ax,) = _figure()
        for label, pts in series.items():
            ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", label=label)
        _scatter_reported(ax, _reported_points(reported, dkey, "time_per_pair"))
        ax.set(xlabel="keypoints per image (mean)", ylabel="median time per pair (ms)",
               title=f"{dname}: time vs keypoints (hollow: paper, its GPU)")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=6)
        refs.append((f"pose-{_slug(dkey)}", f"{dname}: time per pair vs keypoints",
                     _save(fig, site, f"plots/time_vs_keypoints_{_slug(dkey)}.png")))
    return refs


def auc_vs_threshold(results: Results, reported: list[ReportedValue], site: Path) -> list[PlotRef]:
    refs = []
    xs = [float(t) for t in AUC_THRESHOLDS_ALL]
    for dkey, dname in datasets(results, reported):
        fig, (ax,) = _figure()  # measured only: the paper reports AUC at 5/10/20 deg alone
        drawn = 0
        lows, highs = _by_run(results, dkey, "ci_low"), _by_run(results, dkey, "ci_high")
        for run_id, met in _metrics_by_run(results, dkey).items():
            names = [(x, f"pose_auc@{t}deg") for x, t in zip(xs, AUC_THRESHOLDS_ALL)]
            pts = [(x, met[m], lows[run_id].get(m, float("nan")), highs[run_id].get(m, float("nan")))
                   for x, m in names if not _isna(met.get(m))]
            if len(pts) < 2:
                continue
            (line,) = ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", label=_run_label(results, run_id))
            band = [p for p in pts if not (_isna(p[2]) or _isna(p[3]))]
            if len(band) >= 2:  # the 95 % interval as a band in the line's colour
                ax.fill_between([p[0] for p in band], [p[2] for p in band], [p[3] for p in band],
                                color=line.get_color(), alpha=0.15, linewidth=0)
            drawn += 1
        if drawn:
            ax.set(xlabel="pose error threshold (°)", ylabel="pose AUC", ylim=(0, 1),
                   title=f"{dname}: pose AUC vs threshold (bands: 95 % interval)")
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=7)
            refs.append((f"pose-{_slug(dkey)}", f"{dname}: pose AUC vs threshold",
                         _save(fig, site, f"plots/auc_vs_threshold_{_slug(dkey)}.png")))
    return refs


def vo_ate_bars(results: Results, site: Path) -> list[PlotRef]:
    df = results.per_sequence
    if df.empty or pd.to_numeric(df["ate_m"], errors="coerce").isna().all():
        return []
    df = df.assign(ate=pd.to_numeric(df["ate_m"], errors="coerce"),
                   label=df["method"].map(lambda m: "—" if _isna(m) else str(m)) + " " + df["run_id"].astype(str))
    seqs = sorted(df["sequence"].astype(str).unique())
    labels = list(dict.fromkeys(df["label"]))
    fig, (ax,) = _figure(width=max(6.4, 0.9 * len(seqs) * max(1, len(labels)) ** 0.5 + 3))
    width = 0.8 / max(1, len(labels))
    for j, lab in enumerate(labels):
        rows = df[df["label"] == lab]
        by_seq = dict(zip(rows["sequence"].astype(str), rows["ate"]))
        ys = [float(by_seq.get(s, float("nan"))) for s in seqs]
        ax.bar([i + (j - (len(labels) - 1) / 2) * width for i in range(len(seqs))], ys, width=width, label=lab)
    ax.set_xticks(range(len(seqs)), seqs, rotation=30, ha="right", fontsize=7)
    ax.set(ylabel="ATE (m)", title="Visual odometry: ATE per sequence")
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend(fontsize=7)
    return [("vo-ate", "Visual odometry: ATE per sequence", _save(fig, site, "plots/vo_ate_per_sequence.png"))]


_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")


def copy_trajectories(results: Results, site: Path) -> list[PlotRef]:
    """Copy trajectory PNGs into ``plots/trajectories/`` under names safe in a URL and unique per folder."""
    refs = []
    used: set[str] = set()
    for k, (rdir, png) in enumerate(results.plots):
        rel_parts = png.relative_to(rdir / "plots").with_suffix("").parts
        stem = _UNSAFE.sub("-", "_".join(rel_parts)).strip("-") or "plot"
        name = f"{stem}.png"
        if name in used:
            name = f"{stem}-{k}.png"
        used.add(name)
        dest = site / "plots" / "trajectories" / name
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(png, dest)
        refs.append(("trajectories", f"trajectory: {'/'.join(rel_parts)}", f"plots/trajectories/{name}"))
    return refs


def make_plots(results: Results, reported: list[ReportedValue], site: Path) -> list[PlotRef]:
    refs = []
    refs += precision_vs_threshold(results, reported, site)
    refs += auc_vs_budget(results, reported, site)
    refs += auc_vs_threshold(results, reported, site)
    refs += time_vs_keypoints(results, reported, site)
    refs += vo_ate_bars(results, site)
    refs += copy_trajectories(results, site)
    log.info("wrote %d plots under %s", len(refs), site / "plots")
    return refs
