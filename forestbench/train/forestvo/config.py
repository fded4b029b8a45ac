"""The ForestVO training config: ``default_conf`` (every table of a TOML recipe) and its loader."""

from __future__ import annotations

import copy
from pathlib import Path

from forestbench.loaders import synthetic_matches
from forestbench.protocols import get_protocol

from .. import config as train_config
from .. import loop

default_conf: dict = {
    "train": {
        **loop.default_conf,  # the keys of every trainer (forestbench/train/loop.py)
        **loop.steps_conf,  # ... and of a run counted in steps; ForestVO's values:
        "name": "forestvo",  # run name (log, checkpoint metadata)
        "out": "runs/forestvo",  # output folder; --out overrides
        "lr": 1e-3,  # Adam learning rate (paper)
        "weight_decay": 1e-5,  # Adam weight decay (paper)
        "steps": 28000,  # optimiser steps (paper: 28K)
        "eval_every": 1000,  # validation, metrics row and checkpoints every this many steps, and at the end
        "batch_size": 128,  # pairs per step, the global batch under torchrun (paper: 128)
        "beta": 100.0,  # weight of the rotation MSE (paper: 100)
        "val_batch_size": 256,  # pairs per validation forward
    },
    "model": {},  # PoseTransformer conf overrides, checked by pose_transformer.py (empty: the paper's)
    "data": {
        "source": "synthetic",  # "synthetic" | "trajectories" | "trainset"
        "trainset": "",  # path of a vo_trainset .h5 (source "trainset")
        "roots": [],  # TartanAir-layout dataset roots or trajectory folders (source "trajectories")
        "scenes": [],  # filter, e.g. ["seasonsforest", "gascola/Easy"] (empty: all)
        "exclude_protocols": [],  # protocols whose trajectories are never trained on, e.g.
        # ["tartanair-forest-vo"] (the paper's VO test sequences; `forestbench protocols` lists them)
        "exclude_scenes": [],  # further trajectories never used, path substrings
        "val_scenes": [],  # trajectories used for validation, path substrings (empty: last val_fraction)
        "val_fraction": 0.1,  # share of trajectories (or of pairs with one trajectory) held out
        "camera": "left",  # camera whose images are matched
        "matcher": "superpoint-lightglue",  # registry matcher for source "trajectories" (paper's)
        "matcher_conf": {},  # overrides for the matcher (the matcher checks them)
        "cache_dir": "",  # where the trainset cache goes ("" = <out>/cache)
        "max_matches": 512,  # tokens per pair at training time (random subset beyond that)
        "synthetic": {
            "n_train": 20000,  # training pairs
            "n_val": 1000,  # held-out pairs (another seed)
            **copy.deepcopy(synthetic_matches.default_conf),  # the generator (loaders/synthetic_matches.py)
        },
    },
}

#: Keys that may change between a run and its --resume (with forestbench.train.loop.RESUMABLE).
RESUMABLE = ()

#: Keys of configs before the one-loop redesign, and where they went.
MOVED = {
    "seed": "moved to [train] seed",
    "device": "moved to [train] device",
    "out": "moved to [train] out",
    "train.ckpt_every": "was removed: last.pt, best.pt and resume.pt are written after every validation "
    "(train.eval_every)",
    "train.val_every": "was renamed train.eval_every (validation and checkpoints every this many steps)",
}


def load_config(path: str | Path | None = None, overrides: dict | None = None) -> dict:
    """``default_conf`` <- TOML file <- overrides (``--set``); unknown and moved keys raise ConfigError."""
    conf = train_config.load(default_conf, path, overrides, moved=MOVED, free=("model", "data.matcher_conf"))
    train_config.one_of(conf, "data.source", ("synthetic", "trajectories", "trainset"))
    train_config.one_of(conf, "train.best_mode", ("min", "max"))
    for name in conf["data"]["exclude_protocols"]:
        get_protocol(name)  # an unknown name is refused before any data is read (with did-you-mean)
    return conf
