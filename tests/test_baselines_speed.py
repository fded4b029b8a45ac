"""forestbench's ALIKED and DISK forwards (baselines/aliked.py, disk.py: descriptors computed at the
keypoints only) give what kornia's own forward gives, with the official weights on two TartanAir frames,
at 1 and 2 torch threads; and the matches of NN and LightGlue on them are kornia's.

Tolerances, measured on frames 0 and 4 of the sample (640x480, 512 keypoints) and written here:
- ALIKED: kornia's forward at 1 vs 2 threads differs by up to 3.1e-5 (keypoint px, score or
  descriptor component); ours differs from kornia's at 1 thread by as much (3.1e-5 at 1 and at 2
  threads): the sub-pixel refinement and the descriptor head see feature values rounded differently.
  Tolerance 2e-4, the same keypoints in the same order.
- DISK: keypoints and scores bit-equal here (the heatmap is the same convolution channel), descriptors
  within 5.2e-7 (a matrix product instead of the convolution). Tolerance 1e-5 for all three, not
  equality: a one-channel convolution may take another oneDNN kernel (another summation order) on
  another CPU.
- Matches, measured on pairs (0, 4), (20, 24), (40, 44): kornia's own features at 2 threads give
  its 1-thread matches exactly; so do ours at 1 thread (ALIKED and DISK) and DISK's at 2. ALIKED's at
  2 threads changed 1 of 175 mutual-NN matches and 2 of 135 LightGlue matches of pair (0, 4) (the
  others exact): a descriptor rounded differently tips a near tie. Tolerance: 98 % of the NN and 95 %
  of the LightGlue matches in common.
"""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
cv2 = pytest.importorskip("cv2")

from forestbench.baselines import aliked, disk, get_baseline  # noqa: E402
from forestbench.baselines.base import image_size_wh, image_to_tensor  # noqa: E402
from forestbench.core.types import Features, View  # noqa: E402

K = 512
FEATURE_TOL = {"aliked": 2e-4, "disk": 1e-5}
NN_COMMON, LIGHTGLUE_COMMON = 0.98, 0.95


@pytest.fixture(scope="module")
def frames(tartanair_sample):
    paths = [tartanair_sample / "image_left" / f"{i:06d}_left.png" for i in (0, 4)]
    return [np.ascontiguousarray(cv2.imread(str(p))[:, :, ::-1]) for p in paths]


@pytest.fixture
def threads():
    before = torch.get_num_threads()
    yield torch.set_num_threads
    torch.set_num_threads(before)


def _kornia(features: str, model, x):
    if features == "aliked":
        f = model(x)[0]
        return f.keypoints, f.keypoint_scores, f.descriptors
    f = model(x, n=K, window_size=5, score_threshold=0.0, pad_if_not_divisible=True)[0]
    return f.keypoints, f.detection_scores, f.descriptors


def _ours(features: str, model, x):
    if features == "aliked":
        return aliked.aliked_maps(model, x)
    return disk.disk_maps(model, x, K, 5, 0.0)


def _as_features(out, image) -> Features:
    kpts, scores, desc = (t.numpy() for t in out)
    order = np.argsort(-scores, kind="stable")
    return Features(kpts[order], scores[order], desc[order], image_size_wh(image))


def _pairs(m) -> set:
    return set(zip(m.idx0.tolist(), m.idx1.tolist()))


@pytest.fixture(scope="module", params=["aliked", "disk"])
def outputs(request, aliked_weights_dir, frames):
    """{(side, threads): [(kpts, scores, desc) per frame]} for kornia's forward and ours, + baselines."""
    features = request.param
    lg = get_baseline(f"{features}-lightglue", max_keypoints=K, weights_dir=aliked_weights_dir)
    nn = get_baseline(f"{features}-nn", max_keypoints=K, weights_dir=aliked_weights_dir)
    before = torch.get_num_threads()
    out = {}
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            with torch.inference_mode():
                for side, fn in (("kornia", _kornia), ("ours", _ours)):
                    out[side, n] = [fn(features, lg.extractor, image_to_tensor(f)) for f in frames]
    finally:
        torch.set_num_threads(before)
    return features, out, lg, nn


@pytest.mark.parametrize("n_threads", [1, 2])
def test_features_are_kornias_within_rounding(outputs, n_threads):
    features, out, _, _ = outputs
    tol = FEATURE_TOL[features]
    for ref, got in zip(out["kornia", 1], out["ours", n_threads]):
        assert got[0].shape == ref[0].shape and got[2].shape == ref[2].shape
        for name, a, b in zip(("keypoints", "scores", "descriptors"), ref, got):
            assert float((a - b).abs().max()) <= tol, (features, name)


def test_the_baselines_extract_through_our_forward(outputs, frames, threads):
    features, out, lg, nn = outputs
    threads(1)
    for b in (lg, nn):
        got = b.extract(View(frames[0]))
        want = _as_features(out["ours", 1][0], frames[0])
        np.testing.assert_allclose(got.keypoints, want.keypoints, atol=FEATURE_TOL[features])
        np.testing.assert_allclose(got.descriptors, want.descriptors, atol=FEATURE_TOL[features])


@pytest.mark.parametrize("n_threads", [1, 2])
def test_matches_are_kornias(outputs, frames, threads, n_threads):
    features, out, lg, nn = outputs
    threads(1)
    ref = [_as_features(o, f) for o, f in zip(out["kornia", 1], frames)]
    got = [_as_features(o, f) for o, f in zip(out["ours", n_threads], frames)]
    for b, share in ((nn, NN_COMMON), (lg, LIGHTGLUE_COMMON)):
        want, have = _pairs(b.match(*ref)), _pairs(b.match(*got))
        assert len(want) > 50  # a pair both match, so the share means something
        assert len(want & have) >= share * max(len(want), len(have)), (b.name, len(want), len(have))


def test_aliked_feature_map_read_at_pixels_is_kornias_dense_map():
    """The map ALIKED's descriptor head reads, never built (aliked._FeatureMap), equals kornia's dense
    map at every pixel, and the score map kornia's, on an image whose sides are not multiples of 32
    (padding on all four sides) and random weights. Tolerance 1e-5: float rounding of the score
    head's first convolution split per branch and of the interpolation written out (measured: 1.5e-7
    for the map, 6e-8 for the scores); the padding offset one pixel off moves the map by 0.34."""
    torch.manual_seed(0)
    model = aliked.build_aliked({"model_name": "aliked-n16"}).eval()
    x = torch.rand(1, 3, 75, 110)
    with torch.inference_mode():
        want_map, want_score = model.extract_dense_map(x)
        fmap, score = aliked._dense_maps(model, x)
        c, h, w = fmap.shape
        assert (c, h, w) == tuple(want_map.shape[1:])
        ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
        got_map = torch.nn.functional.normalize(fmap.at(ys, xs), dim=-1).permute(2, 0, 1)
    assert float((got_map - want_map[0]).abs().max()) <= 1e-5
    assert float((score - want_score).abs().max()) <= 1e-5


def test_aliked_heads_it_cannot_split_run_through_kornias_forward():
    """A score head whose first layer has a bias (the per-branch split would add it four times) or
    an SDDH head with a mask is not what aliked_maps reads: it runs kornia's forward, bit-equal."""
    torch.manual_seed(0)
    x = torch.rand(1, 3, 64, 96)
    model = aliked.build_aliked({"model_name": "aliked-n16", "max_num_keypoints": 64}).eval()
    assert aliked._reads_like_kornia_0_9(model)
    first = model.score_head[0]
    model.score_head[0] = torch.nn.Conv2d(first.in_channels, first.out_channels, 1, bias=True)
    assert not aliked._reads_like_kornia_0_9(model)
    with torch.inference_mode():
        want = model(x)[0]
        got = aliked.aliked_maps(model, x)
    for a, b in zip(got, (want.keypoints, want.keypoint_scores, want.descriptors)):
        assert torch.equal(a, b)
    model.score_head[0] = first
    model.desc_head.mask = True
    assert not aliked._reads_like_kornia_0_9(model)
    model.desc_head.mask = False
    for i in range(1, 5):  # a model without the four branches the split reads
        delattr(model, f"conv{i}")
    assert not aliked._reads_like_kornia_0_9(model)
