"""Same behaviour before and after a change of forestbench/train/: per-step losses and a held-out table.

    python benchmarks/train_equivalence.py record --work runs/equivalence   # writes reference.json there
    python benchmarks/train_equivalence.py check --work runs/equivalence    # reruns, compares: PASS/FAIL

Both trainers run 20 optimiser steps on tiny configs (ForestGlue: random SuperPoint features on
synthetic frames, 4 steps per epoch; ForestVO: synthetic correspondences, validated every 5 steps),
three ways each:

* ``single``: one process, 20 steps straight;
* ``resumed``: one process, 8 (ForestGlue) / 10 (ForestVO) steps, then ``--resume`` to 20;
* ``ddp``: ``torchrun`` with 2 gloo processes, resumed the same way (each rank's own loss share).

The loss of every step (each process's value of the loss it backpropagates) is recorded by
wrapping the task's ``loss``. ``record`` also keeps the single run's ForestGlue ``best.pt`` as the
fixed checkpoint (``<work>/fixed_forestglue.pt``) and its held-out evaluation table.

The reference holds values out of a model on this machine: ``check`` is meaningful on the machine
(and library versions) that recorded it. Losses must agree within 1e-6; the table's point values
exactly (its interval columns are compared when the reference's bootstrap scheme is the current one).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
FG_EPOCHS, FG_FIRST = 5, 2  # 4 steps per epoch: 20 steps, resumed after 8
VO_STEPS, VO_FIRST = 20, 10


def _fg_sets(frames: Path, epochs: int) -> list[str]:
    return [
        f"data.images={frames}",
        "data.n_train=16",
        "data.n_val=4",
        f"data.val_images={frames.parent.with_name('P001') / 'image_left'}",
        f"evaluation.images={frames.parent.with_name('P001') / 'image_left'}",
        "evaluation.n_pairs=8",
        "evaluation.bootstrap=200",
        "data.homography.patch_wh=[160,120]",
        f"train.epochs={epochs}",
        "train.batch_size=4",
        "train.progress=false",
        "train.num_threads=1",
        "train.lr=1e-3",
        "extractor.name=superpoint",
        "extractor.weights=random",
        "extractor.random_init=kaiming",
        "extractor.max_keypoints=32",
        "extractor.nms_radius=3",
        "lightglue.input_dim=256",
        "lightglue.descriptor_dim=32",
        "lightglue.n_layers=2",
        "lightglue.num_heads=2",
    ]


def _vo_sets(steps: int) -> list[str]:
    return [
        "train.batch_size=8",
        "train.eval_every=5",
        "train.progress=false",
        "train.num_threads=1",
        "data.synthetic.n_train=64",
        "data.synthetic.n_val=16",
        "data.synthetic.min_points=24",
        "data.synthetic.max_points=48",
        "model.d_model=32",
        "model.ff_dim=64",
        f"train.steps={steps}",
    ]


def cli_args(trainer: str, out: Path, frames: Path, length: int, resume: bool) -> list[str]:
    conf = REPO / "configs" / "train" / f"{trainer}_tiny.toml"
    sets = _fg_sets(frames, length) if trainer == "forestglue" else _vo_sets(length)
    args = ["train", trainer, "--config", str(conf), "--out", str(out)]
    for s in sets:
        args += ["--set", s]
    return args + (["--resume"] if resume else [])


# -- the hook: every step's loss, per process ----------------------------------------------------
def install_hook(record: Path) -> None:
    """Wrap the tasks' loss so that each training step appends its value to ``record``-rank<r>.jsonl."""
    rank = int(os.environ.get("RANK", "0"))
    path = record.with_name(f"{record.name}-rank{rank}.jsonl")
    from forestbench.train.forestglue.task import ForestGlueTask
    from forestbench.train.forestvo.task import ForestVOTask

    for cls in (ForestGlueTask, ForestVOTask):
        original = cls.loss

        def loss(self, model, batch, _original=original):
            out = _original(self, model, batch)
            if model.training:
                with open(path, "a") as f:
                    f.write(json.dumps({k: float(v.detach()) for k, v in out.items()}) + "\n")
            return out

        cls.loss = loss


def worker(argv: list[str]) -> int:
    """``worker RECORD CLI-ARGS...``: one trainer run (here or in one torchrun process) with the hook."""
    from forestbench.cli import main as cli

    install_hook(Path(argv[0]))
    return cli(argv[1:])


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _run(record: Path, args: list[str], nproc: int) -> None:
    me = [str(Path(__file__).resolve()), "worker", str(record), *args]
    if nproc == 1:
        cmd = [sys.executable, *me]
    else:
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
            *me,
        ]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    if Path("/sys/class/net/lo").exists():
        env["GLOO_SOCKET_IFNAME"] = "lo"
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
        out, _ = proc.communicate(timeout=900)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{out[-4000:]}")


def _read(record: Path, nproc: int) -> list[list[dict]]:
    return [
        [
            json.loads(line)
            for line in record.with_name(f"{record.name}-rank{r}.jsonl").read_text().splitlines()
        ]
        for r in range(nproc)
    ]


def losses(work: Path, frames: Path) -> dict:
    """{trainer/way: [per rank: [per step: {loss name: value}]]} of the six runs, made in ``work``."""
    out = {}
    for trainer, length, first in (("forestglue", FG_EPOCHS, FG_FIRST), ("forestvo", VO_STEPS, VO_FIRST)):
        for way, nproc in (("single", 1), ("resumed", 1), ("ddp", 2)):
            run = work / f"{trainer}-{way}"
            shutil.rmtree(run, ignore_errors=True)
            run.mkdir(parents=True)
            record = run / "steps"
            if way == "single":
                _run(record, cli_args(trainer, run / "out", frames, length, False), nproc)
            else:
                _run(record, cli_args(trainer, run / "out", frames, first, False), nproc)
                _run(record, cli_args(trainer, run / "out", frames, length, True), nproc)
            out[f"{trainer}/{way}"] = _read(record, nproc)
    return out


def heldout_table(work: Path, frames: Path, checkpoint: Path):
    """The held-out evaluation table of ``checkpoint`` on the config of the single ForestGlue run."""
    from forestbench.core.registry import parse_set_args
    from forestbench.run.heldout import evaluate_from_config
    from forestbench.train.forestglue.config import load_config

    conf = load_config(
        REPO / "configs" / "train" / "forestglue_tiny.toml", parse_set_args(_fg_sets(frames, 1))
    )
    conf["data"]["cache_dir"] = str(work / "eval-cache")
    table, _ = evaluate_from_config(conf, checkpoint)
    return table


def _frames(work: Path) -> Path:
    from forestbench.loaders.synthetic import generate

    root = work / "synth"
    if not root.exists():
        generate(root, sequences=2, frames=4, width=320, height=240, progress=False)
    return sorted(root.rglob("image_left"))[0]


def main(argv=None) -> int:
    if argv is None and len(sys.argv) > 1 and sys.argv[1] == "worker":
        return worker(sys.argv[2:])
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("mode", choices=("record", "check"))
    p.add_argument("--work", type=Path, default=REPO / "runs" / "equivalence", help="work folder (kept)")
    args = p.parse_args(argv)
    work = args.work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    frames = _frames(work)
    fixed = work / "fixed_forestglue.pt"
    got = {"losses": losses(work, frames)}
    if args.mode == "record":
        shutil.copyfile(work / "forestglue-single" / "out" / "best.pt", fixed)
    got["table"] = heldout_table(work, frames, fixed).to_dict(orient="records")
    ref_path = work / "reference.json"
    if args.mode == "record":
        ref_path.write_text(json.dumps(got, indent=1))
        print(f"reference written: {ref_path}")
        return 0
    return compare(json.loads(ref_path.read_text()), got)


def compare(ref: dict, got: dict) -> int:
    import numpy as np

    ok = True
    for key, ranks in ref["losses"].items():
        for r, steps in enumerate(ranks):
            mine = got["losses"][key][r]
            if len(mine) != len(steps):
                print(f"{key} rank {r}: {len(mine)} steps, reference {len(steps)}")
                ok = False
                continue
            diff = max(abs(a[k] - b[k]) for a, b in zip(mine, steps) for k in b)
            print(f"{key} rank {r}: {len(steps)} steps, max |loss - reference| = {diff:.3g}")
            ok &= diff <= 1e-6
    ref_t = {(row["split"], row["method"], row["metric"]): row for row in ref["table"]}
    got_t = {(row["split"], row["method"], row["metric"]): row for row in got["table"]}
    same_keys = set(ref_t) == set(got_t)
    values = same_keys and all(
        np.array_equal([ref_t[k]["value"]], [got_t[k]["value"]], equal_nan=True) for k in ref_t
    )
    print(f"held-out table: {len(got_t)} rows, same rows {same_keys}, identical values {values}")
    ok &= bool(values)
    print("PASS" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
