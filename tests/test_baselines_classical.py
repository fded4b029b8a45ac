"""sift-nn / orb-nn feature contracts (no torch needed)."""

from __future__ import annotations

import numpy as np
import pytest

from forestbench.baselines import get_baseline
from forestbench.core.types import View


@pytest.fixture(scope="module")
def texture():
    import cv2

    rng = np.random.default_rng(3)
    g = sum(cv2.GaussianBlur(rng.normal(size=(160, 200)).astype(np.float32), (0, 0), s) * s for s in (1, 3))
    g = ((g - g.min()) / (g.max() - g.min()) * 255).astype(np.uint8)
    return np.repeat(g[..., None], 3, axis=2)


@pytest.mark.parametrize("name,dtype,dim", [("sift-nn", np.float32, 128), ("orb-nn", np.uint8, 32)])
def test_features_contract(texture, name, dtype, dim):
    b = get_baseline(name, max_keypoints=50)
    f = b.extract(View(texture))
    assert 0 < len(f) <= 50
    assert (
        f.keypoints.dtype == np.float32
        and f.descriptors.dtype == dtype
        and f.descriptors.shape == (len(f), dim)
    )
    assert f.image_size_wh == (200, 160)
    assert (np.diff(f.scores) <= 0).all()
    assert set(f.extra) == {"scales", "oris"} and all(v.shape == (len(f),) for v in f.extra.values())
    assert (np.abs(f.extra["oris"]) <= 2 * np.pi + 1e-5).all()
    # Matching an image with itself pairs every keypoint with itself
    # (or with its duplicate at another orientation).
    m = b.match(f, f)
    assert len(m) > 0.8 * len(f)
    np.testing.assert_allclose(m.kpts0, m.kpts1, atol=1e-6)


def test_root_sift_descriptors_are_unit_l2(texture):
    f = get_baseline("sift-nn", root_sift=True, max_keypoints=30).extract(View(texture))
    np.testing.assert_allclose(np.linalg.norm(f.descriptors, axis=1), 1.0, atol=1e-5)


def test_ratio_threshold_changes_the_match_count(texture):
    import cv2

    H = np.array([[1.0, 0.05, 4.0], [-0.05, 1.0, 2.0], [0.0, 0.0, 1.0]])
    img1 = cv2.warpPerspective(texture, H, texture.shape[1::-1])
    strict = get_baseline("sift-nn", ratio_th=0.5).match_images(texture, img1)
    loose = get_baseline("sift-nn", ratio_th=None).match_images(texture, img1)
    assert len(strict) < len(loose)


@pytest.mark.parametrize("name", ["sift-nn", "orb-nn"])
def test_blank_image_gives_empty_matches(name):
    blank = np.full((64, 64, 3), 128, np.uint8)
    m = get_baseline(name).match_images(blank, blank)
    assert len(m) == 0 and m.idx0.dtype == np.int64 and m.kpts0.shape == (0, 2)
