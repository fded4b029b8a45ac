"""One home for LightGlue (baselines/lightglue.py): the lightglue baselines, the forestglue baseline and
ForestGlue training get the same config, the same v0.1 renaming and the same weights from one
official-layout file (random weights); `train --init official` starts from it. SuperGlue likewise."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from forestbench.baselines import get_baseline
from forestbench.baselines import lightglue as home
from forestbench.baselines.superglue import SuperGlue
from forestbench.baselines.superpoint import SuperPoint
from forestbench.core.errors import ConfigError, WeightsError
from forestbench.core.types import Features

REPO = Path(__file__).resolve().parents[1]
TINY = REPO / "configs" / "train" / "forestglue_tiny.toml"
#: The training config keys that make the tiny recipe's LightGlue the official SuperPoint one.
OFFICIAL_LG = {"input_dim": 256, "descriptor_dim": 256, "n_layers": 9, "num_heads": 4}

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def official_dir(tmp_path_factory):
    """Random weights saved in the official layouts and under the official file names."""
    d = tmp_path_factory.mktemp("weights")
    home.save_random_weights(d / "superpoint_lightglue.pth", "superpoint", seed=3)
    torch.manual_seed(4)
    torch.save(SuperPoint().state_dict(), d / "superpoint_v1.pth")
    torch.save(SuperGlue().state_dict(), d / "superglue_outdoor.pth")
    return d


def _train_conf(weights_dir, matcher="lightglue", **lightglue):
    from forestbench.train.forestglue.config import load_config

    return load_config(
        TINY,
        {
            "train": {
                "init": "official",
                "matcher": matcher,
                "matcher_init": "kornia",
                "weights_dir": str(weights_dir),
            },
            "extractor": {"name": "superpoint", "weights": "random"},
            "lightglue": {**OFFICIAL_LG, **lightglue},
        },
    )


def _training_matcher(weights_dir, matcher="lightglue"):
    from forestbench.train.forestglue.matcher import build_matcher, init_matcher

    conf = _train_conf(weights_dir, matcher)
    model, _ = build_matcher(conf, 256)
    official = {"lightglue": "superpoint_lightglue.pth", "superglue": "superglue_outdoor.pth"}[matcher]
    assert init_matcher(model, conf, weights_dir) == f"official:{official}"
    return model.eval()


def _features(seed: int, n: int = 40) -> Features:
    rng = np.random.default_rng(seed)
    desc = rng.normal(size=(n, 256)).astype(np.float32)
    return Features(
        rng.uniform(0, [150, 110], (n, 2)).astype(np.float32),
        rng.uniform(size=n).astype(np.float32),
        desc / np.linalg.norm(desc, axis=1, keepdims=True),
        (160, 120),
    )


def test_defaults_are_one_config():
    from forestbench.baselines.forestglue import LIGHTGLUE_SUPERPOINT_CONF
    from forestbench.train.forestglue.config import load_config

    assert load_config(None)["lightglue"] == home.default_conf  # the training table's defaults
    assert LIGHTGLUE_SUPERPOINT_CONF == home.official_conf("superpoint") == home.default_conf
    assert home.official_conf("disk")["input_dim"] == 128
    lg = home.SuperPointLightGlue.default_conf
    assert {k: lg[k] for k in ("depth_confidence", "width_confidence", "filter_threshold", "flash")} == {
        k: home.default_conf[k] for k in ("depth_confidence", "width_confidence", "filter_threshold", "flash")
    }


def test_three_users_load_the_same_model_from_one_official_file(official_dir):
    baseline = get_baseline("superpoint-lightglue", weights_dir=official_dir, max_keypoints=64)
    forestglue = get_baseline("forestglue", from_official=True, weights_dir=official_dir, max_keypoints=64)
    trained = _training_matcher(official_dir)
    models = {"superpoint-lightglue": baseline.matcher, "forestglue": forestglue.matcher, "training": trained}
    ref = baseline.matcher.state_dict()
    raw = torch.load(official_dir / "superpoint_lightglue.pth", weights_only=True)
    assert all(torch.equal(ref[home.v01_to_kornia({k: 0}).popitem()[0]], v) for k, v in raw.items())
    for name, m in models.items():
        sd = m.state_dict()
        assert sd.keys() == ref.keys(), name
        assert all(torch.equal(sd[k], ref[k]) for k in ref), name
        for key in (*OFFICIAL_LG, "depth_confidence", "width_confidence", "filter_threshold"):
            assert getattr(m.conf, key) == home.default_conf[key], (name, key)
        assert m.conf.flash is False, name  # flash is honoured on CUDA only
    # the same match call: identical matches and scores from every user's model
    f0 = _features(0)
    f1 = Features(f0.keypoints + 2.0, f0.scores, f0.descriptors, (160, 120))
    out = {name: home.lightglue_match(m, f0, f1) for name, m in models.items()}
    assert len(out["training"]) > 0
    for name, m in out.items():
        np.testing.assert_array_equal(m.idx0, out["superpoint-lightglue"].idx0, err_msg=name)
        np.testing.assert_array_equal(m.scores, out["superpoint-lightglue"].scores, err_msg=name)


def test_training_superglue_from_official_equals_the_baseline(official_dir):
    baseline = get_baseline("superpoint-superglue", weights_dir=official_dir)
    trained = _training_matcher(official_dir, "superglue")
    ref = baseline.superglue.state_dict()
    assert all(torch.equal(trained.state_dict()[k], v) for k, v in ref.items())


def test_official_init_errors_name_the_file_and_the_keys(official_dir, tmp_path):
    from forestbench.train.forestglue.matcher import build_matcher, init_matcher

    conf = _train_conf(tmp_path)  # an empty weights folder
    model, _ = build_matcher(conf, 256)
    with pytest.raises(
        WeightsError,
        match=r"superpoint_lightglue\.pth.*not found under .*"
        r"github\.com/cvg/LightGlue.*put it in.*train\.weights_dir.*"
        r"weights fetch superpoint_lightglue\.pth",
    ):
        init_matcher(model, conf, str(tmp_path))
    with pytest.raises(
        ConfigError, match=r"superpoint_lightglue\.pth.*lightglue\.n_layers=9.*lightglue\.n_layers=3"
    ):
        build_matcher(_train_conf(official_dir, n_layers=3), 256)
    aliked = _train_conf(official_dir, input_dim=64)
    aliked["extractor"]["name"] = "aliked"
    with pytest.raises(ConfigError, match=r"aliked_lightglue\.pth.*input_dim=128.*aliked-n16"):
        build_matcher(aliked, 64)


def test_cli_init_official_refines_the_official_file(official_dir, tmp_path):
    from forestbench.baselines.weights import safe_torch_load
    from forestbench.cli import main as cli
    from forestbench.loaders.synthetic import generate

    generate(tmp_path / "synth", sequences=2, frames=3, width=320, height=240, progress=False)
    frames = sorted((tmp_path / "synth").rglob("image_left"))[0]  # P000 trains, P001 validates
    args = [
        "train",
        "forestglue",
        "--config",
        str(TINY),
        "--out",
        str(tmp_path / "run"),
        "--init",
        "official",
    ]
    for s in (
        f"data.images={frames}",
        "data.n_train=4",
        "data.n_val=2",
        f"data.val_images={frames.parent.with_name('P001') / 'image_left'}",
        "data.homography.patch_wh=[160,120]",
        "train.epochs=1",
        "train.batch_size=4",
        "train.progress=false",
        f"train.weights_dir={official_dir}",
        "extractor.name=superpoint",
        "extractor.weights=random",
        "extractor.max_keypoints=32",
        *(f"lightglue.{k}={v}" for k, v in OFFICIAL_LG.items()),
    ):
        args += ["--set", s]
    assert cli(args) == 0
    ck = safe_torch_load(tmp_path / "run" / "last.pt")
    assert ck["train"]["init"] == "official:superpoint_lightglue.pth"
    start = home.v01_to_kornia(torch.load(official_dir / "superpoint_lightglue.pth", weights_only=True))
    changed = [k for k, v in start.items() if not torch.equal(ck["matcher"]["state_dict"][k], v)]
    assert changed  # one epoch of refinement moved the official weights
    b = get_baseline("forestglue", checkpoint=str(tmp_path / "run" / "last.pt"), max_keypoints=32)
    assert b.matcher.conf.n_layers == 9
