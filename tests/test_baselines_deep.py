"""kornia-based deep baselines with random weights saved in the official layouts and file formats.

Each file is loaded through the same path a user takes (weights_dir + official file name), strictly,
then run on small images on CPU.
"""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("kornia")

from forestbench.baselines import aliked, disk, get_baseline, lightglue, loftr  # noqa: E402
from forestbench.core.errors import WeightsError  # noqa: E402
from forestbench.core.types import Features, Matches, View  # noqa: E402

H, W = 96, 128


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def random_weights(tmp_path_factory):
    d = tmp_path_factory.mktemp("weights")
    aliked.save_random_weights(d / "aliked" / "aliked-n16.pth", "aliked-n16")
    aliked.save_random_weights(d / "aliked-t16.pth", "aliked-t16")
    disk.save_random_weights(d / "depth-save.pth")
    loftr.save_random_weights(d / "loftr_outdoor.ckpt")
    for f in ("disk", "aliked", "superpoint"):
        lightglue.save_random_weights(d / f"{f}_lightglue.pth", f)
    return d


@pytest.fixture(scope="module")
def images():
    import cv2

    rng = np.random.default_rng(0)
    im0 = cv2.GaussianBlur(rng.integers(0, 256, (H, W, 3), dtype=np.uint8), (5, 5), 1.5)
    return im0, np.ascontiguousarray(np.roll(im0, 4, axis=1))


def _check_matches(
    m: Matches, f0: Features | None = None, f1: Features | None = None, max_m: int | None = None
):
    assert m.kpts0.dtype == np.float32 and m.kpts1.dtype == np.float32 and m.scores.dtype == np.float32
    assert m.kpts0.shape == m.kpts1.shape == (len(m), 2) and np.isfinite(m.scores).all()
    for k in (m.kpts0, m.kpts1):
        assert (k >= -0.5).all() and (k[:, 0] <= W - 0.5).all() and (k[:, 1] <= H - 0.5).all()
    if max_m is not None:
        assert len(m) <= max_m
    if f0 is not None:
        assert m.idx0.dtype == np.int64 and m.idx1.dtype == np.int64
        assert len(np.unique(m.idx0)) == len(m) and len(np.unique(m.idx1)) == len(m)
        np.testing.assert_array_equal(m.kpts0, f0.keypoints[m.idx0])
        np.testing.assert_array_equal(m.kpts1, f1.keypoints[m.idx1])


def _check_features(f: Features, dim: int, k: int):
    assert 0 < len(f) <= k and f.descriptors.shape == (len(f), dim)
    assert f.keypoints.dtype == np.float32 and f.image_size_wh == (W, H)
    assert (np.diff(f.scores) <= 0).all(), "strongest keypoints first"


@pytest.mark.parametrize("name,dim", [("aliked-nn", 128), ("disk-nn", 128)])
def test_sparse_nn_with_random_official_weights(random_weights, images, name, dim):
    b = get_baseline(name, weights_dir=random_weights, max_keypoints=64)
    f0, f1 = b.extract(View(images[0])), b.extract(View(images[1]))
    _check_features(f0, dim, 64)
    np.testing.assert_allclose(np.linalg.norm(f0.descriptors, axis=1), 1.0, atol=1e-4)
    m = b.match(f0, f1)
    assert len(m) > 0
    _check_matches(m, f0, f1)


def test_aliked_variant_is_selectable(random_weights, images, monkeypatch):
    from forestbench.baselines import weights

    b = get_baseline("aliked-nn", weights_dir=random_weights, max_keypoints=32, model_name="aliked-t16")
    _check_features(b.extract(View(images[0])), 64, 32)
    monkeypatch.setattr(
        weights, "weights_package", lambda: None
    )  # else aliked-n32.pth comes from the package
    with pytest.raises(WeightsError, match="aliked-n32.pth"):
        get_baseline("aliked-nn", weights_dir=random_weights, model_name="aliked-n32")


def test_aliked_weights_of_another_variant_are_refused(random_weights, tmp_path):
    import shutil

    shutil.copy(random_weights / "aliked-t16.pth", tmp_path / "aliked-n16.pth")
    with pytest.raises(WeightsError, match="shape mismatches"):
        get_baseline("aliked-nn", weights_dir=tmp_path)


def test_disk_needs_the_extractor_key(tmp_path):
    torch.save({"state": {}}, tmp_path / "depth-save.pth")
    with pytest.raises(WeightsError, match="'extractor'"):
        get_baseline("disk-nn", weights_dir=tmp_path)


def test_loftr_lightning_checkpoint_top_k_and_rescaling(random_weights, images):
    ckpt = torch.load(random_weights / "loftr_outdoor.ckpt", weights_only=True)
    assert all(k.startswith("matcher.") for k in ckpt["state_dict"])
    b = get_baseline("loftr", weights_dir=random_weights, max_keypoints=5, match_threshold=0.0)
    m = b.match_images(*images)
    assert 0 < len(m) <= 5 and m.idx0 is None
    _check_matches(m)
    assert (np.diff(m.scores) <= 0).all()
    # Native 128x96 is a multiple of 8: coarse keypoints of image 0 sit on the 8 px grid of the reference
    # frame (pixel centres at +0.5), i.e. at 8k - 0.5 in forestbench's frame.
    np.testing.assert_allclose((m.kpts0 + 0.5) % 8, 0, atol=1e-4)
    m = get_baseline(
        "loftr", weights_dir=random_weights, max_keypoints=50, match_threshold=0.0, resize_long_side=100
    ).match_images(*images)
    _check_matches(m)
    assert len(m) > 0
    # 128x96 -> 104x72 (100/8 = 12.5 -> 13 cells; 75/8 = 9.4 -> 9): the 8 px grid scales by 128/104, 96/72.
    grid = (m.kpts0 + 0.5) / np.array([128 / 104, 96 / 72], np.float32)
    np.testing.assert_allclose(np.abs(grid - 8 * np.round(grid / 8)), 0, atol=1e-3)


def test_loftr_resize_scale_is_exact():
    img = np.zeros((480, 640, 3), np.uint8)
    out, (sx, sy) = loftr.resize_to_multiple(img, 500)
    # 480 * 500/640 = 375 = 46.9 * 8 -> 376; 640 -> 500 = 62.5 * 8 -> 504 (half rounds up)
    assert out.shape[:2] == (376, 504)
    assert sx == pytest.approx(640 / 504) and sy == pytest.approx(480 / 376)
    out, s = loftr.resize_to_multiple(np.zeros((100, 61, 3), np.uint8), None)
    assert out.shape[:2] == (104, 64) and s == pytest.approx((61 / 64, 100 / 104))


def test_loftr_wrong_format_is_refused(tmp_path):
    torch.save({"backbone.conv1.weight": torch.zeros(1)}, tmp_path / "loftr_outdoor.ckpt")
    with pytest.raises(WeightsError, match="state_dict"):
        get_baseline("loftr", weights_dir=tmp_path)


def test_lightglue_v01_renaming_roundtrip():
    state = {
        "self_attn.0.Wqkv.weight": 1,
        "cross_attn.8.to_qk.bias": 2,
        "self_attn.10.ffn.0.weight": 3,
        "log_assignment.3.final_proj.weight": 4,
        "posenc.Wr.weight": 5,
    }
    k = lightglue.v01_to_kornia(state)
    assert k == {
        "transformers.0.self_attn.Wqkv.weight": 1,
        "transformers.8.cross_attn.to_qk.bias": 2,
        "transformers.10.self_attn.ffn.0.weight": 3,
        "log_assignment.3.final_proj.weight": 4,
        "posenc.Wr.weight": 5,
    }
    assert lightglue.kornia_to_v01(k) == state


def test_lightglue_file_uses_official_naming(random_weights):
    state = torch.load(random_weights / "disk_lightglue.pth", weights_only=True)
    assert "self_attn.0.Wqkv.weight" in state and "cross_attn.8.to_qk.weight" in state
    assert not any(k.startswith("transformers.") for k in state)
    assert "input_proj.weight" in state and state["input_proj.weight"].shape == (256, 128)
    assert "confidence_thresholds" not in state


@pytest.mark.parametrize("name", ["disk-lightglue", "aliked-lightglue"])
def test_lightglue_with_random_official_weights(random_weights, images, name):
    b = get_baseline(
        name,
        weights_dir=random_weights,
        max_keypoints=48,
        filter_threshold=0.0,
        depth_confidence=-1,
        width_confidence=-1,
    )
    assert not b.matcher.training and not b.matcher.transformers[0].self_attn.inner_attn.allow_flash
    f0, f1 = b.extract(View(images[0])), b.extract(View(images[1]))
    _check_features(f0, 128, 48)
    m = b.match(f0, f1)
    assert len(m) > 0  # with threshold 0 every mutual best pair is kept
    _check_matches(m, f0, f1)
    empty = Features(np.zeros((0, 2)), np.zeros(0), np.zeros((0, 128), np.float32), (W, H))
    assert len(b.match(empty, f1)) == 0


def test_lightglue_adaptive_settings_reach_the_model(random_weights):
    b = get_baseline(
        "disk-lightglue",
        weights_dir=random_weights,
        depth_confidence=0.9,
        width_confidence=-1,
        filter_threshold=0.3,
    )
    assert (b.matcher.conf.depth_confidence, b.matcher.conf.width_confidence) == (0.9, -1)
    assert b.matcher.conf.filter_threshold == 0.3


def test_lightglue_missing_layer_is_refused(random_weights, tmp_path):
    state = torch.load(random_weights / "aliked_lightglue.pth", weights_only=True)
    del state["self_attn.3.Wqkv.weight"]
    torch.save(state, tmp_path / "aliked_lightglue.pth")
    with pytest.raises(WeightsError, match="missing keys.*transformers.3.self_attn.Wqkv.weight"):
        lightglue.load_official_lightglue(tmp_path / "aliked_lightglue.pth", "aliked")
    # SuperPoint's 256-D descriptors need no input projection; DISK's 128-D ones do.
    with pytest.raises(WeightsError, match="missing keys.*input_proj.weight"):
        lightglue.load_official_lightglue(random_weights / "superpoint_lightglue.pth", "disk")


def test_superpoint_lightglue_with_random_official_weights(random_weights, images, tmp_path):
    sp = pytest.importorskip("forestbench.baselines.superpoint")
    import shutil

    for f in ("superpoint_lightglue.pth",):
        shutil.copy(random_weights / f, tmp_path / f)
    torch.manual_seed(0)
    torch.save(sp.SuperPoint().state_dict(), tmp_path / "superpoint_v1.pth")
    b = get_baseline(
        "superpoint-lightglue",
        weights_dir=tmp_path,
        max_keypoints=40,
        detection_threshold=0.0,
        filter_threshold=0.0,
        depth_confidence=-1,
        width_confidence=-1,
    )
    f0, f1 = b.extract(View(images[0])), b.extract(View(images[1]))
    assert 0 < len(f0) <= 40 and f0.descriptors.shape[1] == 256
    m = b.match(f0, f1)
    assert len(m) > 0
    _check_matches(m, f0, f1)
