"""Synthetic forest generator: layout, determinism, exact depth/pose consistency, dynamic leaves, errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from forestbench.core.conventions import inv_T, ned_to_cv, pose7_to_T, relative_pose_0to1
from forestbench.core.errors import CacheExistsError, ConfigError
from forestbench.loaders import _synth_render as R
from forestbench.loaders import synthetic as S

W, H = 160, 120


@pytest.fixture(autouse=True)
def _one_thread():
    # The renderer is numpy only (no torch); keep OpenCV's SIFT/PNG coding on one core too.
    import cv2

    cv2.setNumThreads(1)


@pytest.fixture(scope="module")
def stereo_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth")
    dirs = S.generate(out, sequences=2, frames=5, seed=7, stereo=True, width=W, height=H, progress=False)
    return out, dirs


@pytest.fixture(scope="module")
def hard_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth_hard")
    dirs = S.generate(out, frames=6, seed=3, dynamic=True, width=W, height=H, progress=False)
    return out, dirs


def _unproject(uv, z, K):
    return np.c_[(uv - K[:2, 2]) / np.diag(K)[:2] * z[:, None], z]


def _project(X, K):
    return X[:, :2] / X[:, 2:] * np.diag(K)[:2] + K[:2, 2]


def _read_pose(path):
    return pose7_to_T(np.loadtxt(path))


# ------------------------------------------------------------------------------------------ layout
def test_layout_matches_tartanair(stereo_run):
    import cv2

    out, dirs = stereo_run
    assert dirs == [out / "synthforest" / "Easy" / "P000", out / "synthforest" / "Easy" / "P001"]
    for d in dirs:
        for cam in ("left", "right"):
            poses = np.loadtxt(d / f"pose_{cam}.txt")
            assert poses.shape == (5, 7)
            np.testing.assert_allclose(np.linalg.norm(poses[:, 3:], axis=1), 1.0, atol=1e-12)
            for i in range(5):
                img = cv2.imread(str(d / f"image_{cam}" / f"{i:06d}_{cam}.png"), cv2.IMREAD_UNCHANGED)
                assert img.shape == (H, W, 3) and img.dtype == np.uint8
                depth = np.load(d / f"depth_{cam}" / f"{i:06d}_{cam}_depth.npy")
                assert depth.shape == (H, W) and depth.dtype == np.float32
                assert np.isfinite(depth).all() and depth.min() > 0.5
        meta = json.loads((d / "synth.json").read_text())
        np.testing.assert_allclose(meta["K"], [[80, 0, 80], [0, 80, 60], [0, 0, 1]])
    # Two sequences are two different forests.
    a = np.load(dirs[0] / "depth_left" / "000000_left_depth.npy")
    b = np.load(dirs[1] / "depth_left" / "000000_left_depth.npy")
    assert not np.array_equal(a, b)


def test_loader_reads_it(stereo_run):
    tartanair = pytest.importorskip("forestbench.loaders.tartanair")
    _, dirs = stereo_run
    K = S.intrinsics(W, H)
    traj = tartanair.read_trajectory(dirs[0], "left", K=K)
    assert len(traj) == 5 and tuple(traj.size_wh) == (W, H)
    np.testing.assert_allclose(traj.T_c2w, ned_to_cv(_read_pose(dirs[0] / "pose_left.txt")))
    right = tartanair.read_trajectory(dirs[0], "right", K=K)
    assert len(right) == 5


def test_intrinsics_scale_like_tartanair():
    np.testing.assert_array_equal(S.intrinsics(640, 480), [[320, 0, 320], [0, 320, 240], [0, 0, 1]])
    np.testing.assert_array_equal(S.intrinsics(320, 240), [[160, 0, 160], [0, 160, 120], [0, 0, 1]])


# ------------------------------------------------------------------------------------------ determinism
def test_same_arguments_same_bytes(tmp_path):
    kw = dict(frames=2, seed=11, dynamic=True, width=64, height=48, progress=False)
    a = S.generate(tmp_path / "a", **kw)[0]
    b = S.generate(tmp_path / "b", **kw)[0]
    files_a = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    assert files_a == files_b and len(files_a) == 2 * 3 + 2
    for rel in files_a:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    c = S.generate(tmp_path / "c", **{**kw, "seed": 12})[0]
    assert (c / "pose_left.txt").read_bytes() != (a / "pose_left.txt").read_bytes()


# ------------------------------------------------------------------------------------------ geometry
def _hand_scene(trunks=(), ellipsoids=()):
    rng = np.random.default_rng(0)
    z3 = np.zeros((0, 3))
    tb = np.array([t[0] for t in trunks]).reshape(-1, 3) if trunks else z3
    return R.Scene(
        trunk_base=tb,
        trunk_axis=np.array([t[1] for t in trunks]).reshape(-1, 3) if trunks else z3,
        trunk_len=np.array([t[2] for t in trunks], float),
        trunk_radius=np.array([t[3] for t in trunks], float),
        trunk_tone=np.ones(len(trunks)),
        trunk_species=np.zeros(len(trunks), int),
        ell_center=np.array([e[0] for e in ellipsoids]).reshape(-1, 3) if ellipsoids else z3,
        ell_radii=np.array([e[1] for e in ellipsoids]).reshape(-1, 3) if ellipsoids else z3,
        ell_colour=np.full((len(ellipsoids), 3), 0.3, np.float32),
        palette=S._palette(rng),
        noise=R.Noise(rng),
    )


def test_ray_casting_on_hand_computed_scenes():
    """Level camera 2 m above the ground looking north (NED identity rotation)."""
    K = S.intrinsics(W, H)
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.0, -2.0]
    _, depth = R.render_static(_hand_scene(), T, K, (W, H))
    # Ground row v (below the horizon row cy): planar depth = height * fy / (v - cy).
    for v in (61, 70, 119):
        np.testing.assert_allclose(depth[v], 2.0 * K[1, 1] / (v - K[1, 2]), rtol=1e-6)
    assert (depth[: int(K[1, 2]) + 1] == R.SKY_RENDER_DEPTH_M).all()  # at and above the horizon: sky
    # A vertical trunk of radius 0.3 m, 10 m ahead: the centre column sees it at 9.7 m.
    trunk = ((np.array([10.0, 0.0, 0.4]), np.array([0.0, 0.0, -1.0]), 12.0, 0.3),)
    _, depth = R.render_static(_hand_scene(trunks=trunk), T, K, (W, H))
    u = int(K[0, 2])
    np.testing.assert_allclose(depth[int(K[1, 2]), u], 9.7, rtol=1e-6)
    # Its image half-width is fx * 0.3 / sqrt(10^2 - 0.3^2) px; columns beyond see ground/sky.
    half = K[0, 0] * 0.3 / np.sqrt(100 - 0.09)
    row = depth[30]
    assert (row[u - int(half) + 1 : u + int(half)] < 10.0).all()
    assert (row[: u - int(np.ceil(half)) - 1] == R.SKY_RENDER_DEPTH_M).all()
    # A 4.4 m trunk from 0.4 m below ground ends 2 m above the camera: its top edge is at row
    # cy - fy * 2 / 9.7 in the centre column (sky above it, trunk below).
    short = ((np.array([10.0, 0.0, 0.4]), np.array([0.0, 0.0, -1.0]), 4.4, 0.3),)
    _, depth = R.render_static(_hand_scene(trunks=short), T, K, (W, H))
    v_top = K[1, 2] - K[1, 1] * 2.0 / 9.7
    assert depth[int(np.floor(v_top)), u] == R.SKY_RENDER_DEPTH_M
    np.testing.assert_allclose(depth[int(np.ceil(v_top)), u], 9.7, rtol=1e-6)
    # A sphere of radius 1 m, 5 m ahead at camera height: 4 m at the centre pixel.
    ball = ((np.array([5.0, 0.0, -2.0]), np.array([1.0, 1.0, 1.0])),)
    _, depth = R.render_static(_hand_scene(ellipsoids=ball), T, K, (W, H))
    np.testing.assert_allclose(depth[int(K[1, 2]), u], 4.0, rtol=1e-6)
    # An ellipsoid 2 m deep along x: 3 m.
    egg = ((np.array([5.0, 0.0, -2.0]), np.array([2.0, 0.5, 0.5])),)
    _, depth = R.render_static(_hand_scene(ellipsoids=egg), T, K, (W, H))
    np.testing.assert_allclose(depth[int(K[1, 2]), u], 3.0, rtol=1e-6)


def test_depth_pose_consistency_exact():
    """Unproject frame-0 pixels with their depth, move them with the poses, ray cast frame j there."""
    seq = S.make_sequence(5, 0, frames=8, width=W, height=H)
    K = seq.K
    _, d0, _ = seq.render(0)
    v, u = np.mgrid[0:H:3, 0:W:3]
    z0 = d0[v, u].astype(np.float64).ravel()
    uv0 = np.c_[u.ravel(), v.ravel()].astype(np.float64)
    keep = z0 < 1000.0
    uv0, z0 = uv0[keep], z0[keep]
    X0 = _unproject(uv0, z0, K)
    T_cv = ned_to_cv(seq.T_c2w_ned)
    checked = 0
    for j in (1, 4, 7):
        T_0toj = relative_pose_0to1(T_cv[0], T_cv[j])
        Xj = X0 @ T_0toj[:3, :3].T + T_0toj[:3, 3]
        uvj = _project(Xj, K)
        inside = (
            (Xj[:, 2] > 0.1)
            & (uvj[:, 0] >= 0)
            & (uvj[:, 0] <= W - 1)
            & (uvj[:, 1] >= 0)
            & (uvj[:, 1] <= H - 1)
        )
        zj = seq.depth_at(j, uvj[inside])
        visible = np.abs(zj - Xj[inside, 2]) < 1e-4 * Xj[inside, 2]
        # Most points are not occluded in frame j (the rest are hidden behind nearer trunks).
        assert visible.mean() > 0.7
        # Back from frame j with j's own depth: lands on the frame-0 pixel.
        Xb = _unproject(uvj[inside][visible], zj[visible], K)
        T_jto0 = inv_T(T_0toj)
        uvb = _project(Xb @ T_jto0[:3, :3].T + T_jto0[:3, 3], K)
        err = np.linalg.norm(uvb - uv0[inside][visible], axis=1)
        assert err.max() < 0.1 and np.median(err) < 1e-3
        checked += visible.sum()
    assert checked > 500


def test_depth_pose_consistency_from_files(stereo_run):
    """Same check on the written files only: NED pose file -> ned_to_cv -> T_0to1, .npy depth."""
    _, dirs = stereo_run
    d = dirs[0]
    K = S.intrinsics(W, H)
    T_cv = ned_to_cv(_read_pose(d / "pose_left.txt"))
    d0 = np.load(d / "depth_left" / "000000_left_depth.npy").astype(np.float64)
    d1 = np.load(d / "depth_left" / "000002_left_depth.npy").astype(np.float64)
    T_0to1 = inv_T(T_cv[2]) @ T_cv[0]
    v, u = np.mgrid[2 : H - 2 : 2, 2 : W - 2 : 2]
    uv0 = np.c_[u.ravel(), v.ravel()].astype(np.float64)
    z0 = d0[v, u].ravel()
    X1 = _unproject(uv0, z0, K) @ T_0to1[:3, :3].T + T_0to1[:3, 3]
    uv1 = _project(X1, K)
    ok = (
        (z0 < 1000)
        & (X1[:, 2] > 0.1)
        & (uv1[:, 0] >= 1)
        & (uv1[:, 0] < W - 2)
        & (uv1[:, 1] >= 1)
        & (uv1[:, 1] < H - 2)
    )
    x, y = uv1[ok, 0], uv1[ok, 1]
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    quad = np.stack([d1[y0, x0], d1[y0, x0 + 1], d1[y0 + 1, x0], d1[y0 + 1, x0 + 1]], axis=1)
    # Only smooth 2x2 neighbourhoods, where bilinear interpolation of depth is meaningful.
    smooth = (quad.max(1) - quad.min(1)) < 0.02 * quad.min(1)
    fx, fy = x - x0, y - y0
    zb = (
        quad[:, 0] * (1 - fx) * (1 - fy)
        + quad[:, 1] * fx * (1 - fy)
        + quad[:, 2] * (1 - fx) * fy
        + quad[:, 3] * fx * fy
    )
    rel = np.abs(zb - X1[ok, 2]) / X1[ok, 2]
    agree = smooth & (rel < 0.01)
    # Where it is smooth, the other frame's depth agrees unless the point is occluded there.
    assert agree.sum() > 300 and agree.sum() > 0.8 * smooth.sum()
    assert np.median(rel[agree]) < 1e-3
    Xb = _unproject(uv1[ok][agree], zb[agree], K)
    T_1to0 = inv_T(T_0to1)
    uvb = _project(Xb @ T_1to0[:3, :3].T + T_1to0[:3, 3], K)
    err = np.linalg.norm(uvb - uv0[ok][agree], axis=1)
    assert np.median(err) < 0.05 and np.percentile(err, 90) < 0.1


def test_stereo_is_rectified_with_quarter_metre_baseline(stereo_run):
    _, dirs = stereo_run
    Tl = ned_to_cv(_read_pose(dirs[0] / "pose_left.txt"))
    Tr = ned_to_cv(_read_pose(dirs[0] / "pose_right.txt"))
    T_l2r = inv_T(Tr) @ Tl
    for T in T_l2r:
        np.testing.assert_allclose(T[:3, :3], np.eye(3), atol=1e-9)
        np.testing.assert_allclose(T[:3, 3], [-0.25, 0.0, 0.0], atol=1e-9)
    # A left pixel with depth z appears at u - fx * b / z on the same row of the right image.
    K = S.intrinsics(W, H)
    dl = np.load(dirs[0] / "depth_left" / "000001_left_depth.npy").astype(np.float64)
    seq = S.make_sequence(7, 0, frames=5, width=W, height=H)
    v, u = np.mgrid[0:H:4, 0:W:4]
    z = dl[v, u].ravel()
    uvr = np.c_[u.ravel() - K[0, 0] * 0.25 / z, v.ravel()]
    ok = (z < 1000) & (uvr[:, 0] >= 0)
    zr = seq.depth_at(1, uvr[ok], camera="right")
    assert np.mean(np.abs(zr - z[ok]) < 1e-4 * z[ok]) > 0.8


def test_trajectory_smooth_forward_and_clear_of_trunks():
    seq = S.make_sequence(0, 0, frames=60, width=W, height=H)
    T = seq.T_c2w_ned
    steps = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)
    assert steps.min() > 0.2 and steps.max() < 0.55
    fwd = T[:, :3, 0]
    yaw = np.unwrap(np.arctan2(fwd[:, 1], fwd[:, 0]))
    pitch = np.arcsin(-fwd[:, 2])
    assert np.ptp(yaw) > 0.05 and np.ptp(pitch) > 0.02
    # Smooth: the per-frame change of the forward axis is small and itself changes slowly.
    turn = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", fwd[1:], fwd[:-1]), -1, 1)))
    assert turn.max() < 8.0 and np.abs(np.diff(turn)).max() < 2.0
    # Camera moves forward along its own optical axis (mostly).
    assert np.mean(np.einsum("ij,ij->i", np.diff(T[:, :3, 3], axis=0), fwd[:-1]) / steps) > 0.8
    sc = seq.scene
    c = T[:, None, :3, 3] - sc.trunk_base[None]
    s = np.clip(np.einsum("fnk,nk->fn", c, sc.trunk_axis), 0, sc.trunk_len[None])
    dist = np.linalg.norm(c - s[..., None] * sc.trunk_axis[None], axis=2) - sc.trunk_radius[None]
    assert dist.min() >= S.CLEARANCE_M - 1e-6
    # Canopy/bush blobs never contain a camera centre.
    q = (T[:, None, :3, 3] - sc.ell_center[None]) / sc.ell_radii[None]
    assert (np.linalg.norm(q, axis=2) > 1.0).all()


# ------------------------------------------------------------------------------------------ appearance
def test_real_detector_finds_and_matches_keypoints():
    import cv2

    cv2.setNumThreads(1)
    seq = S.make_sequence(0, 0, frames=2, width=640, height=480)
    a, _, _ = seq.render(0)
    b, _, _ = seq.render(1)
    sift = cv2.SIFT_create()
    k0, f0 = sift.detectAndCompute(cv2.cvtColor(a, cv2.COLOR_RGB2GRAY), None)
    k1, f1 = sift.detectAndCompute(cv2.cvtColor(b, cv2.COLOR_RGB2GRAY), None)
    assert len(k0) > 300 and len(k1) > 300
    orb = cv2.ORB_create(nfeatures=2000)
    assert len(orb.detect(cv2.cvtColor(a, cv2.COLOR_RGB2GRAY), None)) > 300
    knn = cv2.BFMatcher().knnMatch(f0, f1, k=2)
    m = [x for x, y in knn if x.distance < 0.8 * y.distance]
    assert len(m) > 100
    p0 = np.float64([k0[x.queryIdx].pt for x in m])
    p1 = np.float64([k1[x.trainIdx].pt for x in m])
    T = relative_pose_0to1(ned_to_cv(seq.T_c2w_ned[0]), ned_to_cv(seq.T_c2w_ned[1]))
    t = T[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    Ki = np.linalg.inv(seq.K)
    F = Ki.T @ tx @ T[:3, :3] @ Ki
    x0, x1 = np.c_[p0, np.ones(len(p0))], np.c_[p1, np.ones(len(p1))]
    l1, l0 = x0 @ F.T, x1 @ F
    err = 0.5 * np.abs(np.sum(x1 * l1, 1)) * (1 / np.hypot(*l1[:, :2].T) + 1 / np.hypot(*l0[:, :2].T))
    assert np.mean(err < 1.0) > 0.6


def test_aliked_finds_keypoints(aliked_weights_dir):
    """The real ALIKED-t16 weights (BSD-3, in ../shared) detect structure in a synthetic frame."""
    torch = pytest.importorskip("torch")
    kf = pytest.importorskip("kornia.feature")
    from forestbench.baselines.weights import safe_torch_load

    torch.set_num_threads(1)
    model = kf.ALIKED("aliked-t16", max_num_keypoints=1024)
    model.load_state_dict(safe_torch_load(aliked_weights_dir / "aliked-t16.pth"))
    model.eval()
    img, _, _ = S.make_sequence(0, 0, frames=1, width=320, height=240).render(0)
    with torch.no_grad():
        feats = model(torch.from_numpy(img).permute(2, 0, 1)[None].float() / 255.0)
    kpts = feats[0].keypoints.numpy()
    assert len(kpts) > 100
    # Spread over the image, not stuck on one object: keypoints in at least 3 of 4 quadrants.
    quad = (kpts[:, 0] > 160).astype(int) + 2 * (kpts[:, 1] > 120).astype(int)
    assert len(np.unique(quad)) >= 3


def test_static_colours_agree_between_frames():
    """The colour filter (RGB distance > 10 drops a label) must keep true static matches."""
    seq = S.make_sequence(1, 0, frames=3, width=W, height=H)
    K = seq.K
    a, d0, _ = seq.render(0)
    b, _, _ = seq.render(1)
    v, u = np.mgrid[0:H:2, 0:W:2]
    z = d0[v, u].astype(np.float64).ravel()
    uv = np.c_[u.ravel(), v.ravel()].astype(np.float64)
    T = relative_pose_0to1(ned_to_cv(seq.T_c2w_ned[0]), ned_to_cv(seq.T_c2w_ned[1]))
    X1 = _unproject(uv, z, K) @ T[:3, :3].T + T[:3, 3]
    uv1 = _project(X1, K)
    ok = (z < 1000) & (uv1[:, 0] >= 0) & (uv1[:, 0] <= W - 1) & (uv1[:, 1] >= 0) & (uv1[:, 1] <= H - 1)
    z1 = seq.depth_at(1, uv1[ok])
    vis = np.abs(z1 - X1[ok, 2]) < 1e-4 * X1[ok, 2]
    q = np.round(uv1[ok][vis]).astype(int)
    c0 = a[v.ravel()[ok][vis], u.ravel()[ok][vis]].astype(float)
    c1 = b[q[:, 1], q[:, 0]].astype(float)
    diff = np.linalg.norm(c0 - c1, axis=1)
    assert np.median(diff) < 6.0 and np.mean(diff > 10) < 0.2
    # ...while the images are not flat: neighbouring pixels differ by more than that.
    assert np.median(np.abs(np.diff(a.astype(float), axis=1)).sum(-1)) > 2.0


def test_lighting_and_tint_vary_per_sequence():
    pals = [S.make_sequence(4, k, frames=2, width=W, height=H).scene.palette for k in range(3)]
    suns = np.stack([p.sun for p in pals])
    assert np.linalg.norm(suns[0] - suns[1]) > 1e-3 and np.linalg.norm(suns[1] - suns[2]) > 1e-3
    np.testing.assert_allclose(np.linalg.norm(suns, axis=1), 1.0)
    assert (suns[:, 2] < 0).all()  # the sun is above the horizon (NED: up is -z)
    assert not np.allclose(pals[0].tint, pals[1].tint)


def test_noise_is_smooth_seeded_and_bounded():
    n1 = R.Noise(np.random.default_rng(0))
    n2 = R.Noise(np.random.default_rng(0))
    p = np.random.default_rng(1).uniform(-50, 50, (2000, 3))
    a, b = n1.value3(p), n2.value3(p)
    np.testing.assert_array_equal(a, b)
    assert a.min() >= 0 and a.max() <= 1 and a.std() > 0.1
    # Continuity: a tiny step in world position changes the value very little.
    assert np.abs(n1.value3(p + 1e-4) - a).max() < 1e-2
    # Lattice points take exactly the table values (value noise interpolates them).
    lat = np.array([[3.0, 4.0, 5.0]])
    assert n1.value3(lat)[0] in set(n1._vals.tolist())
    f = n1.fbm(p[:, :2], (1.0, 2.0, 4.0), footprint=np.full(len(p), 10.0))
    np.testing.assert_allclose(f, 0.5)  # every octave is finer than a pixel: the mean remains


# ------------------------------------------------------------------------------------------ dynamic
def test_dynamic_leaves_in_rgb_not_in_depth(hard_run):
    import cv2

    _, dirs = hard_run
    d = dirs[0]
    assert d.parent.name == "Hard"
    seq = S.make_sequence(3, 0, frames=6, dynamic=True, width=W, height=H)
    covered = 0
    for i in range(6):
        img = cv2.imread(str(d / "image_left" / f"{i:06d}_left.png"))[:, :, ::-1]
        depth = np.load(d / "depth_left" / f"{i:06d}_left_depth.npy")
        mask = cv2.imread(str(d / "dynamic_mask" / f"{i:06d}_left_mask.png"), cv2.IMREAD_UNCHANGED)
        assert mask.dtype == np.uint8 and set(np.unique(mask)) <= {0, 255}
        rgb_static, depth_static = R.render_static(seq.scene, seq.camera_pose(i), seq.K, seq.size_wh)
        static = np.round(S._to_srgb(rgb_static) * 255).astype(np.uint8)
        # Depth is the static scene's everywhere, leaves or not.
        np.testing.assert_array_equal(depth, depth_static)
        m = mask > 0
        np.testing.assert_array_equal(img[~m], static[~m])
        if m.any():
            assert np.mean(np.abs(img[m].astype(int) - static[m]).sum(1) > 0) > 0.5
        covered += m.sum()
    assert covered > 20


def test_colour_filter_can_remove_leaf_pixels(hard_run):
    """Pixels on a leaf, reprojected with the static depth, land on something of another colour."""
    import cv2

    _, dirs = hard_run
    d = dirs[0]
    K = S.intrinsics(W, H)
    T_cv = ned_to_cv(_read_pose(d / "pose_left.txt"))
    diffs = []
    for i in range(5):
        a = cv2.imread(str(d / "image_left" / f"{i:06d}_left.png"))[:, :, ::-1].astype(float)
        b = cv2.imread(str(d / "image_left" / f"{i + 1:06d}_left.png"))[:, :, ::-1].astype(float)
        m = cv2.imread(str(d / "dynamic_mask" / f"{i:06d}_left_mask.png"), cv2.IMREAD_UNCHANGED) > 0
        z = np.load(d / "depth_left" / f"{i:06d}_left_depth.npy").astype(np.float64)
        v, u = np.nonzero(m & (z < 1000))
        if len(v) == 0:
            continue
        T = inv_T(T_cv[i + 1]) @ T_cv[i]
        uv1 = _project(_unproject(np.c_[u, v].astype(float), z[v, u], K) @ T[:3, :3].T + T[:3, 3], K)
        q = np.round(uv1).astype(int)
        ok = (q[:, 0] >= 0) & (q[:, 0] < W) & (q[:, 1] >= 0) & (q[:, 1] < H)
        diffs.append(np.linalg.norm(a[v[ok], u[ok]] - b[q[ok, 1], q[ok, 0]], axis=1))
    diffs = np.concatenate(diffs)
    assert len(diffs) > 20 and np.mean(diffs > 10) > 0.7


def test_stereo_dynamic_writes_both_masks(tmp_path):
    import cv2

    d = S.generate(
        tmp_path, frames=2, seed=3, dynamic=True, stereo=True, width=64, height=48, progress=False
    )[0]
    for i in range(2):
        for cam in ("left", "right"):
            m = cv2.imread(str(d / "dynamic_mask" / f"{i:06d}_{cam}_mask.png"), cv2.IMREAD_UNCHANGED)
            assert m.shape == (48, 64) and m.dtype == np.uint8


def test_leaves_move_between_frames():
    seq = S.make_sequence(3, 0, frames=4, dynamic=True, width=W, height=H)
    p0, p1 = seq.particles.positions(0), seq.particles.positions(1)
    step = np.linalg.norm(p1 - p0, axis=1)
    assert len(p0) > 50 and np.median(step) > 0.03
    assert ((-p1[:, 2]) >= 0).all() and ((-p1[:, 2]) <= seq.particles.top_m).all()


# ------------------------------------------------------------------------------------------ errors
def test_existing_trajectory_is_refused_unless_overwrite(tmp_path):
    kw = dict(frames=1, width=32, height=24, progress=False)
    d = S.generate(tmp_path, **kw)[0]
    stamp = (d / "pose_left.txt").read_bytes()
    with pytest.raises(CacheExistsError, match="P000"):
        S.generate(tmp_path, **kw)
    (d / "marker").write_text("old")
    S.generate(tmp_path, overwrite=True, **kw)
    assert not (d / "marker").exists() and (d / "pose_left.txt").read_bytes() == stamp
    assert sorted(p.name for p in d.parent.iterdir()) == ["P000"]
    # A Hard run beside it is a different folder, not a clash.
    assert S.generate(tmp_path, dynamic=True, **kw)[0].parent.name == "Hard"


def test_existing_second_sequence_refused_before_rendering(tmp_path):
    kw = dict(frames=1, width=32, height=24, progress=False)
    (tmp_path / "synthforest" / "Easy" / "P001").mkdir(parents=True)
    with pytest.raises(CacheExistsError, match="P001"):
        S.generate(tmp_path, sequences=2, **kw)
    assert not (tmp_path / "synthforest" / "Easy" / "P000").exists()


def test_interrupted_write_leaves_nothing(tmp_path, monkeypatch):
    calls = {"n": 0}
    real = S.Sequence.render

    def failing(self, i, camera="left"):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(self, i, camera)

    monkeypatch.setattr(S.Sequence, "render", failing)
    with pytest.raises(KeyboardInterrupt):
        S.generate(tmp_path, frames=3, width=32, height=24, progress=False)
    assert list((tmp_path / "synthforest" / "Easy").iterdir()) == []


def test_bad_arguments():
    with pytest.raises(ConfigError, match="frames"):
        S.make_sequence(0, 0, frames=0)
    with pytest.raises(ConfigError, match="unknown"):
        S.make_sequence(0, 0, frames=2, conf={"tress_per_m2": 1})
    with pytest.raises(ConfigError, match="sequences"):
        S.generate("/nonexistent-never-written", sequences=0)
    with pytest.raises(ConfigError, match="frames"):
        S.generate("/nonexistent-never-written", frames=0)
    with pytest.raises(ConfigError, match="size"):
        S.generate("/nonexistent-never-written", width=4)
    with pytest.raises(ConfigError, match="seed"):
        S.generate("/nonexistent-never-written", seed=-1)
    with pytest.raises(ConfigError, match="env"):
        S.generate("/nonexistent-never-written", env="../x")
    with pytest.raises(ConfigError, match="camera"):
        S.make_sequence(0, 0, frames=2, width=32, height=24).camera_pose(0, "middle")


# ------------------------------------------------------------------------------------------ difficulty knobs
def _render_pose(conf, frame=0, seed=2, pose_frame=None, frames=4):
    """Linear RGB and depth of one frame of a conf.

    ``pose_frame`` renders frame's time at another frame's pose."""
    seq = S.make_sequence(seed, 0, frames=frames, width=W, height=H, conf=conf)
    T = seq.camera_pose(frame if pose_frame is None else pose_frame)
    rgb, depth = R.render_static(seq.scene, T, seq.K, seq.size_wh, frame=frame)
    return seq, rgb, depth


def _grad_energy(img):
    g = img.astype(np.float64).mean(-1) if img.ndim == 3 else img.astype(np.float64)
    return float(np.mean(np.diff(g, axis=0) ** 2) + np.mean(np.diff(g, axis=1) ** 2))


def test_easy_preset_and_neutral_knobs_are_the_default(tmp_path):
    """preset="easy" and explicit neutral knob values give the default generator's bytes."""
    kw = dict(frames=2, seed=4, width=64, height=48, progress=False)
    a = S.generate(tmp_path / "a", **kw)[0]
    b = S.generate(tmp_path / "b", preset="easy", **kw)[0]
    assert b.parent.name == "Easy"
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file() and p.name != "synth.json")
    assert len(files) == 2 * 2 + 1
    for rel in files:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    meta_a, meta_b = (json.loads((d / "synth.json").read_text()) for d in (a, b))
    assert "preset" not in meta_a and "knobs_version" not in meta_a
    assert meta_b["preset"] == "easy" and meta_b["knobs_version"] == S.KNOBS_VERSION
    neutral = {
        k: S.default_conf[k]
        for k in (
            "turn_scale",
            "exposure_jitter",
            "cloud_shadow",
            "motion_blur",
            "haze_dist_m",
            "wind_m",
            "ground_texture",
            "repetitive_trunks",
        )
    }
    seq = S.make_sequence(4, 0, frames=2, width=64, height=48, conf=neutral)
    assert seq.scene.extra == {} and seq.exposure is None and seq.motion_blur == 0.0
    np.testing.assert_array_equal(
        seq.render(1)[0], S.make_sequence(4, 0, frames=2, width=64, height=48).render(1)[0]
    )


def test_hard_preset_layout_metadata_and_cli(tmp_path):
    from forestbench.cli import main

    assert (
        main(
            [
                "-q",
                "data",
                "synth",
                str(tmp_path),
                "--preset",
                "hard",
                "--frames",
                "2",
                "--width",
                "64",
                "--height",
                "48",
            ]
        )
        == 0
    )
    d = tmp_path / "synthforest" / "Hard" / "P000"
    meta = json.loads((d / "synth.json").read_text())
    assert meta["preset"] == "hard" and meta["dynamic"] is True and meta["knobs_version"] == S.KNOBS_VERSION
    assert meta["conf"]["motion_blur"] == S.PRESETS["hard"]["conf"]["motion_blur"]
    assert (d / "dynamic_mask" / "000001_left_mask.png").exists()
    with pytest.raises(ConfigError, match="preset"):
        S.generate(tmp_path / "x", preset="medium")
    with pytest.raises(ConfigError, match="motion_blur"):
        S.make_sequence(0, 0, frames=2, conf={"motion_blur": 2.0})


def test_hard_preset_keeps_depth_and_poses_exact():
    """Blur, exposure, clouds, haze and wind change colours only: the written depth is the sharp
    static scene at the frame's pose, and depth-projected points land on their true pixels."""
    seq = S.make_sequence(5, 0, frames=6, width=W, height=H, preset="hard")
    K, T_cv = seq.K, ned_to_cv(seq.T_c2w_ned)
    for i in (0, 3):
        img, depth, _ = seq.render(i)
        _, depth_static = R.render_static(seq.scene, seq.camera_pose(i), K, seq.size_wh)
        np.testing.assert_array_equal(depth, depth_static)
    _, d0, _ = seq.render(0)
    v, u = np.mgrid[0:H:3, 0:W:3]
    z0 = d0[v, u].astype(np.float64).ravel()
    uv0 = np.c_[u.ravel(), v.ravel()].astype(np.float64)
    keep = z0 < 1000.0
    T_01 = relative_pose_0to1(T_cv[0], T_cv[1])
    X1 = _unproject(uv0[keep], z0[keep], K) @ T_01[:3, :3].T + T_01[:3, 3]
    uv1 = _project(X1, K)
    inside = (
        (X1[:, 2] > 0.1) & (uv1[:, 0] >= 0) & (uv1[:, 0] <= W - 1) & (uv1[:, 1] >= 0) & (uv1[:, 1] <= H - 1)
    )
    z1 = seq.depth_at(1, uv1[inside])
    visible = np.abs(z1 - X1[inside, 2]) < 1e-4 * X1[inside, 2]
    assert visible.sum() > 300 and visible.mean() > 0.5


def test_faster_motion_and_turning():
    easy = S.make_sequence(0, 0, frames=30, width=W, height=H)
    hard = S.make_sequence(0, 0, frames=30, width=W, height=H, preset="hard")

    def per_frame(T):
        fwd = T[:, :3, 0]
        turn = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", fwd[1:], fwd[:-1]), -1, 1)))
        return np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1), turn

    (s_e, r_e), (s_h, r_h) = per_frame(easy.T_c2w_ned), per_frame(hard.T_c2w_ned)
    lo, hi = S.PRESETS["hard"]["conf"]["step_m"]
    assert np.median(s_h) > lo * 0.85 and s_h.max() < hi * 1.3 and np.median(s_h) > 1.5 * np.median(s_e)
    assert np.mean(r_h) > 1.5 * np.mean(r_e)
    # The plantation still keeps clear of the (faster) path.
    sc, T = hard.scene, hard.T_c2w_ned
    c = T[:, None, :3, 3] - sc.trunk_base[None]
    s = np.clip(np.einsum("fnk,nk->fn", c, sc.trunk_axis), 0, sc.trunk_len[None])
    dist = np.linalg.norm(c - s[..., None] * sc.trunk_axis[None], axis=2) - sc.trunk_radius[None]
    assert dist.min() >= S.CLEARANCE_M - 1e-6


def test_haze_brightens_far_pixels_towards_the_haze_colour():
    seq, rgb0, depth = _render_pose({})
    _, rgb1, depth1 = _render_pose({"haze_dist_m": 20.0})
    np.testing.assert_array_equal(depth, depth1)
    fog = seq.scene.palette.fog * seq.scene.palette.tint  # the white balance applies to the haze too
    far = (depth > 25.0) & (depth < 1000.0)
    assert far.sum() > 50
    assert rgb1[far].mean() > rgb0[far].mean()
    # Hand-computed: the haze keeps exp(-range / 20 m) of each surface's difference from the haze
    # colour (range = depth times the ray's length per unit depth), wherever no channel clips.
    K = seq.K
    v, u = np.mgrid[0:H, 0:W]
    rng = depth * np.sqrt(1 + ((u - K[0, 2]) / K[0, 0]) ** 2 + ((v - K[1, 2]) / K[1, 1]) ** 2)
    ok = (depth < 1000.0) & (rgb0 < 0.999).all(-1) & (np.abs(rgb0 - fog).max(-1) > 0.02)
    expect = fog + (rgb0[ok] - fog) * np.exp(-rng[ok] / 20.0)[:, None]
    assert ok.sum() > 1000
    np.testing.assert_allclose(rgb1[ok], expect, atol=2e-5)


def test_motion_blur_smears_along_the_motion_and_stays_centred():
    base = S.make_sequence(2, 0, frames=4, width=W, height=H)
    blur = S.make_sequence(2, 0, frames=4, width=W, height=H, conf={"motion_blur": 0.8})
    sharp, d_s, _ = base.render(1)
    smeared, d_b, _ = blur.render(1)
    np.testing.assert_array_equal(d_s, d_b)
    np.testing.assert_array_equal(base.T_c2w_ned, blur.T_c2w_ned)
    assert _grad_energy(smeared) < 0.8 * _grad_energy(sharp)
    # Sub-frame poses interpolate the trajectory: tau 0 / +1 / -1 are the frame and its neighbours.
    np.testing.assert_allclose(blur.subframe_pose(1, 0.0), blur.camera_pose(1), atol=1e-12)
    np.testing.assert_allclose(blur.subframe_pose(1, 1.0), blur.camera_pose(2), atol=1e-9)
    np.testing.assert_allclose(blur.subframe_pose(1, -1.0), blur.camera_pose(0), atol=1e-9)
    # The flow-warp blur approximates the true average of renders over the exposure.
    taus = np.linspace(-0.4, 0.4, 9)
    truth = np.mean(
        [R.render_static(blur.scene, blur.subframe_pose(1, t), blur.K, blur.size_wh)[0] for t in taus], 0
    )
    truth = np.round(S._to_srgb(truth) * 255.0)
    err_blur = np.abs(smeared.astype(float) - truth).mean()
    err_sharp = np.abs(sharp.astype(float) - truth).mean()
    assert err_blur < 0.6 * err_sharp


def test_exposure_changes_brightness_per_frame_only():
    plain = S.make_sequence(3, 0, frames=6, width=W, height=H)
    lit = S.make_sequence(3, 0, frames=6, width=W, height=H, conf={"exposure_jitter": 0.4})
    assert lit.exposure.shape == (6,) and np.ptp(np.log2(lit.exposure)) > 0.3
    for i in range(6):
        a, da, _ = plain.render(i)
        b, db, _ = lit.render(i)
        np.testing.assert_array_equal(da, db)
        if abs(np.log2(lit.exposure[i])) > 0.1:
            assert (b.mean() > a.mean()) == (lit.exposure[i] > 1.0)


def test_cloud_shadows_drift_and_follow_the_sun():
    seq = S.make_sequence(1, 0, frames=4, width=W, height=H, conf={"cloud_shadow": 0.5, "cloud_speed_m": 2.0})
    P = np.random.default_rng(0).uniform([-40, -40, -8], [40, 40, 0], (4000, 3))
    l0 = R.cloud_light(seq.scene, P, 0)
    assert l0.min() >= 0.5 - 1e-6 and l0.max() <= 1.0 and l0.std() > 0.05
    assert np.mean(np.abs(R.cloud_light(seq.scene, P, 3) - l0) > 0.05) > 0.1  # it moves
    # Points on one ray towards the sun share a cloud shadow.
    sun = seq.scene.palette.sun
    np.testing.assert_allclose(R.cloud_light(seq.scene, P + 3.0 * sun, 0), l0, atol=1e-5)
    # Rendering the same pose at another time changes the light, not the depth.
    _, rgb0, d0 = _render_pose({"cloud_shadow": 0.5, "cloud_speed_m": 2.0}, frame=0)
    _, rgb3, d3 = _render_pose({"cloud_shadow": 0.5, "cloud_speed_m": 2.0}, frame=3, pose_frame=0)
    np.testing.assert_array_equal(d0, d3)
    change = np.abs(rgb3 - rgb0).max(-1)
    assert np.mean(change > 0.01) > 0.03 and (change[d0 == R.SKY_RENDER_DEPTH_M] == 0).all()


def test_wind_moves_foliage_texture_only():
    """A bush 4 m ahead: with wind its leaves change between frames,
    its outline (depth) and the ground do not."""
    ball = ((np.array([5.0, 0.0, -1.5]), np.array([1.0, 1.0, 1.0])),)
    scene = _hand_scene(ellipsoids=ball)
    scene.extra["wind_m"] = 0.05
    K = S.intrinsics(W, H)
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.0, -1.5]
    rgb0, d0 = R.render_static(scene, T, K, (W, H), frame=0)
    rgb1, d1 = R.render_static(scene, T, K, (W, H), frame=1)
    np.testing.assert_array_equal(d0, d1)
    kind = R.cast(scene, T, K, (W, H), R.pixel_grid((W, H)), grid=True)[2].reshape(H, W)
    leaf = kind == R.KIND_LEAF
    assert leaf.sum() > 500
    diff = np.abs(rgb1 - rgb0).max(-1)
    assert np.mean(diff[leaf] > 1e-3) > 0.5
    assert diff[~leaf].max() == 0.0
    scene.extra.pop("wind_m")
    np.testing.assert_array_equal(
        R.render_static(scene, T, K, (W, H), frame=0)[0], R.render_static(scene, T, K, (W, H), frame=1)[0]
    )


def test_low_texture_ground_has_less_contrast():
    seq, full, _ = _render_pose({})
    _, flat, _ = _render_pose({"ground_texture": 0.3})
    uv = R.pixel_grid(seq.size_wh)
    kind = R.cast(seq.scene, seq.camera_pose(0), seq.K, seq.size_wh, uv, grid=True)[2].reshape(H, W)
    ground = kind == R.KIND_GROUND
    rows = ground[1:] & ground[:-1]
    g_full = np.diff(full.mean(-1), axis=0)[rows]
    g_flat = np.diff(flat.mean(-1), axis=0)[rows]
    assert rows.sum() > 1000 and np.mean(g_flat**2) < 0.4 * np.mean(g_full**2)
    np.testing.assert_array_equal(full[~ground], flat[~ground])  # trunks, foliage, sky untouched


def test_repetitive_trunks_are_a_plantation_of_identical_trees():
    seq = S.make_sequence(0, 0, frames=10, width=W, height=H, conf={"repetitive_trunks": True})
    sc = seq.scene
    up = sc.trunk_axis[:, 2] < -0.99
    standing = up & (sc.trunk_len > 5.0)
    assert standing.sum() > 50
    np.testing.assert_array_equal(sc.trunk_radius[standing], 0.2)
    assert set(sc.trunk_species[standing].tolist()) == {0}
    # A grid: nearest-neighbour spacing is nearly constant (uniform random spacing is not).
    xy = sc.trunk_base[standing, :2]
    dist = np.linalg.norm(xy[:, None] - xy[None], axis=2) + np.eye(len(xy)) * 1e9
    nn = dist.min(1)
    a = 1.0 / np.sqrt(S.default_conf["trees_per_m2"])
    assert np.median(np.abs(nn - a)) < 0.25 * a
    # Same bark: two trees show the same colour at the same height and angle.
    j, k = np.nonzero(standing)[0][:2]
    ang = np.linspace(0, 2 * np.pi, 50, endpoint=False)
    e1 = np.cross(sc.trunk_axis[j], [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(sc.trunk_axis[j], e1)
    ring = 0.2 * (np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2) + np.array([0.0, 0.0, -1.5])
    fp = np.full(len(ang), 0.01, np.float32)
    dn = np.tile([1.0, 0.0, 0.0], (len(ang), 1))
    cols = [
        R._shade_trunk(sc, sc.trunk_base[t] * [1, 1, 0] + ring, dn, fp, np.full(len(ang), t)) for t in (j, k)
    ]
    np.testing.assert_allclose(cols[0], cols[1], atol=1e-5)


def test_demo_renders_presets_and_replaces_stale_levels(tmp_path):
    """forestbench demo's data stage: Easy/Hard from the presets; an older Hard level (plain
    generator with leaves) or another size is re-rendered, a matching one is reused, and the pair
    set is rebuilt when its images changed."""
    from forestbench.cli.demo import build_demo_pairset, generate_forest

    data = tmp_path / "data"
    old = S.generate(data, frames=2, width=48, height=36, dynamic=True, progress=False)[0]
    stamp = (old / "image_left" / "000001_left.png").read_bytes()
    ps = build_demo_pairset(data, tmp_path / "ps.h5", False)
    dirs = generate_forest(data, 1, 2, 48, 36, False)
    assert [d.parent.name for d in dirs] == ["Easy", "Hard"]
    assert json.loads((dirs[1] / "synth.json").read_text())["preset"] == "hard"
    assert (dirs[1] / "image_left" / "000001_left.png").read_bytes() != stamp
    mtimes = [(d / "synth.json").stat().st_mtime_ns for d in dirs]
    assert generate_forest(data, 1, 2, 48, 36, False) == dirs
    assert [(d / "synth.json").stat().st_mtime_ns for d in dirs] == mtimes  # reused
    from forestbench.loaders import PairSet

    ps = build_demo_pairset(data, tmp_path / "ps.h5", False)  # stale (old Hard images): rebuilt
    with PairSet.open(ps) as p:
        p.verify()
        assert sorted(set(p.pair_groups)) == ["synthforest/Easy/P000", "synthforest/Hard/P000"]
    generate_forest(data, 1, 2, 64, 48, False)  # another size: re-rendered
    assert json.loads((dirs[0] / "synth.json").read_text())["width"] == 64
