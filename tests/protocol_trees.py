"""Helpers (no tests) that write datasets laid out as a protocol expects, with tiny frames.

- :func:`write_tartanair_tree`: ROOT/ENV/Level/Pxxx (or a mirror's ROOT/ENV/ENV/Level/Pxxx) for each of a
  protocol's trajectories, both cameras (image, depth, pose file), ``frames`` frames per camera;
  ``images="forest"`` renders the synthetic forest instead of noise (for runs that must find matches).
- :func:`write_finnforest_tree`: ROOT/<sequence>/ with GT_XX.txt chaining known relative poses, the left
  camera's images and stereoParam_cam23.YAML; returns those relative poses.
- :func:`cut_protocols`: the test-only protocol cut (forestbench.protocols.TEST_FRAMES_ENV) for a test.

Frame counts default to the protocol's (cut by the test-only variable when it is set).
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Iterable, Mapping

import numpy as np

from forestbench.core.conventions import R_to_quat_xyzw
from forestbench.protocols import TEST_FRAMES_ENV, Protocol, get_protocol

#: frames of a trajectory whose protocol count is "all" (full length), unless ``frames`` says otherwise
ALL_FRAMES_DEFAULT = 5


def cut_protocols(monkeypatch, n: int) -> None:
    """Cut every protocol to its first ``n`` frames per trajectory for the rest of the test."""
    monkeypatch.setenv(TEST_FRAMES_ENV, str(int(n)))


def _png_bytes(rng, w: int, h: int, variants: int = 8) -> list[bytes]:
    import cv2

    out = []
    for _ in range(variants):
        ok, buf = cv2.imencode(".png", rng.integers(0, 255, (h, w, 3), dtype=np.uint8))
        assert ok
        out.append(buf.tobytes())
    return out


def _frames_of(protocol, traj: str, frames) -> int:
    if isinstance(frames, Mapping):
        if traj in frames:
            return int(frames[traj])
        frames = None
    if frames is not None:
        return int(frames)
    n = protocol.trajectories[traj]
    return ALL_FRAMES_DEFAULT if n is None else int(n)


def write_tartanair_tree(
    root: Path,
    protocol: str | Protocol = "tartanair-forest-val",
    *,
    frames: int | Mapping[str, int] | None = None,
    size_wh: tuple[int, int] = (8, 6),
    depth: bool = True,
    nested: bool = False,
    omit: Iterable[str] = (),
    images: str = "noise",
    seed: int = 0,
) -> Path:
    """Write every trajectory of ``protocol`` (a name or a Protocol) under ``root`` in TartanAir v1 layout;
    returns ``root``.

    frames: per camera-trajectory (an int, or {trajectory: int}; default the protocol's count). omit:
    "ENV/Level/Pxxx" leaves a trajectory out, "ENV/Level/Pxxx/right" one camera. nested: the mirror
    layout ROOT/ENV/ENV/Level/Pxxx. images: "noise" (random pixels, a wall at ~5 m, forward motion) or
    "forest" (the synthetic forest renderer, both cameras, its own poses and K in synth.json).
    """
    p = get_protocol(protocol) if isinstance(protocol, str) else protocol
    omit = set(omit)
    rng = np.random.default_rng(seed)
    w, h = size_wh
    pngs = _png_bytes(rng, w, h) if images == "noise" else None
    for k, traj in enumerate(p.trajectories):
        if traj in omit:
            continue
        env, level, pid = traj.split("/")
        folder = root / env / (env if nested else "") / level / pid
        n = _frames_of(p, traj, frames)
        cameras = [c for c in ("left", "right") if f"{traj}/{c}" not in omit]
        if images == "forest":
            _render_forest(folder, n, size_wh, seed + k, cameras, depth)
        else:
            for cam in cameras:
                _write_noise_camera(folder, cam, n, pngs, k, depth, w, h)
    return root


def _write_noise_camera(folder: Path, cam: str, n: int, pngs: list[bytes], k: int, depth: bool, w, h):
    (folder / f"image_{cam}").mkdir(parents=True, exist_ok=True)
    if depth:
        (folder / f"depth_{cam}").mkdir(exist_ok=True)
    q = R_to_quat_xyzw(np.eye(3))
    side = 0.0 if cam == "left" else 0.25  # NED y: the right camera 0.25 m to the right
    lines = []
    for i in range(n):
        (folder / f"image_{cam}" / f"{i:06d}_{cam}.png").write_bytes(pngs[(i + k) % len(pngs)])
        if depth:
            np.save(folder / f"depth_{cam}" / f"{i:06d}_{cam}_depth.npy", np.full((h, w), 5.0, np.float32))
        lines.append(" ".join(f"{v:.9e}" for v in (0.05 * i, side, 0.0, *q)))
    (folder / f"pose_{cam}.txt").write_text("\n".join(lines) + "\n")


def _render_forest(folder: Path, n: int, size_wh, seed: int, cameras: list[str], depth: bool) -> None:
    """The synthetic forest (stereo) rendered into ``folder``, keeping only ``cameras``."""
    from forestbench.loaders.synthetic import generate

    tmp = folder.parent / f".render-{folder.name}"
    (made,) = generate(
        tmp, frames=n, seed=seed, stereo=True, width=size_wh[0], height=size_wh[1], progress=False
    )
    folder.parent.mkdir(parents=True, exist_ok=True)
    made.rename(folder)
    shutil.rmtree(tmp)
    for cam in ("left", "right"):
        if cam not in cameras:
            for sub in (f"image_{cam}", f"depth_{cam}"):
                shutil.rmtree(folder / sub, ignore_errors=True)
            (folder / f"pose_{cam}.txt").unlink()
        elif not depth:
            shutil.rmtree(folder / f"depth_{cam}")


def finn_yaml(K: np.ndarray, baseline_mm: float = 200.0) -> str:
    """stereoParam_cam23.YAML in OpenCV FileStorage form with the left and right K and the translation."""
    data = ", ".join(repr(float(v)) for v in np.asarray(K, dtype=np.float64).ravel())
    mat = "!!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ {} ]\n"
    return (
        "%YAML:1.0\n---\n"
        + "K1: "
        + mat.format(data)
        + "K2: "
        + mat.format(data)
        + f"T: !!opencv-matrix\n   rows: 3\n   cols: 1\n   dt: d\n   data: [ {-baseline_mm}, 0., 0. ]\n"
    )


def protocol_K(protocol: str = "finnforest-paper") -> np.ndarray:
    """The left K a FinnForest protocol expects, as a 3x3 matrix."""
    k = get_protocol(protocol).intrinsics
    return np.array([[k["fx"], 0.0, k["cx"]], [0.0, k["fy"], k["cy"]], [0.0, 0.0, 1.0]])


def random_relative_poses(rng, n: int) -> np.ndarray:
    """(n, 4, 4) small random rigid motions (rotations up to ~3 degrees, steps up to 0.5 m)."""
    out = np.tile(np.eye(4), (n, 1, 1))
    for k in range(n):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = rng.uniform(0.0, 0.05)
        Kx = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
        out[k, :3, :3] = np.eye(3) + np.sin(angle) * Kx + (1.0 - np.cos(angle)) * Kx @ Kx
        out[k, :3, 3] = rng.uniform(-0.5, 0.5, 3)
    return out


def write_finnforest_tree(
    root: Path,
    protocol: str = "finnforest-paper",
    *,
    frames: int | Mapping[str, int] | None = None,
    extra_frames: int = 0,
    size_wh: tuple[int, int] = (4, 3),
    K: np.ndarray | None = None,
    omit: Iterable[str] = (),
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """Write every sequence of ``protocol`` under ``root``; returns {sequence: (n-1, 4, 4) T_0to1}.

    Each GT_XX.txt chains known relative poses: T_c2w[i+1] = T_c2w[i] @ inv(T_0to1[i]), so the pair
    (i, i+1) has exactly ``T_0to1[i]`` (the returned array covers every written frame). frames: per
    sequence (default the protocol's count); extra_frames: more frames after them (a real sequence is
    longer than the protocol's range). K: the YAML's left K (default the protocol's intrinsics).
    """
    p = get_protocol(protocol)
    rng = np.random.default_rng(seed)
    pngs = _png_bytes(rng, *size_wh)
    yaml_text = finn_yaml(protocol_K(protocol) if K is None else K)
    rel = {}
    for k, seq in enumerate(p.trajectories):
        if seq in set(omit):
            continue
        n = _frames_of(p, seq, frames) + int(extra_frames)
        folder = root / seq
        img_dir = folder / "images_cam2_sr22555667"
        img_dir.mkdir(parents=True, exist_ok=True)
        T_rel = random_relative_poses(rng, n - 1)
        T = np.eye(4)
        T[:3, 3] = rng.uniform(-10, 10, 3)
        lines = []
        for i in range(n):
            (img_dir / f"{i:06d}.png").write_bytes(pngs[(i + k) % len(pngs)])
            lines.append("\t".join(repr(float(v)) for v in T[:3].ravel()))
            if i < n - 1:
                T = T @ np.linalg.inv(T_rel[i])
        short = seq.split("_")[0]
        (folder / f"GT_{short}.txt").write_text("\n".join(lines) + "\n")
        (folder / "stereoParam_cam23.YAML").write_text(yaml_text)
        rel[seq] = T_rel
    return rel
