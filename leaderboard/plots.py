"""Plots of the leaderboard, each as PNG and SVG (matplotlib, Agg canvas, imported lazily).

Each function reads values that are already in the tables (summary.parquet, per_sequence.parquet,
the paper's csv) and draws them; none computes a metric. Measured values with a bootstrap
interval (summary ``ci_low``/``ci_high``) get error bars or a band; reported points have none.

One :class:`Style` is made per site: a method (``sift-nn``; the paper's ``SuperPoint + LightGlue``
is ``superpoint-lightglue``) has one colour in every plot, a keypoint budget one line style, and
every drawn artist carries the id ``fb-<method>-<k>`` in the SVG, so a reader (or a test) can
tell which marks belong to which method. Only measured datasets get plots, drawn from the runs of
the dataset's first table (the set with the most pairs; a smoke run on fewer pairs is not a point
of the same curve); the paper's points join a plot only where its rows share the dataset's table
(runs on the paper's protocol).
Each function returns ``(anchor table id, title, PNG path, SVG path)`` relative to the site.
"""

from __future__ import annotations

import logging
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from .cells import dataset_key, isna, slug
from .matching_tables import AUC_THRESHOLDS_MAIN, EPI_THRESHOLDS, datasets, pair_groups, paper_matched
from .reported import ReportedValue
from .results import Results
from .runinfo import variant_label

log = logging.getLogger(__name__)

PlotRef = tuple[str, str, str, str]
AUC_THRESHOLDS_ALL = ("1", "2.5", "5", "7.5", "10", "15", "20")
# Qualitative colours, distinguishable in print (tab10, then the darker tab20 halves).
PALETTE = (
    "#1f77b4",
    "#ff7f0e",
    "#2ca02c",
    "#d62728",
    "#9467bd",
    "#8c564b",
    "#e377c2",
    "#7f7f7f",
    "#bcbd22",
    "#17becf",
    "#393b79",
    "#637939",
    "#8c6d31",
    "#843c39",
    "#7b4173",
    "#3182bd",
    "#e6550d",
    "#31a354",
    "#756bb1",
    "#636363",
)
LINESTYLES = ("-", "--", ":", "-.", (0, (5, 1, 1, 1, 1, 1)), (0, (1, 3)))
VARIANT_MARKERS = ("o", "s", "D", "v", "P", "X", "*", "h")
DEVICE_MARKERS = {"CPU": "o", "GPU": "^", "unknown": "s"}
_GPU_WORDS = ("cuda", "gpu", "nvidia", "gtx", "rtx", "tesla", "h100", "a100", "mps")


def method_key(name: str) -> str:
    """One name per method for measured and reported rows: "SuperPoint + LightGlue" ->
    "superpoint-lightglue"."""
    s = str(name).strip().casefold().replace(" + ", "-").replace("+", "-")
    return re.sub(r"[^a-z0-9._-]+", "-", s).strip("-") or "x"


def device_class(device) -> str:
    """ "CPU", "GPU" or "unknown" from a device string ("cpu", "cuda:0 (NVIDIA H100)", "GTX 1080")."""
    if isna(device) or not str(device).strip() or str(device).strip().casefold() == "not stated":
        return "unknown"
    d = str(device).casefold()
    return "GPU" if any(w in d for w in _GPU_WORDS) else "CPU" if "cpu" in d else "unknown"


@dataclass
class Style:
    """Colours by method and line styles by keypoint budget, shared by every plot of a site."""

    colours: dict[str, str] = field(default_factory=dict)
    linestyles: dict[float, object] = field(default_factory=dict)
    # dataset -> the runs its plots show: those of its first table (the most pairs), so a smoke run
    # on fewer pairs is never drawn as a point of the same curve
    plotted: dict[str, set[str]] = field(default_factory=dict)
    _gid: int = 0

    def colour(self, method: str) -> str:
        return self.colours.setdefault(method_key(method), PALETTE[len(self.colours) % len(PALETTE)])

    def linestyle(self, budget) -> object:
        if isna(budget) or float(budget) < 0:
            return "-"
        b = float(budget)
        return self.linestyles.setdefault(b, LINESTYLES[len(self.linestyles) % len(LINESTYLES)])

    def gid(self, method: str) -> str:
        self._gid += 1
        return f"fb-{method_key(method)}-{self._gid}"


def make_style(results: Results, reported: list[ReportedValue]) -> Style:
    """Assign colours in sorted method order and styles in budget order, before any plot is drawn."""
    style = Style()
    measured = {method_key(b) for b in results.runs.get("baseline", pd.Series(dtype=object)) if not isna(b)}
    measured |= {
        method_key(m) for m in results.per_sequence.get("method", pd.Series(dtype=object)) if not isna(m)
    }
    for n in sorted(measured) + sorted({method_key(v.method) for v in reported} - measured):
        style.colour(n)  # measured methods take the first (most distinct) colours
    budgets = pd.to_numeric(results.runs.get("max_keypoints", pd.Series(dtype=float)), errors="coerce")
    for b in sorted({float(b) for b in budgets.dropna() if b >= 0}):
        style.linestyle(b)
    for dkey, dname in datasets(results):
        groups = pair_groups(results, dkey, dname, False)
        if groups:
            style.plotted[dkey] = {r[0] for r in groups[0].runs}
    return style


def _figure(ncols: int = 1, width: float = 6.4, height: float = 4.2):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width * ncols, height), dpi=100, layout="constrained")
    axes = [fig.add_subplot(1, ncols, i + 1) for i in range(ncols)]
    return fig, axes


def _save(fig, site: Path, rel: str) -> tuple[str, str]:
    """Write ``rel`` (PNG) and the same figure as SVG beside it; metadata off so a rebuild is
    byte-identical."""
    import matplotlib

    path = site / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png", metadata={"Software": None})
    fig.set_layout_engine("none")  # the layout of the PNG stays: the SVG is the same figure, laid out once
    svg = str(Path(rel).with_suffix(".svg"))
    with matplotlib.rc_context({"svg.hashsalt": "forestbench", "svg.fonttype": "none"}):
        fig.savefig(site / svg, format="svg", metadata={"Date": None, "Creator": None})
    return rel, svg


def _run_method(results: Results, run_id: str) -> str:
    name = results.run_info(run_id).get("baseline")
    return run_id if isna(name) else str(name)


def _run_label(results: Results, run_id: str) -> str:
    info = results.run_info(run_id)
    name = variant_label(results, run_id)
    budget = info.get("max_keypoints")
    return name if isna(budget) or float(budget) < 0 else f"{name} ({int(float(budget))} kp)"


def _by_run(results: Results, dkey: str, column: str) -> dict[str, dict[str, float]]:
    """run_id -> {metric: the summary column (value, ci_low or ci_high) of group "all"}, NaN where missing."""
    df = results.summary
    df = df[(df["dataset"].map(dataset_key) == dkey) & (df["group"] == "all")]
    out: dict[str, dict[str, float]] = {}
    for run_id, metric, v in zip(df["run_id"], df["metric"], df[column]):
        out.setdefault(run_id, {})[metric] = float(v) if not isna(v) else float("nan")
    return out


def _yerr(ys, lows, highs):
    """Asymmetric error-bar lengths (2, k); 0 where a point has no interval."""
    ys, lo, hi = (np.asarray(a, dtype=float) for a in (ys, lows, highs))
    return np.nan_to_num(np.vstack([ys - lo, hi - ys]), nan=0.0).clip(min=0.0)


class _Runs:
    """The measured runs of one dataset with what every plot needs (value, bounds, style)."""

    def __init__(self, results: Results, dkey: str, style: Style):
        self.results, self.style = results, style
        keep = style.plotted.get(dkey)
        self.values = {r: v for r, v in _by_run(results, dkey, "value").items() if keep is None or r in keep}
        self.lows, self.highs = _by_run(results, dkey, "ci_low"), _by_run(results, dkey, "ci_high")
        # a marker per variant of one method and budget, so equal curves stay apart
        seen: dict[tuple, int] = {}
        self.marker: dict[str, str] = {}
        for run_id in sorted(self.values):
            k = (_run_method(results, run_id), self.budget(run_id))
            self.marker[run_id] = VARIANT_MARKERS[seen.get(k, 0) % len(VARIANT_MARKERS)]
            seen[k] = seen.get(k, 0) + 1

    def budget(self, run_id: str):
        return self.results.run_info(run_id).get("max_keypoints")

    def line_kw(self, run_id: str) -> dict:
        method = _run_method(self.results, run_id)
        return {
            "color": self.style.colour(method),
            "linestyle": self.style.linestyle(self.budget(run_id)),
            "marker": self.marker[run_id],
            "label": _run_label(self.results, run_id),
            "gid": self.style.gid(method),
            "alpha": 0.85,
            "linewidth": 1.6,
            "markersize": 5,
        }

    def bounds(self, run_id: str, names: list[str]):
        return (
            [self.lows.get(run_id, {}).get(m, float("nan")) for m in names],
            [self.highs.get(run_id, {}).get(m, float("nan")) for m in names],
        )


def _dodge(xs, k: int, n: int, log: bool = True) -> list[float]:
    """Shift the k-th of n series a little along x, so equal points and bars do not hide each other."""
    f = (k - (n - 1) / 2) * (0.025 if n > 1 else 0.0)
    return [x * (1 + f) if log else x + f for x in xs]


def _legend(ax, fontsize: int = 6) -> None:
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=fontsize, framealpha=0.85)


def precision_vs_threshold(
    results: Results, reported: list[ReportedValue], site: Path, style: Style, with_paper: set[str]
) -> list[PlotRef]:
    refs = []
    xs = [float(t) for t in EPI_THRESHOLDS]
    names = [f"epi_prec@{t}" for t in EPI_THRESHOLDS]
    for dkey, dname in datasets(results):
        runs = _Runs(results, dkey, style)
        fig, (ax,) = _figure()
        drawn = [r for r, met in sorted(runs.values.items()) if not all(pd.isna([met.get(m) for m in names]))]
        for k, run_id in enumerate(drawn):
            ys = [runs.values[run_id].get(m, float("nan")) for m in names]
            lo, hi = runs.bounds(run_id, names)
            ax.errorbar(
                _dodge(xs, k, len(drawn)), ys, yerr=_yerr(ys, lo, hi), capsize=2, **runs.line_kw(run_id)
            )
        if dkey in with_paper:
            rep: dict[str, dict[str, float]] = {}
            for v in reported:
                if v.table == "refined_precision" and dataset_key(v.dataset) == dkey and v.metric in names:
                    rep.setdefault((v.method, v.training), {})[v.metric] = v.value
            for (method, training), met in rep.items():
                ax.plot(
                    xs,
                    [met.get(m, float("nan")) for m in names],
                    linestyle=(0, (2, 2)),
                    marker="x",
                    color=style.colour(method),
                    alpha=0.7,
                    label=f"{method} ({training}) [paper]",
                    gid=style.gid(method),
                )
        if drawn:
            ax.set(
                xscale="log",
                xlabel="epipolar threshold (normalised coordinates)",
                ylabel="precision",
                title=f"{dname}: precision vs epipolar threshold",
                ylim=(0, 1.02),
            )
            ax.grid(True, alpha=0.3)
            _legend(ax, 7)
            refs.append(
                (
                    f"precision-{slug(dkey)}",
                    f"{dname}: precision vs epipolar threshold",
                    *_save(fig, site, f"plots/precision_vs_threshold_{slug(dkey)}.png"),
                )
            )
    return refs


def _reported_points(reported: list[ReportedValue], dkey: str, metric: str):
    """(keypoints, value, method, training, hardware) of the paper's pose tables."""
    return [
        (float(v.keypoints), v.value, v.method, v.training, v.hardware)
        for v in reported
        if v.table in ("pretrained_pose", "refined_pose")
        and dataset_key(v.dataset) == dkey
        and v.metric == metric
        and v.keypoints
    ]


def _budget_ticks(ax, budgets: list[float]) -> None:
    """Label the log axis at the budgets that occur (512, 1024, 2048) instead of powers of ten."""
    ticks = sorted(set(budgets))
    if ticks:
        ax.set_xticks(ticks, [f"{t:g}" for t in ticks], fontsize=7)
        ax.minorticks_off()


def auc_vs_budget(
    results: Results, reported: list[ReportedValue], site: Path, style: Style, with_paper: set[str]
) -> list[PlotRef]:
    """One line per method variant across its budgets (x: budget, so the line style is the method's solid)."""
    refs = []
    for dkey, dname in datasets(results):
        runs = _Runs(results, dkey, style)
        series: dict[str, list[str]] = {}
        for run_id in sorted(runs.values):
            b = runs.budget(run_id)
            if not isna(b) and float(b) >= 0:
                series.setdefault(variant_label(results, run_id), []).append(run_id)
        fig, axes = _figure(ncols=3, width=4.4, height=4.6)
        budgets: list[float] = []
        for ax, th in zip(axes, AUC_THRESHOLDS_MAIN):
            metric = f"pose_auc@{th}deg"
            for k, (label, ids) in enumerate(sorted(series.items())):
                pts = sorted(
                    (float(runs.budget(r)), runs.values[r].get(metric, float("nan")), r) for r in ids
                )
                pts = [p for p in pts if not isna(p[1])]
                if not pts:
                    continue
                ys = [p[1] for p in pts]
                lo, hi = zip(*(runs.bounds(p[2], [metric]) for p in pts))
                method = _run_method(results, ids[0])
                ax.errorbar(
                    _dodge([p[0] for p in pts], k, len(series)),
                    ys,
                    yerr=_yerr(ys, [v[0] for v in lo], [v[0] for v in hi]),
                    capsize=2,
                    color=style.colour(method),
                    marker=runs.marker[ids[0]],
                    alpha=0.85,
                    label=label,
                    gid=style.gid(method),
                )
                budgets += [p[0] for p in pts]
            if dkey in with_paper:
                rep = _reported_points(reported, dkey, metric)
                for x, y, method, training, _ in rep:
                    ax.scatter(
                        [x],
                        [y],
                        marker="D",
                        facecolors="none",
                        edgecolors=style.colour(method),
                        label=f"{method} ({training}) [paper]",
                        gid=style.gid(method),
                    )
                budgets += [p[0] for p in rep]
            ax.set(xscale="log", xlabel="keypoint budget", ylabel=f"pose AUC@{th}°", ylim=(0, 1))
            ax.grid(True, alpha=0.3)
        for ax in axes:
            _budget_ticks(ax, budgets)
        if series:
            _dedupe_legend(axes[0])
            fig.suptitle(
                f"{dname}: pose AUC vs keypoint budget (bars: 95 % interval; hollow: reported in the paper)"
            )
            refs.append(
                (
                    f"pose-{slug(dkey)}",
                    f"{dname}: pose AUC vs keypoint budget",
                    *_save(fig, site, f"plots/auc_vs_keypoints_{slug(dkey)}.png"),
                )
            )
    return refs


def _dedupe_legend(ax, fontsize: int = 6) -> None:
    handles, labels = ax.get_legend_handles_labels()
    seen: dict[str, object] = {}
    for h, lab in zip(handles, labels):
        seen.setdefault(lab, h)
    if seen:
        ax.legend(list(seen.values()), list(seen), fontsize=fontsize, framealpha=0.85)


def runtime_vs_accuracy(
    results: Results, reported: list[ReportedValue], site: Path, style: Style, with_paper: set[str]
) -> list[PlotRef]:
    """AUC@10° against median time per pair on a log axis; marker shape by CPU/GPU, hollow: the paper's."""
    from matplotlib.lines import Line2D

    refs = []
    metric = "pose_auc@10deg"
    for dkey, dname in datasets(results):
        runs = _Runs(results, dkey, style)
        pts = [
            (r, met["median_time_per_pair_ms"], met[metric])
            for r, met in sorted(runs.values.items())
            if not isna(met.get("median_time_per_pair_ms"))
            and not isna(met.get(metric))
            and met["median_time_per_pair_ms"] > 0
        ]
        if not pts:
            continue
        fig, (ax,) = _figure()
        kinds = set()
        for run_id, ms, auc in pts:
            kind = device_class(results.run_info(run_id).get("device"))
            kinds.add(kind)
            method = _run_method(results, run_id)
            lo, hi = runs.bounds(run_id, [metric])
            ax.errorbar(
                [ms],
                [auc],
                yerr=_yerr([auc], lo, hi),
                fmt=DEVICE_MARKERS[kind],
                color=style.colour(method),
                markersize=7,
                capsize=2,
                alpha=0.85,
                label=_run_label(results, run_id),
                gid=style.gid(method),
            )
        if dkey in with_paper:
            times = {
                (v.method, v.training, v.keypoints): v
                for v in reported
                if v.table in ("pretrained_pose", "refined_pose")
                and dataset_key(v.dataset) == dkey
                and v.metric == "time_per_pair"
            }
            for x, y, method, training, hw in _reported_points(reported, dkey, metric):
                t = times.get((method, training, f"{x:g}"))
                if t is None or t.value <= 0:
                    continue
                kind = device_class(hw)
                kinds.add(kind)
                ax.scatter(
                    [t.value],
                    [y],
                    marker=DEVICE_MARKERS[kind],
                    s=49,
                    facecolors="none",
                    edgecolors=style.colour(method),
                    label=f"{method} ({training}) [paper, {hw}]",
                    gid=style.gid(method),
                )
        _plain_log_ticks(ax)
        ax.set(
            xlabel="median time per pair (ms, log scale)",
            ylabel="pose AUC@10°",
            ylim=(0, 1),
            title=f"{dname}: accuracy vs runtime",
        )
        ax.grid(True, which="both", alpha=0.3)
        handles, labels = ax.get_legend_handles_labels()
        handles += [
            Line2D([], [], linestyle="none", marker=DEVICE_MARKERS[k], color="black", fillstyle="none")
            for k in sorted(kinds)
        ]
        labels += [f"marker: {k}" for k in sorted(kinds)]
        ax.legend(handles, labels, fontsize=6, framealpha=0.85, loc="best")
        refs.append(
            (
                f"pose-{slug(dkey)}",
                f"{dname}: pose AUC@10° vs time per pair (log time; ○ CPU, △ GPU)",
                *_save(fig, site, f"plots/runtime_vs_accuracy_{slug(dkey)}.png"),
            )
        )
    return refs


def _plain_log_ticks(ax) -> None:
    """Log-axis ticks as plain numbers (50, 200, 1000), not 2×10²."""
    from matplotlib.ticker import FuncFormatter, LogLocator

    ax.set_xscale("log")
    ax.xaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    ax.xaxis.set_minor_formatter(FuncFormatter(lambda v, _: ""))


def auc_vs_threshold(
    results: Results, reported: list[ReportedValue], site: Path, style: Style, with_paper: set[str]
) -> list[PlotRef]:
    refs = []
    xs = [float(t) for t in AUC_THRESHOLDS_ALL]
    names = [f"pose_auc@{t}deg" for t in AUC_THRESHOLDS_ALL]
    for dkey, dname in datasets(results):
        fig, (ax,) = _figure()  # measured only: the paper reports AUC at 5/10/20 deg alone
        runs = _Runs(results, dkey, style)
        drawn = 0
        for run_id, met in sorted(runs.values.items()):
            lo, hi = runs.bounds(run_id, names)
            pts = [(x, met[m], a, b) for x, m, a, b in zip(xs, names, lo, hi) if not isna(met.get(m))]
            if len(pts) < 2:
                continue
            kw = runs.line_kw(run_id)
            ax.plot([p[0] for p in pts], [p[1] for p in pts], **kw)
            band = [p for p in pts if not (isna(p[2]) or isna(p[3]))]
            if len(band) >= 2:  # the 95 % interval as a band in the line's colour
                ax.fill_between(
                    [p[0] for p in band],
                    [p[2] for p in band],
                    [p[3] for p in band],
                    color=kw["color"],
                    alpha=0.12,
                    linewidth=0,
                    gid=style.gid(_run_method(results, run_id)),
                )
            drawn += 1
        if drawn:
            ax.set(
                xlabel="pose error threshold (°)",
                ylabel="pose AUC",
                ylim=(0, 1),
                title=f"{dname}: pose AUC vs threshold (bands: 95 % interval)",
            )
            ax.grid(True, alpha=0.3)
            _legend(ax, 7)
            refs.append(
                (
                    f"pose-{slug(dkey)}",
                    f"{dname}: pose AUC vs threshold",
                    *_save(fig, site, f"plots/auc_vs_threshold_{slug(dkey)}.png"),
                )
            )
    return refs


def vo_ate_bars(results: Results, site: Path, style: Style) -> list[PlotRef]:
    df = results.per_sequence
    if df.empty or pd.to_numeric(df["ate_m"], errors="coerce").isna().all():
        return []
    df = df.assign(
        ate=pd.to_numeric(df["ate_m"], errors="coerce"),
        name=df["method"].map(lambda m: "—" if isna(m) else str(m)),
        label=df["method"].map(lambda m: "—" if isna(m) else str(m)) + " " + df["run_id"].astype(str),
    )
    seqs = sorted(df["sequence"].astype(str).unique())
    labels = list(dict.fromkeys(df["label"]))
    fig, (ax,) = _figure(width=max(6.4, 0.9 * len(seqs) * max(1, len(labels)) ** 0.5 + 3))
    width = 0.8 / max(1, len(labels))
    for j, lab in enumerate(labels):
        rows = df[df["label"] == lab]
        by_seq = dict(zip(rows["sequence"].astype(str), rows["ate"]))
        ys = [float(by_seq.get(s, float("nan"))) for s in seqs]
        name = str(rows["name"].iloc[0])
        ax.bar(
            [i + (j - (len(labels) - 1) / 2) * width for i in range(len(seqs))],
            ys,
            width=width,
            label=lab,
            color=style.colour(name),
            linewidth=0,
            gid=style.gid(name),
        )
    ax.set_xticks(range(len(seqs)), seqs, rotation=30, ha="right", fontsize=7)
    ax.set(ylabel="ATE (m)", title="Visual odometry: ATE per sequence")
    ax.grid(True, axis="y", alpha=0.3)
    _legend(ax, 7)
    return [
        ("vo-ate", "Visual odometry: ATE per sequence", *_save(fig, site, "plots/vo_ate_per_sequence.png"))
    ]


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
        svg = png.with_suffix(".svg")
        svg_rel = ""
        if svg.is_file():  # the VO bench may write an SVG beside its PNG
            shutil.copyfile(svg, dest.with_suffix(".svg"))
            svg_rel = f"plots/trajectories/{Path(name).with_suffix('.svg')}"
        refs.append(
            ("trajectories", f"trajectory: {'/'.join(rel_parts)}", f"plots/trajectories/{name}", svg_rel)
        )
    return refs


def make_plots(results: Results, reported: list[ReportedValue], site: Path) -> list[PlotRef]:
    style = make_style(results, reported)
    with_paper = paper_matched(results, reported)
    refs = []
    refs += precision_vs_threshold(results, reported, site, style, with_paper)
    refs += auc_vs_budget(results, reported, site, style, with_paper)
    refs += auc_vs_threshold(results, reported, site, style, with_paper)
    refs += runtime_vs_accuracy(results, reported, site, style, with_paper)
    refs += vo_ate_bars(results, site, style)
    refs += copy_trajectories(results, site)
    log.info("wrote %d plots under %s", len(refs), site / "plots")
    return refs
