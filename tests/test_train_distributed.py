"""Multi-process training (torchrun, gloo on CPU): 2 processes sharing each global batch follow the
single-process run, resume included; rank 0 alone writes the files."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from forestbench.core.errors import ConfigError
from forestbench.train.ddp import Dist, DistributedBatchSampler

REPO = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _torchrun(args: list[str], nproc: int = 2, timeout: float = 180) -> str:
    """``torchrun --nproc-per-node nproc -m forestbench ARGS`` on 127.0.0.1; its output. The process group
    it started is killed if it overruns."""
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc-per-node",
        str(nproc),
        "--nnodes",
        "1",
        "--master-addr",
        "127.0.0.1",
        "--master-port",
        str(_free_port()),
        "-m",
        "forestbench",
        *args,
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    if Path("/sys/class/net/lo").exists():
        env["GLOO_SOCKET_IFNAME"] = "lo"  # gloo's connections between the processes stay on loopback
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
        cwd=REPO,
        start_new_session=True,
    )
    try:
        out, _ = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            _stop(proc)
    assert proc.returncode == 0, out[-4000:]
    return out


def _descendants(pid: int) -> list[int]:
    """The processes below ``pid`` (Linux /proc; empty elsewhere)."""
    found, todo = [], [pid]
    while todo:
        for task in Path(f"/proc/{todo.pop()}/task").glob("*"):
            try:
                kids = [int(k) for k in (task / "children").read_text().split()]
            except OSError:
                continue
            found += kids
            todo += kids
    return found


def _stop(proc: subprocess.Popen, grace: float = 10) -> None:
    """Stop an overrunning torchrun: SIGTERM first (it stops its workers), then SIGKILL to its session
    and, by pid, to every process it started (its workers lead sessions of their own)."""
    workers = _descendants(proc.pid)
    proc.terminate()
    try:
        proc.wait(timeout=grace)
    except subprocess.TimeoutExpired:
        pass
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)
    for pid in workers:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    proc.wait()


# -- the sampler --------------------------------------------------------------------------------
def test_sampler_shares_are_the_single_process_batches():
    one = DistributedBatchSampler(22, 8, seed=3)
    ranks = [DistributedBatchSampler(22, 8, seed=3, dist=Dist(r, 2)) for r in range(2)]
    order = np.random.default_rng([3, 5]).permutation(22)
    single = one.epoch(5)
    assert [list(b) for b, _ in single] == [list(order[:8]), list(order[8:16]), list(order[16:])]
    assert [n for _, n in single] == [8, 8, 6]
    shares = [r.epoch(5) for r in ranks]
    for s, (batch, n) in enumerate(single):
        (b0, n0), (b1, n1) = shares[0][s], shares[1][s]
        assert n0 == n1 == n and len(b0) == len(b1)
        assert sorted([*b0, *b1]) == sorted(batch)  # the same global batch, split in two equal shares
    # a last batch of 5 over 2 processes is cut to 4; one of 1 is dropped
    assert DistributedBatchSampler(21, 8, 0, Dist(0, 2)).epoch(0)[-1][1] == 4
    assert len(DistributedBatchSampler(17, 8, 0, Dist(1, 2))) == 2
    assert len(DistributedBatchSampler(100, 8, 0, Dist(1, 2), max_steps=3)) == 3
    with pytest.raises(ConfigError, match="divisible by the number of processes"):
        DistributedBatchSampler(22, 7, 0, Dist(0, 2))


def test_device_per_process():
    assert Dist(1, 2, local_rank=1).device("cuda") == "cuda:1"
    assert Dist(1, 2, local_rank=1).device("cpu") == "cpu"
    assert Dist().device("cuda:3") == "cuda:3"  # single-process: as given
    with pytest.raises(ConfigError, match="CUDA_VISIBLE_DEVICES"):
        Dist(0, 2).device("cuda:0")


# -- ForestVO -------------------------------------------------------------------------------------
VO_SETS = [
    "train.batch_size=8",
    "train.eval_every=1",
    "train.progress=false",
    "train.num_threads=1",
    "data.synthetic.n_train=64",
    "data.synthetic.n_val=16",
    "data.synthetic.min_points=24",
    "data.synthetic.max_points=48",
    "model.d_model=32",
    "model.ff_dim=64",
]


def _vo_args(out: Path, steps: int, *extra: str) -> list[str]:
    args = [
        "train",
        "forestvo",
        "--config",
        str(REPO / "configs" / "train" / "forestvo_tiny.toml"),
        "--out",
        str(out),
    ]
    for s in [*VO_SETS, f"train.steps={steps}"]:
        args += ["--set", s]
    return args + list(extra)


def _history(out: Path) -> list[dict]:
    import pandas as pd

    return pd.read_csv(out / "metrics.csv").to_dict(orient="records")


def test_forestvo_two_processes_follow_single_process_and_resume(tmp_path):
    from forestbench.baselines.weights import safe_torch_load
    from forestbench.cli import main as cli

    torch.set_num_threads(1)
    assert cli(_vo_args(tmp_path / "single", 4)) == 0
    _torchrun(_vo_args(tmp_path / "ddp", 2))
    _torchrun(_vo_args(tmp_path / "ddp", 4, "--resume"))
    ref, got = _history(tmp_path / "single"), _history(tmp_path / "ddp")
    assert [r["step"] for r in got] == [1, 2, 3, 4]  # one writer: rank 0 logged each step once
    for key in ("train_total", "val_loss", "val_t_err_m", "val_R_err_deg"):
        np.testing.assert_allclose([r[key] for r in got], [r[key] for r in ref], rtol=1e-4, err_msg=key)
    # (the weights themselves are not compared: attention key biases get only rounding noise as
    # gradient, which Adam scales to steps of size lr, so they differ while every output agrees)
    ck = safe_torch_load(tmp_path / "ddp" / "last.pt")
    assert ck["train"]["step"] == 4 and ck["train"]["processes"] == 2


# -- ForestGlue -----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    from forestbench.loaders.synthetic import generate

    root = tmp_path_factory.mktemp("synth")
    generate(root, sequences=2, frames=4, width=320, height=240, progress=False)
    return sorted(root.rglob("image_left"))[0]  # P000 trains; P001 validates (_fg_args)


def _fg_args(out: Path, frames: Path, epochs: int, *extra: str) -> list[str]:
    sets = [
        f"data.images={frames}",
        "data.n_train=8",
        "data.n_val=4",
        f"data.val_images={frames.parent.with_name('P001') / 'image_left'}",
        "data.homography.patch_wh=[160,120]",
        f"train.epochs={epochs}",
        "train.batch_size=4",
        "train.max_steps_per_epoch=2",
        "train.progress=false",
        "train.num_threads=1",
        "extractor.name=superpoint",
        "extractor.weights=random",
        "extractor.max_keypoints=32",
        "extractor.nms_radius=3",
        "lightglue.input_dim=256",
        "lightglue.descriptor_dim=32",
        "lightglue.n_layers=2",
        "lightglue.num_heads=2",
    ]
    args = [
        "train",
        "forestglue",
        "--config",
        str(REPO / "configs" / "train" / "forestglue_tiny.toml"),
        "--out",
        str(out),
    ]
    for s in sets:
        args += ["--set", s]
    return args + list(extra)


def test_forestglue_two_processes_follow_single_process_and_resume(tmp_path, frames):
    import pandas as pd

    from forestbench.baselines.weights import safe_torch_load
    from forestbench.cli import main as cli

    torch.set_num_threads(1)
    assert cli(_fg_args(tmp_path / "single", frames, 2)) == 0
    _torchrun(_fg_args(tmp_path / "ddp", frames, 1))
    _torchrun(_fg_args(tmp_path / "ddp", frames, 2, "--resume"))
    ref, got = (pd.read_csv(tmp_path / d / "metrics.csv") for d in ("single", "ddp"))
    assert got["epoch"].tolist() == [0, 1]
    for key in ("train_total", "train_nll", "train_conf", "val_loss", "val_precision", "val_recall"):
        np.testing.assert_allclose(got[key], ref[key], rtol=1e-4, atol=1e-6, err_msg=key)
    ck = safe_torch_load(tmp_path / "ddp" / "last.pt")
    assert ck["train"]["epoch"] == 1 and ck["train"]["processes"] == 2
    assert not any(".tmp" in p.name for p in (tmp_path / "ddp").iterdir())


@pytest.mark.skipif(
    not (Path("/proc/self/task").exists() and hasattr(os, "pidfd_open")),
    reason="reads /proc, waits on a pidfd",
)
def test_an_overrunning_launcher_is_stopped_with_the_workers_it_started_in_their_own_sessions():
    """_torchrun's clean-up: a launcher that ignores SIGTERM and whose worker leads a session of its
    own (as torchrun's workers do) leaves no process behind."""
    import select

    worker = "import time; time.sleep(60)"
    launcher = (
        "import signal, subprocess, sys, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
        f"subprocess.Popen([sys.executable, '-c', {worker!r}], start_new_session=True); "
        "print('up', flush=True); "
        "time.sleep(60)"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", launcher], stdout=subprocess.PIPE, text=True, start_new_session=True
    )
    assert proc.stdout.readline().strip() == "up"
    (pid,) = _descendants(proc.pid)
    pidfd = os.pidfd_open(pid)
    try:
        _stop(proc, grace=0.5)
        exited, _, _ = select.select([pidfd], [], [], 30)  # readable once the worker has exited
    finally:
        os.close(pidfd)
    assert exited, f"worker {pid} still running 30 s after the launcher was stopped"
    assert proc.returncode is not None
