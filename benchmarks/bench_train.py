"""Acceptance benchmark of ForestGlue training: does training beat its controls on held-out pairs?

1. renders synthetic forests: training forest seed 0 (trajectories P000, P001 train, P002
   validates: another trajectory), held-out forest seed 1 (P000, P001);
2. trains configs/train/forestglue_accept.toml (3-layer 64-dim LightGlue, residual-identity
   start, frozen real ALIKED-t16 features) on a few hundred hard homography pairs (difficulty
   1.0, rotations up to 45 deg) for ``--minutes`` after feature extraction;
3. evaluates best.pt with forestbench.run.heldout on three held-out splits of the other
   forest: two independent hard draws (draw A from P000, draw B from P001, different homography
   seeds) and the saturated easy split (difficulty 0.5, 10 deg, both trajectories), against
   MNN by similarity, MNN by Lowe's ratio and the untrained matcher (step 0), on the same keypoints.

The table goes to ``<run>/best.eval.parquet``; a summary with bootstrap intervals (over source
frames) goes to stderr. The last line is

    ap_gain=<f> max_recall_gain=<f> forestglue_ap=<f> best_control_ap=<f> saturated_ap_gain=<f>

``ap_gain``: the smaller over the two hard draws of (trained AP - best control AP);
``max_recall_gain``: the smaller of (trained max recall - MNN max recall); the APs: means over
the draws; ``saturated_ap_gain``: trained AP - best control AP on the easy split. Pass:
ap_gain >= 0.04, max_recall_gain >= 0.05 and a homography failure rate no worse than MNN's on
both draws (printed on stderr as ``PASS``/``FAIL``).

    .venv/bin/python benchmarks/bench_train.py --weights-dir ../shared/weights [--minutes 5] [--out DIR]
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "configs" / "train" / "forestglue_accept.toml"

#: Held-out splits: (name, trajectories of the held-out forest, homography seed, difficulty, max angle).
SPLITS = (
    ("hard_a", ["P000"], 101, 1.0, 45.0),
    ("hard_b", ["P001"], 202, 1.0, 45.0),
    ("easy", ["P000", "P001"], 303, 0.5, 10.0),
)


def render(work: Path) -> None:
    from forestbench.loaders.synthetic import generate

    if not (work / "train_frames").exists():
        generate(work / "train_frames", sequences=3, frames=16, seed=0, progress=False)
    if not (work / "test_frames").exists():
        generate(work / "test_frames", sequences=2, frames=12, seed=1, progress=False)


def evaluate_splits(checkpoint, conf: dict, work: Path, n_pairs: int):
    """One table over SPLITS (column ``split``)."""
    import copy

    import pandas as pd

    from forestbench.loaders.homography import split_sequences
    from forestbench.run import heldout as ev
    from forestbench.train.forestglue.extractor import FrozenExtractor

    extractor = FrozenExtractor(conf["extractor"], weights_dir=conf["train"]["weights_dir"] or None)
    trained, train_conf = ev.load_trained(checkpoint)
    untrained = ev.step0_model(train_conf)
    e = ev.evaluation_conf(conf)
    tables = []
    for name, seqs, seed, difficulty, angle in SPLITS:
        hconf = copy.deepcopy(e["homography"])
        hconf.update(difficulty=difficulty, max_angle_deg=angle)
        images = split_sequences(work / "test_frames", seqs, key="split", need_rest=False)[1]
        data, frames = ev.heldout_data(
            images,
            hconf,
            extractor=extractor,
            n_pairs=n_pairs,
            seed=seed,
            augment_conf=conf["data"]["augment"],
            cache_dir=work / "cache",
        )
        items = [data.get(i) for i in range(len(data))]
        data.cache.close()
        matches = ev.run_methods(trained, untrained, items, train_conf, e)
        tables.append(ev.evaluate_matches(matches, items, frames, e, split=name))
    return pd.concat(tables, ignore_index=True)


def gains(table) -> dict:
    """The final line's numbers and the pass checks from an evaluation table over SPLITS."""
    from forestbench.run.heldout import CONTROLS, metric

    def best_control(split):
        return max(metric(table, c, "ap", split) for c in CONTROLS)

    hard = [s[0] for s in SPLITS if s[0] != "easy"]
    ap = {s: metric(table, "forestglue", "ap", s) for s in hard}
    ctrl = {s: best_control(s) for s in hard}
    out = {
        "ap_gain": min(ap[s] - ctrl[s] for s in hard),
        "max_recall_gain": min(
            metric(table, "forestglue", "max_recall", s) - metric(table, "mnn_similarity", "max_recall", s)
            for s in hard
        ),
        "forestglue_ap": sum(ap.values()) / len(hard),
        "best_control_ap": sum(ctrl.values()) / len(hard),
        "saturated_ap_gain": metric(table, "forestglue", "ap", "easy") - best_control("easy"),
    }
    out["failure_ok"] = all(
        metric(table, "forestglue", "failure_rate", s) <= metric(table, "mnn_similarity", "failure_rate", s)
        for s in hard
    )
    out["passed"] = out["ap_gain"] >= 0.04 and out["max_recall_gain"] >= 0.05 and out["failure_ok"]
    return out


def print_summary(table) -> None:
    from forestbench.run.heldout import summary_lines

    for line in summary_lines(table):
        print(line, file=sys.stderr)
    keys = [
        "precision@recall0.6",
        "precision@recall0.7",
        "precision@recall0.75",
        "corner_error_mean_px",
        "homography_auc@3px",
        "homography_auc@5px",
    ]
    sub = table[table["metric"].isin(keys) & ~table["metric"].str.startswith("gain")]
    print(
        sub.pivot_table(index=["split", "method"], columns="metric", values="value").round(4).to_string(),
        file=sys.stderr,
    )
    g = table[
        table["metric"].isin(["gain_vs_" + c + ":ap" for c in ("step0", "mnn_similarity", "mnn_ratio")])
    ]
    for _, r in g.iterrows():
        print(
            f"{r['split']} {r['metric']}: {r['value']:+.4f} [{r['ci_low']:+.4f}, {r['ci_high']:+.4f}]",
            file=sys.stderr,
        )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, allow_abbrev=False, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--weights-dir",
        default=str(REPO.parent / "shared" / "weights"),
        help="folder holding aliked-t16.pth (default: ../shared/weights)",
    )
    ap.add_argument(
        "--minutes",
        type=float,
        default=5.0,
        help="training time budget (train.time_limit_s; feature extraction is not counted)",
    )
    ap.add_argument(
        "--out",
        default=None,
        help="work folder (default: a temporary folder); a rerun reuses "
        "its frames and feature caches and resumes the run, whose "
        "budget counts the training of every session: give a larger "
        "--minutes to train on (use a new folder to reproduce a result)",
    )
    ap.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch CPU threads (default 1: on a shared machine extra threads spin and run slower)",
    )
    ap.add_argument(
        "--test-pairs", type=int, default=64, help="held-out homography pairs per split (default 64)"
    )
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a key of configs/train/forestglue_accept.toml (repeatable)",
    )
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname).1s %(name)s: %(message)s", stream=sys.stderr)

    import torch

    from forestbench.core.registry import merge_config, parse_set_args
    from forestbench.run.heldout import table_path, write_table
    from forestbench.train import checkpoint, loop
    from forestbench.train.forestglue.config import RESUMABLE, load_config
    from forestbench.train.forestglue.task import train

    torch.set_num_threads(args.threads)
    work = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench_train_"))
    t0 = time.time()
    render(work)
    print(f"rendered frames in {time.time() - t0:.0f} s", file=sys.stderr)
    base = {
        "train": {
            "weights_dir": args.weights_dir,
            "time_limit_s": args.minutes * 60.0,
            "num_threads": args.threads,
            "progress": False,
        },
        "data": {
            "images": str(work / "train_frames"),
            "val_sequences": ["P002"],
            "cache_dir": str(work / "cache"),
        },
    }
    conf = merge_config(load_config(CONFIG, base), parse_set_args(args.set), "--set")
    run = work / f"run-{checkpoint.run_identity(conf, loop.RESUMABLE + RESUMABLE)['hash'][:8]}"
    res = train(conf, run, resume=(run / "resume.pt").exists())
    t_train = time.time()
    print(f"trained {len(res['metrics'])} epochs; {t_train - t0:.0f} s so far", file=sys.stderr)
    print(
        res["metrics"][
            ["epoch", "train_total", "val_loss", "val_precision", "val_recall", "time_s"]
        ].to_string(index=False),
        file=sys.stderr,
    )
    table = evaluate_splits(res["best"], conf, work, args.test_pairs)
    write_table(table, table_path(res["best"]))
    print_summary(table)
    g = gains(table)
    print(
        f"evaluation {time.time() - t_train:.0f} s; total wall {time.time() - t0:.0f} s; "
        f"failure rate no worse than MNN: {g['failure_ok']}; {'PASS' if g['passed'] else 'FAIL'}",
        file=sys.stderr,
    )
    print(
        f"ap_gain={g['ap_gain']:.4f} max_recall_gain={g['max_recall_gain']:.4f} "
        f"forestglue_ap={g['forestglue_ap']:.4f} best_control_ap={g['best_control_ap']:.4f} "
        f"saturated_ap_gain={g['saturated_ap_gain']:.4f}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
