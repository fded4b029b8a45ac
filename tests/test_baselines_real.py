"""Real behaviour: poses from matches against ground truth, and matches against a known homography.

Ground truth comes from independent sources: TartanAir's pose_left.txt (NED -> OpenCV as in
REFERENCE.md, T_0to1 = inv(T_cv1) @ T_cv0) and the homography used to warp an image.
"""

from __future__ import annotations

import numpy as np
import pytest

from forestbench.baselines import get_baseline

K_TARTANAIR = (320.0, 320.0, 320.0, 240.0)


def _read_rgb(path):
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None, path
    return np.ascontiguousarray(img[:, :, ::-1])


def _gt_T_0to1(sample, i: int, j: int) -> np.ndarray:
    from forestbench.core.conventions import ned_to_cv, pose7_to_T

    poses = np.loadtxt(sample / "pose_left.txt")
    T_cv = ned_to_cv(pose7_to_T(poses))
    return np.linalg.inv(T_cv[j]) @ T_cv[i]


def _pose_errors_deg(m, T_0to1, size_wh=(640, 480), th_px=1.0):
    poselib = pytest.importorskip("poselib")
    cam = {"model": "PINHOLE", "width": size_wh[0], "height": size_wh[1], "params": list(K_TARTANAIR)}
    pose, info = poselib.estimate_relative_pose(
        m.kpts0.astype(np.float64), m.kpts1.astype(np.float64), cam, cam, {"max_epipolar_error": th_px}, {}
    )
    R_gt, t_gt = T_0to1[:3, :3], T_0to1[:3, 3]
    cos_r = (np.trace(pose.R.T @ R_gt) - 1) / 2
    err_R = np.degrees(np.arccos(np.clip(cos_r, -1, 1)))
    cos_t = abs(pose.t @ t_gt) / (np.linalg.norm(pose.t) * np.linalg.norm(t_gt))
    err_t = np.degrees(np.arccos(np.clip(cos_t, -1, 1)))
    return err_R, err_t, info["num_inliers"]


@pytest.fixture(scope="module")
def one_thread():
    torch = pytest.importorskip("torch")
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_aliked_nn_real_weights_pose_on_tartanair(tartanair_sample, aliked_weights_dir, one_thread):
    b = get_baseline("aliked-nn", weights_dir=aliked_weights_dir.parent, max_keypoints=2048, device="cpu")
    img0 = _read_rgb(tartanair_sample / "image_left" / "000000_left.png")
    img1 = _read_rgb(tartanair_sample / "image_left" / "000005_left.png")
    m = b.match_images(img0, img1)
    assert len(m) > 200
    err_R, err_t, n_inl = _pose_errors_deg(m, _gt_T_0to1(tartanair_sample, 0, 5))
    # Measured: 1.7 deg rotation, 7.2 deg translation direction (GT motion 0.62 m, low-texture indoor scene;
    # OpenCV's estimator gives the same). Random or mis-placed keypoints give tens of degrees.
    assert err_R < 3.0 and err_t < 10.0, (err_R, err_t)
    assert n_inl > 100


@pytest.mark.parametrize("name", ["sift-nn", "orb-nn"])
def test_classical_pose_on_tartanair(tartanair_sample, name):
    # Frames 0-5 of this low-texture sample give SIFT/ORB fewer than 30 matches; 30-35 is textured enough.
    b = get_baseline(name, max_keypoints=2048)
    img0 = _read_rgb(tartanair_sample / "image_left" / "000030_left.png")
    img1 = _read_rgb(tartanair_sample / "image_left" / "000035_left.png")
    m = b.match_images(img0, img1)
    assert len(m) >= 30
    err_R, err_t, _ = _pose_errors_deg(m, _gt_T_0to1(tartanair_sample, 30, 35))
    assert max(err_R, err_t) < 5.0, (err_R, err_t)


def _texture(h=240, w=320, seed=0):
    import cv2

    rng = np.random.default_rng(seed)
    img = np.zeros((h, w), np.float32)
    for sigma in (1.0, 3.0, 8.0):  # bark-like detail at several scales
        img += cv2.GaussianBlur(rng.normal(size=(h, w)).astype(np.float32), (0, 0), sigma) * sigma
    img = (img - img.min()) / (img.max() - img.min()) * 255
    return np.repeat(img.astype(np.uint8)[..., None], 3, axis=2)


def _homography_check(b, img0, H, tol_px: float, min_inlier_frac: float, min_matches: int):
    import cv2

    h, w = img0.shape[:2]
    img1 = cv2.warpPerspective(img0, H, (w, h), flags=cv2.INTER_LINEAR)
    m = b.match_images(img0, img1)
    assert len(m) >= min_matches
    proj = cv2.perspectiveTransform(m.kpts0.reshape(-1, 1, 2).astype(np.float64), H).reshape(-1, 2)
    err = np.linalg.norm(proj - m.kpts1, axis=1)
    frac = float((err < tol_px).mean())
    assert frac >= min_inlier_frac, (frac, np.median(err))
    return err


H_SIM = np.array(
    [
        [0.95 * np.cos(0.15), -0.95 * np.sin(0.15), 30.0],
        [0.95 * np.sin(0.15), 0.95 * np.cos(0.15), -10.0],
        [1e-5, 2e-5, 1.0],
    ]
)


@pytest.mark.parametrize("name,tol,frac", [("sift-nn", 1.5, 0.9), ("orb-nn", 2.5, 0.8)])
def test_classical_matches_follow_a_known_homography(name, tol, frac):
    err = _homography_check(get_baseline(name, max_keypoints=500), _texture(), H_SIM, tol, frac, 50)
    if name == "sift-nn":
        # Sub-pixel SIFT in OpenCV's pixel-centre frame: a half-pixel convention slip would show here.
        assert np.median(err) < 0.3  # measured 0.08; a (0.5, 0.5) px shift gives 0.69


def test_aliked_real_weights_follow_a_known_homography(tartanair_sample, aliked_weights_dir, one_thread):
    img0 = _read_rgb(tartanair_sample / "image_left" / "000050_left.png")[::2, ::2].copy()
    b = get_baseline("aliked-nn", weights_dir=aliked_weights_dir, max_keypoints=512)
    err = _homography_check(b, img0, H_SIM, 3.0, 0.6, 50)  # measured: 87 % within 3 px
    assert np.median(err) < 1.0  # measured 0.73; a (0.5, 0.5) px shift gives 1.17


@pytest.fixture(scope="module")
def synthetic_pair():
    synthetic = pytest.importorskip(
        "forestbench.loaders.synthetic",
        reason="forestbench.loaders.synthetic (the synthetic forest generator) is not importable",
    )
    from forestbench.core.conventions import ned_to_cv, relative_pose_0to1

    # 640x480 as TartanAir: at 320x240 ORB's pyramid keypoints are too coarse for a stable translation.
    seq = synthetic.make_sequence(0, 0, frames=3, width=640, height=480)
    img0, img1 = seq.render(0)[0], seq.render(2)[0]
    T_0to1 = relative_pose_0to1(ned_to_cv(seq.camera_pose(0)), ned_to_cv(seq.camera_pose(2)))
    return img0, img1, T_0to1, seq.K


@pytest.mark.parametrize("name", ["sift-nn", "orb-nn"])
def test_classical_pose_on_synthetic_forest(synthetic_pair, name):
    poselib = pytest.importorskip("poselib")
    img0, img1, T_0to1, K = synthetic_pair
    m = get_baseline(name, max_keypoints=2048).match_images(img0, img1)
    assert len(m) >= 50
    cam = {"model": "PINHOLE", "width": 640, "height": 480, "params": [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]}
    pose, _ = poselib.estimate_relative_pose(
        m.kpts0.astype(np.float64), m.kpts1.astype(np.float64), cam, cam, {"max_epipolar_error": 1.0}, {}
    )
    err_R = np.degrees(np.arccos(np.clip((np.trace(pose.R.T @ T_0to1[:3, :3]) - 1) / 2, -1, 1)))
    t_gt = T_0to1[:3, 3]
    err_t = np.degrees(np.arccos(np.clip(abs(pose.t @ t_gt) / np.linalg.norm(t_gt), -1, 1)))
    # Measured: under 1 deg for both on seeds 0-2 (the rendered images and poses are exactly consistent).
    assert max(err_R, err_t) < 3.0, (err_R, err_t)
