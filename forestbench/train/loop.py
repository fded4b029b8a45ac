"""The one training loop of forestbench: :func:`fit` runs a :class:`Task` into an output folder.

The loop owns what every trainer does the same way: the output-folder guard (``--resume`` /
``--overwrite``), the log, optimiser steps (Adam, float16 autocast with grad scaling on CUDA,
gradient clipping) under one learning-rate schedule (torch's ``LambdaLR`` over steps),
DistributedDataParallel under ``torchrun``, rank-0 validation every ``eval_every`` steps and after
the last, the metrics table, ``last.pt`` / ``best.pt`` (the task's export) and ``resume.pt`` (the
training state, :mod:`forestbench.train.checkpoint`), the time limit and the stop broadcast.

A run is counted in optimiser steps: its :class:`Schedule` (length, validation interval, learning
rate of every step). A run counted in steps takes it from ``train.steps``, ``train.eval_every`` and
``train.warmup_steps`` (:func:`step_schedule`); a recipe counted in epochs (ForestGlue's) turns its
epochs into steps from the size of its data.

A task supplies the model and its data and owns its loss (as in glue-factory's trainer):

* ``build(dist)`` -> the module to train, seeded, on its device;
* ``prepare(out)``: data preparation (feature extraction, a training set), excluded from
  ``train.time_limit_s``;
* ``schedule()`` -> the :class:`Schedule` (after ``prepare``: a recipe in epochs needs the data size);
* ``batches(step)`` -> this process's batches, one per optimiser step from 0-based step ``step`` on
  (its share of every global batch); the loop draws as many as it trains;
* ``loss(model, batch)`` -> {name: scalar tensor}; ``"total"`` is backpropagated;
* ``validate(model)`` -> {metric: float} (rank 0);
* ``export(model, path, info)``: the loadable checkpoint (``last.pt`` / ``best.pt``);
* ``close()``: release what ``prepare`` opened (feature caches); :func:`fit` calls it however it ends.

A task whose batches come from a stateful generator names it ``rng``: ``resume.pt`` keeps its state.

Files in ``out`` (rank 0 writes them): ``config.json``, ``train.log``, ``metrics.csv`` /
``metrics.parquet`` (one row per validation), ``last.pt``, ``best.pt``, ``resume.pt``.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from tqdm import tqdm

from forestbench.core.cache import atomic_path
from forestbench.core.errors import CacheExistsError, ConfigError

from . import checkpoint, ddp

logger = logging.getLogger(__name__)

#: The [train] keys of every trainer (each trainer's default_conf adds its own).
default_conf = {
    "name": "run",  # run name (log, checkpoint metadata)
    "out": "runs/train",  # output folder; --out overrides
    "device": "cpu",  # "cpu" or "cuda[:N]"; --device overrides
    "seed": 0,  # seeds weights, data order and sampling
    "lr": 1e-3,  # Adam learning rate: the schedule's base (step s trains at lr x its factor)
    "warmup_steps": 0,  # linear warm-up: step s (0-based) at lr * min(1, (s + 1) / warmup_steps); 0 = none
    "weight_decay": 0.0,  # Adam weight decay
    "grad_clip": 0.0,  # max gradient norm; 0 disables clipping
    "mixed_precision": False,  # float16 autocast + grad scaling (CUDA only; ignored on CPU)
    "time_limit_s": 0.0,  # 0: none; else stop after the validation at which training time crosses this
    "best_metric": "val_loss",  # metrics column selecting best.pt
    "best_mode": "min",  # "min" or "max" for best_metric
    "num_threads": 0,  # torch CPU threads; 0 leaves torch's default
    "progress": True,  # tqdm progress bars
}

#: The [train] keys of a run counted in steps (ForestVO, the refinement; ForestGlue counts epochs).
steps_conf = {
    "steps": 1000,  # optimiser steps of the run
    "eval_every": 100,  # validation, metrics row and checkpoints every this many steps, and after the last
}

#: [train] keys that may change between a run and its --resume (every trainer adds its own).
RESUMABLE = (
    "train.out",
    "train.device",
    "train.progress",
    "train.num_threads",
    "train.time_limit_s",
    "train.steps",
)


@dataclass(frozen=True)
class Schedule:
    """How long a run is and how its learning rate moves, in optimiser steps."""

    steps: int  # optimiser steps of the run
    eval_every: int  # steps between validations; the last step is validated too
    lr_factor: Callable[[int], float]  # 0-based step s trains at train.lr x lr_factor(s) (LambdaLR)


def warmup(warmup_steps: int) -> Callable[[int], float]:
    """The linear warm-up factor of step s: min(1, (s + 1) / warmup_steps); 1 with no warm-up."""
    w = int(warmup_steps)
    if w < 0:
        raise ConfigError(f"train.warmup_steps must be >= 0, got {w}")
    return lambda s: min(1.0, (s + 1) / w) if w > 0 else 1.0


def step_schedule(t: dict) -> Schedule:
    """The schedule of a run counted in steps: ``train.steps``, ``train.eval_every``, the warm-up."""
    if int(t["steps"]) < 0 or int(t["eval_every"]) < 1:
        raise ConfigError(
            f"train.steps must be >= 0 and train.eval_every >= 1, got {t['steps']} and {t['eval_every']}"
        )
    return Schedule(int(t["steps"]), int(t["eval_every"]), warmup(t["warmup_steps"]))


class Task:
    """What a trainer supplies to :func:`fit`; see the module docstring. ``conf`` is its full config."""

    name = "task"  # the checkpoint ``format`` tag of its exports
    resumable: tuple = ()  # dotted config keys that may change on --resume, beyond RESUMABLE
    find_unused_parameters = False  # DDP: some parameters get no gradient in a step
    use_amp = True  # float16 autocast may be used (train.mixed_precision on CUDA)
    rng: torch.Generator | None = None  # the generator batches() draws from, if any (kept in resume.pt)

    def __init__(self, conf: dict):
        self.conf = conf

    def build(self, dist: ddp.Dist) -> torch.nn.Module:
        raise NotImplementedError

    def prepare(self, out: Path) -> None:
        pass

    def schedule(self) -> Schedule:
        return step_schedule(self.conf["train"])

    def batches(self, step: int) -> Iterator:
        raise NotImplementedError

    def loss(self, model, batch) -> dict:
        raise NotImplementedError

    def validate(self, model) -> dict:
        raise NotImplementedError

    def export(self, model, path: Path, info: dict) -> None:
        raise NotImplementedError

    def close(self) -> None:
        pass


@dataclass
class _State:
    """Progress of a run: what resume.pt restores."""

    step: int = 0  # optimiser steps done
    rows: list = field(default_factory=list)
    best: float | None = None
    train_s: float = 0.0  # training time of the finished intervals (time_limit_s counts this)


def fit(task: Task, conf: dict, out: str | Path, *, resume: bool = False, overwrite: bool = False) -> dict:
    """Train ``task`` into ``out``; {"out", "last", "best", "best_value", "metrics" (DataFrame)}.

    Under torchrun every process calls it (after :func:`ddp.init_from_env`); they train one model
    together and rank 0 validates and writes every file.
    """
    out, dist = Path(out), ddp.current()
    if resume and overwrite:
        raise ConfigError("--resume continues the run in --out and --overwrite replaces it: give one of them")
    if (out / "resume.pt").exists() and not (resume or overwrite):
        raise CacheExistsError(
            f"{out} already holds a training run (resume.pt); pass --resume to continue it, "
            f"--overwrite to replace it, or choose another --out"
        )
    out.mkdir(parents=True, exist_ok=True)
    handler = _log_to(out / "train.log") if dist.is_main else None
    try:
        return _fit(task, conf, out, dist, resume)
    finally:
        task.close()
        if handler is not None:
            logging.getLogger("forestbench").removeHandler(handler)
            handler.close()


@dataclass
class _Run:
    task: Task
    conf: dict
    dist: ddp.Dist
    device: str
    model: torch.nn.Module  # what checkpoints store
    wrapped: torch.nn.Module  # the model in DistributedDataParallel when multi-process
    opt: torch.optim.Optimizer
    lr_schedule: torch.optim.lr_scheduler.LambdaLR
    scaler: torch.amp.GradScaler
    use_amp: bool
    identity: dict
    out: Path
    stateful: dict  # what resume.pt keeps beside the progress (checkpoint.save_resume's keywords)


def _fit(task: Task, conf: dict, out: Path, dist: ddp.Dist, resume: bool) -> dict:
    t = conf["train"]
    if int(t["num_threads"]) > 0:
        torch.set_num_threads(int(t["num_threads"]))
    model = task.build(dist)
    device = str(next(model.parameters()).device)
    use_amp = bool(t["mixed_precision"]) and device.startswith("cuda") and task.use_amp
    opt = torch.optim.Adam(
        [p for p in model.parameters() if p.requires_grad],
        lr=float(t["lr"]),
        weight_decay=float(t["weight_decay"]),
    )
    scaler = torch.amp.GradScaler("cuda", enabled=use_amp)
    identity = checkpoint.run_identity(conf, RESUMABLE + tuple(task.resumable))
    saved = None  # read (and its config checked) before the data preparation, restored after it
    if resume and (out / "resume.pt").exists():
        saved = checkpoint.read_resume(out / "resume.pt", identity, device)
    elif resume:
        logger.info("nothing to resume in %s: starting a new run", out)
    task.prepare(out)  # before the clock starts: extraction is not training time
    plan = task.schedule()
    lr_schedule = torch.optim.lr_scheduler.LambdaLR(opt, plan.lr_factor)
    stateful = dict(model=model, opt=opt, lr_schedule=lr_schedule, scaler=scaler, rng=task.rng)
    state = _State(**checkpoint.restore(saved, **stateful)) if saved else _State()
    if dist.is_main:
        with atomic_path(out / "config.json", overwrite=True) as tmp:
            tmp.write_text(json.dumps(checkpoint.json_safe(conf), indent=2))
    wrapped = ddp.wrap(model, dist, device, find_unused_parameters=task.find_unused_parameters)
    run = _Run(
        task, conf, dist, device, model, wrapped, opt, lr_schedule, scaler, use_amp, identity, out, stateful
    )
    _train(run, state, plan)
    return {
        "out": out,
        "last": out / "last.pt",
        "best": out / "best.pt",
        "best_value": state.best,
        "metrics": pd.DataFrame(state.rows),
    }


def _train(run: _Run, state: _State, plan: Schedule) -> None:
    """Steps up to ``plan.steps`` in intervals of ``eval_every``, each closed by rank 0's validation."""
    batches = iter(run.task.batches(state.step))
    show = bool(run.conf["train"]["progress"]) and run.dist.is_main
    bar = tqdm(total=plan.steps, initial=state.step, desc=run.task.name, disable=not show, leave=False)
    try:
        while state.step < plan.steps:
            t0 = time.time()
            end = min(plan.steps, (state.step // plan.eval_every + 1) * plan.eval_every)
            row = _train_steps(run, state, batches, end, bar)
            stop = False
            if run.dist.is_main:
                _evaluate(run, state, row, t0)
                stop = _time_is_up(run.conf["train"], state)
            row, state.best, stop = ddp.from_main((row, state.best, stop), run.dist)
            if not run.dist.is_main:
                state.rows.append(row)
            if stop:
                break
    finally:
        bar.close()


def _train_steps(run: _Run, state: _State, batches: Iterator, end: int, bar) -> dict:
    """Optimiser steps until step ``end``; the metrics row (loss means over steps and processes)."""
    dist, grad_clip = run.dist, float(run.conf["train"]["grad_clip"])
    run.wrapped.train()
    sums, n, lr = {}, 0, run.opt.param_groups[0]["lr"]
    while state.step < end:
        batch = next(batches, None)
        if batch is None:
            raise RuntimeError(f"{run.task.name}: batches() ended at step {state.step} of {end}")
        lr = run.opt.param_groups[0]["lr"]
        losses = _step(run, batch, grad_clip)
        run.lr_schedule.step()
        for k, v in losses.items():
            sums[k] = sums.get(k, 0.0) + float(v.detach())
        n += 1
        state.step += 1
        bar.update(1)
        bar.set_postfix(loss=f"{float(losses['total'].detach()):.3f}")
    keys = sorted(sums)
    # the mean over steps of each process's loss, averaged over the processes
    means = ddp.sum_over_ranks([sums[k] / max(n, 1) for k in keys], dist, run.device) / dist.world_size
    return {"step": state.step, "lr": lr, **{f"train_{k}": float(v) for k, v in zip(keys, means)}}


def _step(run: _Run, batch, grad_clip: float) -> dict:
    """Forward + loss, backward (scaled under AMP), clipping and one optimiser step."""
    with torch.autocast("cuda", dtype=torch.float16, enabled=run.use_amp):
        losses = run.task.loss(run.wrapped, batch)
    run.opt.zero_grad(set_to_none=True)
    run.scaler.scale(losses["total"]).backward()
    if grad_clip > 0:
        run.scaler.unscale_(run.opt)
        torch.nn.utils.clip_grad_norm_(run.model.parameters(), grad_clip)
    run.scaler.step(run.opt)
    run.scaler.update()
    return losses


def _evaluate(run: _Run, state: _State, row: dict, t0: float) -> None:
    """Rank 0: validate, log, export last.pt (and best.pt), write the metrics table and resume.pt.

    ``t0``: when the interval started; ``time_s`` is the training time so far (steps and validation)."""
    t = run.conf["train"]
    row.update(run.task.validate(run.model))
    run.model.train()
    state.train_s += time.time() - t0
    row["time_s"] = state.train_s
    state.rows.append(row)
    logger.info(
        "step %d: %s", row["step"], ", ".join(f"{k}={v:.4g}" for k, v in row.items() if isinstance(v, float))
    )
    info = {
        "name": t["name"],
        "config": checkpoint.json_safe(run.conf),
        "run_identity": run.identity["hash"],
        "step": state.step,
        "metrics": checkpoint.json_safe(row),
        "processes": run.dist.world_size,
    }
    run.task.export(run.model, run.out / "last.pt", info)
    if t["best_metric"] not in row:
        raise ConfigError(
            f"train.best_metric {t['best_metric']!r} is not a metrics column; available: {', '.join(row)}"
        )
    value, best = float(row[t["best_metric"]]), state.best
    sign = 1.0 if t["best_mode"] == "min" else -1.0
    if best is None or (np.isfinite(value) and (not np.isfinite(best) or sign * value < sign * best)):
        state.best = value
        run.task.export(run.model, run.out / "best.pt", info)
    _write_metrics(state.rows, run.out)
    checkpoint.save_resume(run.out / "resume.pt", run.identity, vars(state), **run.stateful)


def _write_metrics(rows: list, out: Path) -> None:
    df = pd.DataFrame(rows)
    with atomic_path(out / "metrics.csv", overwrite=True) as tmp:
        df.to_csv(tmp, index=False)
    with atomic_path(out / "metrics.parquet", overwrite=True) as tmp:
        df.to_parquet(tmp, index=False)


def _time_is_up(t: dict, state: _State) -> bool:
    limit = float(t["time_limit_s"])
    if limit > 0 and state.train_s > limit:
        logger.info(
            "time limit %.0f s reached after step %d (%.0f s of training)", limit, state.step, state.train_s
        )
        return True
    return False


def _log_to(path: Path) -> logging.Handler:
    h = logging.FileHandler(path)
    h.setFormatter(logging.Formatter("%(asctime)s %(levelname).1s %(name)s: %(message)s"))
    root = logging.getLogger("forestbench")
    root.addHandler(h)
    if root.getEffectiveLevel() > logging.INFO:
        root.setLevel(logging.INFO)
    return h
