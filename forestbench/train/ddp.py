"""Multi-process training under ``torchrun``: process group, rank-0 duties, and the batch sampler.

``torchrun --nproc-per-node N -m forestbench train ...`` starts N copies of the trainer with
``RANK``, ``LOCAL_RANK`` and ``WORLD_SIZE`` in their environment. :func:`init_from_env` joins
them in one process group (gloo on CPU, nccl on CUDA; rank ``r`` of a node uses ``cuda:LOCAL_RANK``);
without those variables (or with ``WORLD_SIZE=1``) training is single-process and nothing here
talks to other processes.

Every rank sees the same global batch as single-process training would
(:class:`DistributedBatchSampler`) and takes its share of it; DistributedDataParallel averages the
gradients, so with losses normalised by the *global* batch size the update equals the
single-process one up to float rounding. Rank 0 alone validates, logs and writes checkpoints.
"""

from __future__ import annotations

import datetime
import gc
import logging
import os
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as tdist
from torch.nn.parallel import DistributedDataParallel

from forestbench.core.errors import ConfigError

logger = logging.getLogger(__name__)

#: How long a rank waits at a collective (rank 0 extracting features or validating) before giving up.
TIMEOUT = datetime.timedelta(hours=2)


@dataclass(frozen=True)
class Dist:
    """This process's place in the (possibly one-process) group."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        """Rank 0: the process that validates, logs and writes files."""
        return self.rank == 0

    @property
    def active(self) -> bool:
        return self.world_size > 1

    def device(self, device: str) -> str:
        """``cuda`` -> ``cuda:LOCAL_RANK`` in a multi-process run; anything else unchanged."""
        if self.active and str(device).startswith("cuda:"):
            raise ConfigError(
                f"device {device!r}: in a multi-process run give 'cuda' (process r of a node then "
                f"uses cuda:LOCAL_RANK; choose GPUs with CUDA_VISIBLE_DEVICES) or 'cpu'"
            )
        if self.active and str(device) == "cuda":
            return f"cuda:{self.local_rank}"
        return str(device)


def init_from_env(device: str) -> Dist:
    """Join the torchrun process group when ``WORLD_SIZE`` > 1 (idempotent); the process's :class:`Dist`."""
    if int(os.environ.get("WORLD_SIZE", "1") or 1) <= 1 or tdist.is_initialized():
        return current()
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    cuda = str(device).startswith("cuda")
    if cuda:
        if not torch.cuda.is_available():
            raise ConfigError("train.device is cuda but no CUDA device is available")
        torch.cuda.set_device(local_rank)
    tdist.init_process_group("nccl" if cuda else "gloo", timeout=TIMEOUT)
    d = current()
    logger.info(
        "process group: rank %d of %d (local rank %d, backend %s)",
        d.rank,
        d.world_size,
        d.local_rank,
        tdist.get_backend(),
    )
    return d


def current() -> Dist:
    """The :class:`Dist` of this process: from the initialised process group, else single-process."""
    if not (tdist.is_available() and tdist.is_initialized()):
        return Dist()
    return Dist(tdist.get_rank(), tdist.get_world_size(), int(os.environ.get("LOCAL_RANK", tdist.get_rank())))


def shutdown(*, finished: bool = True) -> None:
    """Leave the process group if this process joined one.

    After a finished run every rank first drops what still refers to the group (DistributedDataParallel's
    reducer) and meets the others at a barrier, so that no rank tears down its gloo connections while a
    peer still holds them: a rank that left early could make rank 0 abort at exit ("terminate called
    without an active exception") after all its work was written. After an error there is no barrier,
    since the other ranks may never arrive (torchrun stops them).
    """
    if not (tdist.is_available() and tdist.is_initialized()):
        return
    if finished:
        gc.collect()
        tdist.barrier()
    tdist.destroy_process_group()


def barrier(dist: Dist) -> None:
    if dist.active:
        tdist.barrier()


def sum_over_ranks(values, dist: Dist, device: str) -> np.ndarray:
    """Element-wise sum of a float vector over all ranks (the vector itself when single-process)."""
    values = np.asarray(values, np.float64)
    if not dist.active:
        return values
    t = torch.as_tensor(values, dtype=torch.float64, device=device)
    tdist.all_reduce(t)
    return t.cpu().numpy()


def from_main(value, dist: Dist):
    """Rank 0's ``value`` on every rank (a picklable object, e.g. a stop decision)."""
    if not dist.active:
        return value
    box = [value if dist.is_main else None]
    tdist.broadcast_object_list(box, src=0)
    return box[0]


def wrap(module, dist: Dist, device: str, *, find_unused_parameters: bool = False):
    """``module`` in DistributedDataParallel when multi-process; else ``module`` itself."""
    if not dist.active:
        return module
    ids = [int(str(device).split(":")[1])] if str(device).startswith("cuda:") else None
    return DistributedDataParallel(module, device_ids=ids, find_unused_parameters=find_unused_parameters)


class ForwardModule(torch.nn.Module):
    """``fn(module, *args)`` as a module's forward, so that DistributedDataParallel can wrap it.

    DDP synchronises gradients only for a forward that runs through the wrapper; the training
    forwards call the matcher's submodules layer by layer, not its ``forward``.
    """

    def __init__(self, module, fn):
        super().__init__()
        self.module, self.fn = module, fn

    def forward(self, *args):
        return self.fn(self.module, *args)


def check_batch_size(batch_size: int, dist: Dist) -> None:
    if int(batch_size) % dist.world_size:
        raise ConfigError(
            f"train.batch_size = {batch_size} is the global batch; it must be divisible by the number "
            f"of processes ({dist.world_size}) so that every process gets the same share"
        )


class DistributedBatchSampler:
    """Per epoch, the global batches of single-process training, each split across the ranks.

    Epoch ``e`` shuffles the items with ``default_rng([seed, e])`` and cuts the order into batches
    of ``batch_size``; rank ``r`` of ``W`` takes items ``r, r + W, ...`` of each batch. With one
    process this is exactly the single-process order. (torch's DistributedSampler shards the whole
    epoch and pads it by repeating items, which changes the batches; here a batch is the same
    whatever the number of processes.) A last, partial batch is cut to a multiple of ``W`` items
    (dropped if smaller than ``W``) so that every rank takes part in every step.
    """

    def __init__(self, n_items: int, batch_size: int, seed: int, dist: Dist = Dist(), max_steps: int = 0):
        check_batch_size(batch_size, dist)
        self.n, self.bs, self.seed, self.dist = int(n_items), int(batch_size), int(seed), dist
        full, rest = divmod(self.n, self.bs)
        w = dist.world_size
        self._last = rest - rest % w if w > 1 else rest
        steps = full + (self._last > 0)
        self.steps = min(steps, int(max_steps)) if int(max_steps) > 0 else steps

    def __len__(self) -> int:
        return self.steps

    def epoch(self, epoch: int) -> list[tuple[np.ndarray, int]]:
        """[(this rank's item indices, size of the global batch)] for each step of ``epoch``."""
        order = np.random.default_rng([self.seed, int(epoch)]).permutation(self.n)
        out = []
        for s in range(self.steps):
            batch = order[s * self.bs : (s + 1) * self.bs]
            if len(batch) < self.bs:
                batch = batch[: self._last]
            out.append((batch[self.dist.rank :: self.dist.world_size], len(batch)))
        return out
