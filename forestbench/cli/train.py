"""`forestbench train forestvo|forestglue|forestglue-refine`: load the config, join torchrun, train, report.

The trainers (``forestbench.train.<model>.task.train``) take a config dict and keyword arguments;
this module maps the command line onto them and imports them only when a command runs.
"""

from __future__ import annotations

import importlib

from forestbench.core.registry import parse_set_args

from ..run import set_threads
from .args import add_long_command_flags, output_dir

#: model -> (module with load_config, module with train) under forestbench.train
TRAINERS = {
    "forestvo": ("forestvo.config", "forestvo.task"),
    "forestglue": ("forestglue.config", "forestglue.task"),
    "forestglue-refine": ("forestglue.refine", "forestglue.refine"),
}
INITS = ("random", "official", "checkpoint", "scratch")


def register(sub) -> None:
    p = sub.add_parser(
        "train",
        help="train ForestVO's pose transformer or a ForestGlue matcher",
        description="Train a model from a TOML config; --set key=value overrides config keys. "
        "Every run writes config.json, train.log, metrics.csv/.parquet, last.pt, "
        "best.pt and resume.pt into --out. Under `torchrun --nproc-per-node N` the N "
        "processes train together (DistributedDataParallel; docs/training.md).",
    )
    tsub = p.add_subparsers(dest="model", metavar="MODEL")
    tsub.required = True
    for model in TRAINERS:
        tp = tsub.add_parser(
            model,
            help="refine a pretrained matcher on depth-supervised pose pairs "
            "(configs/train/forestglue_refine.toml)"
            if model == "forestglue-refine"
            else f"train {model}",
        )
        tp.add_argument("--config", required=True, help="TOML config file (see configs/train/)")
        tp.add_argument(
            "--set",
            action="append",
            default=[],
            metavar="KEY=VALUE",
            help="override a config key (dotted keys for nested tables); repeatable",
        )
        tp.add_argument("--out", type=output_dir, help="output folder (default: train.out of the config)")
        mode = tp.add_mutually_exclusive_group()
        mode.add_argument(
            "--resume",
            action="store_true",
            help="continue the run in --out from its resume.pt (a new run when there is none)",
        )
        mode.add_argument(
            "--overwrite",
            action="store_true",
            help="start afresh in an --out that already holds a run (its checkpoints and metrics "
            "are replaced; cached features and training sets of the same config are reused)",
        )
        tp.add_argument("--device", default=None, help="cpu or cuda (default: train.device of the config)")
        add_long_command_flags(
            tp,
            "CPU threads for torch and OpenCV (train.num_threads; default: the config's, 0 = torch's own)",
        )
        if model.startswith("forestglue"):
            tp.add_argument(
                "--init",
                choices=INITS,
                default=None,
                help="train.init: 'official' refines the official LightGlue file of the extractor "
                "(superpoint_lightglue.pth / aliked_lightglue.pth, or superglue_outdoor.pth) "
                "found in the weights folder (default: from config)",
            )
        if model == "forestglue":
            tp.add_argument(
                "--eval",
                action="store_true",
                help="after training, evaluate best.pt on the held-out pairs of the config's "
                "[evaluation] table against its controls; writes best.eval.parquet beside it",
            )
        tp.set_defaults(
            func=_run,
            stop_note="the run up to its last validation is kept (last.pt, resume.pt); add --resume to the "
            "same command to continue from there",
        )


def _run(args) -> int:
    # deferred: torch and the trainers load only when `forestbench train` runs (`--help` stays fast)
    from forestbench.run import heldout
    from forestbench.train import ddp

    config_module, task_module = TRAINERS[args.model]
    config = importlib.import_module(f"forestbench.train.{config_module}")
    conf = config.load_config(args.config, parse_set_args(args.set))
    if args.model == "forestglue":  # the [evaluation] table is checked (and completed) before training
        conf["evaluation"] = heldout.evaluation_conf(conf)
    if args.device:
        conf["train"]["device"] = args.device
    if args.threads is not None:
        set_threads(args.threads)  # OpenCV's too (the trainer sets torch's from train.num_threads)
        conf["train"]["num_threads"] = args.threads
    if args.no_progress:
        conf["train"]["progress"] = False
    if getattr(args, "init", None):  # argparse offers only valid values of train.init
        conf["train"]["init"] = args.init
    out = args.out or conf["train"]["out"]
    dist = ddp.init_from_env(conf["train"]["device"])
    finished = False
    try:
        res = importlib.import_module(f"forestbench.train.{task_module}").train(
            conf, out, resume=args.resume, overwrite=args.overwrite
        )
        finished = True
    finally:
        ddp.shutdown(finished=finished)
    if not dist.is_main:  # under torchrun only rank 0 reports and evaluates
        return 0
    _report(res, conf)
    if getattr(args, "eval", False):
        return _evaluate(conf, res["best"])
    return 0


def _report(res: dict, conf: dict) -> None:
    if not res["last"].exists():  # no step trained (e.g. train.epochs = 0): data caches are filled
        print(f"no step trained, no checkpoint written (out: {res['out']}); data caches are filled")
        return
    last = res["metrics"].iloc[-1].to_dict() if len(res["metrics"]) else {}
    print(f"best checkpoint: {res['best']} ({conf['train']['best_metric']}={res['best_value']})")
    print(
        f"last checkpoint: {res['last']} (step {int(last.get('step', 0))}, "
        f"{last.get('time_s', float('nan')):.1f} s of training)"
    )
    vals = [
        f"{k}={v:.4g}"
        for k, v in last.items()
        if k.startswith(("val_", "constant_motion_")) and isinstance(v, float)
    ]
    if vals:
        print("last validation: " + ", ".join(vals))


def _evaluate(conf: dict, checkpoint) -> int:
    # deferred: the held-out evaluation loads torch, kornia and cv2; only `train forestglue --eval` needs them
    from forestbench.run import heldout

    table, path = heldout.evaluate_from_config(conf, checkpoint, device=str(conf["train"]["device"]))
    for line in heldout.summary_lines(table):
        print(line)
    print(f"evaluation table: {path}")
    return 0
