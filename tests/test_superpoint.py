"""SuperPoint: official layout, NMS, descriptor sampling, multi-modal init and input modes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from forestbench.baselines.superpoint import (
    SCORE_RESOLUTION,
    SuperPoint,
    load_superpoint,
    multimodal_from_pretrained,
    nms,
    normalise_depth,
    sample_descriptors,
    strongest_first,
    superpoint_features,
    view_to_input,
)
from forestbench.core.errors import ConfigError, InputError, WeightsError
from forestbench.core.types import View

torch.set_num_threads(1)

OFFICIAL_KEYS = [
    f"{n}.{p}"
    for n in (
        "conv1a",
        "conv1b",
        "conv2a",
        "conv2b",
        "conv3a",
        "conv3b",
        "conv4a",
        "conv4b",
        "convPa",
        "convPb",
        "convDa",
        "convDb",
    )
    for p in ("weight", "bias")
]


def _textured(h=120, w=160, seed=0):
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, (h // 8, w // 8, 3)).astype(np.uint8)
    return np.kron(img, np.ones((8, 8, 1), dtype=np.uint8))  # blocks give corners at known places


def _model(**conf):
    torch.manual_seed(0)
    return SuperPoint(**conf).eval()


def test_parameter_count_and_official_layout():
    sp = SuperPoint()
    assert sum(p.numel() for p in sp.parameters()) == 1_300_865
    sd = sp.state_dict()
    assert sorted(sd) == sorted(OFFICIAL_KEYS)  # 24 entries, no buffers
    assert sum(v.numel() for v in sd.values()) == 1_300_865
    assert sd["convPb.weight"].shape == (65, 256, 1, 1)
    assert sd["convDb.weight"].shape == (256, 256, 1, 1)
    assert sd["conv1a.weight"].shape == (64, 1, 3, 3)
    # 6 channels add 5 * 64 * 9 weights to conv1a only
    assert sum(p.numel() for p in SuperPoint(input_channels=6).parameters()) == 1_300_865 + 5 * 64 * 9


def test_unknown_conf_key_rejected():
    with pytest.raises(ConfigError, match="max_keypoints"):
        SuperPoint(max_keypoints=10)


def test_strict_load_from_plain_state_dict(tmp_path):
    torch.save(_model().state_dict(), tmp_path / "superpoint_v1.pth")
    sp = load_superpoint(tmp_path / "superpoint_v1.pth")
    assert not sp.training
    bad = _model().state_dict()
    bad.pop("convDb.bias")
    torch.save(bad, tmp_path / "bad.pth")
    with pytest.raises(WeightsError, match="convDb.bias"):
        load_superpoint(tmp_path / "bad.pth")


def test_nms_keeps_isolated_maxima_and_recovers_shadowed_ones():
    s = torch.zeros(1, 20, 30)
    s[0, 10, 5], s[0, 10, 9], s[0, 10, 13] = 1.0, 0.9, 0.8  # chain 4 px apart, radius 4
    s[0, 2, 25] = 0.3  # isolated
    out = nms(s, 4)
    kept = {tuple(x) for x in torch.nonzero(out[0]).tolist()}
    # 0.9 lies inside the window of 1.0; 0.8 is only shadowed by the suppressed 0.9, so it comes back.
    assert kept == {(10, 5), (10, 13), (2, 25)}
    assert out[0, 10, 13] == pytest.approx(0.8)


def test_sample_descriptors_pixel_to_cell_mapping():
    # channel 0 = column index, channel 1 = 1: after L2 normalisation ch0/ch1 is the sampled column.
    hc, wc, cell = 3, 5, 8
    dmap = torch.zeros(1, 2, hc, wc)
    dmap[0, 0] = torch.arange(wc, dtype=torch.float32)[None].expand(hc, wc)
    dmap[0, 1] = 1.0
    # Hand-computed from the released convention: pixel 3.5 is column 0, pixel 8*wc - 1 = 39 is column wc-1.
    x = torch.tensor([3.5, 39.0, (3.5 + 39.0) / 2])
    kpts = torch.stack([x, torch.full_like(x, 11.5)], -1)[None]
    d = sample_descriptors(kpts, dmap, cell)[0]
    np.testing.assert_allclose((d[:, 0] / d[:, 1]).numpy(), [0.0, 4.0, 2.0], atol=1e-5)
    np.testing.assert_allclose(d.norm(dim=1).numpy(), 1.0, atol=1e-6)


def test_forward_outputs_are_well_formed():
    sp = _model(max_num_keypoints=64)
    img = torch.from_numpy(view_to_input(View(image=_textured()), "gray"))[None]
    with torch.no_grad():
        out = sp({"image": img})
    k, s, d = out["keypoints"][0], out["keypoint_scores"][0], out["descriptors"][0]
    assert k.dtype == torch.float32 and k.shape[1] == 2 and 0 < len(k) <= 64
    assert d.shape == (len(k), 256)
    np.testing.assert_allclose(d.norm(dim=1).numpy(), 1.0, atol=1e-5)
    cells = torch.round(s.double() / SCORE_RESOLUTION)
    assert (cells[:-1] >= cells[1:]).all() and (s > 0.005).all()  # strongest first, above threshold
    assert (k >= 4).all() and (k[:, 0] < 160 - 4).all() and (k[:, 1] < 120 - 4).all()  # borders removed
    assert torch.equal(k, k.round())  # pixel centres


def test_batch_is_padded_with_mask():
    sp = _model()
    imgs = torch.stack(
        [torch.from_numpy(view_to_input(View(image=_textured(seed=i)), "gray")) for i in (1, 2)]
    )
    imgs[1, :, :, 80:] = 0  # fewer keypoints in the second image
    with torch.no_grad():
        out = sp({"image": imgs})
        single = sp({"image": imgs[1:]})
    n1 = single["keypoints"].shape[1]
    mask = out["keypoint_mask"]
    assert mask[1].sum() == n1 and mask[0].all()
    assert torch.allclose(out["keypoints"][1, :n1], single["keypoints"][0])
    assert (out["keypoint_scores"][1, n1:] == 0).all() and (out["descriptors"][1, n1:] == 0).all()


def test_strongest_first_breaks_ties_by_raster_position():
    kpts = torch.tensor([[5.0, 2.0], [1.0, 2.0], [9.0, 0.0], [3.0, 7.0], [0.0, 0.0]])
    # 0.5 and 0.5 + 1e-7 share a grid cell (a float32 rounding difference, not a real one)
    scores = torch.tensor([0.5, 0.5 + 1e-7, 0.5, 0.9, 0.1])
    # 0.9 first; then the three ~0.5 by row (y=0 before y=2), then column (x=1 before x=5); then 0.1
    assert strongest_first(kpts, scores).tolist() == [3, 2, 1, 0, 4]
    assert strongest_first(kpts[:0], scores[:0]).tolist() == []


def test_keypoint_order_ignores_last_bit_score_noise():
    """The order a batched run gives when its scores differ from a single run's in the last bits."""
    sp = _model()
    img = torch.from_numpy(view_to_input(View(image=_textured(seed=3)), "gray"))
    heat = nms(sp.heatmap(sp.encode(img[None])), 4)[0].detach()
    # every other pixel one float32 step up or down, as a differently blocked convolution rounds
    step = torch.randint(-1, 2, heat.shape, generator=torch.Generator().manual_seed(1))
    noisy = torch.where(
        step > 0,
        torch.nextafter(heat, torch.ones_like(heat)),
        torch.where(step < 0, torch.nextafter(heat, torch.zeros_like(heat)), heat),
    )
    k0, s0 = sp._select(heat)
    k1, _ = sp._select(noisy)
    cells = torch.round(s0.double() / SCORE_RESOLUTION)
    assert len(k0) > 50 and (cells[:-1] == cells[1:]).sum() > 10  # ties exist: the tie-break is exercised
    assert not torch.equal(noisy, heat)
    assert torch.equal(k0, k1)


@pytest.mark.parametrize("mode,channels", [("rgb", 3), ("rgbd", 4), ("stereo", 6)])
def test_multimodal_init_reproduces_gray_response(mode, channels):
    sp1 = _model()
    state = multimodal_from_pretrained(sp1.state_dict(), mode)
    assert state["conv1a.weight"].shape == (64, channels, 3, 3)
    assert torch.equal(state["conv1b.weight"], sp1.state_dict()["conv1b.weight"])
    spc = SuperPoint(input_channels=channels).eval()
    spc.load_state_dict(state, strict=True)
    gray = torch.rand(1, 1, 48, 64)
    with torch.no_grad():
        np.testing.assert_allclose(
            spc.conv1a(gray.repeat(1, channels, 1, 1)).numpy(), sp1.conv1a(gray).numpy(), atol=1e-6
        )
        h1 = sp1.heatmap(sp1.encode(gray))
        hc = spc.heatmap(spc.encode(gray.repeat(1, channels, 1, 1)))
    np.testing.assert_allclose(hc.numpy(), h1.numpy(), atol=1e-6)


def test_multimodal_init_rejects_widened_input():
    state = multimodal_from_pretrained(_model().state_dict(), "rgb")
    with pytest.raises(ConfigError, match="1-channel"):
        multimodal_from_pretrained(state, "rgb")
    with pytest.raises(ConfigError, match="input_mode"):
        multimodal_from_pretrained(_model().state_dict(), "rgbdd")


def test_view_to_input_values():
    img = np.zeros((16, 24, 3), np.uint8)
    img[..., 0] = 255
    right = np.full((16, 24, 3), 51, np.uint8)
    depth = np.full((16, 24), 2.0, np.float32)
    depth[0, 0] = 8.0
    depth[1, 1] = np.nan
    v = View(image=img, depth=depth, image_right=right, name="f/000001")
    np.testing.assert_allclose(view_to_input(v, "gray"), 0.299, atol=1e-6)
    rgb = view_to_input(v, "rgb")
    assert rgb.shape == (3, 16, 24) and rgb[0].min() == 1.0 and rgb[1:].max() == 0.0
    rgbd = view_to_input(v, "rgbd")
    assert rgbd.shape == (4, 16, 24)
    assert rgbd[3, 0, 0] == 1.0 and rgbd[3, 1, 1] == 0.0 and rgbd[3, 5, 5] == pytest.approx(0.25)
    st = view_to_input(v, "stereo")
    assert st.shape == (6, 16, 24) and np.allclose(st[3:], 0.2)


def test_normalise_depth_hand_computed():
    d = np.array([[1.0, 2.0], [np.nan, 4.0], [1e4, 0.0], [-1.0, np.inf]], np.float32)
    np.testing.assert_allclose(normalise_depth(d), [[0.25, 0.5], [0, 1], [0, 0], [0, 0]])
    assert not normalise_depth(np.full((2, 2), np.nan)).any()


def test_missing_depth_or_right_image_named():
    v = View(image=_textured(), name="seq/000007")
    with pytest.raises(InputError, match=r"seq/000007.*depth"):
        view_to_input(v, "rgbd")
    with pytest.raises(InputError, match="image_right"):
        view_to_input(v, "stereo")
    with pytest.raises(InputError, match="shape"):
        view_to_input(View(image=_textured(), depth=np.ones((10, 10), np.float32)), "rgbd")


@pytest.mark.parametrize("mode", ["gray", "rgb", "rgbd", "stereo"])
def test_superpoint_features_every_mode(mode):
    from forestbench.baselines.superpoint import input_channels

    sp = _model(input_channels=input_channels(mode), max_num_keypoints=100)
    img = _textured()
    v = View(
        image=img,
        depth=np.linspace(1, 30, 120 * 160, dtype=np.float32).reshape(120, 160),
        image_right=np.roll(img, -4, axis=1),
    )
    f = superpoint_features(sp, v, mode)
    assert f.keypoints.dtype == np.float32 and f.descriptors.dtype == np.float32
    assert f.descriptors.shape == (len(f), 256) and 0 < len(f) <= 100
    assert f.image_size_wh == (160, 120)
    if mode != "gray":
        with pytest.raises(ConfigError, match="channels"):
            superpoint_features(_model(), v, mode)
