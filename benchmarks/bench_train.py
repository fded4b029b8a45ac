"""Acceptance benchmark of ForestGlue training: the tiny CPU recipe against mutual nearest neighbour.

1. renders synthetic forest sequences (training: seed 0, held out: seed 1, another forest);
2. trains configs/train/forestglue_tiny.toml (3-layer 64-dim LightGlue) on homography pairs of
   the training frames for a few minutes, on frozen features of one of the issue's two
   extractors: ``--extractor superpoint-random`` (default: SuperPoint with seeded He-normal
   random weights, 256-D descriptors) or ``--extractor aliked`` (real ALIKED-t16 weights);
3. on held-out homography pairs (same extractor, same keypoints for both methods) compares
   label precision of the trained matcher and of mutual nearest neighbour (descriptor dot
   product) at the recall the trained matcher reaches: MNN matches are ranked by similarity
   and the shortest prefix reaching that recall is scored (all of them where MNN never
   reaches it).

Before it, stderr gets a sweep of the trained matcher's threshold with MNN's precision at
each recall reached (the last line keeps the config's threshold) and MNN's own matches ranked
by the trained score. Feature caches are shared by all runs of a work folder (``<out>/cache``);
each config trains in its own run folder.

The last line is ``forestglue_prec=<float> mnn_prec=<float> recall=<float>``. With ALIKED-t16
the trained matcher stays below MNN (docs/training.md explains why).

    .venv/bin/python benchmarks/bench_train.py --weights-dir ../shared/weights [--minutes 3] [--extractor aliked]
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


#: Config overrides of each --extractor choice.
EXTRACTORS = {
    "aliked": {},
    "superpoint-random": {"extractor": {"name": "superpoint", "weights": "random", "random_init": "kaiming",
                                        "nms_radius": 3},
                          "lightglue": {"input_dim": 256}},
}


def mutual_nn(desc0: np.ndarray, desc1: np.ndarray):
    """(idx0, idx1, similarity) of mutual nearest neighbours by dot product."""
    if len(desc0) == 0 or len(desc1) == 0:
        return np.zeros(0, int), np.zeros(0, int), np.zeros(0)
    sim = desc0 @ desc1.T
    nn01, nn10 = sim.argmax(1), sim.argmax(0)
    idx0 = np.flatnonzero(nn10[nn01] == np.arange(len(desc0)))
    return idx0, nn01[idx0], sim[idx0, nn01[idx0]]


def precision_at_recall(correct: np.ndarray, judged: np.ndarray, scores: np.ndarray, n_pos: int,
                        recall: float) -> tuple[float, float]:
    """Precision of the best-scored prefix of matches whose recall first reaches ``recall``.

    Returns (precision, recall reached); all matches when the target is never reached.
    """
    order = np.argsort(-scores, kind="stable")
    c, j = correct[order], judged[order]
    rec = np.cumsum(c) / max(n_pos, 1)
    k = int(np.searchsorted(rec, recall - 1e-12)) + 1 if len(rec) else 0
    k = min(k, len(rec))
    if k == 0:
        return float("nan"), 0.0
    return float(c[:k].sum() / max(j[:k].sum(), 1)), float(rec[k - 1])


def evaluate(model, data, conf, device="cpu"):
    """Pooled (ForestGlue precision, recall), the per-match arrays of MNN (correct, judged,
    similarity), the number of GT positives, and the trained matcher's log-assignment score of
    every MNN match (same order), to rank MNN's own matches by it."""
    import torch

    from forestbench.conventions import IGNORED
    from forestbench.train.forestglue import forward, predict_matches
    from forestbench.train.glue_data import collate

    model.eval()
    fg_correct = fg_judged = n_pos = fg_rec = 0
    mnn_c, mnn_j, mnn_s, mnn_fg = [], [], [], []
    with torch.no_grad():
        for i in range(len(data)):
            it = data.get(i)
            gt0 = it["gt_matches0"]
            n_pos += int((gt0 >= 0).sum())
            batch = collate([it], device)
            la = forward(model, batch, conf)["log_assignment"][-1]
            m0, _ = predict_matches(model, la, conf)
            pred = m0[0].cpu().numpy()
            idx0 = np.flatnonzero(pred >= 0)
            fg_judged += int((gt0[idx0] != IGNORED).sum())
            fg_correct += int((gt0[idx0] == pred[idx0]).sum())
            fg_rec += int(((gt0 >= 0) & (pred == gt0)).sum())
            a, b, s = mutual_nn(it["desc0"], it["desc1"])
            mnn_c.append(gt0[a] == b)
            mnn_j.append(gt0[a] != IGNORED)
            mnn_s.append(s)
            mnn_fg.append(la[0, torch.as_tensor(a), torch.as_tensor(b)].cpu().numpy())
    return (fg_correct / max(fg_judged, 1), fg_rec / max(n_pos, 1), np.concatenate(mnn_c),
            np.concatenate(mnn_j), np.concatenate(mnn_s), n_pos, np.concatenate(mnn_fg))


#: Match-score thresholds of the precision-recall sweep (the last line uses the config's own).
SWEEP_THRESHOLDS = (0.01, 0.05, 0.1, 0.2, 0.3, 0.5, 0.7, 0.9)


def print_sweep(model, data, conf, mnn_correct, mnn_judged, mnn_scores, n_pos) -> None:
    """To stderr: for each ForestGlue threshold, its precision/recall and MNN's precision at that recall."""
    import copy

    print("threshold  forestglue_prec  recall  mnn_prec_at_recall", file=sys.stderr)
    for th in SWEEP_THRESHOLDS:
        c = copy.deepcopy(conf)
        c["validation"]["match_threshold"] = th
        p, r = evaluate(model, data, c)[:2]
        mp, _ = precision_at_recall(mnn_correct, mnn_judged, mnn_scores, n_pos, r)
        print(f"{th:9.2f}  {p:15.4f}  {r:6.4f}  {mp:18.4f}", file=sys.stderr)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights-dir", default=str(REPO.parent / "shared" / "weights"),
                    help="folder holding aliked-t16.pth (default: ../shared/weights)")
    ap.add_argument("--minutes", type=float, default=5.0, help="training time budget, after feature extraction (default 5)")
    ap.add_argument("--out", default=None, help="work folder (default: a temporary folder)")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1: extra threads spin on a busy machine)")
    ap.add_argument("--test-pairs", type=int, default=64, help="held-out homography pairs (default 64)")
    ap.add_argument("--extractor", choices=("superpoint-random", "aliked"), default="superpoint-random",
                    help="frozen features: a SuperPoint with seeded He-normal random weights (default) or "
                         "real ALIKED-t16 (with which the tiny recipe does not beat MNN)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a key of configs/train/forestglue_tiny.toml (repeatable)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname).1s %(name)s: %(message)s", stream=sys.stderr)

    import torch

    from forestbench.baselines.forestglue import build_matcher
    from forestbench.baselines.weights import safe_torch_load
    from forestbench.loaders.synthetic import generate
    from forestbench.registry import merge_config, parse_set_args
    from forestbench.train.forestglue import load_config, train
    from forestbench.train.glue_data import FrozenExtractor, HomographyFeatureData
    from forestbench.train.homography import HomographyPairs, list_images

    torch.set_num_threads(args.threads)
    work = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench_train_"))
    t0 = time.time()
    if not (work / "train_frames").exists():
        generate(work / "train_frames", sequences=2, frames=16, seed=0, progress=False)
    if not (work / "test_frames").exists():
        generate(work / "test_frames", sequences=1, frames=12, seed=1, progress=False)
    print(f"rendered frames in {time.time() - t0:.0f} s", file=sys.stderr)

    conf = load_config(REPO / "configs" / "train" / "forestglue_tiny.toml",
                       {"train": {"weights_dir": args.weights_dir, "time_limit_s": args.minutes * 60.0,
                                  "num_threads": args.threads, "progress": False},
                        "data": {"images": str(work / "train_frames")}, **EXTRACTORS[args.extractor]})
    conf = merge_config(conf, parse_set_args(args.set), "--set")
    from forestbench.cache import config_hash
    from forestbench.train.forestglue import _config_for_hash

    # features are named by their own config hash, so every run of this work folder shares one cache
    conf["data"]["cache_dir"] = str(work / "cache")
    # a run folder per config: --resume refuses another config, and a rerun resumes its own run
    run = work / f"run-{args.extractor}-{config_hash(_config_for_hash(conf))[:8]}"
    res = train(conf, run, resume=(run / "resume.pt").exists())
    print(f"trained {len(res['curves'])} epochs in {time.time() - t0:.0f} s total", file=sys.stderr)

    ck = safe_torch_load(res["best"])
    model = build_matcher("lightglue", ck["matcher"]["conf"], ck["matcher"]["state_dict"]).eval()
    extractor = FrozenExtractor(conf["extractor"], weights_dir=args.weights_dir)
    test_pairs = HomographyPairs(list_images(work / "test_frames"), conf["data"]["homography"], seed=12345,
                                 augment_conf=conf["data"]["augment"], length=args.test_pairs)
    data = HomographyFeatureData(test_pairs, extractor, fixed=True, cache_dir=work / f"test_cache-{args.extractor}")
    fg_prec, fg_rec, c, j, s, n_pos, fg_of_mnn = evaluate(model, data, conf)
    mnn_prec, mnn_rec = precision_at_recall(c, j, s, n_pos, fg_rec)
    print(f"held-out pairs: {len(data)}, GT positives: {n_pos}, MNN max recall {c.sum() / max(n_pos, 1):.3f}, "
          f"MNN recall at the cut {mnn_rec:.3f}", file=sys.stderr)
    # Ranking quality apart from the match set: MNN's own matches ordered by the trained score.
    rr_prec, _ = precision_at_recall(c, j, fg_of_mnn, n_pos, fg_rec)
    print(f"MNN's matches ranked by the trained matcher's score: precision {rr_prec:.4f} at recall {fg_rec:.4f} "
          f"(ranked by descriptor similarity: {mnn_prec:.4f})", file=sys.stderr)
    print_sweep(model, data, conf, c, j, s, n_pos)
    print(f"forestglue_prec={fg_prec:.4f} mnn_prec={mnn_prec:.4f} recall={fg_rec:.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
