"""The ForestGlue training config: ``default_conf`` (every table of a TOML recipe), its loader, and the
one place a recipe counted in epochs becomes the loop's steps (:func:`epoch_schedule`)."""

from __future__ import annotations

import copy
from pathlib import Path

from forestbench.core.errors import ConfigError

from .. import config as train_config
from .. import loop
from . import data, extractor, matcher

default_conf = {
    "train": {
        **loop.default_conf,  # the keys of every trainer (forestbench/train/loop.py); ForestGlue's values:
        "name": "forestglue",  # run name (log, checkpoint metadata)
        "out": "runs/forestglue",  # output folder; --out overrides
        "lr": 1e-4,  # initial learning rate (Adam)
        "mixed_precision": True,  # float16 autocast + grad scaling (CUDA, LightGlue only: SuperGlue's
        # log-space Sinkhorn loses too much in float16)
        "matcher": "lightglue",  # "lightglue" | "superglue"
        "init": "random",  # "random" | "official" | "checkpoint" | "scratch"
        "matcher_init": "kornia",  # random weights: "kornia" (its own init) | "residual_identity" (untrained
        # model = dual-softmax mutual matching of the raw descriptors; LightGlue only, see matcher.py)
        "init_temperature": 0.1,  # residual_identity: initial similarity = descriptor dot product / this
        "init_matchability_bias": 4.0,  # residual_identity: initial matchability logit of every keypoint
        "init_checkpoint": "",  # ForestGlue checkpoint to start from with init = "checkpoint"
        "scratch_config": "",  # homography pre-training config run first with init = "scratch"
        "batch_size": 64,  # pairs per optimiser step (the global batch under torchrun)
        "frozen_prefixes": [],  # matcher parameters whose name starts with one of these stay fixed, e.g.
        # ["transformers", "input_proj"]: only the assignment/confidence heads train
        "grad_checkpointing": False,  # recompute transformer layers in backward (CUDA memory saver)
        "conf_weight": 1.0,  # weight of LightGlue's token-confidence BCE
        "nll_balance": 0.5,  # weight of positives vs unmatched in LightGlue's NLL
        "epipolar_loss": False,  # add the paper's epipolar hinge term (pairs with pose only)
        "epipolar_alpha": 0.2,  # the hinge term of a pair is clipped at alpha * main loss
        "weights_dir": "",  # folder of official weight files; "" -> $FORESTBENCH_WEIGHTS or default
        # a ForestGlue recipe is counted in epochs (passes over the training pairs): epoch_schedule() below
        "epochs": 40,  # passes over the training pairs (validation and checkpoints after each)
        "lr_decay_start": 20,  # first epoch (0-based) whose lr is decayed
        "lr_decay_factor": 0.8,  # multiplier per epoch from lr_decay_start on
        "max_steps_per_epoch": 0,  # 0: all batches; >0 caps steps per epoch (quick runs)
    },
    "data": copy.deepcopy(data.default_conf),  # training and validation data (see data.py)
    "extractor": copy.deepcopy(extractor.default_conf),  # frozen extractor (see extractor.py)
    **copy.deepcopy(matcher.default_conf),  # [lightglue] and [superglue] architectures (see matcher.py)
    "validation": {
        "match_threshold": 0.1,  # LightGlue score threshold of validation matches (SuperGlue uses its own)
        "ransac_th_px": 0.5,  # PoseLib LO-RANSAC threshold for pose AUC (paper: 0.5 px on TartanAir)
        "auc_thresholds_deg": [5.0, 10.0, 20.0],  # pose AUC thresholds
    },
    # held-out evaluation of best.pt with --eval: its keys are default_conf of forestbench/run/heldout.py,
    # which checks them (the CLI before training starts); training itself does not read this table
    "evaluation": {},
}

#: The [train] keys of an epoch-counted recipe (a recipe counted in steps has loop.steps_conf instead).
EPOCH_KEYS = ("epochs", "lr_decay_start", "lr_decay_factor", "max_steps_per_epoch")

#: Keys that may change between a run and its --resume (with forestbench.train.loop.RESUMABLE).
RESUMABLE = ("train.epochs", "data.cache_dir", "evaluation")

#: Keys of a run counted in steps, which a ForestGlue recipe is not.
MOVED = {
    key: "is not a ForestGlue key: a ForestGlue run is counted in epochs (train.epochs; it validates after "
    "each, and its steps are the training pairs / train.batch_size, capped by train.max_steps_per_epoch)"
    for key in ("train.steps", "train.eval_every")
}


def load_config(path: str | Path | None = None, overrides: dict | None = None) -> dict:
    """``default_conf`` <- TOML file <- overrides (``--set``); unknown or invalid values raise ConfigError."""
    conf = train_config.load(default_conf, path, overrides, moved=MOVED, free=("evaluation",))
    check(conf)
    return conf


def check(conf: dict) -> None:
    """ConfigError for a value that no ForestGlue run takes (the tables every matcher recipe shares)."""
    for key, valid in (
        ("train.matcher", ("lightglue", "superglue")),
        ("train.best_mode", ("min", "max")),
        ("train.init", ("random", "official", "checkpoint", "scratch")),
        ("train.matcher_init", matcher.MATCHER_INITS),
        ("data.kind", ("homography", "depth")),
    ):
        train_config.one_of(conf, key, valid)
    d = conf["data"]
    if d["protocol"] and d["kind"] != "depth":
        raise ConfigError("data.protocol names the protocol of data.pairset: it needs data.kind = 'depth'")
    if d["val_protocol"] and not d["val_pairset"]:
        raise ConfigError("data.val_protocol names the protocol of data.val_pairset, which is not set")
    if conf["train"]["matcher_init"] == "residual_identity" and conf["train"]["matcher"] != "lightglue":
        raise ConfigError(
            "train.matcher_init = 'residual_identity' is implemented for LightGlue only; "
            "use matcher_init = 'kornia' with train.matcher = 'superglue'"
        )


def epoch_schedule(t: dict, steps_per_epoch: int) -> loop.Schedule:
    """The loop's schedule of a recipe counted in epochs: the one place epochs become steps.

    ``steps_per_epoch``: optimiser steps per pass over the training pairs (the training pairs /
    ``train.batch_size``, capped by ``train.max_steps_per_epoch``). The run is ``train.epochs`` x
    that many steps, validated after every epoch; step s belongs to epoch s // steps_per_epoch and
    trains at ``train.lr`` x the warm-up's factor x ``lr_decay_factor`` per epoch from epoch
    ``lr_decay_start`` on.
    """
    spe, epochs = int(steps_per_epoch), int(t["epochs"])
    if epochs > 0 and spe < 1:
        raise ConfigError(f"train.epochs = {epochs} but an epoch has no step (no training pairs)")
    warm = loop.warmup(t["warmup_steps"])
    start, factor = int(t["lr_decay_start"]), float(t["lr_decay_factor"])

    def lr_factor(step: int) -> float:
        return warm(step) * factor ** max(0, step // max(spe, 1) - start + 1)

    return loop.Schedule(epochs * spe, max(spe, 1), lr_factor)
