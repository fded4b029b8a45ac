"""Label semantics on analytic cases, equivalence with a dense reference, and memory that grows with N."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

from forestbench.core.conventions import IGNORED, UNMATCHED
from forestbench.loaders.labels import label_depth, label_homography, project_with_depth, reprojection_errors

K = np.array([[100.0, 0, 63.5], [0, 100.0, 47.5], [0, 0, 1]])
W, H = 128, 96


def _grid(step=16, margin=12):
    ys, xs = np.mgrid[margin : H - margin : step, margin : W - margin : step]
    return np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float32)


def _shift_pose(tx):
    T = np.eye(4)
    T[0, 3] = tx
    return T


def test_homography_known_shift():
    k0 = _grid()
    Ht = np.array([[1.0, 0, 2], [0, 1, 0], [0, 0, 1]])
    m0, m1 = label_homography(Ht, k0, k0 + [2, 0], (W, H), (W, H))
    np.testing.assert_array_equal(m0, np.arange(len(k0)))
    np.testing.assert_array_equal(m1, np.arange(len(k0)))
    assert m0.dtype == np.int64 and m1.dtype == np.int64
    # The other image's keypoints 4 px off: a near miss, ignored; 10 px off (grid step 16): unmatched.
    m0, m1 = label_homography(np.eye(3), k0, k0 + [4, 0], (W, H), (W, H))
    assert (m0 == IGNORED).all() and (m1 == IGNORED).all()
    m0, m1 = label_homography(np.eye(3), k0, k0 + [8, 0], (W, H), (W, H))
    assert (m0 == UNMATCHED).all()


def test_homography_points_leaving_the_image_are_unmatched():
    k0 = np.array([[10.0, 10.0], [100.0, 50.0]], np.float32)
    Ht = np.array([[1.0, 0, 60], [0, 1, 0], [0, 0, 1]])  # second point lands at x=160 > W
    k1 = np.array([[70.0, 10.0]], np.float32)
    m0, m1 = label_homography(Ht, k0, k1, (W, H), (W, H))
    assert m0.tolist() == [0, UNMATCHED] and m1.tolist() == [0]


def test_depth_known_shift_plane():
    # Camera 1 sits 0.1 m to the right: points at 5 m move 100 * 0.1 / 5 = 2 px to the left.
    depth = np.full((H, W), 5.0, np.float32)
    k0 = _grid()
    T = _shift_pose(-0.1)
    proj = project_with_depth(k0, depth, K, K, T, depth)
    np.testing.assert_allclose(proj, k0 - [2, 0], atol=1e-4)
    m0, m1 = label_depth(k0, k0 - [2, 0], depth, depth, K, K, T)
    np.testing.assert_array_equal(m0, np.arange(len(k0)))
    np.testing.assert_array_equal(m1, np.arange(len(k0)))
    err = reprojection_errors(k0, k0 - [1, 0], depth, K, K, T, depth)
    np.testing.assert_allclose(err, 1.0, atol=1e-4)


def test_depth_invalid_is_ignored_and_far_is_unmatched():
    depth0 = np.full((H, W), 5.0, np.float32)
    depth0[:, :40] = np.nan  # no depth on the left (sky)
    depth1 = np.full((H, W), 5.0, np.float32)
    k0 = np.array([[20.0, 40.0], [80.0, 40.0]], np.float32)
    k1 = np.array([[20.0, 40.0], [110.0, 80.0]], np.float32)
    m0, m1 = label_depth(k0, k1, depth0, depth1, K, K, np.eye(4))
    assert m0.tolist() == [IGNORED, UNMATCHED]  # no depth -> ignored; nothing within 5 px -> unmatched
    # k1[0] has depth in image 1 and projects onto k0[0], but k0[0] has no depth: no positive possible.
    assert m1[0] != 0


def test_occluder_removes_positives_only_with_the_check():
    # A pure rotation (here: none) has no parallax, so projections ignore depth and only the
    # occlusion check can tell that camera 1 sees an occluder at 1 m instead of the wall at 5 m.
    depth0 = np.full((H, W), 5.0, np.float32)
    depth1 = depth0.copy()
    depth1[30:70, 40:90] = 1.0
    k0 = _grid()
    hidden = (k0[:, 0] >= 40) & (k0[:, 0] <= 89) & (k0[:, 1] >= 30) & (k0[:, 1] <= 69)
    assert hidden.any() and (~hidden).any()
    m0, m1 = label_depth(k0, k0.copy(), depth0, depth1, K, K, np.eye(4))
    assert (m0[hidden] == IGNORED).all() and (m1[hidden] == IGNORED).all()
    np.testing.assert_array_equal(m0[~hidden], np.flatnonzero(~hidden))
    m0_off, _ = label_depth(k0, k0.copy(), depth0, depth1, K, K, np.eye(4), occlusion=False)
    np.testing.assert_array_equal(m0_off, np.arange(len(k0)))
    # A 10 % relative tolerance: an occluder at 4.6 m (8 % off) is not an occluder.
    depth1[30:70, 40:90] = 4.6
    m0, _ = label_depth(k0, k0.copy(), depth0, depth1, K, K, np.eye(4))
    np.testing.assert_array_equal(m0, np.arange(len(k0)))


def test_colour_change_removes_positive_on_both_sides():
    rng = np.random.default_rng(0)
    img0 = np.full((H, W, 3), 120, np.uint8)
    img1 = img0.copy()
    depth = np.full((H, W), 5.0, np.float32)
    k0 = _grid()
    k1 = k0.copy()
    changed = np.zeros(len(k0), bool)
    changed[rng.choice(len(k0), 5, replace=False)] = True
    for x, y in k1[changed].astype(int):
        img1[y, x] = (120, 140, 120)  # a leaf moved in: 20 > 10 units of RGB difference
    for x, y in k1[~changed][:3].astype(int):
        img1[y, x] = (125, 125, 120)  # 7.1 units: below the threshold, kept
    m0, m1 = label_depth(k0, k1, depth, depth, K, K, np.eye(4), image0=img0, image1=img1)
    assert (m0[changed] == IGNORED).all() and (m1[changed] == IGNORED).all()
    np.testing.assert_array_equal(m0[~changed], np.flatnonzero(~changed))
    m0, _ = label_depth(k0, k1, depth, depth, K, K, np.eye(4), image0=img0, image1=img1, colour_th=None)
    np.testing.assert_array_equal(m0, np.arange(len(k0)))


def test_colour_filter_with_per_frame_colours_equals_sampling_the_positives():
    from forestbench.core.geometry import sample_image
    from forestbench.loaders.labels import colour_filter

    rng = np.random.default_rng(3)
    img0, img1 = (rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for _ in range(2))
    k0 = rng.uniform(0, [W - 1, H - 1], (200, 2))
    k1 = rng.uniform(0, [W - 1, H - 1], (180, 2))
    m0 = np.full(200, UNMATCHED)
    m0[:150] = rng.permutation(180)[:150]
    m1 = np.full(180, UNMATCHED)
    m1[m0[:150]] = np.arange(150)
    a0, a1, b0, b1 = m0.copy(), m1.copy(), m0.copy(), m1.copy()
    colour_filter(a0, a1, k0, k1, img0, img1, 60.0)
    colour_filter(
        b0, b1, k0, k1, img0, img1, 60.0, colours0=sample_image(img0, k0), colours1=sample_image(img1, k1)
    )
    assert 0 < (a0 == IGNORED).sum() < 150  # the threshold splits the random colours
    np.testing.assert_array_equal(a0, b0)
    np.testing.assert_array_equal(a1, b1)


def _dense_reference(k0, k1, proj0, proj1, vis0, vis1, valid0, valid1, pos=3.0, neg=5.0):
    """The rule of REFERENCE.md s5 written with the full N0 x N1 matrix (as the LightGlue authors do)."""
    d0 = ((proj0[:, None] - k1[None]) ** 2).sum(-1)
    d1 = ((k0[:, None] - proj1[None]) ** 2).sum(-1)
    d0 = np.where(np.isnan(d0), np.inf, d0)
    d1 = np.where(np.isnan(d1), np.inf, d1)
    dist = np.maximum(d0, d1)
    dist = np.where(vis0[:, None] & vis1[None], dist, np.inf)
    a0, a1 = dist.argmin(1), dist.argmin(0)
    pos0 = (a1[a0] == np.arange(len(k0))) & (dist[np.arange(len(k0)), a0] < pos**2)
    m0 = np.full(len(k0), IGNORED)
    m1 = np.full(len(k1), IGNORED)
    m0[valid0 & (d0.min(1) > neg**2)] = UNMATCHED
    m1[valid1 & (d1.min(0) > neg**2)] = UNMATCHED
    m0[pos0] = a0[pos0]
    m1[a0[pos0]] = np.flatnonzero(pos0)
    return m0, m1


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_dense_reference_on_clustered_points(seed):
    from forestbench.core.geometry import inside_image, warp_homography

    rng = np.random.default_rng(seed)
    # Clustered keypoints (many within 3 px of each other) make argmin ties and conflicts likely.
    c = rng.uniform(0, [W, H], size=(40, 2))
    k0 = (c[rng.integers(0, 40, 300)] + rng.normal(0, 2, (300, 2))).astype(np.float32)
    k1 = (c[rng.integers(0, 40, 280)] + rng.normal(0, 2, (280, 2)) + [1.5, -1]).astype(np.float32)
    Hm = np.array([[1.0, 0.02, 1.5], [-0.01, 1.0, -1.0], [1e-4, 0, 1]])
    m0, m1 = label_homography(Hm, k0, k1, (W, H), (W, H))
    p0 = warp_homography(Hm, k0)
    p1 = warp_homography(np.linalg.inv(Hm), k1)
    r0, r1 = _dense_reference(
        k0.astype(float),
        k1.astype(float),
        p0,
        p1,
        inside_image(p0, (W, H)),
        inside_image(p1, (W, H)),
        np.ones(300, bool),
        np.ones(280, bool),
    )
    np.testing.assert_array_equal(m0, r0)
    np.testing.assert_array_equal(m1, r1)
    assert (m0 >= 0).sum() > 20  # the case is not trivially empty


def test_empty_keypoints():
    depth = np.full((H, W), 5.0, np.float32)
    m0, m1 = label_depth(np.zeros((0, 2)), _grid(), depth, depth, K, K, np.eye(4))
    assert m0.shape == (0,) and (m1 == UNMATCHED).all()
    # With the colour filter too (a frame where the detector finds nothing, e.g. ORB on a flat image).
    img = np.zeros((H, W, 3), np.uint8)
    m0, m1 = label_depth(np.zeros((0, 2)), _grid(), depth, depth, K, K, np.eye(4), image0=img, image1=img)
    assert m0.shape == (0,) and (m1 == UNMATCHED).all()


def test_sample_image_nearest_pixel_and_no_keypoint():
    from forestbench.core.geometry import sample_image

    img = np.arange(4 * 5 * 3, dtype=np.uint8).reshape(4, 5, 3)
    got = sample_image(img, np.array([[0.4, 0.4], [3.6, 1.2], [9.0, -2.0]]))  # the last is clipped
    np.testing.assert_array_equal(got, [img[0, 0], img[1, 4], img[0, 4]])
    assert sample_image(img, np.zeros((0, 2))).shape == (0, 3)
    assert sample_image(img[..., 0], np.zeros((0, 2))).shape == (0, 1)
    np.testing.assert_array_equal(sample_image(img[..., 0], np.array([[1.0, 2.0]])), [[img[2, 1, 0]]])


def _peak_traced_mb(fn) -> float:
    """The peak of the memory numpy and Python allocate while ``fn()`` runs, in MB (tracemalloc)."""
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1] / 1e6
    finally:
        tracemalloc.stop()


def test_labels_of_2048_keypoints_never_build_the_dense_matrix():
    """What keeps 2048 x 2048 labels fast (benchmarks/bench_labels.py times them): the mutual nearest
    neighbours come from KD-trees, so memory grows with N, not N0 x N1. One dense 2048 x 2048 float64
    matrix is 33.6 MB; the KD-tree path peaks at 0.8 MB here (numpy 2, this CPU or any)."""
    rng = np.random.default_rng(0)
    h, w = 480, 640
    Kb = np.array([[320.0, 0, 320], [0, 320, 240], [0, 0, 1]])
    depth0 = rng.uniform(3, 20, (h, w)).astype(np.float32)
    img = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)

    def peak(n):
        k0 = rng.uniform(0, [w - 1, h - 1], (n, 2)).astype(np.float32)
        k1 = rng.uniform(0, [w - 1, h - 1], (n, 2)).astype(np.float32)

        def run():
            label_depth(k0, k1, depth0, depth0, Kb, Kb, np.eye(4), image0=img, image1=img)

        run()  # warm-up: imports and caches are not the labels' memory
        return _peak_traced_mb(run)

    p2048, p8192 = peak(2048), peak(8192)
    assert p2048 < 2048 * 2048 * 8 / 1e6 / 8, p2048  # an eighth of one dense matrix
    assert p8192 / p2048 < 8, (p2048, p8192)  # linear (4x the keypoints), not quadratic (16x)


def test_raw_depth_with_sky_and_zeros_is_cleaned():
    depth = np.full((H, W), 5.0, np.float32)
    depth[:, :40] = 1e4  # raw TartanAir sky
    depth[:, 40:50] = 0.0  # zero-filled holes
    k = np.array([[20.0, 40.0], [45.0, 40.0], [80.0, 40.0]], np.float32)
    m0, _ = label_depth(k, k.copy(), depth, depth, K, K, np.eye(4))
    assert m0.tolist() == [IGNORED, IGNORED, 2]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_knn_candidates_equal_the_radius_search(seed):
    """The one bounded k-NN search (with the exhaustive fallback for saturated rows) labels exactly
    like the radius search of every row (knn=0), on dense, clustered and duplicated keypoints."""
    from scipy.spatial import cKDTree

    from forestbench.loaders.labels import LABEL_KNN, _assign_labels

    rng = np.random.default_rng(seed)
    w, h, n0, n1 = 640, 480, 2048, 1900
    centres = rng.uniform(0, [w, h], (120, 2))

    def points(n):
        clustered = centres[rng.integers(0, len(centres), n // 2)] + rng.normal(0, 1.2, (n // 2, 2))
        pts = np.concatenate([clustered, rng.uniform(0, [w, h], (n - n // 2, 2))]).astype(np.float32)
        pts[:60] = pts[60:120]  # one location, several orientations (as SIFT reports them)
        return pts.astype(np.float64)

    k0, k1 = points(n0), points(n1)
    proj0 = k0 + rng.normal(0, 1.0, (n0, 2)) + [0.7, -0.4]
    proj1 = k1 + rng.normal(0, 1.0, (n1, 2)) - [0.7, -0.4]
    proj0[rng.random(n0) < 0.05] = np.nan
    proj1[rng.random(n1) < 0.05] = np.nan
    vis0, vis1 = rng.random(n0) < 0.9, rng.random(n1) < 0.9
    val0, val1 = rng.random(n0) < 0.95, rng.random(n1) < 0.95
    args = (k0, k1, proj0, proj1, vis0, vis1, val0, val1, 3.0, 5.0)
    fin0 = np.isfinite(proj0).all(1)
    crowded = cKDTree(k1).query_ball_point(proj0[fin0], 3.0, return_length=True)
    assert (crowded >= LABEL_KNN).sum() > 50  # saturated rows: the fallback is exercised
    for unmatched1 in (True, False):
        ref0, ref1 = _assign_labels(*args, unmatched1=unmatched1, knn=0)
        assert (ref0 >= 0).sum() > 200 and (ref0 == UNMATCHED).sum() > 20 and (ref0 == IGNORED).sum() > 200
        for knn in (1, 2, LABEL_KNN, 64):
            trees = {"tree_k0": cKDTree(k0), "tree_k1": cKDTree(k1)} if knn == LABEL_KNN else {}
            got0, got1 = _assign_labels(*args, unmatched1=unmatched1, knn=knn, **trees)
            np.testing.assert_array_equal(got0, ref0)
            np.testing.assert_array_equal(got1, ref1)


class _FakePairs:
    """Two pairs (gaps 1 and 5) whose geometric and colour-filtered labels are given by hand."""

    gap = np.array([1, 5])

    def __getitem__(self, i):
        from types import SimpleNamespace

        return SimpleNamespace(image0=np.zeros((8, 8, 3), np.uint8), image1=np.zeros((8, 8, 3), np.uint8))

    def label(self, i, kpts0, kpts1, colour_th=None):
        assert i == 0, "the gap-5 pair is not static and must be skipped"
        if colour_th is None:
            return np.array([0, 1, 2, UNMATCHED, 4]), None
        # two of the four geometric positives fail the colour check; -1 stays -1
        return np.array([0, IGNORED, 2, UNMATCHED, IGNORED]), None


def test_colour_filter_cost_counts_removed_geometric_positives():
    from forestbench.loaders.labels import colour_filter_cost

    got = colour_filter_cost(
        _FakePairs(), colour_th=10.0, max_gap=3, keypoints=lambda img, n: np.zeros((5, 2))
    )
    assert got == {"pairs": 1, "positives": 4, "removed": 2, "fraction": 0.5, "colour_th": 10.0, "max_gap": 3}


def test_colour_filter_cost_on_a_static_synthetic_pair_set(tmp_path, capsys):
    from forestbench.cli import main as cli
    from forestbench.loaders.labels import colour_filter_cost
    from forestbench.loaders.pairset import PairSet

    from helpers import build_synth_pairset

    path = build_synth_pairset(tmp_path, frames=4, dynamic=False, max_gap=2)
    with PairSet.open(path) as ps:
        default = colour_filter_cost(ps, max_pairs=3)
        never = colour_filter_cost(ps, colour_th=1e9, max_pairs=3)  # no colour difference is that large
        always = colour_filter_cost(ps, colour_th=-1.0, max_pairs=3)  # every distance exceeds -1
    assert default["pairs"] == 3 and default["positives"] > 50
    assert never["removed"] == 0 and always["removed"] == always["positives"] == default["positives"]
    assert 0.0 < default["fraction"] < 1.0  # keypoints on strong gradients: some exact positives fail
    capsys.readouterr()
    assert cli(["data", "info", str(path), "--colour-cost", "3"]) == 0
    assert (
        f"colour filter   removes {100 * default['fraction']:.1f} % of {default['positives']} geometric "
        f"positives (threshold 10, 3 pairs with gap <= 3"
    ) in capsys.readouterr().out
