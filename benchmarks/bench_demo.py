"""Cost and separating power of `forestbench demo`'s data: stages 1-3 of the demo, timed, then its
comparisons.

    .venv/bin/python benchmarks/bench_demo.py [--design 16x3 --design 20x2 ...] [--width 320 --height 240]
        [--out DIR] [--threads 1] [--baselines NAME ...]

A design ``SxF`` is S trajectories per level (Easy and Hard) of F frames each (the demo's
``--sequences S --frames F``), at ``--width`` x ``--height`` (default the demo's; the earlier
design was ``--design 2x10 --width 640 --height 480``); without ``--design`` the demo's defaults.
For each design this renders the synthetic forest, builds the pair set and runs the demo matrix
(forestbench/cli/demo.toml) into ``OUT/<design>-<W>x<H>/`` exactly as `forestbench demo --no-vo`
does, and prints

* the wall and CPU time (user + sys of this process) of each stage: CPU time is the number to
  compare on a shared machine (the matching stage must not cost more than the old design's);
* trajectories, frames and pairs, per level;
* every run's AUC@10° with its 95 % interval and its paired difference from the best run (the
  leaderboard's "vs best" column), and how many of those comparisons are significant (the
  interval excludes 0: the page shows no "≈").

A folder that already holds a design's results is reused (its stages then cost almost nothing:
the times printed are what this call computed); give a new ``--out`` to time a design afresh.
"""

from __future__ import annotations

import argparse
import re
import tempfile
import time
from pathlib import Path

from forestbench.cli.demo import (
    DEFAULT_FRAMES,
    DEFAULT_HEIGHT,
    DEFAULT_SEQUENCES,
    DEFAULT_WIDTH,
    PAIRSET_NAME,
    build_demo_pairset,
    demo_matrix,
    generate_forest,
)
from forestbench.leaderboard.compare import BETTER, COMPARE_METRIC, TIED, WORSE, compare_to_best
from forestbench.leaderboard.results import load_results
from forestbench.leaderboard.runinfo import variant_label
from forestbench.loaders import PairSet
from forestbench.run import run_matrix, set_threads
from forestbench.run.results import group_level


def _design(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"(\d+)x(\d+)", text.strip())
    if not m or int(m.group(1)) < 1 or int(m.group(2)) < 2:
        raise argparse.ArgumentTypeError(
            f"a design is SxF (S >= 1 trajectories per level, F >= 2 frames), got {text!r}"
        )
    return int(m.group(1)), int(m.group(2))


def _timed(label: str, fn, times: list):
    t, c = time.perf_counter(), time.process_time()
    out = fn()
    times.append((label, time.perf_counter() - t, time.process_time() - c))
    return out


def _layout(pairset: Path) -> list[str]:
    with PairSet.open(pairset) as ps:
        groups = list(ps.frame_groups)
        pair_groups = list(ps.pair_groups)
        n_frames = ps.num_frames
    lines = [f"{len(set(groups))} trajectories, {n_frames} frames, {len(pair_groups)} pairs"]
    for level in sorted({group_level(g) or "?" for g in groups}):
        trajs = {g for g in groups if (group_level(g) or "?") == level}
        pairs = sum(1 for g in pair_groups if g in trajs)
        lines.append(f"  {level}: {len(trajs)} trajectories, {pairs} pairs")
    return lines


def _comparisons(results_dir: Path) -> list[str]:
    results = load_results([results_dir])
    s = results.summary
    s = s[(s["group"] == "all") & (s["metric"] == COMPARE_METRIC)]
    values = dict(zip(s["run_id"], s["value"].astype(float)))
    ci = {r: (lo, hi) for r, lo, hi in zip(s["run_id"], s["ci_low"], s["ci_high"])}
    comps, groups = compare_to_best(results, values)
    lines = []
    for g in groups:
        compared = [r for r in g.runs[1:] if comps[r].status in (WORSE, BETTER, TIED)]
        significant = [r for r in compared if comps[r].status in (WORSE, BETTER)]
        lines.append(
            f"{len(significant)} of {len(compared)} comparisons with the best are significant "
            f"({len(g.runs)} runs on the same {g.n_pairs} pairs)"
        )
        for r in g.runs:
            info = results.run_info(r)
            c = comps[r]
            vs = "best" if r == g.runs[0] else f"{c.diff:+.3f} [{c.low:+.3f}, {c.high:+.3f}] {c.status}"
            label = f"{variant_label(results, r)} {int(info.get('max_keypoints', 0))}"
            lines.append(
                f"  {label:28s} AUC@10 {values[r]:.3f} [{ci[r][0]:.3f}, {ci[r][1]:.3f}]  vs best {vs}"
            )
    return lines


def run_design(root: Path, sequences: int, frames: int, args) -> None:
    out = root / f"{sequences}x{frames}-{args.width}x{args.height}"
    times: list = []
    _timed(
        "synthetic forest",
        lambda: generate_forest(out / "data", sequences, frames, args.width, args.height, False),
        times,
    )
    pairset = _timed(
        "pair set", lambda: build_demo_pairset(out / "data", out / "pairsets" / PAIRSET_NAME, False), times
    )
    matrix = demo_matrix()
    if args.baselines:
        matrix["baselines"] = [b for b in matrix["baselines"] if b in args.baselines]
    _timed(
        "matching benchmark",
        lambda: run_matrix(matrix, out / "results", pairset_root=out, progress=False, skipped=[]),
        times,
    )
    print(
        f"\n== design {sequences}x{frames}: {sequences} trajectories per level of {frames} frames "
        f"at {args.width}x{args.height} ({out})"
    )
    for label, wall, cpu in times:
        print(f"{label:20s} wall {wall:7.1f} s  CPU {cpu:7.1f} s")
    for line in _layout(pairset) + _comparisons(out / "results"):
        print(line)


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, allow_abbrev=False, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--design",
        type=_design,
        action="append",
        metavar="SxF",
        help=(
            "trajectories per level x frames (repeatable; default "
            f"{DEFAULT_SEQUENCES}x{DEFAULT_FRAMES}, the demo's)"
        ),
    )
    ap.add_argument("--out", default=None, metavar="DIR", help="work folder (default: a new temporary one)")
    ap.add_argument(
        "--width", type=int, default=DEFAULT_WIDTH, help=f"image width (default {DEFAULT_WIDTH}, the demo's)"
    )
    ap.add_argument(
        "--height",
        type=int,
        default=DEFAULT_HEIGHT,
        help=f"image height (default {DEFAULT_HEIGHT}, the demo's)",
    )
    ap.add_argument("--threads", type=int, default=None, help="CPU threads (default 1, the demo's)")
    ap.add_argument(
        "--baselines",
        nargs="+",
        default=None,
        metavar="NAME",
        help="run only these baselines of the demo matrix (default all; the stage time is then theirs only)",
    )
    a = ap.parse_args()
    set_threads(a.threads)
    root = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="bench_demo_"))
    for sequences, frames in a.design or [(DEFAULT_SEQUENCES, DEFAULT_FRAMES)]:
        run_design(root, sequences, frames, a)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
