"""Refining a pretrained matcher (the official ALIKED LightGlue) on depth-supervised forest pairs.

The paper's stage 2 as a :class:`forestbench.train.loop.Task` (:class:`RefineTask`), built from
ForestGlue's parts (``task.py``: the models and their checkpoint, the loss, the validation) and its
own: fine-tune the official weights on pose pairs with the benchmark's labels (``pose_pairs``,
``data.DepthFeatureData``; :class:`RefinePairs`), guarding against forgetting the way fine-tuning
work does. The anti-forgetting choices:

* a low ``train.lr`` reached by a linear warm-up (``train.warmup_steps``, per optimiser step);
* ``refine.train_layers``: only the last transformer layers (and their assignment / confidence
  heads) train; the frozen early layers keep the official weights, and since their outputs do not
  change they are computed once per pair (in memory, in ``prepare``: :class:`FrozenLayers`), so a
  step costs only the trained layers; ``train.frozen_prefixes`` freezes further parameters by name;
* ``refine.l2_init``: the L2-SP penalty ``l2_init * sum ||theta - theta_0||^2`` over the trained
  parameters pulls them towards the official weights (:class:`Anchor`);
* ``refine.mix_homography``: this share of every batch is homography pairs of the training frames
  (the official model's own kind of supervision), the rest depth pairs. ``mix_homography = 1`` is
  the optional stage 1 (homography refinement), whose best.pt a stage-2 run starts from with
  ``train.init = "checkpoint"``.

A run is counted in steps: ``train.steps`` optimiser steps, validated (and checkpointed) every
``train.eval_every``; batch ``s`` depends only on ``(train.seed, s)``, so a stopped run resumed is
bit-identical to one that never stopped. ``train.time_limit_s`` is the loop's: feature extraction
and the frozen layers' outputs (``prepare``) are outside it. Exports are ForestGlue checkpoints
whose ``train`` entry records the initial weights with their sha256, the pair sets with their
config hashes and trajectories, and the recipe.
"""

from __future__ import annotations

import copy
import json
import logging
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
from .data import DepthFeatureData, HomographyFeatureData, collate, depth_data
from .matcher import freeze_parameters, layers_forward, official_matcher_state, positional_encodings
from .task import MatcherModels, compute_loss, validate

logger = logging.getLogger(__name__)

default_conf = {
    "train_layers": 3,  # LightGlue: train only the last this many transformer layers (and their heads); the
    # frozen layers' outputs are computed once per pair and kept in memory, so a step runs only the
    # trained layers (the CPU budget); 0 = train every layer (train.frozen_prefixes still applies)
    "l2_init": 0.0,  # weight of sum ||theta - theta_0||^2 over trained parameters (L2-SP); 0 = off
    "mix_homography": 0.0,  # share of every batch drawn from homography pairs of the training frames
    "n_homography": 256,  # fixed homography pairs (cached once) that mixing draws from
}

#: Keys that may change on --resume (with forestbench.train.loop.RESUMABLE, which has train.steps).
RESUMABLE = fg_config.RESUMABLE

#: Keys of the refinement before its loop counted steps, and ForestGlue's epoch keys.
MOVED = {
    "refine.steps": "moved to [train] steps",
    "refine.val_every": "moved to [train] eval_every",
    "refine.warmup_steps": "moved to [train] warmup_steps",
    **{
        f"train.{k}": "is not a refinement key: a refinement is counted in steps (train.steps, "
        "train.eval_every, train.warmup_steps)"
        for k in fg_config.EPOCH_KEYS
    },
}


# -- config -------------------------------------------------------------------------------------
def config_defaults() -> dict:
    """The refinement's full config: ForestGlue's tables (but [evaluation]), its [train] counted in
    steps (``loop.steps_conf``) instead of epochs, and ``[refine]`` (:data:`default_conf`)."""
    fg = copy.deepcopy(fg_config.default_conf)
    train = {k: v for k, v in fg.pop("train").items() if k not in fg_config.EPOCH_KEYS}
    del fg["evaluation"]
    steps = {
        "steps": 300,  # optimiser steps (train.time_limit_s may stop the run earlier, after a validation)
        "eval_every": 40,  # validation, metrics row and checkpoints every this many steps, and at the end
        "warmup_steps": 20,  # linear lr warm-up into the low train.lr
    }
    return {"train": {**train, **loop.steps_conf, **steps}, **fg, "refine": copy.deepcopy(default_conf)}


def load_config(path: str | Path | None = None, overrides: dict | None = None) -> dict:
    """:func:`config_defaults` <- TOML file <- overrides (``--set``), checked as ForestGlue's and more."""
    conf = train_config.load(config_defaults(), path, overrides, moved=MOVED)
    fg_config.check(conf)
    loop.step_schedule(conf["train"])  # train.steps, eval_every and warmup_steps are valid
    r = conf["refine"]
    if conf["data"]["kind"] != "depth" and float(r["mix_homography"]) < 1.0:
        raise ConfigError(
            "refinement trains on depth pairs: data.kind must be 'depth' (data.pairset), or "
            "refine.mix_homography = 1 for a homography-only stage 1"
        )
    if not 0.0 <= float(r["mix_homography"]) <= 1.0:
        raise ConfigError(f"refine.mix_homography must be in [0, 1], got {r['mix_homography']}")
    for key in ("n_homography", "train_layers"):
        if int(r[key]) < 0:
            raise ConfigError(f"refine.{key} must be >= 0, got {r[key]}")
    if float(r["l2_init"]) < 0:
        raise ConfigError(f"refine.l2_init must be >= 0, got {r['l2_init']}")
    if not conf["data"]["val_pairset"]:
        raise ConfigError("refinement needs data.val_pairset (a validation forest: best.pt is chosen on it)")
    return conf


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


class FrozenLayers:
    """``refine.train_layers``: the matcher's first layers frozen (at construction, before the optimiser
    is made) and their outputs on every training pair computed once (:meth:`cache`)."""

    def __init__(self, matcher, conf: dict):
        self.n = frozen_layers(matcher, conf)
        freeze_parameters(matcher, prefix_parameter_names(matcher, self.n))
        self.hidden = {}  # (source, item index) -> (hidden0, hidden1)

    def cache(self, matcher, pairs: RefinePairs, device: str, progress: bool) -> None:
        if not self.n:
            return
        keys = [(s, i) for s, data in pairs.train.items() if data is not None for i in range(len(data))]
        for key in tqdm(keys, desc=f"frozen layers 0-{self.n - 1}", disable=not progress, leave=False):
            self.hidden[key] = prefix_forward(matcher, pairs.item(key), self.n, device)

    def forward(self, matcher, batch: dict) -> dict:
        """The matcher's training outputs of a batch of cached pairs (``batch["keys"]``)."""
        return suffix_forward(matcher, batch, [self.hidden[k] for k in batch["keys"]], self.n)


class Anchor:
    """The matcher's trained parameters at the start (theta_0): the L2-SP penalty and the drift from it."""

    def __init__(self, matcher):
        self.theta0 = {n: p.detach().clone() for n, p in matcher.named_parameters() if p.requires_grad}

    def penalty(self, matcher) -> torch.Tensor:
        """sum ||theta - theta_0||^2 over the trained parameters."""
        return sum(
            ((p - self.theta0[n]) ** 2).sum() for n, p in matcher.named_parameters() if n in self.theta0
        )

    def drift(self, matcher) -> float:
        """||theta - theta_0|| / ||theta_0|| over the trained parameters (how far the refinement moved)."""
        with torch.no_grad():
            num = sum(
                float(((p - self.theta0[n]) ** 2).sum())
                for n, p in matcher.named_parameters()
                if n in self.theta0
            )
            den = sum(float((v**2).sum()) for v in self.theta0.values())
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


# -- the data source ------------------------------------------------------------------------------
class RefinePairs:
    """The refinement's labelled feature pairs (features cached): depth pairs of ``data.pairset`` and,
    with ``refine.mix_homography``, homography pairs of the training frames; validation on the depth
    pairs of ``data.val_pairset`` (another forest)."""

    def __init__(self, conf: dict, extractor, out: Path):
        t, d, r = conf["train"], conf["data"], conf["refine"]
        cache_dir = Path(d["cache_dir"]) if d["cache_dir"] else out / "cache"
        self.train = {"depth": None, "homography": None}
        self.val = None
        try:
            if float(r["mix_homography"]) < 1.0:
                self.train["depth"] = self._depth(d, "pairset", d["max_pairs"], extractor, cache_dir)
            if float(r["mix_homography"]) > 0.0:
                images = list_images(d["images"]) if d["images"] else _pairset_images(d["pairset"])
                pairs = HomographyPairs(
                    images,
                    d["homography"],
                    seed=int(t["seed"]),
                    augment_conf=d["augment"],
                    length=int(r["n_homography"]),
                )
                self.train["homography"] = HomographyFeatureData(
                    pairs,
                    extractor,
                    fixed=True,
                    cache_dir=cache_dir,
                    pos_th_px=float(d["pos_th_px"]),
                    neg_th_px=float(d["neg_th_px"]),
                )
            self.val = self._depth(d, "val_pairset", d["max_val_pairs"], extractor, cache_dir)
        except BaseException:
            self.close()
            raise
        self.sizes = {s: len(data) for s, data in self.train.items() if data is not None}

    @staticmethod
    def _depth(d: dict, key: str, max_pairs, extractor, cache_dir) -> DepthFeatureData:
        if not d[key]:
            split = "tartanair-forest-val" if key == "val_pairset" else "tartanair-forest-train"
            raise ConfigError(
                f"refinement needs data.{key} (a pair set with depth, e.g. the paper's split: "
                f"`forestbench data build tartanair ROOT --protocol {split} --out X.h5`)"
            )
        return depth_data(d, key, max_pairs, extractor, cache_dir)

    def extract(self, progress: bool) -> None:
        """Fill the feature caches (before training: extraction is not training time)."""
        for what, data in (*self.train.items(), ("validation", self.val)):
            if data is not None:
                for i in tqdm(range(len(data)), desc=f"features ({what})", disable=not progress, leave=False):
                    data.get(i)

    def item(self, key: tuple[str, int]) -> dict:
        source, i = key
        return self.train[source].get(i)

    def record(self, conf: dict) -> dict:
        """What the checkpoints record of the data: pair sets, config hashes, trajectories, sizes."""
        rec = {"mix_homography": float(conf["refine"]["mix_homography"])}
        for key, d in (("depth", self.train["depth"]), ("val", self.val)):
            if d is not None:
                rec[key] = {
                    "pairset": str(Path(d.path).resolve()),
                    "config_hash": getattr(d.ps, "config_hash", None),
                    "n_pairs": len(d),
                    "trajectories": list(d.ps.groups),
                }
        h = self.train["homography"]
        if h is not None:
            rec["homography"] = {"n_pairs": len(h), "n_images": len(h.pairs.images), "conf": h.pairs.conf}
        return rec

    def close(self) -> None:
        for data in (*self.train.values(), self.val):
            if data is not None and data.cache is not None:
                data.cache.close()


# -- the task -----------------------------------------------------------------------------------
class RefineTask(loop.Task):
    """ForestGlue's models, loss and validation on :class:`RefinePairs`, in steps, with the frozen
    layers and the L2-SP anchor; single-process (the frozen layers' outputs live in its memory)."""

    name = "forestglue"  # its exports are ForestGlue checkpoints
    resumable = RESUMABLE

    def __init__(self, conf: dict):
        super().__init__(conf)
        self.use_amp = conf["train"]["matcher"] == "lightglue"  # as ForestGlue's: not SuperGlue's Sinkhorn

    def build(self, dist: ddp.Dist) -> torch.nn.Module:
        if dist.active:
            raise ConfigError(
                "refinement runs in one process (the frozen layers' outputs live in its memory); "
                "start it without torchrun"
            )
        self.models = MatcherModels(self.conf, dist)
        self.models.extractor = FrameMemo(self.models.extractor)
        self.device, matcher = self.models.device, self.models.matcher
        self.frozen = FrozenLayers(matcher, self.conf)
        self.anchor = Anchor(matcher)
        self.init_record = _init_record(self.models.provenance, self.conf)
        return self.models.module()

    def prepare(self, out: Path) -> None:
        """Features (cached), the frozen layers' outputs, the initial model's validation: no training time."""
        t, r, progress = self.conf["train"], self.conf["refine"], bool(self.conf["train"]["progress"])
        self.pairs = RefinePairs(self.conf, self.models.extractor, out)
        self.pairs.extract(progress)
        self.frozen.cache(self.models.matcher, self.pairs, self.device, progress)
        n_layers = len(self.models.matcher.transformers)
        logger.info(
            "refine %s from %s: %s depth pairs, %s homography pairs, mix %.2f, lr %g (warm-up %d steps), "
            "l2_init %g, last %d of %d layers train",
            t["name"],
            self.models.provenance,
            self.pairs.sizes.get("depth", 0),
            self.pairs.sizes.get("homography", 0),
            float(r["mix_homography"]),
            float(t["lr"]),
            int(t["warmup_steps"]),
            float(r["l2_init"]),
            n_layers - self.frozen.n,
            n_layers,
        )
        initial = out / "initial_validation.json"
        if (
            not initial.exists()
        ):  # the official model on the validation forest: what every row is compared with
            row = validate(self.models.matcher, self.pairs.val, self.conf, self.device, pose=True)
            logger.info("initial model: %s", ", ".join(f"{k}={v:.4g}" for k, v in row.items()))
            with atomic_path(initial, overwrite=True) as tmp:
                tmp.write_text(json.dumps(checkpoint.json_safe(row), indent=2))

    def batches(self, step: int):
        """Batch s: :func:`batch_indices` of step s, with the frozen layers' outputs of its pairs."""
        while True:
            keys = batch_indices(self.conf, step, self.pairs.sizes)
            batch = collate([self.pairs.item(k) for k in keys], self.device)
            batch["keys"] = keys
            yield batch
            step += 1

    def loss(self, model, batch) -> dict:
        out = self.frozen.forward(self.models.matcher, batch) if self.frozen.n else model(batch)
        losses = compute_loss(out, batch, self.conf)
        lam, l2 = float(self.conf["refine"]["l2_init"]), torch.zeros((), device=losses["total"].device)
        if lam > 0:
            l2 = self.anchor.penalty(self.models.matcher)
        return {"total": losses["total"] + lam * l2, "main": losses["main"], "l2": l2}

    def validate(self, model) -> dict:
        matcher = self.models.matcher
        row = validate(matcher, self.pairs.val, self.conf, self.device, pose=True)
        return {**row, "drift": self.anchor.drift(matcher)}

    def export(self, model, path: Path, info: dict) -> None:
        record = {
            "init_record": self.init_record,
            "data": self.pairs.record(self.conf),
            "recipe": checkpoint.json_safe(self.conf["refine"]),
        }
        self.models.export(path, {**info, **record})

    def close(self) -> None:
        if getattr(self, "pairs", None) is not None:
            self.pairs.close()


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
