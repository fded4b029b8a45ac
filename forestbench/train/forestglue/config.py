"""The ForestGlue training config: ``default_conf`` (every table of a TOML recipe) and its loader."""

from __future__ import annotations

import copy
from pathlib import Path

from forestbench.core.errors import ConfigError
from forestbench.loaders import homography

from .. import config as train_config
from .. import loop
from . import data, extractor, heldout, matcher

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
        "epochs": 40,  # passes over the training pairs
        "batch_size": 64,  # pairs per optimiser step (the global batch under torchrun)
        "lr_decay_start": 20,  # first epoch (0-based) whose lr is decayed
        "lr_decay_factor": 0.8,  # multiplier per epoch from lr_decay_start on
        "frozen_prefixes": [],  # matcher parameters whose name starts with one of these stay fixed, e.g.
        # ["transformers", "input_proj"] trains only the assignment/confidence heads of a residual_identity start
        "grad_checkpointing": False,  # recompute transformer layers in backward (CUDA memory saver)
        "conf_weight": 1.0,  # weight of LightGlue's token-confidence BCE
        "nll_balance": 0.5,  # weight of positives vs unmatched in LightGlue's NLL
        "epipolar_loss": False,  # add the paper's epipolar hinge term (pairs with pose only)
        "epipolar_alpha": 0.2,  # the hinge term of a pair is clipped at alpha * main loss
        "max_steps_per_epoch": 0,  # 0: all batches; >0 caps steps per epoch (quick runs)
        "weights_dir": "",  # folder of official weight files; "" -> $FORESTBENCH_WEIGHTS or default
    },
    "data": copy.deepcopy(data.default_conf),  # training and validation data (see data.py)
    "extractor": copy.deepcopy(extractor.default_conf),  # frozen extractor (see extractor.py)
    **copy.deepcopy(matcher.default_conf),  # [lightglue] and [superglue] architectures (see matcher.py)
    "validation": {
        "match_threshold": 0.1,  # LightGlue score threshold of validation matches (SuperGlue uses its own)
        "ransac_th_px": 0.5,  # PoseLib LO-RANSAC threshold for pose AUC (paper: 0.5 px on TartanAir)
        "auc_thresholds_deg": [5.0, 10.0, 20.0],  # pose AUC thresholds
    },
    "evaluation": {  # held-out evaluation of best.pt with --eval (forestbench/train/forestglue/heldout.py)
        "images": "",  # folder of held-out frames (another forest seed / trajectory than data.images)
        "sequences": [],  # only these trajectories under evaluation.images (names as data.val_sequences); [] = all
        "n_pairs": 64,  # held-out homography pairs
        "seed": 12345,  # seed of the held-out homographies and augmentation
        "augment": True,  # apply data.augment to the held-out pairs as to the training pairs
        "homography": copy.deepcopy(homography.default_conf),  # held-out homographies (loaders/homography.py)
        **copy.deepcopy(heldout.default_conf),  # metrics, MAGSAC and bootstrap (see heldout.py)
    },
}

#: Keys that may change between a run and its --resume (with forestbench.train.loop.RESUMABLE).
RESUMABLE = ("train.epochs", "data.cache_dir", "evaluation")


def load_config(path: str | Path | None = None, overrides: dict | None = None) -> dict:
    """``default_conf`` <- TOML file <- overrides (``--set``); unknown or invalid values raise ConfigError."""
    conf = train_config.load(default_conf, path, overrides)
    for key, valid in (
        ("train.matcher", ("lightglue", "superglue")),
        ("train.best_mode", ("min", "max")),
        ("train.init", ("random", "official", "checkpoint", "scratch")),
        ("train.matcher_init", matcher.MATCHER_INITS),
        ("data.kind", ("homography", "depth")),
    ):
        train_config.one_of(conf, key, valid)
    if conf["train"]["matcher_init"] == "residual_identity" and conf["train"]["matcher"] != "lightglue":
        raise ConfigError(
            "train.matcher_init = 'residual_identity' is implemented for LightGlue only; "
            "use matcher_init = 'kornia' with train.matcher = 'superglue'"
        )
    return conf


def lr_at(conf: dict, epoch: int) -> float:
    """Learning rate of 0-based ``epoch``: constant, then x factor per epoch from lr_decay_start on."""
    t = conf["train"]
    k = max(0, int(epoch) - int(t["lr_decay_start"]) + 1)
    return float(t["lr"]) * float(t["lr_decay_factor"]) ** k
