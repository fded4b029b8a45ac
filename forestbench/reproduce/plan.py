"""`forestbench reproduce paper --plan`: what the reproduction would run, and its CPU time, computing nothing.

Pairs and frames per protocol come from the protocol and the download (pose-file lines, nothing
decoded). A run's time is estimated from per-pair costs measured on this machine: the latest
stored run of the same baseline and keypoint budget (same protocol first) in OUT/results or a
``--timings`` folder, its ``median_time_per_pair_ms`` (extract both frames + match) plus
``median_estimate_ms`` (PoseLib), times the pairs. Image reading, depth labels and metrics are
not in those medians: the wall time is longer. VO runs: frames / the stored run's frames per second.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from forestbench.loaders.protocol_pairsets import scan_download
from forestbench.protocols import get_protocol

from .paper import (
    FORESTGLUE_PROTOCOLS,
    FORESTGLUE_ROWS,
    MATCHING_PROTOCOLS,
    PaperOptions,
    check_options,
    dataset_roots,
    pairset_path,
    vo_downloads,
)

HOW = (
    "Estimated CPU time = pairs x (median_time_per_pair_ms + median_estimate_ms) of the latest stored run "
    "of the same baseline and keypoint budget on this machine (same protocol first); image reading, depth "
    "labels and metrics come on top. VO: frames / the stored run's frames per second."
)


def stored_costs(folders: list[Path]) -> pd.DataFrame:
    """One row per stored matching run: run_id, baseline, max_keypoints, protocol, device, started_at,
    ms_per_pair, folder."""
    rows = []
    for d in folders:
        runs_p, summ_p = d / "runs.parquet", d / "summary.parquet"
        if not (runs_p.is_file() and summ_p.is_file()):
            continue
        runs, summ = pd.read_parquet(runs_p), pd.read_parquet(summ_p)
        summ = summ[summ["group"] == "all"]
        med = summ.pivot_table(index="run_id", columns="metric", values="value", aggfunc="first")
        for r in runs.to_dict("records"):
            rid = str(r["run_id"])
            if rid not in med.index or "median_time_per_pair_ms" not in med.columns:
                continue
            t = med.loc[rid, "median_time_per_pair_ms"]
            e = med.loc[rid].get("median_estimate_ms", 0.0)
            if pd.isna(t):
                continue
            rows.append(
                {
                    "run_id": rid,
                    "baseline": str(r.get("baseline")),
                    "max_keypoints": r.get("max_keypoints"),
                    "protocol": str(r.get("protocol") or ""),
                    "device": str(r.get("device")),
                    "started_at": str(r.get("started_at") or ""),
                    "ms_per_pair": float(t) + (0.0 if pd.isna(e) else float(e)),
                    "folder": str(d),
                }
            )
    return pd.DataFrame(rows)


def estimate(costs: pd.DataFrame, baseline: str, budget: int, protocol: str) -> tuple[float | None, str]:
    """(ms per pair, where it comes from) for a run of ``baseline`` at ``budget``; (None, why) without one."""
    if costs.empty:
        return None, "no stored run to time it from"
    c = costs[(costs["baseline"] == baseline) & (pd.to_numeric(costs["max_keypoints"]) == budget)]
    if c.empty:
        return None, f"no stored run of {baseline} at {budget} keypoints"
    c = c.assign(same=c["protocol"] == protocol).sort_values(["same", "started_at"], ascending=False)
    best = c.iloc[0]
    return float(best["ms_per_pair"]), f"run {best['run_id']} in {best['folder']} ({best['device']})"


def _duration(ms: float) -> str:
    s = ms / 1000.0
    if s < 120:
        return f"{s:.0f} s"
    if s < 7200:
        return f"{s / 60:.0f} min"
    return f"{s / 3600:.1f} h"


def plan_paper(opts: PaperOptions, timings: list[Path] | None = None) -> str:
    """The text of ``--plan``: protocols (frames, pairs, coverage), runs with their estimated CPU time."""
    check_options(opts)
    lines = ["reproduce paper --plan: what would run (nothing is computed)", ""]
    counts = {}
    for ds, root in dataset_roots(opts).items():
        p = get_protocol(MATCHING_PROTOCOLS[ds])
        dl = scan_download(p, root)
        counts[p.name] = dl
        built = " (pair set built)" if pairset_path(opts, p.name).exists() else ""
        frames = sum(int(it.present.sum()) for it in dl.items)
        lines.append(
            f"{p.name} v{p.version}: {len(dl.items)} camera-trajectories, {frames:,} frames, "
            f"{dl.pairs_present:,} of {dl.pairs_total:,} pairs ({dl.coverage:.1%}){built}"
        )
        if not dl.complete:
            how = "built with its coverage" if opts.allow_partial else "refused without --allow-partial"
            lines.append(f"  {root} lacks {'; '.join(dl.gaps())}: {how}")
    costs = stored_costs([opts.results_dir, *map(Path, timings or [])])
    runs = [(name, b, get_protocol(name).keypoint_budget(b)) for name in counts for b in opts.baselines]
    runs += [
        (name, f"forestglue ({row})", FORESTGLUE_ROWS[row])
        for row in sorted(opts.forestglue)
        for name in FORESTGLUE_PROTOCOLS[row]
        if name in counts
    ]
    lines += ["", f"matching runs ({len(runs)}):"]
    total_ms, unknown = 0.0, 0
    for name, b, budget in runs:
        pairs = counts[name].pairs_present
        ms, why = estimate(costs, b.split(" ")[0], budget, name)
        if ms is None:
            unknown += 1
            est = f"time unknown: {why}"
        else:
            total_ms += ms * pairs
            est = f"~{_duration(ms * pairs)} CPU ({ms:.0f} ms per pair, from {why})"
        lines.append(f"  {name:24s} {b:28s} {budget:5d} keypoints  {pairs:7,d} pairs  {est}")
    vo_lines, vo_ms = _vo_plan(opts, list(map(Path, timings or [])))
    lines += vo_lines
    lines += [
        "",
        f"total of the estimated runs: ~{_duration(total_ms + vo_ms)} CPU"
        + (f"; {unknown} runs without an estimate" if unknown else ""),
        HOW,
    ]
    return "\n".join(lines)


def stored_fps(folders: list[Path]) -> dict[str, tuple[float, str]]:
    """VO method name -> (median frames/s over its stored sequences, which run): the latest run each."""
    out: dict[str, tuple[str, float, str]] = {}
    for d in folders:
        if not ((d / "per_sequence.parquet").is_file() and (d / "runs.parquet").is_file()):
            continue
        seqs = pd.read_parquet(d / "per_sequence.parquet")
        started = pd.read_parquet(d / "runs.parquet").set_index("run_id")["started_at"].astype(str)
        for (rid, method), g in seqs.groupby(["run_id", "method"]):
            fps = pd.to_numeric(g["fps"], errors="coerce").median()
            when = started.get(rid, "")
            if pd.notna(fps) and fps > 0 and (method not in out or when > out[method][0]):
                out[str(method)] = (when, float(fps), f"run {rid} in {d}")
    return {m: (fps, src) for m, (_, fps, src) in out.items()}


def _vo_plan(opts: PaperOptions, timings: list[Path]) -> tuple[list[str], float]:
    """The VO lines of the plan and their estimated CPU time (ms)."""
    if opts.forestvo is None or opts.tartanair is None:
        return ["", "VO runs: none (they need --forestvo CKPT and --tartanair ROOT)"], 0.0
    fps = stored_fps([opts.results_dir, *timings])
    out, total = ["", "VO runs (ForestVO and geometric VO, left camera):"], 0.0
    for p, dl in vo_downloads(opts.tartanair):
        name = p.name
        if not dl.complete:
            out.append(f"  {name} v{p.version}: not run, {opts.tartanair} lacks {'; '.join(dl.gaps())}")
            continue
        frames = sum(it.frames for it in dl.items)
        for method in ("forestvo", f"geometric-{opts.vo_matcher}"):
            if method in fps:
                ms = 1000.0 * frames / fps[method][0]
                total += ms
                est = f"~{_duration(ms)} CPU ({fps[method][0]:.1f} frames/s, from {fps[method][1]})"
            else:
                est = f"time unknown: no stored run of {method}"
            out.append(f"  {name:24s} {method:28s} {len(p.trajectories)} sequences, {frames:,} frames  {est}")
    return out, total
