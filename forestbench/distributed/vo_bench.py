"""`forestbench vo bench --engine ray`: one Ray task per (method, sequence) trajectory.

The driver renders the matrix's synthetic sequences and checks every method's checkpoint as the
serial bench does (a missing one is an error naming its train command), then submits a task for
every trajectory that is not on disk yet; each task writes its own trajectory and timing files
(OUT/vo/<run_id>/<sequence>.txt). The serial :func:`forestbench.vo.run_bench` then finds every
trajectory done, evaluates them, draws the plots
and writes the tables, so the two engines give the same per_sequence rows (fps aside) and share
the trajectories. A task that fails is handled by that serial pass: an optional method is skipped
with its message, any other error stops the bench.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

from forestbench.core.errors import ForestbenchError

from .. import vo
from ..run import set_threads
from ..vo import read_sequence, run_sequence, write_run
from .engine import EngineOptions, _cause, _validate, connected
from .tasks import check_visible, node_label

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrajectorySpec:
    """One VO task: run ``method`` over the sequence at ``seq_dir`` into ``est_path``."""

    seq_dir: str
    max_frames: int | None
    method: str
    matcher: str
    matcher_conf: dict
    checkpoint: str | None
    ransac_th_px: float
    device: str
    est_path: str
    threads: int = 1
    camera: str = "left"


def vo_trajectory(spec: TrajectorySpec) -> dict:
    """Worker side: compute and write one trajectory with its timings."""
    check_visible({"sequence": spec.seq_dir, "results folder": str(Path(spec.est_path).parents[2])})
    set_threads(spec.threads)
    seq = read_sequence(spec.seq_dir, spec.camera, max_frames=spec.max_frames)
    T, timings = run_sequence(
        seq,
        spec.method,
        spec.matcher,
        spec.matcher_conf,
        spec.checkpoint,
        spec.ransac_th_px,
        spec.device,
        progress=False,
    )
    write_run(spec.est_path, T, timings, seq)
    return {"est_path": spec.est_path, "node": node_label(), "frames": len(seq)}


def trajectory_specs(
    matrix_path, out_dir: Path, overwrite: bool, device: str | None, threads: int, weights_dir=None
) -> list:
    """The specs of every (method, sequence) trajectory missing under ``out_dir`` (all with overwrite)."""
    mx = vo.load_matrix(matrix_path)
    bench, base = mx["bench"], mx["path"].parent
    device = device or bench["device"]
    seqs = vo.bench.prepare_sequences(mx, out_dir)
    specs = []
    for entry in mx["method"]:
        if entry["method"] == "files":
            continue  # nothing to compute: the serial pass scores its files
        try:
            mp = vo.bench.plan_method(entry, bench, out_dir, weights_dir, base)
            ckpt = vo.bench.method_checkpoint(entry, base)
        except (ForestbenchError, ImportError):
            continue  # the serial pass reports it (or skips an optional method)
        for seq_entry, seq_dir in seqs:
            est = mp.est_path(seq_entry["name"])
            if not overwrite and est.exists() and vo.timing_path_for(est).exists():
                continue
            specs.append(
                TrajectorySpec(
                    str(seq_dir),
                    bench["max_frames"] or None,
                    entry["method"],
                    mp.matcher,
                    mp.matcher_conf,
                    ckpt,
                    mp.ransac_th_px,
                    device,
                    str(est),
                    threads,
                    seq_entry.get("camera", "left"),
                )
            )
    return specs


def run_bench_ray(
    matrix_path,
    out_dir,
    *,
    overwrite: bool = False,
    device: str | None = None,
    weights_dir=None,
    progress: bool = False,
    options: EngineOptions | None = None,
) -> dict:
    """:func:`forestbench.vo.run_bench` with its trajectories computed as Ray tasks; returns its result
    with ``"tasks"`` (one dict per finished task) and ``"startup_s"`` added."""
    opts = options or EngineOptions()
    _validate(opts)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)  # the folder every task checks that it sees
    specs = trajectory_specs(matrix_path, out_dir, overwrite, device, opts.cpus_per_task, weights_dir)
    finished = []
    t0 = time.perf_counter()
    with connected(opts) as ray:
        startup_s = time.perf_counter() - t0
        task = ray.remote(vo_trajectory).options(
            num_cpus=opts.cpus_per_task,
            num_gpus=opts.gpus_per_task,
            max_retries=opts.max_retries,
            retry_exceptions=False,
        )
        refs = {task.remote(s): s for s in specs}
        while refs:
            ready, _ = ray.wait(list(refs), num_returns=1)
            spec = refs.pop(ready[0])
            try:
                finished.append(ray.get(ready[0]))
            except Exception as exc:  # noqa: BLE001 - the serial pass below reports it
                log.warning(
                    "trajectory %s failed on the cluster (%s); the serial pass handles it",
                    spec.est_path,
                    _cause(exc),
                )
    res = vo.run_bench(
        matrix_path, out_dir, overwrite=False, device=device, weights_dir=weights_dir, progress=progress
    )
    return {**res, "tasks": finished, "startup_s": startup_s}
