"""ForestVO training as a :class:`forestbench.train.loop.Task`, and :func:`train`.

Loss (paper): ``MSE(t) + beta * MSE(r6d)``, beta = 100; Adam lr 1e-3, weight decay 1e-5, batch
128 padded and masked, 28K steps (``train.steps``), validated every ``train.eval_every`` steps.
Every step draws its global batch (and the match subsets of long pairs) from one seeded generator
(the task's ``rng``), the same on every rank, and each rank keeps its share; the generator's state
is part of ``resume.pt``.
Each metrics row holds the held-out errors and those of the constant-motion predictor (the
bar to beat).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from forestbench.baselines.pose_transformer import (
    PoseTransformer,
    count_parameters,
    pad_batch,
    rotation_6d_to_matrix,
)
from forestbench.core.errors import InputError
from forestbench.metrics.pose import angle_error_R

from .. import checkpoint, ddp, loop
from .config import RESUMABLE
from .trainset import make_datasets, targets

logger = logging.getLogger(__name__)


def pose_loss(out: dict, t, r6d, beta: float):
    """(total, translation MSE, r6d MSE) of a PoseTransformer output against targets (B, 3), (B, 6)."""
    lt = F.mse_loss(out["t"], t)
    lr = F.mse_loss(out["r6d"], r6d)
    return lt + beta * lr, lt, lr


def _batch(samples, idx, max_matches, gen):
    cs, ts, rs = [], [], []
    for k in idx:
        c, T = samples[int(k)]
        if len(c) > max_matches:
            keep = torch.randperm(len(c), generator=gen)[:max_matches].sort().values.numpy()
            c = c[keep]
        t, r = targets(T)
        cs.append(c), ts.append(t), rs.append(r)
    coords, mask = pad_batch(cs)
    return coords, mask, torch.as_tensor(np.stack(ts)), torch.as_tensor(np.stack(rs))


def evaluate_model(
    model, samples, beta: float, batch_size: int = 256, max_matches: int | None = None, device: str = "cpu"
) -> dict:
    """Mean loss, translation error (m) and rotation error (deg) of ``model`` on ``samples``."""
    model.eval()
    tot, t_err, r_err = 0.0, [], []
    with torch.no_grad():
        for s in range(0, len(samples), batch_size):
            chunk = samples[s : s + batch_size]
            coords, mask = pad_batch([c if max_matches is None else c[:max_matches] for c, _ in chunk])
            tg = [targets(T) for _, T in chunk]
            t = torch.as_tensor(np.stack([a for a, _ in tg])).to(device)
            r = torch.as_tensor(np.stack([b for _, b in tg])).to(device)
            out = model(coords.to(device), mask.to(device))
            loss, _, _ = pose_loss(out, t, r, beta)
            tot += float(loss) * len(chunk)
            T_gt = np.stack([T for _, T in chunk])
            t_err.append(np.linalg.norm(out["t"].cpu().double().numpy() - T_gt[:, :3, 3], axis=1))
            r_err += [
                angle_error_R(R, R_gt) for R, R_gt in zip(out["R"].cpu().double().numpy(), T_gt[:, :3, :3])
            ]
    return {
        "loss": tot / max(len(samples), 1),
        "t_err_m": float(np.mean(np.concatenate(t_err))),
        "R_err_deg": float(np.mean(r_err)),
    }


def constant_motion_errors(train, val) -> dict:
    """Errors of predicting the mean training motion for every held-out pair (the bar to beat)."""
    ts, rs = zip(*[targets(T) for _, T in train])
    t_mean = np.mean(ts, axis=0).astype(np.float64)
    R_mean = rotation_6d_to_matrix(torch.as_tensor(np.mean(rs, axis=0))).double().numpy()
    T_gt = np.stack([T for _, T in val])
    return {
        "t_err_m": float(np.mean(np.linalg.norm(T_gt[:, :3, 3] - t_mean, axis=1))),
        "R_err_deg": float(np.mean([angle_error_R(R_mean, R_gt) for R_gt in T_gt[:, :3, :3]])),
    }


class ForestVOTask(loop.Task):
    """The PoseTransformer on (train, val) sample lists; ``data`` passes them directly (tests, benchmarks)."""

    name = "forestvo"
    resumable = RESUMABLE
    use_amp = False  # the pose regression trains in float32

    def __init__(self, conf: dict, data: tuple[list, list] | None = None):
        super().__init__(conf)
        self.data = data

    def build(self, dist: ddp.Dist) -> torch.nn.Module:
        tc, self.dist = self.conf["train"], dist
        ddp.check_batch_size(tc["batch_size"], dist)
        self.device = dist.device(str(tc["device"]))
        torch.manual_seed(int(tc["seed"]))
        self.rng = torch.Generator().manual_seed(int(tc["seed"]))
        return PoseTransformer(self.conf["model"]).to(self.device)

    def prepare(self, out: Path) -> None:
        """The samples: rank 0 builds (and caches) them, then the other processes read them."""
        if self.data is None:
            if self.dist.is_main:
                self.data = make_datasets(self.conf, out, self.conf["train"]["progress"])
            ddp.barrier(self.dist)
            if not self.dist.is_main:
                self.data = make_datasets(self.conf, out, False, build=False)
        train, val = self.data
        if not train or not val:
            raise InputError(f"empty training ({len(train)}) or validation ({len(val)}) set")
        self.constant_motion = constant_motion_errors(train, val)
        logger.info(
            "%d training / %d validation pairs, %d process(es)", len(train), len(val), self.dist.world_size
        )

    def batches(self, step: int):
        """Batches drawn from ``rng`` (at ``step`` on a resume it holds the state of that step)."""
        tc, dist, train = self.conf["train"], self.dist, self.data[0]
        while True:
            # every rank draws the same global batch (same generator), then keeps its share of it
            idx = torch.randint(0, len(train), (tc["batch_size"],), generator=self.rng)
            coords, mask, t, r = (
                x[dist.rank :: dist.world_size]
                for x in _batch(train, idx, self.conf["data"]["max_matches"], self.rng)
            )
            yield {
                "coords": coords.to(self.device),
                "mask": mask.to(self.device),
                "t": t.to(self.device),
                "r6d": r.to(self.device),
            }

    def loss(self, model, batch) -> dict:
        total, lt, lr = pose_loss(
            model(batch["coords"], batch["mask"]), batch["t"], batch["r6d"], float(self.conf["train"]["beta"])
        )
        return {"total": total, "t": lt, "r6d": lr}

    def validate(self, model) -> dict:
        tc = self.conf["train"]
        ev = evaluate_model(
            model,
            self.data[1],
            tc["beta"],
            tc["val_batch_size"],
            self.conf["data"]["max_matches"],
            self.device,
        )
        return {
            "val_loss": ev["loss"],
            "val_t_err_m": ev["t_err_m"],
            "val_R_err_deg": ev["R_err_deg"],
            **{f"constant_motion_{k}": v for k, v in self.constant_motion.items()},
        }

    def export(self, model, path: Path, info: dict) -> None:
        checkpoint.save(
            path,
            {
                "format": self.name,
                "model": model.state_dict(),
                "model_conf": model.conf,
                "n_parameters": count_parameters(model),
                "train": info,
            },
        )


def train(
    conf: dict,
    out: str | Path | None = None,
    *,
    resume: bool = False,
    overwrite: bool = False,
    data: tuple[list, list] | None = None,
) -> dict:
    """Train a PoseTransformer into ``out`` (default ``train.out``); the result of :func:`loop.fit`.

    ``data`` passes (train, val) sample lists directly (tests, benchmarks)."""
    return loop.fit(
        ForestVOTask(conf, data), conf, Path(out or conf["train"]["out"]), resume=resume, overwrite=overwrite
    )
