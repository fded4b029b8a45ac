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
from .palette import method_colour, method_key
from .reported import ReportedValue
from .results import Results
from .runinfo import variant_label

log = logging.getLogger(__name__)

PlotRef = tuple[str, str, str, str]
AUC_THRESHOLDS_ALL = ("1", "2.5", "5", "7.5", "10", "15", "20")
#: Line style of a keypoint budget, fixed like the colours (the same budget looks the same on every page).
BUDGET_LINESTYLES: dict[float, object] = {
    256.0: ":",
    512.0: "--",
    1024.0: "-",
    2048.0: "-.",
    4096.0: (0, (5, 1)),
}
#: Other budgets: by the nearest power of two.
OTHER_LINESTYLES = ((0, (3, 1, 1, 1)), (0, (1, 2)), (0, (6, 2)), (0, (2, 1, 2, 3)))
VARIANT_MARKERS = ("o", "s", "D", "v", "P", "X", "*", "h")
DEVICE_MARKERS = {"CPU": "o", "GPU": "^", "unknown": "s"}
_GPU_WORDS = ("cuda", "gpu", "nvidia", "gtx", "rtx", "tesla", "h100", "a100", "mps")


def device_class(device) -> str:
    """ "CPU", "GPU" or "unknown" from a device string ("cpu", "cuda:0 (NVIDIA H100)", "GTX 1080")."""
    if isna(device) or not str(device).strip() or str(device).strip().casefold() == "not stated":
        return "unknown"
    d = str(device).casefold()
    return "GPU" if any(w in d for w in _GPU_WORDS) else "CPU" if "cpu" in d else "unknown"


def budget_linestyle(budget) -> object:
    """The line style of a keypoint budget, from its value alone; solid without a cap."""
    if isna(budget) or float(budget) <= 0:
        return "-"
    b = float(budget)
    if b in BUDGET_LINESTYLES:
        return BUDGET_LINESTYLES[b]
    return OTHER_LINESTYLES[int(round(np.log2(b))) % len(OTHER_LINESTYLES)]


@dataclass
class Style:
    """What every plot of a site shares: the runs each dataset's plots show, and the SVG ids.

    A method's colour (:func:`method_colour`) and a budget's line style (:func:`budget_linestyle`)
    come from the name and the value alone, never from what else a page shows.
    """

    # dataset -> the runs its plots show: those of its first table (the most pairs), so a smoke run
    # on fewer pairs is never drawn as a point of the same curve
    plotted: dict[str, set[str]] = field(default_factory=dict)
    _gid: int = 0

    @staticmethod
    def colour(method: str) -> str:
        return method_colour(method)

    @staticmethod
    def linestyle(budget) -> object:
        return budget_linestyle(budget)

    def gid(self, method: str) -> str:
        self._gid += 1
        return f"fb-{method_key(method)}-{self._gid}"


def make_style(results: Results) -> Style:
    """The runs each measured dataset's plots show, before any plot is drawn."""
    style = Style()
    for dkey, dname in datasets(results):
        groups = pair_groups(results, dkey, dname, False)
        if groups:
            style.plotted[dkey] = {r[0] for r in groups[0].runs}
    return style


#: Text sizes (pt at 100 dpi; the page shows the PNGs at their own size up to 1350 px wide, so 9 pt is
#: 12.5 px on screen): tests/test_leaderboard_chromium.py reads them back at 1400 px.
FONT_PT = {"font.size": 10, "axes.titlesize": 11, "axes.labelsize": 10, "legend.fontsize": 9}
FONT_PT |= {"xtick.labelsize": 9, "ytick.labelsize": 9, "figure.titlesize": 11}


def _figure(ncols: int = 1, width: float = 6.4, height: float = 4.2):
    import matplotlib
    from matplotlib.figure import Figure

    with matplotlib.rc_context(FONT_PT):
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
    # log axis: 2.5 % of x per series; linear (thresholds 1-20 deg, the closest 1.5 apart): 0.2 per series
    f = (k - (n - 1) / 2) * ((0.025 if log else 0.2) if n > 1 else 0.0)
    return [x * (1 + f) if log else x + f for x in xs]


def _legend(ax, handles=None, labels=None) -> None:
    """The legend right of the axes (never over the data), one entry per label, at FONT_PT's size."""
    if handles is None:
        handles, labels = ax.get_legend_handles_labels()
    seen: dict[str, object] = {}
    for h, lab in zip(handles, labels):
        seen.setdefault(lab, h)
    if seen:
        ax.legend(
            list(seen.values()),
            list(seen),
            fontsize=FONT_PT["legend.fontsize"],
            loc="upper left",
            bbox_to_anchor=(1.02, 1.0),
            borderaxespad=0.0,
            frameon=False,
        )


def precision_vs_threshold(
    results: Results, reported: list[ReportedValue], site: Path, style: Style, with_paper: set[str]
) -> list[PlotRef]:
    refs = []
    xs = [float(t) for t in EPI_THRESHOLDS]
    names = [f"epi_prec@{t}" for t in EPI_THRESHOLDS]
    for dkey, dname in datasets(results):
        runs = _Runs(results, dkey, style)
        fig, (ax,) = _figure(width=9.6, height=4.8)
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
            _budget_ticks(ax, xs)  # plain numbers at the thresholds, not 10^-4 with tiny exponents
            ax.grid(True, alpha=0.3)
            _legend(ax)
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
    """Label the log axis at the values that occur (budgets 512, 1024, 2048; thresholds) as plain
    numbers, instead of powers of ten."""
    ticks = sorted(set(budgets))
    if ticks:
        ax.set_xticks(ticks, [f"{t:g}" for t in ticks])
        ax.minorticks_off()


def auc_vs_budget(
    results: Results, reported: list[ReportedValue], site: Path, style: Style, with_paper: set[str]
) -> list[PlotRef]:
    """Pose AUC@5/10/20° against the keypoint budget, one line per method variant across its budgets.

    With a single budget on the whole plot (measured and paper points alike) the x axis lists the
    methods instead: points spread around one budget would read as budgets of their own.
    """
    refs = []
    for dkey, dname in datasets(results):
        runs = _Runs(results, dkey, style)
        series: dict[str, list[str]] = {}
        for run_id in sorted(runs.values):
            b = runs.budget(run_id)
            if not isna(b) and float(b) >= 0:
                series.setdefault(variant_label(results, run_id), []).append(run_id)
        if not series:
            continue
        rep = {th: _reported_points(reported, dkey, f"pose_auc@{th}deg") for th in AUC_THRESHOLDS_MAIN}
        if dkey not in with_paper:
            rep = {th: [] for th in rep}
        budgets = {float(runs.budget(r)) for ids in series.values() for r in ids}
        budgets |= {p[0] for pts in rep.values() for p in pts}
        one_budget = len(budgets) == 1
        fig, axes = _figure(ncols=3, width=4.4, height=4.8)
        hollow = False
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
                    [k] * len(pts) if one_budget else _dodge([p[0] for p in pts], k, len(series)),
                    ys,
                    yerr=_yerr(ys, [v[0] for v in lo], [v[0] for v in hi]),
                    capsize=3,
                    color=style.colour(method),
                    marker=runs.marker[ids[0]],
                    markersize=6,
                    alpha=0.9,
                    label=label,
                    gid=style.gid(method),
                )
            for j, (x, y, method, training, _) in enumerate(rep[th]):
                hollow = True
                ax.scatter(
                    [len(series) + j] if one_budget else [x],
                    [y],
                    marker="D",
                    s=36,
                    facecolors="none",
                    edgecolors=style.colour(method),
                    label=f"{method} ({training}) [paper]",
                    gid=style.gid(method),
                )
            ax.set(ylabel=f"pose AUC@{th}°", ylim=(0, 1))
            ax.grid(True, alpha=0.3)
            if one_budget:
                n = len(series) + len(rep[th])
                ax.set_xticks(range(n), [""] * n)  # the legend names the points
                ax.set_xlim(-0.6, n - 0.4)
                ax.set_xlabel(f"method (all at {next(iter(budgets)):g} keypoints)")
            else:
                ax.set(xscale="log", xlabel="keypoint budget")
                _budget_ticks(ax, sorted(budgets))
        handles, labels = axes[0].get_legend_handles_labels()
        _legend(axes[-1], handles, labels)
        what = "bars: 95 % interval" + ("; hollow: reported in the paper" if hollow else "")
        fig.suptitle(f"{dname}: pose AUC vs keypoint budget ({what})")
        refs.append(
            (
                f"pose-{slug(dkey)}",
                f"{dname}: pose AUC vs keypoint budget",
                *_save(fig, site, f"plots/auc_vs_keypoints_{slug(dkey)}.png"),
            )
        )
    return refs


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
        fig, (ax,) = _figure(width=9.6, height=4.8)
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
        _legend(ax, handles, labels)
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
    """Pose AUC against the error threshold, one line per run; its 95 % interval as error bars,
    each run's shifted a little sideways (overlapping shaded bands read as one blur)."""
    refs = []
    xs = [float(t) for t in AUC_THRESHOLDS_ALL]
    names = [f"pose_auc@{t}deg" for t in AUC_THRESHOLDS_ALL]
    for dkey, dname in datasets(results):
        fig, (ax,) = _figure(
            width=9.6, height=4.8
        )  # measured only: the paper reports AUC at 5/10/20 deg alone
        runs = _Runs(results, dkey, style)
        drawn = [r for r, met in sorted(runs.values.items()) if sum(not isna(met.get(m)) for m in names) >= 2]
        for k, run_id in enumerate(drawn):
            met = runs.values[run_id]
            lo, hi = runs.bounds(run_id, names)
            pts = [(x, met[m], a, b) for x, m, a, b in zip(xs, names, lo, hi) if not isna(met.get(m))]
            ys = [p[1] for p in pts]
            ax.errorbar(
                _dodge([p[0] for p in pts], k, len(drawn), log=False),
                ys,
                yerr=_yerr(ys, [p[2] for p in pts], [p[3] for p in pts]),
                capsize=2,
                elinewidth=1.0,
                **runs.line_kw(run_id),
            )
        if drawn:
            ax.set(
                xlabel="pose error threshold (°)",
                ylabel="pose AUC",
                ylim=(0, 1),
                title=f"{dname}: pose AUC vs threshold (bars: 95 % interval)",
            )
            ax.set_xticks(xs, [f"{x:g}" for x in xs])
            ax.grid(True, alpha=0.3)
            _legend(ax)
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
    fig, (ax,) = _figure(width=max(8.0, 0.9 * len(seqs) * max(1, len(labels)) ** 0.5 + 5), height=4.8)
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
    ax.set_xticks(range(len(seqs)), seqs, rotation=30, ha="right")
    ax.set(ylabel="ATE (m)", title="Visual odometry: ATE per sequence")
    ax.grid(True, axis="y", alpha=0.3)
    _legend(ax)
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
    style = make_style(results)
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
