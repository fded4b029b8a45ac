"""What the pair pages (galleries, comparisons) add to a leaderboard build.

Usage: python benchmarks/bench_show_site.py [DEMO_OUT]
DEMO_OUT: the folder of `forestbench demo` (its results/ and vo/ are read; default demo_out when it
has results, else two runs on a small synthetic pair set are made in a temporary folder). Prints the
wall and CPU time (user + system of the build process) of `leaderboard build --no-pairs`, of a
build with pair pages into a new site (every drawing drawn) and of the rebuild with unchanged runs
(every drawing reused), and their ratios. On a loaded machine compare the CPU times.
Target (issue 33): the first build stays within a few seconds of --no-pairs on an idle 2-core
machine, and the rebuild costs no more than --no-pairs; the drawings are bounded by
GALLERY_PAIRS x 3 + COMPARE_PAIRS per run.
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

REPO = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "forestbench", "-q"]


def _results(tmp: Path, given: str | None) -> list[Path]:
    demo = Path(given) if given else REPO / "demo_out"
    if (demo / "results" / "runs.parquet").is_file():
        return [d for d in (demo / "results", demo / "vo") if d.is_dir()]
    if given:
        sys.exit(f"{demo}: no results/runs.parquet (run `forestbench demo --out {demo}` first)")
    sys.path.insert(0, str(REPO / "tests"))
    from helpers import build_synth_pairset

    print("(no demo_out: two runs, sift-nn and orb-nn, on a 10-frame synthetic pair set)")
    ps = build_synth_pairset(tmp, frames=10, dynamic=False)
    for b in ("sift-nn", "orb-nn"):
        subprocess.run(
            [*CLI, "run", "--pairset", str(ps), "--baseline", b, "--out", str(tmp / "res")], check=True
        )
    return [tmp / "res"]


def _cpu_children() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _build(results: list[Path], site: Path, *extra: str) -> tuple[float, float, str]:
    """(wall s, CPU s, first stdout line) of one `leaderboard build` in its own process."""
    cpu, t = _cpu_children(), time.perf_counter()
    out = subprocess.run(
        [*CLI, "leaderboard", "build", *map(str, results), "--out", str(site), *extra],
        check=True,
        capture_output=True,
        text=True,
    )
    return time.perf_counter() - t, _cpu_children() - cpu, out.stdout.strip().splitlines()[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("demo_out", nargs="?", help="folder of `forestbench demo` (default: demo_out)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        results = _results(tmp, args.demo_out)
        plain = _build(results, tmp / "plain", "--no-pairs")
        first = _build(results, tmp / "site")
        again = _build(results, tmp / "site")
    print(f"{'':34s} {'wall':>8s} {'CPU':>8s}")
    print(f"leaderboard build --no-pairs       {plain[0]:7.2f}s {plain[1]:7.2f}s")
    print(f"with pair pages, new site          {first[0]:7.2f}s {first[1]:7.2f}s  ({first[2]})")
    print(f"with pair pages, unchanged runs    {again[0]:7.2f}s {again[1]:7.2f}s  ({again[2]})")
    for what, k in (("wall", 0), ("CPU", 1)):
        print(
            f"{what}: first build / --no-pairs {first[k] / plain[k]:.2f}x ({first[k] - plain[k]:+.2f} s); "
            f"rebuild - --no-pairs {again[k] - plain[k]:+.2f} s"
        )


if __name__ == "__main__":
    main()
