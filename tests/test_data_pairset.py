"""Pair-set build, read, labels cache and failure modes; acceptance on the real TartanAir sample."""

from __future__ import annotations

import shutil

import h5py
import numpy as np
import pytest

from forestbench.core.errors import CacheExistsError, ForestbenchError, InputError, SchemaError
from forestbench.core.types import View
from forestbench.loaders import PairSet, build_tartanair_pairset, pairset_build
from forestbench.loaders import pairset as pairset_mod

from helpers import make_tartanair_traj


@pytest.fixture
def tiny(tmp_path):
    root = tmp_path / "ds"
    make_tartanair_traj(root / "forest" / "Easy" / "P000", n=4, right=True)
    make_tartanair_traj(root / "forest" / "Hard" / "P003", n=3, seed=5)
    return root


def _expected_overlap(w=64, h=48, z0=5.0, z1=4.9, step=8):
    # Grid of frame 0; rows 0..3 are sky, so bilinear depth is valid from row 4 on. The wall is
    # fronto-parallel, so a point moves radially from (cx, cy) by z0 / z1 (no occlusion possible).
    cx, cy = w / 2, h / 2
    n_in = n = 0
    for y in range(0, h, step):
        for x in range(0, w, step):
            n += 1
            if y < 4:
                continue
            x1, y1 = cx + (x - cx) * z0 / z1, cy + (y - cy) * z0 / z1
            n_in += (0 <= x1 <= w - 1) and (0 <= y1 <= h - 1)
    return n_in / n


def test_build_and_read_tiny(tiny, tmp_path):
    out = build_tartanair_pairset(tiny, tmp_path / "ps.h5", progress=False)
    assert not list(tmp_path.glob("ps.h5.tmp-*"))
    with PairSet.open(out) as ps:
        assert ps.dataset == "tartanair" and ps.num_frames == 7 and len(ps) == 3 + 2
        assert ps.frame_names[0] == "forest/Easy/P000/000000"
        assert ps.groups == ["forest/Easy/P000", "forest/Hard/P003"]
        np.testing.assert_array_equal(ps.pair_frames, [[0, 1], [1, 2], [2, 3], [4, 5], [5, 6]])
        p = ps[0]
        assert (p.name0, p.name1, p.gap, p.group) == (
            "forest/Easy/P000/000000",
            "forest/Easy/P000/000001",
            1,
            "forest/Easy/P000",
        )
        assert p.K0.dtype == np.float64 and p.T_0to1.dtype == np.float64
        np.testing.assert_allclose(p.T_0to1, np.linalg.inv(ps.T_c2w[1]) @ ps.T_c2w[0], atol=1e-12)
        np.testing.assert_allclose(p.T_0to1[:3, 3], [0, 0, -0.1], atol=1e-9)  # camera 1 is 0.1 m further
        assert p.overlap == pytest.approx(_expected_overlap(), abs=1e-6)
        d = p.depth0
        assert d.dtype == np.float32 and d.shape == (48, 64)
        assert np.isnan(d[:4]).all() and np.allclose(d[4:], 5.0, rtol=1e-3)
        img = p.image1
        assert img.dtype == np.uint8 and img.shape == (48, 64, 3)
        v = ps.view(0)
        assert isinstance(v, View) and v.name == p.name0 and v.image_right.shape == (48, 64, 3)
        assert ps.view(4).image_right is None  # the Hard trajectory has no right camera
        assert ps.config["gaps"] == [1] and ps.config_hash and ps.source_root == tiny.resolve()
        ps.verify()
        info = ps.info()
        assert info["frames"] == 7 and info["pairs"] == 5 and info["stereo"] is True
        # DataLoader workers pickle the pair set; the copy reopens the file on first use.
        import pickle

        clone = pickle.loads(pickle.dumps(ps))
        np.testing.assert_array_equal(clone.depth(5), ps.depth(5))
        clone.close()


def test_pairs_stride_gap_overlap_filter(tiny, tmp_path):
    build_tartanair_pairset(
        tiny, tmp_path / "a.h5", scenes=["forest/Easy"], stride=1, max_gap=2, progress=False
    )
    with PairSet.open(tmp_path / "a.h5") as ps:
        assert ps.pair_frames.tolist() == [[0, 1], [0, 2], [1, 2], [1, 3], [2, 3]]
        assert ps.gap.tolist() == [1, 2, 1, 2, 1]
    build_tartanair_pairset(tiny, tmp_path / "b.h5", scenes=["forest/Easy"], stride=2, progress=False)
    with PairSet.open(tmp_path / "b.h5") as ps:
        assert ps.pair_frames.tolist() == [[0, 2], [1, 3]]
    ov = _expected_overlap()
    build_tartanair_pairset(tiny, tmp_path / "c.h5", min_overlap=ov + 0.01, progress=False)
    with PairSet.open(tmp_path / "c.h5") as ps:
        assert len(ps) < 5 and (ps.overlap >= ov + 0.01).all()


def test_depth_dtype_float32(tiny, tmp_path):
    build_tartanair_pairset(tiny, tmp_path / "f.h5", depth_dtype="float32", progress=False)
    with PairSet.open(tmp_path / "f.h5") as ps:
        assert ps.info()["depth_dtype"] == "float32"
        assert ps.depth(1)[10, 10] == np.float32(4.9)


def test_existing_output_refused_unless_overwrite(tiny, tmp_path):
    out = tmp_path / "ps.h5"
    out.write_text("precious")
    with pytest.raises(CacheExistsError, match="--overwrite"):
        build_tartanair_pairset(tiny, out, progress=False)
    assert out.read_text() == "precious"
    build_tartanair_pairset(tiny, out, overwrite=True, progress=False)
    assert PairSet.open(out).num_frames == 7


def test_other_schema_version_or_kind_refused(tiny, tmp_path):
    out = build_tartanair_pairset(tiny, tmp_path / "ps.h5", progress=False)
    shutil.copy(out, tmp_path / "v2.h5")
    with h5py.File(tmp_path / "v2.h5", "a") as h5:
        h5.attrs["schema_version"] = 2
    with pytest.raises(SchemaError, match="schema_version 2"):
        PairSet.open(tmp_path / "v2.h5")
    with h5py.File(tmp_path / "v2.h5", "a") as h5:
        h5.attrs["schema_version"] = 1
        h5.attrs["kind"] = "predictions"
    with pytest.raises(SchemaError, match="predictions"):
        PairSet.open(tmp_path / "v2.h5")
    (tmp_path / "junk.h5").write_text("not hdf5")
    with pytest.raises(InputError, match="HDF5"):
        PairSet.open(tmp_path / "junk.h5")


def test_interrupted_build_leaves_nothing(tiny, tmp_path, monkeypatch):
    calls = []
    real = pairset_build.read_depth

    def flaky(path, **kw):
        calls.append(path)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(path, **kw)

    monkeypatch.setattr(pairset_build, "read_depth", flaky)
    with pytest.raises(KeyboardInterrupt):
        build_tartanair_pairset(tiny, tmp_path / "ps.h5", progress=False)
    assert list(tmp_path.iterdir()) == [tiny]


def test_truncated_png_fails_build(tiny, tmp_path):
    p = tiny / "forest/Hard/P003/image_left/000001_left.png"
    p.write_bytes(p.read_bytes()[:-30])
    with pytest.raises(InputError, match="truncated PNG") as ei:
        build_tartanair_pairset(tiny, tmp_path / "ps.h5", progress=False)
    assert str(p) in str(ei.value)
    assert not (tmp_path / "ps.h5").exists()


def test_wrong_depth_shape_fails_build(tiny, tmp_path):
    p = tiny / "forest/Easy/P000/depth_left/000002_left_depth.npy"
    np.save(p, np.ones((48, 60), np.float32))
    with pytest.raises(
        InputError, match=r"000002_left_depth.npy: depth has shape \(48, 60\), expected \(48, 64\)"
    ):
        build_tartanair_pairset(tiny, tmp_path / "ps.h5", progress=False)


def test_verify_and_moved_dataset(tiny, tmp_path):
    out = build_tartanair_pairset(tiny, tmp_path / "ps.h5", progress=False)
    moved = tmp_path / "moved"
    shutil.move(tiny, moved)
    with PairSet.open(out) as ps:
        with pytest.raises(InputError, match="source_root"):
            ps.image(0)
    with PairSet.open(out, source_root=moved) as ps:
        assert ps.image(0).shape == (48, 64, 3)
        ps.verify()
        p = moved / "forest/Easy/P000/image_left/000000_left.png"
        p.write_bytes(p.read_bytes() + b"x")
        with pytest.raises(InputError, match="sha1"):
            ps.verify()


def test_label_cache_sidecar(tiny, tmp_path, monkeypatch):
    out = build_tartanair_pairset(tiny, tmp_path / "ps.h5", progress=False)
    ys, xs = np.mgrid[8:40:6, 6:58:6]
    k0 = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float32)
    with PairSet.open(out) as ps:
        p = ps[0]
        # Frame 1 sees the wall 0.1 m closer: pixel offsets from (cx, cy) grow by 5 / 4.9.
        k1 = ((k0 - [32, 24]) * (5 / 4.9) + [32, 24]).astype(np.float32)
        m0, m1 = ps.label(0, k0, k1, colour_th=None, cache_key="extractorA")
        inside = (k1[:, 0] <= 63) & (k1[:, 0] >= 0)
        np.testing.assert_array_equal(m0[inside], np.flatnonzero(inside))
        assert (tmp_path / "ps.h5.labels.h5").is_file()
        monkeypatch.setattr(
            pairset_mod,
            "label_depth",  # where PairSet.label looks it up
            lambda *a, **k: (_ for _ in ()).throw(AssertionError("recomputed")),
        )
        c0, c1 = ps.label(0, k0, k1, colour_th=None, cache_key="extractorA")
        np.testing.assert_array_equal(c0, m0)
        np.testing.assert_array_equal(c1, m1)
        with pytest.raises(AssertionError, match="recomputed"):  # other keypoints: not a cache hit
            ps.label(0, k0[:-1], k1, colour_th=None, cache_key="extractorA")
        with pytest.raises(ForestbenchError, match="unknown label parameter"):
            ps.label(0, k0, k1, colour=3)
        assert p.pairset is ps
    # A sidecar that belongs to another pair set is refused, not silently reused.
    out2 = build_tartanair_pairset(tiny, tmp_path / "ps2.h5", stride=2, progress=False)
    with PairSet.open(out2) as ps2:
        monkeypatch.undo()
        with pytest.raises(CacheExistsError, match=r"belongs to pair set .*delete it"):
            ps2.label(0, k0, k1, cache_key="extractorA", cache_path=tmp_path / "ps.h5.labels.h5")
    with h5py.File(tmp_path / "ps.h5.labels.h5", "a") as h5:
        h5.attrs["schema_version"] = 1  # a sidecar of before the ItemStore layout
    with PairSet.open(out) as ps, pytest.raises(SchemaError, match=r"schema_version 1 .* reads version 2"):
        ps.label(0, k0, k1, colour_th=None, cache_key="extractorA")


# ---------------------------------------------------------------------------------------------
# Acceptance on the real 60-frame TartanAir sample
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sample_pairset(tartanair_sample, tmp_path_factory):
    out = tmp_path_factory.mktemp("sample") / "sample.h5"
    return build_tartanair_pairset(tartanair_sample, out, progress=False)


def _T_cv_from_pose_line(row):
    """Independent NED -> OpenCV conversion: scipy quaternions and the axis permutation by hand."""
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(row[3:7]).as_matrix()  # scipy is scalar-last too
    T[:3, 3] = row[:3]
    P = np.zeros((4, 4))
    P[0, 1] = P[1, 2] = P[2, 0] = P[3, 3] = 1  # x_cv = y_ned (right), y_cv = z_ned (down), z_cv = x_ned
    return P @ T @ P.T


def test_sample_pairs_and_poses(sample_pairset, tartanair_sample):
    rows = np.loadtxt(tartanair_sample / "pose_left.txt")
    with PairSet.open(sample_pairset) as ps:
        assert len(ps) == 59 and ps.num_frames == 60
        assert ps.pair_frames.tolist() == [[i, i + 1] for i in range(59)]
        for i in range(59):
            T0, T1 = _T_cv_from_pose_line(rows[i]), _T_cv_from_pose_line(rows[i + 1])
            np.testing.assert_allclose(ps[i].T_0to1, np.linalg.inv(T1) @ T0, atol=1e-9)
        assert np.all((ps.overlap > 0.5) & (ps.overlap <= 1))


def test_sample_sift_positives_reproject_within_3px(sample_pairset, tartanair_sample):
    import cv2

    cv2.setNumThreads(1)
    sift = cv2.SIFT_create(nfeatures=400)
    K = np.array([[320.0, 0, 320], [0, 320, 240], [0, 0, 1]])
    n_pos = 0
    with PairSet.open(sample_pairset) as ps:
        for i in range(0, 59, 12):
            p = ps[i]
            kp = [
                np.array([k.pt for k in sift.detect(cv2.cvtColor(im, cv2.COLOR_RGB2GRAY))], np.float32)
                for im in (p.image0, p.image1)
            ]
            m0, _ = ps.label(i, kp[0], kp[1])
            pos = np.flatnonzero(m0 >= 0)
            n_pos += len(pos)
            # Reproject with the raw float32 depth file and scipy's bilinear interpolation
            # (independent of the labeler, which reads the pair set's float16 depth).
            from scipy.ndimage import map_coordinates

            d0 = np.load(tartanair_sample / "depth_left" / f"{p.idx0:06d}_left_depth.npy").astype(np.float64)
            u = kp[0][pos].astype(np.float64)
            z = map_coordinates(d0, [u[:, 1], u[:, 0]], order=1)
            X = np.c_[(u[:, 0] - 320) / 320 * z, (u[:, 1] - 240) / 320 * z, z]
            X1 = X @ p.T_0to1[:3, :3].T + p.T_0to1[:3, 3]
            uv1 = (X1 @ K.T)[:, :2] / X1[:, 2:3]
            err = np.linalg.norm(uv1 - kp[1][m0[pos]], axis=1)
            # 0.01 px of slack: float16 storage moves a reprojection by well under that.
            assert np.all(err < 3.0 + 1e-2), err.max()
    assert n_pos > 50


def test_config_hash_depends_on_content_not_location(tmp_path):
    a = make_tartanair_traj(tmp_path / "a" / "P000", n=2, seed=1)
    b = make_tartanair_traj(tmp_path / "b" / "P000", n=2, seed=2)  # same layout, other images
    c = tmp_path / "c" / "P000"
    shutil.copytree(a, c)  # same bytes elsewhere
    hashes = []
    for k, root in enumerate((a, b, c)):
        with PairSet.open(build_tartanair_pairset(root, tmp_path / f"{k}.h5", progress=False)) as ps:
            hashes.append(ps.config_hash)
    assert hashes[0] != hashes[1] and hashes[0] == hashes[2]


def test_right_camera_pairset(tiny, tmp_path):
    out = build_tartanair_pairset(
        tiny, tmp_path / "r.h5", scenes=["forest/Easy"], camera="right", progress=False
    )
    with PairSet.open(out) as ps:
        assert ps.num_frames == 4 and len(ps) == 3 and not ps.has_depth and np.isnan(ps.overlap).all()
        assert ps.frame_paths[0] == "forest/Easy/P000/image_right/000000_right.png"
        assert ps.view(0).image_right is None and ps.config["camera"] == "right"
        np.testing.assert_allclose(ps.T_c2w[0][:3, 3], [0.25, 0, 0])


@pytest.mark.parametrize("bad", ["../elsewhere/000000_left.png", "forest/../../x.png", "/etc/passwd"])
def test_stored_path_escaping_the_root_is_refused_on_read(tiny, tmp_path, bad):
    out = build_tartanair_pairset(tiny, tmp_path / "ps.h5", progress=False)
    with h5py.File(out, "r+") as h5:
        paths = h5["frames/path"][()].astype(object)
        paths[1] = bad
        del h5["frames/path"]
        h5["frames"].create_dataset("path", data=paths, dtype=h5py.string_dtype())
    with pytest.raises(SchemaError, match="escapes the dataset root"):
        PairSet.open(out)
