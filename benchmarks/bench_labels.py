"""Whether caching the runner's depth labels would pay: label time per pair vs the rest of pass 2.

    .venv/bin/python benchmarks/bench_labels.py [--baselines sift-nn aliked-nn] [--max-keypoints 2048]
        [--pairs 0] [--repeat 3] [--threads 1]

On ../shared's real TartanAir sample (a pair set with gaps 1-2), each baseline is exported once, then
pass 2 of stage 2 (``forestbench.run.evaluate.score_pairs``: labels and metrics) runs --repeat times
with ``forestbench.run.pairs.depth_labels`` timed inside it. Per pair, as medians over the repeats:

* pass2: the whole pass 2 (frames read, depth frames, labels, every metric),
* labels: the ``depth_labels`` calls (what a label cache would skip; the depth frames and the
  reprojection they share with the metrics are computed either way),
* read: reading the same labels back from an HDF5 item store (what a label cache would cost instead).

Weights of aliked-nn come from $FORESTBENCH_WEIGHTS, else ../shared/weights; without them it is skipped.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("FORESTBENCH_SHARED", REPO.parent / "shared"))
SAMPLE = SHARED / "data" / "tartanair-v1-sample" / "P000"


def timed_pass2(plan, pairs: list[int]) -> tuple[float, float, list]:
    """(pass 2 ms, depth_labels ms, the labels) of one pass 2 over ``pairs``."""
    from forestbench.run import pairs as pairs_module
    from forestbench.run.evaluate import ScoreJob, score_pairs

    spent, labels, original = [0.0], [], pairs_module.depth_labels

    def timed(*args, **kwargs):
        t0 = time.perf_counter()
        out = original(*args, **kwargs)
        spent[0] += (time.perf_counter() - t0) * 1e3
        labels.append(out)
        return out

    job = ScoreJob(
        str(plan.pairset_path),
        str(plan.pairset.source_root),
        str(plan.cache_path),
        str(plan.features_path),
        pairs,
    )
    pairs_module.depth_labels = timed
    try:
        t0 = time.perf_counter()
        score_pairs(job, plan.pairset)
        total = (time.perf_counter() - t0) * 1e3
    finally:
        pairs_module.depth_labels = original
    return total, spent[0], labels


def read_back_ms(labels: list, tmp: Path) -> float:
    """ms to read every pair's labels from an item store holding them (one dataset per pair)."""
    from forestbench.core.cache import ItemStore

    path = tmp / "labels.h5"
    with ItemStore.open(path, "bench_labels", 1, {}, group="labels", overwrite=True) as store:
        for p, m0 in enumerate(labels):
            store.finish(store.new_dataset(p, np.asarray(m0, np.int64)))
    t0 = time.perf_counter()
    with ItemStore.read(path, "bench_labels", 1, group="labels") as store:
        for p in range(len(labels)):
            store.get(p)[()]
    return (time.perf_counter() - t0) * 1e3


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--baselines", nargs="+", default=["sift-nn", "aliked-nn"])
    p.add_argument("--max-keypoints", type=int, default=2048)
    p.add_argument("--pairs", type=int, default=0, help="pairs of the pair set to score (0: all)")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--threads", type=int, default=1, help="OpenCV / torch threads")
    args = p.parse_args(argv)
    from forestbench.loaders import build_tartanair_pairset
    from forestbench.run import export_predictions, plan_run, set_threads

    if not SAMPLE.exists():
        raise SystemExit(f"{SAMPLE} not found (the real TartanAir sample in ../shared)")
    set_threads(args.threads)
    weights = os.environ.get("FORESTBENCH_WEIGHTS", str(SHARED / "weights"))
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        ps_path = build_tartanair_pairset(SAMPLE, tmp / "sample.h5", max_gap=2, progress=False)
        print(
            f"{'baseline':12s} {'pairs':>5s} {'pass2 ms/pair':>14s} {'labels ms/pair':>15s} "
            f"{'share':>6s} {'read ms/pair':>13s}"
        )
        for baseline in args.baselines:
            conf = {"max_keypoints": args.max_keypoints}
            if baseline != "sift-nn":
                conf["weights_dir"] = weights
            try:
                plan = plan_run(ps_path, baseline, conf, out_dir=tmp / baseline, max_pairs=args.pairs or None)
            except Exception as exc:  # a missing weight file: skip the baseline, say why
                print(f"{baseline}: skipped ({exc})")
                continue
            export_predictions(plan, progress=False)
            pairs = [int(x) for x in plan.pair_indices]
            runs = [timed_pass2(plan, pairs) for _ in range(args.repeat)]
            total = statistics.median(r[0] for r in runs) / len(pairs)
            labels = statistics.median(r[1] for r in runs) / len(pairs)
            read = statistics.median(read_back_ms(runs[0][2], tmp) for _ in range(args.repeat)) / len(pairs)
            share = labels / total
            print(f"{baseline:12s} {len(pairs):5d} {total:14.2f} {labels:15.2f} {share:6.1%} {read:13.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
