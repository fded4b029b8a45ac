"""End-to-end ForestGlue training runs (tiny, CPU): homography, resume, depth fine-tuning, baseline load."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from forestbench.baselines.weights import safe_torch_load
from forestbench.core.errors import CacheExistsError, ConfigError
from forestbench.train.forestglue.config import epoch_schedule, load_config
from forestbench.train.forestglue.task import train

REPO = Path(__file__).resolve().parents[1]
TINY = REPO / "configs" / "train" / "forestglue_tiny.toml"


@pytest.fixture(scope="module")
def forest_root(tmp_path_factory):
    """Two short synthetic forest trajectories (static) in the TartanAir layout."""
    from forestbench.loaders.synthetic import generate

    root = tmp_path_factory.mktemp("synth")
    generate(root, sequences=2, frames=6, width=320, height=240, progress=False)
    return root


@pytest.fixture(scope="module")
def forest_frames(forest_root):
    """The first trajectory's images, used as homography sources (the second validates)."""
    return sorted(forest_root.rglob("image_left"))[0]


def _val_frames(images) -> str:
    """The validation frames of a training folder P000/image_left: the other trajectory's."""
    return str(Path(images).parent.with_name("P001") / "image_left") if images else ""


def _tiny(weights_dir, images, **sets) -> dict:
    over = {
        "train": {
            "epochs": 3,
            "batch_size": 8,
            "weights_dir": str(weights_dir),
            "progress": False,
            "lr_decay_start": 100,
        },
        "data": {
            "images": str(images),
            "n_train": 16,
            "n_val": 8,
            "val_images": _val_frames(images),
            "homography": {"patch_wh": [160, 120]},
        },
        "extractor": {"max_keypoints": 128},
    }
    for k, v in sets.items():
        over.setdefault(k, {}).update(v)
    return load_config(TINY, over)


def test_epoch_recipe_in_steps():
    """3 steps per epoch: x0.5 per epoch from epoch 2 (steps 6-8: 0.5, 9-11: 0.25), after a 2-step warm-up;
    the run is epochs x steps per epoch, validated after every epoch."""
    t = load_config(TINY, {"train": {"lr_decay_start": 2, "lr_decay_factor": 0.5, "warmup_steps": 2}})[
        "train"
    ]
    plan = epoch_schedule({**t, "epochs": 4}, steps_per_epoch=3)
    assert (plan.steps, plan.eval_every) == (12, 3)
    want = [0.5, 1, 1, 1, 1, 1, 0.5, 0.5, 0.5, 0.25, 0.25, 0.25]
    assert [plan.lr_factor(s) for s in range(12)] == want
    with pytest.raises(ConfigError, match="no step"):
        epoch_schedule(t, steps_per_epoch=0)
    assert (
        epoch_schedule({**t, "epochs": 0}, steps_per_epoch=0).steps == 0
    )  # fills the caches, trains nothing
    with pytest.raises(ConfigError, match="counted in epochs"):
        load_config(TINY, {"train": {"steps": 100}})


def test_unknown_config_key_is_refused():
    with pytest.raises(ConfigError, match="lerning_rate"):
        load_config(TINY, {"train": {"lerning_rate": 1}})
    with pytest.raises(ConfigError, match="init"):
        load_config(TINY, {"train": {"init": "magic"}})
    with pytest.raises(ConfigError, match="matcher_init"):
        load_config(TINY, {"train": {"matcher_init": "identity"}})
    with pytest.raises(ConfigError, match="LightGlue only"):  # the tiny recipe's init, with SuperGlue
        load_config(TINY, {"train": {"matcher": "superglue"}})


def test_homography_training_loss_falls_and_resumes(tmp_path, forest_frames, aliked_weights_dir):
    torch.set_num_threads(1)
    out = tmp_path / "run"
    conf = _tiny(aliked_weights_dir, forest_frames, train={"epochs": 2})
    first = train(conf, out)
    for name in (
        "best.pt",
        "last.pt",
        "resume.pt",
        "metrics.csv",
        "metrics.parquet",
        "train.log",
        "config.json",
    ):
        assert (out / name).is_file(), name
    with pytest.raises(CacheExistsError):
        train(conf, out)  # an existing run is never silently overwritten
    changed = _tiny(aliked_weights_dir, forest_frames, train={"epochs": 3, "lr": 5e-4})
    with pytest.raises(ConfigError, match="another config"):
        train(changed, out, resume=True)
    res = train(_tiny(aliked_weights_dir, forest_frames, train={"epochs": 3}), out, resume=True)
    curves = res["metrics"]
    assert curves["epoch"].tolist() == [0, 1, 2]
    np.testing.assert_allclose(curves["train_total"][:2], first["metrics"]["train_total"])
    assert curves["train_total"].iloc[-1] < curves["train_total"].iloc[0]
    assert curves["val_loss"].iloc[-1] < curves["val_loss"].iloc[0]

    ck = safe_torch_load(out / "last.pt")
    assert ck["format"] == "forestglue" and ck["extractor"]["name"] == "aliked"
    assert ck["train"]["epoch"] == 2
    from kornia.feature import LightGlue

    lg = LightGlue(features=None, **ck["matcher"]["conf"])
    lg.load_state_dict(ck["matcher"]["state_dict"], strict=True)
    assert ck["matcher"]["conf"]["n_layers"] == 3
    assert ck["train"]["init"] == "random:residual_identity"  # the tiny recipe's start


def test_aliked_checkpoint_is_benchmarked_by_forestbench_run(
    tmp_path, forest_root, forest_frames, aliked_weights_dir
):
    """A checkpoint of the tiny ALIKED recipe loads in the forestglue baseline and runs through
    `forestbench run` on a small pair set, like any other baseline."""
    import pandas as pd

    from forestbench.baselines import get_baseline
    from forestbench.cli import main as cli
    from forestbench.loaders import build_tartanair_pairset
    from forestbench.loaders.frames import read_image

    torch.set_num_threads(1)
    out = tmp_path / "run"
    train(_tiny(aliked_weights_dir, forest_frames, train={"epochs": 1}, data={"n_train": 8, "n_val": 4}), out)
    ck = str(out / "best.pt")
    bl = get_baseline("forestglue", checkpoint=ck, max_keypoints=128)
    img = read_image(sorted(forest_frames.iterdir())[0])
    m = bl.match_images(img, img)
    assert m.kpts0.dtype == np.float32 and m.idx0.dtype == np.int64
    # an image against itself: a matcher that starts as mutual nearest neighbour keeps its keypoints
    assert len(m.idx0) > 64  # of at most 128 keypoints
    np.testing.assert_allclose(m.kpts0, m.kpts1, atol=1.0)

    ps = build_tartanair_pairset(forest_root, tmp_path / "pairs.h5", progress=False)
    results = tmp_path / "results"
    rc = cli(
        [
            "run",
            "--pairset",
            str(ps),
            "--baseline",
            "forestglue",
            "--set",
            f"checkpoint={ck}",
            "--max-keypoints",
            "128",
            "--max-pairs",
            "2",
            "--weights-dir",
            str(aliked_weights_dir),
            "--out",
            str(results),
            "--no-progress",
        ]
    )
    assert rc == 0
    per_pair = pd.read_parquet(results / "per_pair.parquet")
    assert len(per_pair) == 2


def test_superpoint_run_via_cli_loads_in_forestglue_baseline(tmp_path, forest_frames):
    """SuperPoint (random weights) + a 2-layer LightGlue, through the CLI; the checkpoint is a
    regular ForestGlue checkpoint that the forestglue baseline benchmarks."""
    from forestbench.baselines import get_baseline
    from forestbench.cli import main as cli
    from forestbench.loaders.frames import read_image

    torch.set_num_threads(1)
    out = tmp_path / "sp"
    rc = cli(
        [
            "train",
            "forestglue",
            "--config",
            str(TINY),
            "--out",
            str(out),
            "--set",
            f"data.images={forest_frames}",
            "--set",
            "data.n_train=8",
            "--set",
            "data.n_val=4",
            "--set",
            f"data.val_images={_val_frames(forest_frames)}",
            "--set",
            "data.homography.patch_wh=[160,120]",
            "--set",
            "train.epochs=1",
            "--set",
            "train.progress=false",
            "--set",
            "extractor.name=superpoint",
            "--set",
            "extractor.weights=random",
            "--set",
            "extractor.max_keypoints=64",
            "--set",
            "extractor.nms_radius=3",
            "--set",
            "lightglue.input_dim=256",
            "--set",
            "lightglue.descriptor_dim=32",
            "--set",
            "lightglue.n_layers=2",
            "--set",
            "lightglue.num_heads=2",
        ]
    )
    assert rc == 0
    again = [
        "train",
        "forestglue",
        "--config",
        str(TINY),
        "--out",
        str(out),
        "--set",
        f"data.images={forest_frames}",
        "--set",
        "data.n_train=4",
        "--set",
        "data.n_val=2",
        "--set",
        f"data.val_images={_val_frames(forest_frames)}",
        "--set",
        "data.homography.patch_wh=[160,120]",
        "--set",
        "train.epochs=1",
        "--set",
        "train.progress=false",
        "--set",
        "extractor.name=superpoint",
        "--set",
        "extractor.weights=random",
        "--set",
        "extractor.max_keypoints=64",
        "--set",
        "extractor.nms_radius=3",
        "--set",
        "lightglue.input_dim=256",
        "--set",
        "lightglue.descriptor_dim=32",
        "--set",
        "lightglue.n_layers=2",
        "--set",
        "lightglue.num_heads=2",
    ]
    assert cli(again) == 1  # the run in --out is refused ...
    assert cli(again + ["--overwrite"]) == 0  # ... unless --overwrite replaces it
    with pytest.raises(SystemExit):  # contradictory: argparse refuses the pair
        cli(again + ["--overwrite", "--resume"])
    assert safe_torch_load(out / "last.pt")["train"]["config"]["data"]["n_train"] == 4
    bl = get_baseline("forestglue", checkpoint=str(out / "best.pt"), max_keypoints=64)
    img = read_image(sorted(forest_frames.iterdir())[0])
    m = bl.match_images(img, img)
    assert m.kpts0.dtype == np.float32 and m.idx0.dtype == np.int64
    assert bl.train_info["config"]["lightglue"]["n_layers"] == 2


def test_superglue_training_runs(tmp_path, forest_frames, aliked_weights_dir):
    from forestbench.baselines.forestglue import build_matcher

    torch.set_num_threads(1)
    conf = _tiny(
        aliked_weights_dir,
        forest_frames,
        train={"epochs": 1, "matcher": "superglue", "matcher_init": "kornia"},
        superglue={
            "descriptor_dim": 64,
            "n_layers": 1,
            "keypoint_encoder": [16, 32],
            "sinkhorn_iterations": 10,
        },
        data={"n_train": 8, "n_val": 4},
    )
    res = train(conf, tmp_path / "sg")
    assert math.isfinite(res["metrics"]["train_total"].iloc[0])
    ck = safe_torch_load(tmp_path / "sg" / "best.pt")
    assert ck["matcher"]["type"] == "superglue"
    build_matcher("superglue", ck["matcher"]["conf"], ck["matcher"]["state_dict"])  # strict load


def test_depth_finetuning_on_tartanair_sample(tmp_path, tartanair_sample, aliked_weights_dir):
    from forestbench.loaders import build_tartanair_pairset

    torch.set_num_threads(1)
    ps = build_tartanair_pairset(tartanair_sample, tmp_path / "p000.h5", stride=5, progress=False)
    conf = _tiny(
        aliked_weights_dir,
        "",
        train={
            "epochs": 1,
            "batch_size": 2,
            "epipolar_loss": True,
            "best_metric": "pose_auc@10deg",
            "best_mode": "max",
        },
        data={"kind": "depth", "pairset": str(ps), "max_pairs": 4, "max_val_pairs": 2},
        extractor={"max_keypoints": 128},
    )
    res = train(conf, tmp_path / "depth")
    row = res["metrics"].iloc[-1]
    assert {"pose_auc@5deg", "pose_auc@10deg", "pose_auc@20deg", "val_precision", "val_recall"} <= set(
        row.index
    )
    assert math.isfinite(row["train_total"]) and row["train_epipolar"] >= 0.0
    assert (tmp_path / "depth" / "best.pt").is_file()


def test_depth_finetuning_scratch_on_dynamic_synthetic(tmp_path, aliked_weights_dir):
    """init = "scratch": homography pre-training, then depth fine-tuning on a dynamic (falling
    leaves) sequence with the colour filter on."""
    from forestbench.loaders import build_tartanair_pairset
    from forestbench.loaders.synthetic import generate

    torch.set_num_threads(1)
    traj, val_traj = generate(
        tmp_path / "dyn", sequences=2, frames=4, width=160, height=120, dynamic=True, progress=False
    )
    ps = build_tartanair_pairset(tmp_path / "dyn", tmp_path / "dyn.h5", progress=False)
    pre = tmp_path / "pre.toml"
    pre.write_text(
        TINY.read_text()
        .replace('val_images = ""', f'val_images = "{val_traj / "image_left"}"')
        .replace('\nimages = ""', f'\nimages = "{traj / "image_left"}"')
        .replace("n_train = 768", "n_train = 4")
        .replace("n_val = 32", "n_val = 2")
        .replace("epochs = 30", "epochs = 1")
        .replace("patch_wh = [320, 240]", "patch_wh = [128, 96]")
    )
    conf = _tiny(
        aliked_weights_dir,
        "",
        train={
            "epochs": 1,
            "batch_size": 2,
            "init": "scratch",
            "scratch_config": str(pre),
            "epipolar_loss": True,
        },
        data={"kind": "depth", "pairset": str(ps), "max_val_pairs": 1, "labels": {"colour_filter": True}},
        extractor={"max_keypoints": 64},
    )
    res = train(conf, tmp_path / "scratch")
    assert (tmp_path / "scratch" / "pretrain" / "best.pt").is_file()
    ck = safe_torch_load(tmp_path / "scratch" / "best.pt")
    assert ck["train"]["init"].endswith(str(Path("pretrain") / "best.pt"))
    assert ck["train"]["config"]["data"]["labels"]["colour_filter"] is True
    assert math.isfinite(res["metrics"]["train_total"].iloc[-1])


def test_cache_dir_does_not_change_the_run_hash():
    """Moving the feature cache (data.cache_dir) must not make --resume refuse a run; other keys must."""
    from forestbench.train import checkpoint, loop
    from forestbench.train.forestglue.config import RESUMABLE

    def identity(conf):
        return checkpoint.run_identity(conf, loop.RESUMABLE + RESUMABLE)

    base = load_config(TINY)
    moved = load_config(
        TINY, {"data": {"cache_dir": "/elsewhere"}, "train": {"epochs": 99, "device": "cuda"}}
    )
    other = load_config(TINY, {"train": {"init_temperature": 0.05}})
    assert identity(base)["hash"] == identity(moved)["hash"]
    assert identity(base)["hash"] != identity(other)["hash"]
    assert checkpoint.differing_keys(identity(base)["config"], identity(other)["config"]) == [
        "train.init_temperature"
    ]


def test_freeze_parameters_by_prefix():
    from forestbench.baselines.lightglue import build_lightglue
    from forestbench.train.forestglue.matcher import freeze_parameters

    model = build_lightglue({"input_dim": 32, "descriptor_dim": 32, "n_layers": 2, "flash": False})
    n_transformer = sum(1 for n, _ in model.named_parameters() if n.startswith("transformers."))
    assert freeze_parameters(model, ["transformers"]) == n_transformer > 0
    for name, p in model.named_parameters():
        assert p.requires_grad == (not name.startswith("transformers.")), name
    assert freeze_parameters(build_lightglue({"input_dim": 32, "descriptor_dim": 32, "n_layers": 2}), []) == 0
    with pytest.raises(ConfigError, match="transformer"):  # a typo must not silently train everything
        freeze_parameters(model, ["transformer"])


def test_frozen_transformers_keep_their_residual_identity_weights(
    tmp_path, forest_frames, aliked_weights_dir
):
    torch.set_num_threads(1)
    conf = _tiny(
        aliked_weights_dir,
        forest_frames,
        train={"epochs": 1, "lr": 1e-2, "frozen_prefixes": ["transformers", "posenc"]},
        data={"n_train": 8, "n_val": 4},
    )
    train(conf, tmp_path / "frozen")
    state = safe_torch_load(tmp_path / "frozen" / "last.pt")["matcher"]["state_dict"]
    # residual_identity zeroes each FFN's output layer; frozen, they are still exactly zero
    ffn_out = [k for k in state if k.startswith("transformers.") and ".ffn.3." in k]
    assert len(ffn_out) == 3 * 2 * 2  # 3 layers x (self, cross) x (weight, bias)
    for k in ffn_out:
        assert torch.count_nonzero(state[k]) == 0, k
    # ... while the heads trained away from final_proj = s I (s**2 / sqrt(64) = 1 / 0.1)
    w = state["log_assignment.2.final_proj.weight"]
    s = (64**0.5 / 0.1) ** 0.5
    assert not torch.allclose(w, torch.eye(64) * s)
