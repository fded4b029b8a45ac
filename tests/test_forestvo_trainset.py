"""ForestVO training-set builder (HDF5, resumable, config-hashed) and training from trajectories."""

from __future__ import annotations

import numpy as np
import pytest

from forestbench.core.conventions import inv_T
from forestbench.core.errors import CacheExistsError
from forestbench.train.forestvo import config as vo_config
from forestbench.train.forestvo import trainset as trainer


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory):
    synthetic = pytest.importorskip(
        "forestbench.loaders.synthetic", reason="synthetic forest generator missing"
    )
    root = tmp_path_factory.mktemp("forest")
    synthetic.generate(root, sequences=2, frames=5, width=160, height=120, seed=1, progress=False)
    return root


class _Counting:
    """Wraps a registry matcher and counts extract() calls."""

    def __init__(self, inner):
        self.inner, self.kind, self.n_extract = inner, inner.kind, 0

    def extract(self, view):
        self.n_extract += 1
        return self.inner.extract(view)

    def match(self, f0, f1):
        return self.inner.match(f0, f1)


def test_build_trainset_targets_resume_and_refusal(synth_root, tmp_path):
    pytest.importorskip("forestbench.baselines.sift", reason="sift-nn baseline missing")
    from forestbench.baselines import get_baseline
    from forestbench.loaders.tartanair import find_trajectories, read_trajectory

    dirs = find_trajectories(synth_root)
    assert len(dirs) == 2
    net = _Counting(get_baseline("sift-nn", max_keypoints=256))
    path = trainer.build_trainset(
        dirs,
        matcher="sift-nn",
        matcher_conf={"max_keypoints": 256},
        cache_dir=tmp_path,
        matcher_obj=net,
        progress=False,
    )
    assert net.n_extract == 10  # 2 trajectories x 5 frames: every frame extracted once
    assert path.name.startswith("vo_trainset-")
    trajs = trainer.read_trainset(path)
    assert len(trajs) == 2
    for t, d in zip(trajs, dirs):
        T = read_trajectory(d).T_c2w_ned
        assert len(t["coords"]) == 4 and all(c.shape[1] == 4 and c.dtype == np.float32 for c in t["coords"])
        for i in range(4):
            assert np.allclose(t["T_rel"][i], inv_T(T[i]) @ T[i + 1])
        assert sum(len(c) for c in t["coords"]) > 20
    # Resuming a finished build matches nothing again.
    net2 = _Counting(get_baseline("sift-nn", max_keypoints=256))
    assert (
        trainer.build_trainset(
            dirs,
            matcher="sift-nn",
            matcher_conf={"max_keypoints": 256},
            cache_dir=tmp_path,
            matcher_obj=net2,
            progress=False,
        )
        == path
    )
    assert net2.n_extract == 0
    # The same file name with another config is refused.
    with pytest.raises(CacheExistsError, match="another config"):
        trainer.build_trainset(dirs[:1], path, matcher="sift-nn", progress=False)


def test_train_cli_from_trajectories(synth_root, tmp_path, capsys, restore_process):
    pytest.importorskip("forestbench.baselines.sift", reason="sift-nn baseline missing")
    import torch

    torch.set_num_threads(1)
    from forestbench.cli import main

    cfg = tmp_path / "c.toml"
    cfg.write_text(f"""
[model]
d_model = 16
num_heads = 2
num_layers = 1
ff_dim = 32
coord_norm = "image"
image_size_wh = [160, 120]
[data]
source = "trajectories"
roots = ["{synth_root}"]
matcher = "sift-nn"
max_matches = 32
[data.matcher_conf]
max_keypoints = 128
[train]
steps = 3
batch_size = 4
eval_every = 3
progress = false
""")
    argv = [
        "train",
        "forestvo",
        "--config",
        str(cfg),
        "--out",
        str(tmp_path / "run"),
        "--set",
        "train.seed=2",
    ]
    rc = main([*argv, "--threads", "1", "--no-progress"])  # a long command's flags
    assert rc == 0
    out = capsys.readouterr().out
    assert "constant_motion_t_err_m=" in out and "val_t_err_m=" in out
    assert (tmp_path / "run" / "last.pt").is_file()
    assert list((tmp_path / "run" / "cache").glob("vo_trainset-*.h5"))


def test_read_only_datasets_are_what_rank_zero_built(synth_root, tmp_path):
    """Under torchrun rank 0 builds the trainset and the other ranks read it (build=False): the same
    samples, and reading writes nothing and refuses nothing."""
    pytest.importorskip("forestbench.baselines.sift", reason="sift-nn baseline missing")
    conf = vo_config.load_config(
        overrides={
            "data": {
                "source": "trajectories",
                "roots": [str(synth_root)],
                "matcher": "sift-nn",
                "matcher_conf": {"max_keypoints": 128},
            }
        }
    )
    built = trainer.make_datasets(conf, tmp_path, progress=False)
    cache = sorted((tmp_path / "cache").glob("vo_trainset-*.h5"))
    assert len(cache) == 1
    stamp = cache[0].stat().st_mtime_ns
    read = trainer.make_datasets(conf, tmp_path, progress=False, build=False)
    assert cache[0].stat().st_mtime_ns == stamp
    for a, b in zip(built, read):
        assert len(a) == len(b) and a
        for (ca, Ta), (cb, Tb) in zip(a, b):
            np.testing.assert_array_equal(ca, cb)
            np.testing.assert_array_equal(Ta, Tb)


def test_the_paper_recipe_excludes_the_vo_protocol_by_name():
    from pathlib import Path

    from forestbench.core.errors import ConfigError
    from forestbench.protocols import get_protocol

    conf = vo_config.load_config(Path(__file__).resolve().parents[1] / "configs/train/forestvo_paper.toml")
    d = conf["data"]
    assert d["exclude_protocols"] == ["tartanair-forest-vo"] and d["exclude_scenes"] == []
    tests = list(get_protocol("tartanair-forest-vo").trajectories)
    assert len(tests) == 6
    for t in tests:
        env, level, traj = t.split("/")
        assert trainer._excluded(Path("/data/tartanair") / t, d)
        # the download nests ENV/ENV/ and writes the level in lower case
        assert trainer._excluded(Path("/data/tartanair") / env / env / level.lower() / traj, d)
    for t in ("gascola/Easy/P001", "seasonsforest/Hard/P001", "seasonsforest_winter/Easy/P008", "P008"):
        assert not trainer._excluded(Path("/data/tartanair") / t, d), t
    assert not trainer._excluded(Path("/data/tartanair/gascola/Easy/P008"), {**d, "exclude_protocols": []})
    with pytest.raises(ConfigError, match="tartanair-forest-vo"):
        vo_config.load_config(None, {"data": {"exclude_protocols": ["tartanair-forest-v0"]}})
