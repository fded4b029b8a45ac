"""What the pair pages (galleries, comparisons) add to a leaderboard build.

Usage: python benchmarks/bench_show_site.py [DEMO_OUT]
DEMO_OUT: the folder of `forestbench demo` (its results/ and vo/ are read; default demo_out when it
has results, else two runs on a small synthetic pair set are made in a temporary folder). Prints the
wall time of `leaderboard build --no-pairs`, of a build with pair pages into a new site (every
drawing drawn) and of the rebuild with unchanged runs (every drawing reused), and their ratios.
Target (issue 33): the rebuild stays within a few seconds of --no-pairs on an idle 2-core machine;
the first build's extra cost is bounded by GALLERY_PAIRS x 3 + COMPARE_PAIRS drawings per run.
"""

from __future__ import annotations

import argparse
import os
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


def _build(results: list[Path], site: Path, *extra: str) -> tuple[float, str]:
    t = time.perf_counter()
    out = subprocess.run(
        [*CLI, "leaderboard", "build", *map(str, results), "--out", str(site), *extra],
        check=True,
        capture_output=True,
        text=True,
    )
    return time.perf_counter() - t, out.stdout.strip().splitlines()[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("demo_out", nargs="?", help="folder of `forestbench demo` (default: demo_out)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        results = _results(tmp, args.demo_out)
        plain, _ = _build(results, tmp / "plain", "--no-pairs")
        first, first_line = _build(results, tmp / "site")
        again, again_line = _build(results, tmp / "site")
    print(f"leaderboard build --no-pairs      {plain:7.2f} s")
    print(f"with pair pages, new site         {first:7.2f} s  ({first_line})")
    print(f"with pair pages, unchanged runs   {again:7.2f} s  ({again_line})")
    print(f"first build / --no-pairs: {first / plain:.2f}x; rebuild - --no-pairs: {again - plain:+.2f} s")


if __name__ == "__main__":
    main()
