"""`forestbench train forestvo|forestglue`: training entry points (lazy imports)."""

from __future__ import annotations

import importlib
import os

# model -> module exposing add_arguments(parser) and main(args) -> int
TRAINERS = {
    "forestvo": "forestbench.train.forestvo",
    "forestglue": "forestbench.train.forestglue",
}


def register(sub) -> None:
    p = sub.add_parser("train", help="train ForestVO's pose transformer or a ForestGlue matcher",
                       description="Train a model from a TOML config; --set key=value overrides config keys. "
                                   "Under `torchrun --nproc-per-node N` the N processes train together "
                                   "(DistributedDataParallel; docs/training.md).")
    tsub = p.add_subparsers(dest="model", metavar="MODEL")
    tsub.required = True
    for model in TRAINERS:
        tp = tsub.add_parser(model, help=f"train {model}")
        tp.add_argument("--config", required=True, help="TOML config file (see configs/train/)")
        tp.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config key (dotted keys for nested tables); repeatable")
        tp.add_argument("--out", help="output folder for checkpoints and logs (default: from config)")
        tp.add_argument("--resume", action="store_true", help="continue from the last checkpoint in --out")
        tp.add_argument("--device", default=None, help="cpu or cuda (default: from config)")
        if model == "forestglue":  # forestvo's trainer has no overwrite mode: it only offers --resume
            tp.add_argument("--overwrite", action="store_true",
                            help="start afresh in an --out that already holds a run (its checkpoints and curves "
                                 "are replaced; cached features of the same config are reused)")
            tp.add_argument("--init", choices=("random", "official", "checkpoint", "scratch"), default=None,
                            help="train.init: 'official' refines the official LightGlue file of the extractor "
                                 "(superpoint_lightglue.pth / aliked_lightglue.pth, or superglue_outdoor.pth) "
                                 "found in the weights folder (default: from config)")
            tp.add_argument("--eval", action="store_true",
                            help="after training, evaluate best.pt on the held-out pairs of the config's "
                                 "[evaluation] table against its controls; writes best.eval.parquet beside it")
        tp.set_defaults(func=_run, _trainer=model)


def _run(args) -> int:
    mod = importlib.import_module(TRAINERS[args._trainer])
    rc = mod.main(args)
    # Under torchrun only rank 0 evaluates: one process writes best.eval.parquet.
    if rc == 0 and getattr(args, "eval", False) and os.environ.get("RANK", "0") == "0":
        from forestbench.train.evaluate import main_eval

        rc = main_eval(args)
    return rc
