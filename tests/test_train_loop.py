"""forestbench.train.loop.fit on a toy task (a linear regression): files, best/last, resume, the time limit,
the learning-rate schedule."""

from __future__ import annotations

import pytest
import torch

from forestbench.baselines.weights import safe_torch_load
from forestbench.core.errors import CacheExistsError, ConfigError
from forestbench.train import checkpoint, config, loop


class Line(loop.Task):
    """y = 3 x + 1 from 4 fixed batches, drawn in turn; ``prepare_s`` / ``step_s`` advance ``clock`` (the
    loop's, conftest.TrainingClock) to test what the training time counts."""

    name = "line"

    def __init__(self, conf, *, prepare_s=0.0, step_s=0.0, clock=None, val=None):
        super().__init__(conf)
        self.prepare_s, self.step_s, self.clock, self.val = prepare_s, step_s, clock, val

    def build(self, dist):
        torch.manual_seed(int(self.conf["train"]["seed"]))
        return torch.nn.Linear(1, 1)

    def prepare(self, out):
        if self.prepare_s:
            self.clock.advance(self.prepare_s)
        g = torch.Generator().manual_seed(0)
        self.x = torch.rand(4, 8, 1, generator=g)

    def batches(self, step):
        while True:
            if self.step_s:
                self.clock.advance(self.step_s)
            yield self.x[step % 4]
            step += 1

    def loss(self, model, x):
        return {"total": ((model(x) - (3 * x + 1)) ** 2).mean()}

    def validate(self, model):
        with torch.no_grad():
            mse = float(self.loss(model, self.x[0])["total"])
        return {"val_loss": mse if self.val is None else self.val.pop(0)}

    def export(self, model, path, info):
        checkpoint.save(path, {"format": self.name, "model": model.state_dict(), "train": info})


def _conf(**train):
    return config.load(
        {"train": {**loop.default_conf, **loop.steps_conf}},
        None,
        {"train": {"progress": False, "lr": 0.1, "steps": 12, "eval_every": 4, **train}},
    )


def test_fit_writes_the_files_and_keeps_the_best(tmp_path):
    res = loop.fit(Line(_conf(), val=[2.0, 1.0, 1.5]), _conf(), tmp_path / "run")
    for name in (
        "config.json",
        "train.log",
        "metrics.csv",
        "metrics.parquet",
        "last.pt",
        "best.pt",
        "resume.pt",
    ):
        assert (tmp_path / "run" / name).is_file(), name
    m = res["metrics"]
    assert m["step"].tolist() == [4, 8, 12]
    assert m["train_total"].iloc[-1] < m["train_total"].iloc[0]
    assert res["best_value"] == 1.0
    assert safe_torch_load(tmp_path / "run" / "best.pt")["train"]["step"] == 8  # the best, not the last
    assert safe_torch_load(tmp_path / "run" / "last.pt")["train"]["step"] == 12
    assert not [p for p in (tmp_path / "run").iterdir() if ".tmp" in p.name]


def test_resume_continues_exactly_and_refuses_another_config(tmp_path):
    """6 steps, stop, resume to 11 == 11 steps in one go (a warm-up and a validation after the odd last
    step included): the schedule's state is in resume.pt, and an interval ends at a multiple of eval_every."""
    kw = dict(steps=11, warmup_steps=5)
    full = loop.fit(Line(_conf(**kw)), _conf(**kw), tmp_path / "full")
    assert full["metrics"]["step"].tolist() == [4, 8, 11]
    loop.fit(Line(_conf(**{**kw, "steps": 6})), _conf(**{**kw, "steps": 6}), tmp_path / "split")
    with pytest.raises(CacheExistsError, match="--resume"):
        loop.fit(Line(_conf(**kw)), _conf(**kw), tmp_path / "split")
    with pytest.raises(ConfigError, match=r"changed: train.lr"):
        loop.fit(Line(_conf(**kw, lr=0.2)), _conf(**kw, lr=0.2), tmp_path / "split", resume=True)
    with pytest.raises(ConfigError, match="give one of them"):
        loop.fit(Line(_conf()), _conf(), tmp_path / "split", resume=True, overwrite=True)
    resumed = loop.fit(Line(_conf(**kw)), _conf(**kw), tmp_path / "split", resume=True)
    assert resumed["metrics"]["step"].tolist() == [4, 6, 8, 11]
    # the same validations (train means differ only over the interval the stop cut: 4-6 and 6-8)
    cols = ["step", "lr", "val_loss"]
    same = resumed["metrics"].iloc[[0, 2, 3]].reset_index(drop=True)
    assert same[cols].equals(full["metrics"][cols])
    assert same["train_total"].iloc[-1] == full["metrics"]["train_total"].iloc[-1]
    a, b = (safe_torch_load(tmp_path / d / "last.pt")["model"] for d in ("full", "split"))
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_time_limit_counts_training_only(tmp_path, training_clock):
    """A slow data preparation (feature extraction) does not count: with 2000 s of preparation and a
    1500 s limit every step still trains; slow steps stop the run after the validation that crosses it.
    The seconds are the clock's (added by the task, not slept), the real ones add a few at most."""
    conf = _conf(time_limit_s=1500)
    res = loop.fit(Line(conf, prepare_s=2000, clock=training_clock), conf, tmp_path / "slow_prepare")
    assert res["metrics"]["step"].tolist() == [4, 8, 12]
    assert res["metrics"]["time_s"].iloc[-1] < 1000  # the training clock, without the preparation
    conf = _conf(time_limit_s=300)
    res = loop.fit(Line(conf, step_s=100, clock=training_clock), conf, tmp_path / "slow_steps")
    assert res["metrics"]["step"].tolist() == [4]  # 400 s per interval
    assert res["metrics"]["time_s"].iloc[0] >= 400


def test_every_step_trains_at_its_scheduled_lr(tmp_path, monkeypatch):
    """The optimiser's lr at each step is train.lr x the schedule's factor of that step (torch's LambdaLR),
    seen by the task as each batch is drawn."""
    seen = []

    class Recording(Line):
        def batches(self, step):
            for x in super().batches(step):  # drawn just before its step
                seen.append(self.opt.param_groups[0]["lr"])
                yield x

    task = Recording(_conf(steps=7, warmup_steps=4, lr=0.1))
    real_adam = torch.optim.Adam

    def adam(params, **kw):
        task.opt = real_adam(params, **kw)
        return task.opt

    monkeypatch.setattr(torch.optim, "Adam", adam)  # the loop's optimiser, seen by the task
    res = loop.fit(task, task.conf, tmp_path / "run")
    assert seen == pytest.approx([0.025, 0.05, 0.075, 0.1, 0.1, 0.1, 0.1])
    assert res["metrics"]["lr"].tolist() == pytest.approx([0.1, 0.1])  # the lr of each interval's last step
    assert [loop.warmup(0)(s) for s in range(3)] == [1.0, 1.0, 1.0]
    with pytest.raises(ConfigError, match="eval_every >= 1"):
        loop.step_schedule(_conf(eval_every=0)["train"])


def test_an_old_resume_file_is_refused_with_the_way_out(tmp_path):
    loop.fit(Line(_conf(steps=4)), _conf(steps=4), tmp_path / "run")
    st = safe_torch_load(tmp_path / "run" / "resume.pt")
    del st["version"]
    checkpoint.save(tmp_path / "run" / "resume.pt", st)
    with pytest.raises(ConfigError, match="--overwrite"):
        loop.fit(Line(_conf(steps=8)), _conf(steps=8), tmp_path / "run", resume=True)


def test_atomic_path_writes_files_and_folders_whole(tmp_path):
    """The one atomic-write helper (checkpoints, tables, feature caches, rendered trajectories): nothing
    appears before the block succeeds, a failed block leaves the old target, a folder replaces a folder."""
    from forestbench.core.cache import atomic_path

    target = tmp_path / "f.txt"
    with atomic_path(target) as tmp:
        tmp.write_text("one")
        assert not target.exists() and tmp.name.startswith(".")  # a killed write leaves no visible file
    with pytest.raises(CacheExistsError):
        with atomic_path(target):
            pass
    with pytest.raises(RuntimeError):
        with atomic_path(target, overwrite=True) as tmp:
            tmp.write_text("two")
            raise RuntimeError("interrupted")
    assert target.read_text() == "one" and sorted(p.name for p in tmp_path.iterdir()) == ["f.txt"]
    folder = tmp_path / "P000"
    for text in ("old", "new"):
        with atomic_path(folder, overwrite=True) as tmp:
            tmp.mkdir()
            (tmp / "frame.txt").write_text(text)
    assert (folder / "frame.txt").read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["P000", "f.txt"]  # the old folder is gone
