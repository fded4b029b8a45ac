"""ForestVO pose transformer and its trainer: architecture, masking, 6D rotations, training, resume."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from forestbench.baselines.pose_transformer import (
    PoseTransformer,
    count_parameters,
    load_pose_transformer,
    matrix_to_rotation_6d,
    pad_batch,
    rotation_6d_to_matrix,
)
from forestbench.core.conventions import C_NED2CV, inv_T
from forestbench.core.errors import CacheExistsError, ConfigError
from forestbench.loaders import synthetic_matches
from forestbench.train.forestvo import config as vo_config
from forestbench.train.forestvo import task as vo_task

TINY_MODEL = {
    "d_model": 16,
    "num_heads": 2,
    "num_layers": 1,
    "ff_dim": 32,
    "coord_norm": "image",
    "positional_encoding": False,
}


def test_paper_model_has_531721_parameters():
    assert count_parameters(PoseTransformer()) == 531_721


def test_default_conf_is_papers():
    c = PoseTransformer().conf
    assert (c["d_model"], c["num_heads"], c["num_layers"], c["ff_dim"], c["dropout"]) == (128, 4, 4, 256, 0.1)
    assert c["coord_norm"] == "none" and c["mean_over_padding"] is False


def test_unknown_conf_key_is_refused():
    with pytest.raises(ConfigError, match="unknown config key 'dmodel'"):
        PoseTransformer(dmodel=3)


def test_forward_shapes_and_rotation():
    torch.manual_seed(0)
    m = PoseTransformer().eval()
    out = m(torch.rand(3, 7, 4) * 640, torch.ones(3, 7, dtype=torch.bool))
    assert out["t"].shape == (3, 3) and out["r6d"].shape == (3, 6) and out["R"].shape == (3, 3, 3)
    R = out["R"].double()
    assert torch.allclose(R.transpose(1, 2) @ R, torch.eye(3, dtype=torch.float64).expand(3, 3, 3), atol=1e-5)
    assert torch.allclose(torch.det(R), torch.ones(3, dtype=torch.float64), atol=1e-5)


def test_masked_mean_is_invariant_to_padding():
    torch.manual_seed(0)
    m = PoseTransformer().eval()
    real = torch.rand(1, 9, 4) * 640
    alone = m(real)
    for pad in (1, 20):
        junk = torch.rand(1, pad, 4) * 1e4  # whatever sits in the padded slots must not matter
        padded = torch.cat([real, junk], dim=1)
        mask = torch.zeros(1, 9 + pad, dtype=torch.bool)
        mask[:, :9] = True
        out = m(padded, mask)
        assert torch.allclose(out["t"], alone["t"], atol=1e-5)
        assert torch.allclose(out["r6d"], alone["r6d"], atol=1e-5)


def test_mean_over_padding_reproduces_the_release_and_differs():
    torch.manual_seed(0)
    m = PoseTransformer(mean_over_padding=True).eval()
    real = torch.rand(1, 9, 4) * 640
    padded = torch.cat([real, torch.zeros(1, 5, 4)], dim=1)
    mask = torch.zeros(1, 14, dtype=torch.bool)
    mask[:, :9] = True
    a, b = m(real), m(padded, mask)
    assert not torch.allclose(a["t"], b["t"], atol=1e-4)  # padding leaks into the mean, as in the release


def test_empty_match_set_is_finite():
    m = PoseTransformer(**TINY_MODEL).eval()
    coords, mask = pad_batch([np.zeros((0, 4), np.float32), np.ones((3, 4), np.float32)])
    out = m(coords, mask)
    assert torch.isfinite(out["t"]).all() and torch.isfinite(out["R"]).all()


def test_6d_rotation_round_trip():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(50, 4))
    from forestbench.core.conventions import quat_xyzw_to_R

    R = torch.as_tensor(quat_xyzw_to_R(q))
    assert torch.allclose(rotation_6d_to_matrix(matrix_to_rotation_6d(R)), R, atol=1e-12)
    # Gram-Schmidt of a perturbed 6D vector is still a rotation, and it keeps the first column's direction.
    r6 = matrix_to_rotation_6d(R) + 0.1 * torch.as_tensor(rng.normal(size=(50, 6)))
    Rg = rotation_6d_to_matrix(r6)
    assert torch.allclose(Rg.transpose(1, 2) @ Rg, torch.eye(3, dtype=Rg.dtype).expand(50, 3, 3), atol=1e-12)
    a1 = r6[:, :3] / r6[:, :3].norm(dim=1, keepdim=True)
    assert torch.allclose(Rg[:, :, 0], a1, atol=1e-12)


def test_synthetic_pair_is_geometrically_exact():
    """Noise-free synthetic matches satisfy the epipolar constraint of the returned NED pose."""
    conf = {**synthetic_matches.default_conf, "pixel_noise_px": 0.0, "outlier_ratio": 0.0}
    coords, T_rel = synthetic_matches.synthetic_pair(np.random.default_rng(1), conf)
    fx, fy, cx, cy = conf["K"]
    C = np.eye(4)
    C[:3, :3] = C_NED2CV
    T_0to1 = inv_T(C @ T_rel @ C.T)
    R, t = T_0to1[:3, :3], T_0to1[:3, 3]
    E = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ R
    x0 = np.stack([(coords[:, 0] - cx) / fx, (coords[:, 1] - cy) / fy, np.ones(len(coords))], 1)
    x1 = np.stack([(coords[:, 2] - cx) / fx, (coords[:, 3] - cy) / fy, np.ones(len(coords))], 1)
    assert len(coords) > 10
    assert np.abs(np.einsum("ni,ij,nj->n", x1, E, x0)).max() < 1e-5
    assert T_rel[0, 3] > 0  # mostly forward along NED x


def _tiny_conf(steps, **train):
    return vo_config.load_config(
        None,
        {
            "model": TINY_MODEL,
            "data": {"max_matches": 64, "synthetic": {"n_train": 256, "n_val": 64, "max_points": 96}},
            "train": {
                "steps": steps,
                "batch_size": 16,
                "eval_every": 10,
                "progress": False,
                "lr": 3e-3,
                **train,
            },
        },
    )


def test_tiny_training_reduces_validation_loss(tmp_path):
    torch.set_num_threads(1)
    conf = _tiny_conf(40)
    res = vo_task.train(conf, tmp_path / "run")
    losses = res["metrics"]["val_loss"].tolist()
    assert len(losses) == 4 and res["metrics"]["step"].tolist() == [10, 20, 30, 40]
    assert losses[-1] < 0.7 * losses[0]
    # the bar to beat (constant motion), on the same held-out pairs in every row
    assert (
        res["metrics"]["constant_motion_t_err_m"].nunique() == 1
        and res["metrics"]["constant_motion_R_err_deg"][0] > 0
    )
    for name in (
        "last.pt",
        "best.pt",
        "resume.pt",
        "metrics.csv",
        "metrics.parquet",
        "config.json",
        "train.log",
    ):
        assert (tmp_path / "run" / name).is_file(), name
    # The checkpoint is plain tensors and containers: weights_only loading works and rebuilds the model.
    m = load_pose_transformer(tmp_path / "run" / "last.pt")
    assert m.conf["d_model"] == 16
    ck = torch.load(tmp_path / "run" / "last.pt", weights_only=True)
    assert (
        ck["format"] == "forestvo"
        and ck["train"]["step"] == 40
        and ck["train"]["config"]["train"]["steps"] == 40
    )
    state = torch.load(tmp_path / "run" / "resume.pt", weights_only=True)
    assert state["format"] == "forestbench_resume" and "optimizer" in state and "lr_schedule" in state
    assert state["rng"]["task"] is not None  # the batch generator's state


def test_resume_gives_identical_continuation(tmp_path):
    torch.set_num_threads(1)
    full = vo_task.train(_tiny_conf(20), tmp_path / "full")
    vo_task.train(_tiny_conf(10), tmp_path / "split")
    resumed = vo_task.train(_tiny_conf(20), tmp_path / "split", resume=True)
    a = torch.load(tmp_path / "full" / "last.pt", weights_only=True)
    b = torch.load(tmp_path / "split" / "last.pt", weights_only=True)
    for k in a["model"]:
        assert torch.equal(a["model"][k], b["model"][k]), k
    cols = ["step", "train_total", "val_loss", "val_t_err_m"]
    assert full["metrics"][cols].equals(resumed["metrics"][cols])


def test_existing_run_needs_resume_and_same_config(tmp_path):
    torch.set_num_threads(1)
    vo_task.train(_tiny_conf(2, eval_every=2), tmp_path / "r")
    with pytest.raises(CacheExistsError, match="--resume"):
        vo_task.train(_tiny_conf(2, eval_every=2), tmp_path / "r")
    with pytest.raises(ConfigError, match=r"another config \(changed: train.lr\)"):
        vo_task.train(_tiny_conf(4, eval_every=2, lr=1e-2), tmp_path / "r", resume=True)
    again = vo_task.train(_tiny_conf(2, eval_every=2, lr=1e-2), tmp_path / "r", overwrite=True)  # replaced
    assert again["metrics"]["step"].tolist() == [2]
    assert torch.load(tmp_path / "r" / "last.pt", weights_only=True)["train"]["config"]["train"]["lr"] == 1e-2


def test_config_files_load_and_reject_unknown_keys(tmp_path):
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "configs" / "train"
    paper = vo_config.load_config(root / "forestvo_paper.toml")
    t = paper["train"]
    assert (t["steps"], t["batch_size"], t["lr"], t["weight_decay"], t["beta"]) == (
        28000,
        128,
        1e-3,
        1e-5,
        100.0,
    )
    assert count_parameters(PoseTransformer(paper["model"])) == 531_721
    assert paper["data"]["matcher"] == "superpoint-lightglue"
    vo_config.load_config(root / "forestvo_tiny.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[train]\nstepz = 3\n")
    with pytest.raises(ConfigError, match="stepz"):
        vo_config.load_config(bad)
    # configs written before the one-loop redesign are refused with one line naming the new place
    old = tmp_path / "old.toml"
    old.write_text("seed = 0\n[train]\nsteps = 3\n")
    with pytest.raises(ConfigError, match=r"key 'seed' moved to \[train\] seed"):
        vo_config.load_config(old)
    with pytest.raises(ConfigError, match="train.ckpt_every' was removed"):
        vo_config.load_config(None, {"train": {"ckpt_every": 5}})
    with pytest.raises(ConfigError, match="train.val_every' was renamed train.eval_every"):
        vo_config.load_config(None, {"train": {"val_every": 5}})


def test_coord_norms_keep_the_parameter_count_and_are_linear():
    c = torch.tensor([[[320.0, 240.0, 330.0, 236.0]]])
    for norm, expected in (
        ("none", [320.0, 240.0, 330.0, 236.0]),
        ("image", [0.0, 0.0, 1 / 32, -1 / 60]),
        ("flow", [0.0, 0.0, 10 / 32, -10 / 60]),
    ):
        m = PoseTransformer(coord_norm=norm)
        assert count_parameters(m) == 531_721
        assert torch.allclose(m.normalize_coords(c), torch.tensor(expected), atol=1e-6), norm
    # The actual image size can be given (a model normalised by size runs on other resolutions).
    m = PoseTransformer(coord_norm="image")
    assert torch.allclose(m.normalize_coords(c / 2, (320, 240)), m.normalize_coords(c), atol=1e-6)
    with pytest.raises(ConfigError, match="coord_norm"):
        PoseTransformer(coord_norm="K")


def test_a_state_dict_that_does_not_fit_names_the_file(tmp_path):
    """The pose transformer loads through the one strict loader: a file for another architecture is
    one WeightsError naming the file and what does not fit, never a half-initialised model."""
    from forestbench.core.errors import WeightsError

    model = PoseTransformer(TINY_MODEL)
    path = tmp_path / "other.pt"
    torch.save({"model": model.state_dict(), "model_conf": {**TINY_MODEL, "d_model": 32}}, path)
    with pytest.raises(WeightsError, match=rf"{path}: does not fit PoseTransformer: .*shape mismatches"):
        load_pose_transformer(path)
    state = dict(model.state_dict(), extra_key=torch.zeros(1))
    torch.save({"model": state, "model_conf": TINY_MODEL}, path)
    with pytest.raises(WeightsError, match=r"1 unexpected keys \(e.g. extra_key\)"):
        load_pose_transformer(path)
    torch.save({"model": model.state_dict(), "model_conf": TINY_MODEL}, path)
    assert load_pose_transformer(path).conf["d_model"] == TINY_MODEL["d_model"]
