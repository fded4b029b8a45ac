"""Refining a pretrained matcher (the official ALIKED LightGlue) on depth-supervised forest pairs.

The paper's stage 2 as a :class:`forestbench.train.loop.Task` (:class:`RefineTask`, a
:class:`~forestbench.train.forestglue.task.ForestGlueTask` with its model, forward, loss,
validation and checkpoints): fine-tune the official weights on pose pairs with the benchmark's
labels (``pose_pairs``, ``data.DepthFeatureData``), guarding against forgetting the way fine-tuning
work does. What it adds are the anti-forgetting choices of ``[refine]``:

* a linear learning-rate warm-up (``warmup_steps``, per optimiser step) into the low ``train.lr``;
* ``train_layers``: only the last transformer layers (and their assignment / confidence heads)
  train; the frozen early layers keep the official weights, and since their outputs do not change
  they are computed once per pair (in memory, in ``prepare``), so a step costs only the trained
  layers; ``train.frozen_prefixes`` freezes further parameters by name;
* ``l2_init``: the L2-SP penalty ``l2_init * sum ||theta - theta_0||^2`` over the trained
  parameters pulls them towards the official weights;
* ``mix_homography``: this share of every batch is homography pairs of the training frames (the
  official model's own kind of supervision), the rest depth pairs. ``mix_homography = 1`` is the
  optional stage 1 (homography refinement), whose best.pt a stage-2 run starts from with
  ``train.init = "checkpoint"``.

A run is ``refine.steps`` optimiser steps in epochs of ``refine.val_every`` (the loop
validates and writes checkpoints after each); batch ``s`` depends only on ``(train.seed, s)``, so a
stopped run resumed is bit-identical to one that never stopped. ``train.time_limit_s`` is the
loop's: feature extraction and the frozen layers' outputs (``prepare``) are outside it. Exports are
ForestGlue checkpoints whose ``train`` entry records the initial weights with their sha256, the pair
sets with their config hashes and trajectories, and the recipe.
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from forestbench.core.cache import atomic_path, file_digest
from forestbench.core.errors import ConfigError
from forestbench.loaders import PairSet
from forestbench.loaders.homography import HomographyPairs, list_images

from .. import checkpoint, ddp, loop
from .. import config as train_config
from . import config as fg_config
from .data import DepthFeatureData, HomographyFeatureData, collate
from .matcher import freeze_parameters, layers_forward, official_matcher_state, positional_encodings
from .task import ForestGlueTask, compute_loss, validate

logger = logging.getLogger(__name__)

default_conf = {
    "steps": 300,  # optimiser steps (train.time_limit_s may stop the run earlier, after an epoch)
    "val_every": 40,  # steps per epoch: validation, metrics row and checkpoints after each (as ForestVO's)
    "warmup_steps": 20,  # linear lr warm-up: step s uses lr * min(1, (s + 1) / warmup_steps); 0 = none
    "train_layers": 3,  # LightGlue: train only the last this many transformer layers (and their heads); the
    # frozen layers' outputs are computed once per pair and kept in memory, so a step runs only the
    # trained layers (the CPU budget); 0 = train every layer (train.frozen_prefixes still applies)
    "l2_init": 0.0,  # weight of sum ||theta - theta_0||^2 over trained parameters (L2-SP); 0 = off
    "mix_homography": 0.0,  # share of every batch drawn from homography pairs of the training frames
    "n_homography": 256,  # fixed homography pairs (cached once) that mixing draws from
}

#: Keys that may change on --resume (the loop's and ForestGlue's, and the length of the run).
RESUMABLE = fg_config.RESUMABLE + ("refine.steps",)


# -- config -------------------------------------------------------------------------------------
def load_config(path: str | Path | None = None, overrides: dict | None = None) -> dict:
    """ForestGlue's training config (``forestglue.config``) plus the ``[refine]`` table."""
    conf = train_config.load({**fg_config.default_conf, "refine": default_conf}, path, overrides)
    base = {k: v for k, v in conf.items() if k != "refine"}
    fg_config.load_config(None, base)  # ForestGlue's own checks of the other tables
    r = conf["refine"]
    if conf["data"]["kind"] != "depth" and float(r["mix_homography"]) < 1.0:
        raise ConfigError(
            "refinement trains on depth pairs: data.kind must be 'depth' (data.pairset), or "
            "refine.mix_homography = 1 for a homography-only stage 1"
        )
    if not 0.0 <= float(r["mix_homography"]) <= 1.0:
        raise ConfigError(f"refine.mix_homography must be in [0, 1], got {r['mix_homography']}")
    for key in ("steps", "warmup_steps", "n_homography", "train_layers"):
        if int(r[key]) < 0:
            raise ConfigError(f"refine.{key} must be >= 0, got {r[key]}")
    if int(r["val_every"]) < 1:
        raise ConfigError(f"refine.val_every must be >= 1, got {r['val_every']}")
    if float(r["l2_init"]) < 0:
        raise ConfigError(f"refine.l2_init must be >= 0, got {r['l2_init']}")
    if not conf["data"]["val_pairset"]:
        raise ConfigError("refinement needs data.val_pairset (a validation forest: best.pt is chosen on it)")
    return conf


def lr_at_step(conf: dict, step: int) -> float:
    """Learning rate of 0-based optimiser step ``step``: linear warm-up, then train.lr."""
    w = int(conf["refine"]["warmup_steps"])
    scale = min(1.0, (int(step) + 1) / w) if w > 0 else 1.0
    return float(conf["train"]["lr"]) * scale


def batch_indices(conf: dict, step: int, sizes: dict) -> list[tuple[str, int]]:
    """[(source, item index)] of batch ``step`` (sizes: {"homography": n, "depth": n}): a function of
    (train.seed, step) only."""
    B = int(conf["train"]["batch_size"])
    rng = np.random.default_rng([int(conf["train"]["seed"]), int(step), 7])
    n_h = int(round(B * float(conf["refine"]["mix_homography"])))
    out = []
    for source, n in (("homography", n_h), ("depth", B - n_h)):
        if n:
            out += [(source, int(i)) for i in rng.choice(sizes[source], n, replace=n > sizes[source])]
    return out


# -- frozen early layers ------------------------------------------------------------------------
def frozen_layers(model, conf: dict) -> int:
    """How many leading transformer layers refine.train_layers freezes (0: none)."""
    k = int(conf["refine"]["train_layers"])
    if k == 0:
        return 0
    if conf["train"]["matcher"] != "lightglue":
        raise ConfigError("refine.train_layers applies to LightGlue; set it to 0 for SuperGlue")
    n = len(model.transformers)
    if not 0 < k <= n:
        raise ConfigError(f"refine.train_layers must be in 1..{n} (the matcher's layers) or 0, got {k}")
    return n - k


def prefix_parameter_names(model, n_frozen: int) -> list[str]:
    """Parameter-name prefixes of the input projection, positional encoding and first ``n_frozen`` layers."""
    if not n_frozen:
        return []
    tops = {name.split(".")[0] for name, _ in model.named_parameters()}
    names = [p for p in ("input_proj", "posenc") if p in tops]
    for i in range(n_frozen):
        names += [f"transformers.{i}", f"log_assignment.{i}"]
        if i < len(model.token_confidence):
            names.append(f"token_confidence.{i}")
    return names


def prefix_forward(model, item: dict, n_frozen: int, device: str) -> tuple:
    """(hidden0 (N0, D), hidden1 (N1, D)) tensors: one pair through the first ``n_frozen`` layers."""
    with torch.no_grad():
        b = collate([item], device)
        enc0, enc1 = positional_encodings(model, b)
        d0, d1 = model.input_proj(b["desc0"].contiguous()), model.input_proj(b["desc1"].contiguous())
        for layer in list(model.transformers)[:n_frozen]:
            d0, d1 = layer(d0, d1, enc0, enc1)
    return d0[0].detach().clone(), d1[0].detach().clone()


def suffix_forward(model, batch: dict, hidden: list, n_frozen: int) -> dict:
    """The trained layers on cached hidden states: ``matcher.layers_forward`` from layer ``n_frozen`` on."""
    mask0, mask1 = batch["mask0"], batch["mask1"]
    B, M, N = mask0.shape[0], mask0.shape[1], mask1.shape[1]
    D, dt = hidden[0][0].shape[-1], hidden[0][0].dtype
    d0 = torch.zeros((B, M, D), dtype=dt, device=mask0.device)
    d1 = torch.zeros((B, N, D), dtype=dt, device=mask0.device)
    for b, (h0, h1) in enumerate(hidden):
        d0[b, : len(h0)], d1[b, : len(h1)] = h0, h1
    with torch.no_grad():
        enc0, enc1 = positional_encodings(model, batch)
    return layers_forward(model, d0, d1, enc0, enc1, mask0, mask1, start=n_frozen)


def weight_drift(model, theta0: dict) -> float:
    """||theta - theta_0|| / ||theta_0|| over the trained parameters (how far the refinement moved)."""
    with torch.no_grad():
        num = sum(float(((p - theta0[n]) ** 2).sum()) for n, p in model.named_parameters() if n in theta0)
        den = sum(float((v**2).sum()) for v in theta0.values())
    return (num / den) ** 0.5 if den > 0 else 0.0


class FrameMemo:
    """A frozen extractor that extracts each named frame once (a frame is in several pairs)."""

    def __init__(self, extractor):
        self.extractor, self._memo = extractor, {}

    def __getattr__(self, name):
        return getattr(self.extractor, name)

    def __call__(self, view):
        if not view.name:
            return self.extractor(view)
        if view.name not in self._memo:
            self._memo[view.name] = self.extractor(view)
        return self._memo[view.name]


# -- the task -----------------------------------------------------------------------------------
class RefineTask(ForestGlueTask):
    """ForestGlue training of a pretrained matcher in steps, with the anti-forgetting choices of [refine]."""

    resumable = RESUMABLE

    def n_epochs(self) -> int:
        r = self.conf["refine"]
        return math.ceil(int(r["steps"]) / int(r["val_every"]))

    def lr(self, epoch: int) -> float:
        return lr_at_step(self.conf, int(epoch) * int(self.conf["refine"]["val_every"]))

    def lr_at_step(self, epoch: int, step: int) -> float:
        return lr_at_step(self.conf, step)

    def build(self, dist: ddp.Dist) -> torch.nn.Module:
        if dist.active:
            raise ConfigError(
                "refinement runs in one process (the frozen layers' outputs live in its memory); "
                "start it without torchrun"
            )
        module = super().build(dist)
        self.extractor = FrameMemo(self.extractor)
        self.n_frozen = frozen_layers(self.matcher, self.conf)
        freeze_parameters(self.matcher, prefix_parameter_names(self.matcher, self.n_frozen))
        self.theta0 = {n: p.detach().clone() for n, p in self.matcher.named_parameters() if p.requires_grad}
        self.init_record = _init_record(self.provenance, self.conf)
        return module

    def prepare(self, out: Path) -> None:
        """Features (cached), the frozen layers' outputs and the initial model's validation, before training."""
        conf, t, d, r = self.conf, self.conf["train"], self.conf["data"], self.conf["refine"]
        cache_dir = Path(d["cache_dir"]) if d["cache_dir"] else out / "cache"
        self.data = {"depth": None, "homography": None}
        if float(r["mix_homography"]) < 1.0:
            if not d["pairset"]:
                raise ConfigError(
                    "refinement needs data.pairset (a pair set with depth, e.g. "
                    "forestbench.loaders.pose_pairs.build_all)"
                )
            self.data["depth"] = DepthFeatureData(
                d["pairset"],
                self.extractor,
                cache_dir=cache_dir,
                label_conf=d["labels"],
                max_pairs=int(d["max_pairs"]),
            )
        if float(r["mix_homography"]) > 0.0:
            images = list_images(d["images"]) if d["images"] else _pairset_images(d["pairset"])
            pairs = HomographyPairs(
                images,
                d["homography"],
                seed=int(t["seed"]),
                augment_conf=d["augment"],
                length=int(r["n_homography"]),
            )
            self.data["homography"] = HomographyFeatureData(
                pairs,
                self.extractor,
                fixed=True,
                cache_dir=cache_dir,
                pos_th_px=float(d["pos_th_px"]),
                neg_th_px=float(d["neg_th_px"]),
            )
        self.val = DepthFeatureData(
            d["val_pairset"],
            self.extractor,
            cache_dir=cache_dir,
            label_conf=d["labels"],
            max_pairs=int(d["max_val_pairs"]),
        )
        self.datasets = [x for x in (*self.data.values(), self.val) if x is not None]  # closed by close()
        for what, data in (*self.data.items(), ("validation", self.val)):
            if data is not None:
                for i in tqdm(
                    range(len(data)), desc=f"features ({what})", disable=not t["progress"], leave=False
                ):
                    data.get(i)
        self.hidden = {}
        if self.n_frozen:
            keys = [(s, i) for s, data in self.data.items() if data is not None for i in range(len(data))]
            for s, i in tqdm(
                keys, desc=f"frozen layers 0-{self.n_frozen - 1}", disable=not t["progress"], leave=False
            ):
                self.hidden[(s, i)] = prefix_forward(
                    self.matcher, self.data[s].get(i), self.n_frozen, self.device
                )
        self.record = {
            "init": self.provenance,
            "init_record": self.init_record,
            "data": self._data_record(),
            "recipe": checkpoint.json_safe(r),
        }
        logger.info(
            "refine %s from %s: %s depth pairs, %s homography pairs, mix %.2f, lr %g (warm-up %d steps), "
            "l2_init %g, last %d of %d layers train",
            t["name"],
            self.provenance,
            len(self.data["depth"]) if self.data["depth"] else 0,
            len(self.data["homography"]) if self.data["homography"] else 0,
            float(r["mix_homography"]),
            float(t["lr"]),
            int(r["warmup_steps"]),
            float(r["l2_init"]),
            len(self.matcher.transformers) - self.n_frozen,
            len(self.matcher.transformers),
        )
        initial = out / "initial_validation.json"
        if (
            not initial.exists()
        ):  # the official model on the validation forest: what every epoch is compared with
            row = validate(self.matcher, self.val, conf, self.device, pose=True)
            logger.info("initial model: %s", ", ".join(f"{k}={v:.4g}" for k, v in row.items()))
            with atomic_path(initial, overwrite=True) as tmp:
                tmp.write_text(json.dumps(checkpoint.json_safe(row), indent=2))

    def _data_record(self) -> dict:
        rec = {"mix_homography": float(self.conf["refine"]["mix_homography"])}
        for key, d in (("depth", self.data["depth"]), ("val", self.val)):
            if d is not None:
                rec[key] = {
                    "pairset": str(Path(d.path).resolve()),
                    "config_hash": getattr(d.ps, "config_hash", None),
                    "n_pairs": len(d),
                    "trajectories": list(d.ps.groups),
                }
        h = self.data["homography"]
        if h is not None:
            rec["homography"] = {"n_pairs": len(h), "n_images": len(h.pairs.images), "conf": h.pairs.conf}
        return rec

    def batches(self, epoch: int):
        r = self.conf["refine"]
        spe = int(r["val_every"])
        sizes = {s: len(d) for s, d in self.data.items() if d is not None}
        for step in range(epoch * spe, min(int(r["steps"]), (epoch + 1) * spe)):
            keys = batch_indices(self.conf, step, sizes)
            batch = collate([self.data[s].get(i) for s, i in keys], self.device)
            batch["hidden"] = [self.hidden[k] for k in keys] if self.n_frozen else None
            yield batch

    def loss(self, model, batch) -> dict:
        if self.n_frozen:
            out = suffix_forward(self.matcher, batch, batch["hidden"], self.n_frozen)
        else:
            out = model(batch)
        losses = compute_loss(out, batch, self.conf)
        lam, l2 = float(self.conf["refine"]["l2_init"]), torch.zeros((), device=losses["total"].device)
        if lam > 0:
            l2 = sum(
                ((p - self.theta0[n]) ** 2).sum()
                for n, p in self.matcher.named_parameters()
                if n in self.theta0
            )
        return {"total": losses["total"] + lam * l2, "main": losses["main"], "l2": l2}

    def validate(self, model) -> dict:
        return {
            **validate(self.matcher, self.val, self.conf, self.device, pose=True),
            "drift": weight_drift(self.matcher, self.theta0),
        }


def _init_record(provenance: str, conf: dict) -> dict:
    """The initial matcher with its file's sha256."""
    rec = {"init": provenance}
    if provenance.startswith("official:"):
        path, _ = official_matcher_state(conf, conf["train"]["weights_dir"] or None)
        rec["init_sha256"] = file_digest(path)
    elif provenance.startswith("checkpoint:"):
        rec["init_sha256"] = file_digest(provenance.split(":", 1)[1])
    return rec


def _pairset_images(pairset) -> list[Path]:
    """The image files of a pair set's frames (the homography pairs come from the training frames)."""
    if not pairset:
        raise ConfigError("refine.mix_homography > 0 needs data.images or data.pairset (its frames)")
    ps = PairSet.open(pairset)
    try:
        return [ps.image_path(i) for i in range(len(ps.frame_paths))]
    finally:
        ps.close()


def train(
    conf: dict, out: str | Path | None = None, *, resume: bool = False, overwrite: bool = False
) -> dict:
    """Refine into ``out`` (default ``train.out``); the result of :func:`forestbench.train.loop.fit`."""
    return loop.fit(
        RefineTask(conf), conf, Path(out or conf["train"]["out"]), resume=resume, overwrite=overwrite
    )
