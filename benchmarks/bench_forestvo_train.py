"""Does the tiny ForestVO config learn? Held-out errors vs a constant-motion predictor.

    python benchmarks/bench_forestvo_train.py [--config configs/train/forestvo_tiny.toml] [--steps N]

Trains the config (synthetic correspondences; a few minutes on one CPU core) into a temporary
folder, then reports the mean translation error (m) and rotation error (deg) on held-out pairs
for the model and for predicting the mean training motion for every pair.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, allow_abbrev=False, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--config", default=str(REPO / "configs" / "train" / "forestvo_tiny.toml"))
    ap.add_argument("--steps", type=int, default=None, help="override train.steps")
    ap.add_argument("--out", default=None, help="keep the run here instead of a temporary folder")
    args = ap.parse_args(argv)

    from forestbench.train.forestvo.config import load_config
    from forestbench.train.forestvo.task import train

    over = {"train": {"progress": False}}
    if args.steps:
        over["train"].update(steps=args.steps, eval_every=args.steps)
    conf = load_config(args.config, over)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.out) if args.out else Path(tmp) / "run"
        t0 = time.perf_counter()
        res = train(conf, out)
        dt = time.perf_counter() - t0
    last = res["metrics"].iloc[-1]  # the validation after the last step
    v = {k: last[f"val_{k}"] for k in ("t_err_m", "R_err_deg")}
    c = {k: last[f"constant_motion_{k}"] for k in ("t_err_m", "R_err_deg")}
    print(f"{conf['train']['steps']} steps in {dt:.0f} s")
    print(f"{'predictor':<22}{'t_err_m':>10}{'R_err_deg':>11}")
    print(f"{'pose transformer':<22}{v['t_err_m']:>10.4f}{v['R_err_deg']:>11.3f}")
    print(f"{'constant motion':<22}{c['t_err_m']:>10.4f}{c['R_err_deg']:>11.3f}")
    better = v["t_err_m"] < c["t_err_m"] and v["R_err_deg"] < c["R_err_deg"]
    print("model beats constant motion on both" if better else "WARNING: model does not beat constant motion")
    return 0 if better else 1


if __name__ == "__main__":
    sys.exit(main())
