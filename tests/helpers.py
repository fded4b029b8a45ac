"""Helpers shared by the test files (no tests, no fixtures: those are in conftest.py).

``REPO`` and ``SHARED`` (../shared beside the repository, or $FORESTBENCH_SHARED), a small synthetic
pair set, the training loop's clock, and writers of tiny TartanAir/FinnForest folders for the data
layer (tests/protocol_trees.py builds the protocols' trees).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from forestbench.core.conventions import R_to_quat_xyzw

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("FORESTBENCH_SHARED", REPO.parent / "shared"))
#: The test files that start Ray instances (each in a temp dir of its own: RAY_TMPDIR or --temp-dir).
#: Under pytest-xdist they run on one worker, one after the other (conftest.py); test_suite_hygiene
#: checks that the list names every file that sets a Ray temp dir.
RAY_FILES = frozenset({"test_plugin_package.py", "test_ray_connect.py", "test_ray_engine.py"})


def build_synth_pairset(root: Path, *, frames: int, dynamic: bool = True, max_gap: int | None = None) -> Path:
    """A small synthetic-forest pair set (320x240) under ``root``: one static sequence and, with
    ``dynamic``, one with falling leaves; ``max_gap`` as in build_tartanair_pairset. Shared by
    the runner tests' module fixtures."""
    from forestbench.loaders import build_tartanair_pairset
    from forestbench.loaders.synthetic import generate

    generate(root / "data", sequences=1, frames=frames, width=320, height=240, progress=False)
    if dynamic:
        generate(
            root / "data", sequences=1, frames=frames, width=320, height=240, dynamic=True, progress=False
        )
    return build_tartanair_pairset(root / "data", root / "synth.h5", max_gap=max_gap, progress=False)


class TrainingClock:
    """The training loop's clock (``forestbench.train.loop.time.time``) as real time plus seconds that a
    test adds with :meth:`advance`: a slow step or extraction without sleeping, so that an assert on
    ``time_s`` compares seconds the test chose, far above what the machine's load can add."""

    def __init__(self):
        import time

        self.offset = 0.0
        self._real = time.time

    def time(self) -> float:
        return self._real() + self.offset

    def advance(self, seconds: float) -> None:
        self.offset += seconds


def write_png(path: Path, image: np.ndarray) -> None:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), np.ascontiguousarray(image[..., ::-1]))


def make_tartanair_traj(
    root: Path,
    n: int = 4,
    w: int = 64,
    h: int = 48,
    seed: int = 0,
    depth_m: float = 5.0,
    right: bool = False,
    step_m: float = 0.1,
) -> Path:
    """A trajectory folder flying forward (NED x) past a fronto-parallel textured wall."""
    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    lines = []
    for i in range(n):
        write_png(root / "image_left" / f"{i:06d}_left.png", rng.integers(0, 255, (h, w, 3), dtype=np.uint8))
        if right:
            write_png(
                root / "image_right" / f"{i:06d}_right.png", rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
            )
        d = np.full((h, w), depth_m - step_m * i, np.float32)
        d[:4] = 1e4  # a strip of sky
        (root / "depth_left").mkdir(exist_ok=True)
        np.save(root / "depth_left" / f"{i:06d}_left_depth.npy", d)
        q = R_to_quat_xyzw(np.eye(3))
        lines.append(" ".join(f"{v:.9e}" for v in [step_m * i, 0.0, 0.0, *q]))
    (root / "pose_left.txt").write_text("\n".join(lines) + "\n")
    if right:
        rl = [" ".join(f"{v:.9e}" for v in [step_m * i, 0.25, 0.0, 0, 0, 0, 1]) for i in range(n)]
        (root / "pose_right.txt").write_text("\n".join(rl) + "\n")
    return root


FINN_YAML = """%YAML:1.0
---
K1: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 50.0, 0., 31.5, 0., 51.0, 23.5, 0., 0., 1. ]
K2: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 50.0, 0., 31.5, 0., 51.0, 23.5, 0., 0., 1. ]
T: !!opencv-matrix
   rows: 3
   cols: 1
   dt: d
   data: [ -200.0, 0., 0. ]
"""


def make_finnforest_seq(
    root: Path,
    n: int = 4,
    w: int = 64,
    h: int = 48,
    seed: int = 1,
    yaml_text: str = FINN_YAML,
    sep: str = "\t",
) -> Path:
    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    lines = []
    for i in range(n):
        write_png(
            root / "images_cam2_sr22555667" / f"{i:06d}.png", rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
        )
        write_png(
            root / "images_cam3_sr22555660" / f"{i:06d}.png", rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
        )
        T = np.eye(4)[:3]
        T = T.copy()
        T[2, 3] = 0.5 * i  # forward along the optical axis
        lines.append(sep.join(f"{v:.6f}" for v in T.ravel()))
    name = root.name.split("_")[0]
    (root / f"GT_{name}.txt").write_text("\n".join(lines) + "\n")
    (root / "stereoParam_cam23.YAML").write_text(yaml_text)
    (root / f"times_{name}.txt").write_text("\n".join(f"{i / 13:.6f}" for i in range(n)) + "\n")
    return root
