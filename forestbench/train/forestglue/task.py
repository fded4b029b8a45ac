"""ForestGlue training as a :class:`forestbench.train.loop.Task`, and :func:`train`.

The parts every ForestGlue task shares: :class:`MatcherModels` (the frozen extractor and the
matcher, built per ``train.init``, and their checkpoint), :func:`compute_loss` and
:func:`validate`; :class:`ForestGlueTask` adds the data of ``build_datasets`` in epochs, the
refinement (``refine.py``) its own data source, frozen layers and penalty.

One run, all in its output folder: ``cache/features-<hash>.h5`` (frozen-extractor features and
labels of fixed data, filled before training, resumable) and the loop's files (``last.pt`` /
``best.pt`` are ForestGlue checkpoints, ``format: forestglue``, loadable by the ``forestglue``
baseline with ``weights_only=True``).

``init = "scratch"`` is the paper's "Scratch" row: a homography pre-training run from random
weights (``scratch_config``) into ``<out>/pretrain/``, then this config's training from its best
checkpoint. Both stages resume.
"""

from __future__ import annotations

import copy
import logging
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from forestbench.baselines.forestglue_checkpoint import save_forestglue_checkpoint
from forestbench.core.conventions import IGNORED
from forestbench.core.errors import CacheExistsError, ConfigError
from forestbench.metrics.estimation import estimate_relative_pose
from forestbench.metrics.pose import pose_auc, pose_error

from .. import ddp, loop
from .config import RESUMABLE, epoch_schedule, load_config
from .data import FeatureCache, build_datasets, collate
from .losses import epipolar_hinge, lightglue_loss, superglue_nll
from .matcher import forward, freeze_parameters, initial_models, predict_matches

logger = logging.getLogger(__name__)


def compute_loss(
    out: dict, batch: dict, conf: dict, *, norm: float | None = None, world_size: int = 1
) -> dict:
    """Scalar losses: "total" (to backpropagate), "main", "nll", "conf", "epipolar".

    Per-pair terms are averaged over the batch; with ``norm`` they are summed and multiplied by it
    instead (multi-process training passes world size / global batch size, so that DDP's gradient
    average is the gradient of the global batch mean) and the batch-summed epipolar term is
    multiplied by ``world_size`` for the same reason.
    """

    def reduce(per_pair):
        return per_pair.mean() if norm is None else per_pair.sum() * norm

    t = conf["train"]
    las = out["log_assignment"]
    g0, g1, m0, m1 = batch["gt_matches0"], batch["gt_matches1"], batch["mask0"], batch["mask1"]
    if t["matcher"] == "lightglue":
        lg = lightglue_loss(
            las,
            out["tokens"],
            g0,
            g1,
            m0,
            m1,
            conf_weight=float(t["conf_weight"]),
            balance=float(t["nll_balance"]),
        )
        per_pair, nll, cl = lg["total"], reduce(lg["nll"]), reduce(lg["conf"])
    else:
        per_pair = superglue_nll(las[-1], g0, g1, m0, m1)
        nll = reduce(per_pair)
        cl = torch.zeros_like(nll)
    main = reduce(per_pair)
    epi = torch.zeros_like(main)
    if t["epipolar_loss"] and bool(batch["has_pose"].any()):
        # the hinge is clipped at alpha x the main loss of this process's batch
        epi = epipolar_hinge(
            las[-1],
            batch["kpts0"],
            batch["kpts1"],
            batch["K0"],
            batch["K1"],
            batch["T_0to1"],
            per_pair.mean(),
            mask0=m0,
            mask1=m1,
            pair_valid=batch["has_pose"],
            alpha=float(t["epipolar_alpha"]),
        ).sum()  # the paper sums over the batch
        epi = epi * world_size
    return {"total": main + epi, "main": main, "nll": nll, "conf": cl, "epipolar": epi}


def validate(model, data, conf: dict, device: str, *, pose: bool = False) -> dict:
    """Mean loss, label precision/recall (pooled over pairs) and, with ``pose``, pose AUC."""
    if data is None or len(data) == 0:
        return {}
    model.eval()
    bs = max(1, int(conf["train"]["batch_size"]))
    losses, counts, errors, n_matches = (
        [],
        np.zeros(4, np.int64),
        [],
        [],
    )  # correct, judged, positives, recalled
    with torch.no_grad():
        for start in range(0, len(data), bs):
            items = [data.get(i) for i in range(start, min(len(data), start + bs))]
            batch = collate(items, device)
            out = forward(model, batch, conf)
            losses.append(float(compute_loss(out, batch, conf)["main"]) * len(items))
            m0 = predict_matches(out["log_assignment"][-1], conf)
            for b, it in enumerate(items):
                pred = m0[b, : len(it["kpts0"])].cpu().numpy()
                gt, idx0 = it["gt_matches0"], np.flatnonzero(pred >= 0)
                counts += [
                    (gt[idx0] == pred[idx0]).sum(),
                    (gt[idx0] != IGNORED).sum(),
                    (gt >= 0).sum(),
                    ((gt >= 0) & (pred == gt)).sum(),
                ]
                n_matches.append(len(idx0))
                if pose and it["has_pose"]:
                    errors.append(_pose_error(it, idx0, pred[idx0], conf))
    res = {
        "val_loss": float(np.sum(losses) / len(data)),
        "val_precision": counts[0] / counts[1] if counts[1] else float("nan"),
        "val_recall": counts[3] / counts[2] if counts[2] else float("nan"),
        "val_matches": float(np.mean(n_matches)) if n_matches else 0.0,
    }
    if errors:
        res.update(pose_auc(errors, conf["validation"]["auc_thresholds_deg"]))
    return {k: float(v) for k, v in res.items()}


def _pose_error(item: dict, idx0, idx1, conf: dict) -> float:
    est = estimate_relative_pose(
        item["kpts0"][idx0],
        item["kpts1"][idx1],
        item["K0"],
        item["K1"],
        method="poselib",
        th_px=float(conf["validation"]["ransac_th_px"]),
        image_size0_wh=tuple(int(v) for v in item["size0"]),
        image_size1_wh=tuple(int(v) for v in item["size1"]),
    )
    if not est.success:
        return float("inf")
    return float(pose_error(est.R, est.t, item["T_0to1"])[2])


class MatcherModels:
    """The frozen extractor and the matcher every ForestGlue task trains and exports (the shared part).

    Built as before the first step (:func:`~.matcher.initial_models`: seeded, ``train.init``), with
    ``train.frozen_prefixes`` frozen, on this process's device."""

    def __init__(self, conf: dict, dist: ddp.Dist):
        self.conf, self.device = conf, dist.device(str(conf["train"]["device"]))
        if self.device.startswith("cuda") and not torch.cuda.is_available():
            raise ConfigError("train.device is cuda but no CUDA device is available")
        self.extractor, self.matcher, self.matcher_conf, self.provenance = initial_models(conf, self.device)
        freeze_parameters(self.matcher, conf["train"]["frozen_prefixes"])

    def module(self) -> torch.nn.Module:
        """The training forward as a module (what DistributedDataParallel wraps)."""
        return ddp.ForwardModule(self.matcher, lambda model, batch: forward(model, batch, self.conf)).train()

    def export(self, path: Path, train: dict) -> None:
        """A ForestGlue checkpoint (``baselines/forestglue_checkpoint.py``); ``train``: its train entry."""
        ex = self.extractor.checkpoint_entry()
        save_forestglue_checkpoint(
            path,
            input_mode=ex["input_mode"],
            extractor_conf=ex["conf"],
            extractor_state=ex["state_dict"],
            matcher_type=self.conf["train"]["matcher"],
            matcher_conf=self.matcher_conf,
            matcher_state=self.matcher.state_dict(),
            extractor_name=ex["name"],
            train={**train, "init": self.provenance, "extractor_hash": self.extractor.hash},
        )


class ForestGlueTask(loop.Task):
    """A matcher on frozen-extractor features, trained in epochs over the pairs of ``build_datasets``."""

    name = "forestglue"
    resumable = RESUMABLE

    def __init__(self, conf: dict):
        super().__init__(conf)
        lightglue = conf["train"]["matcher"] == "lightglue"
        self.use_amp = lightglue  # SuperGlue's log-space Sinkhorn loses too much in float16
        # LightGlue's last token-confidence head never enters the loss (no early stop after the last layer)
        self.find_unused_parameters = lightglue
        self.epoch = 0  # the epoch of the last batch drawn (metrics rows and checkpoints record it)

    def build(self, dist: ddp.Dist) -> torch.nn.Module:
        """Extractor, then the matcher (initialised per train.init); the training forward as a module."""
        self.dist, self.models = dist, MatcherModels(self.conf, dist)
        self.device = self.models.device
        return self.models.module()

    def prepare(self, out: Path) -> None:
        """(train, val, pose val) data. Rank 0 fills the feature caches; in a multi-process run every
        process then reads the training cache read-only (the others build their data uncached) and
        takes its share of every global batch (:class:`forestbench.train.ddp.DistributedBatchSampler`)."""
        conf, dist, t, extractor = self.conf, self.dist, self.conf["train"], self.models.extractor
        if not dist.is_main:
            conf = copy.deepcopy(conf)
            conf["data"]["cache"] = False
        self.datasets = build_datasets(conf, extractor, out)
        train, val, _ = self.datasets
        if dist.is_main:
            for d, what in zip(self.datasets, ("training", "validation", "pose validation")):
                if d is not None and d.cache is not None:
                    for i in tqdm(
                        range(len(d)), desc=f"features ({what})", disable=not t["progress"], leave=False
                    ):
                        d.get(i)
            logger.info(
                "run %s: %d training pairs, %d validation pairs, matcher %s (%s), extractor %s, device %s, "
                "%d process(es)",
                t["name"],
                len(train),
                len(val) if val is not None else 0,
                t["matcher"],
                self.models.provenance,
                extractor.conf["name"],
                self.device,
                dist.world_size,
            )
        if dist.active:  # rank 0 closes its writable handle before any process opens the file to read
            path = str(train.cache.path) if train.cache is not None else None
            if train.cache is not None:
                train.cache.close()
            path = ddp.from_main(path, dist)
            if path is not None:
                train.cache = FeatureCache(path, None, read_only=True)
        self.sampler = ddp.DistributedBatchSampler(
            len(train), int(t["batch_size"]), int(t["seed"]), dist, int(t["max_steps_per_epoch"])
        )

    def schedule(self) -> loop.Schedule:
        return epoch_schedule(self.conf["train"], len(self.sampler))

    def batches(self, step: int):
        """Step s is batch s % steps-per-epoch of epoch s // steps-per-epoch (the sampler's order)."""
        data, spe = self.datasets[0], len(self.sampler)
        epoch, skip = divmod(step, max(spe, 1))
        while spe:
            for idx, n_global in self.sampler.epoch(epoch)[skip:]:
                batch = collate([data.get(int(i), epoch) for i in idx], self.device)
                batch["n_global"] = n_global
                self.epoch = epoch
                yield batch
            epoch, skip = epoch + 1, 0

    def loss(self, model, batch) -> dict:
        norm = self.dist.world_size / batch["n_global"] if self.dist.active else None
        return compute_loss(model(batch), batch, self.conf, norm=norm, world_size=self.dist.world_size)

    def validate(self, model) -> dict:
        (_, val_data, pose_val), matcher = self.datasets, self.models.matcher
        row = {
            "epoch": self.epoch,
            **validate(matcher, val_data, self.conf, self.device, pose=val_data is pose_val),
        }
        if pose_val is not None and pose_val is not val_data:
            pv = validate(matcher, pose_val, self.conf, self.device, pose=True)
            row.update({k if k.startswith("pose_auc") else f"pose_{k}": v for k, v in pv.items()})
        return row

    def export(self, model, path: Path, info: dict) -> None:
        self.models.export(path, {**info, "epoch": self.epoch})

    def close(self) -> None:
        for d in getattr(self, "datasets", ()):
            if d is not None and d.cache is not None:
                d.cache.close()


def train(
    conf: dict, out: str | Path | None = None, *, resume: bool = False, overwrite: bool = False
) -> dict:
    """Train a ForestGlue matcher into ``out`` (default ``train.out``); the result of :func:`loop.fit`."""
    out = Path(out or conf["train"]["out"])
    if conf["train"]["init"] == "scratch":
        conf = _run_scratch_pretraining(conf, out, resume)
    return loop.fit(ForestGlueTask(conf), conf, out, resume=resume, overwrite=overwrite)


def _run_scratch_pretraining(conf: dict, out: Path, resume: bool) -> dict:
    """First stage of init = "scratch": homography pre-training from random weights."""
    t = conf["train"]
    if not t["scratch_config"]:
        raise ConfigError(
            "train.init = 'scratch' needs train.scratch_config (a homography pre-training config)"
        )
    pre = load_config(t["scratch_config"])
    if pre["train"]["init"] not in ("random",) or pre["data"]["kind"] != "homography":
        raise ConfigError(
            f"{t['scratch_config']}: the scratch pre-training must be homography data from init = 'random'"
        )
    for key in ("device", "matcher", "seed", "weights_dir", "progress", "num_threads"):
        pre["train"][key] = t[key]
    pre["extractor"], pre["lightglue"], pre["superglue"] = (
        conf["extractor"],
        conf["lightglue"],
        conf["superglue"],
    )
    stage = out / "pretrain"
    if not (stage / "best.pt").exists() or resume:
        if (stage / "resume.pt").exists() and not resume:
            raise CacheExistsError(f"{stage} holds a pre-training run; pass --resume")
        logger.info("scratch: homography pre-training into %s", stage)
        train(pre, stage, resume=resume)
    conf = copy.deepcopy(conf)
    conf["train"]["init"] = "checkpoint"
    conf["train"]["init_checkpoint"] = str(stage / "best.pt")
    return conf
