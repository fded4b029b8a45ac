"""Synthetic homography pairs cut from any folder of images (ForestGlue's pre-training and held-out data).

A pair is two patches cut from one source image: patch 0 from an axis-aligned
rectangle, patch 1 from the same rectangle moved by a random similarity plus a
perspective jitter. ``H_0to1`` maps pixels of patch 0 to pixels of patch 1
(``x1 ~ H_0to1 @ [x0, y0, 1]``), pixel centres at integer coordinates (OpenCV's
convention, also forestbench's keypoint convention).

``difficulty`` in [0, 1] scales every range linearly (rotation, translation,
scale, perspective), as in the paper (0.5, with a 10 degree maximum angle). Each patch may be
augmented photometrically (``loaders/augment.py``) with the pair's own generator.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from forestbench.core.errors import ConfigError, InputError
from forestbench.core.registry import merge_config

from .augment import photometric_augment
from .frames import read_image

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")

default_conf = {
    "patch_wh": [640, 480],  # size of both patches in pixels (width, height)
    "difficulty": 0.5,  # linear scale in [0, 1] of all ranges below (paper: 0.5)
    "max_angle_deg": 10.0,  # rotation range at difficulty 1 is +-max_angle_deg (paper: 10)
    "max_scale": 0.5,  # log2 zoom range at difficulty 1 is +-max_scale
    "max_translation": 1.0,  # shift range at difficulty 1, as a fraction of the slack left around the quad
    "max_perspective": 0.2,  # corner jitter at difficulty 1, as a fraction of the patch side
    "crop_fraction": 0.8,  # the reference rectangle covers this fraction of the source image's fitting box
}


@dataclass
class HomographyPair:
    """image0/1: (h, w, 3) uint8 RGB patches; H_0to1: (3, 3) float64; source: the image it came from."""

    image0: np.ndarray
    image1: np.ndarray
    H_0to1: np.ndarray
    source: str = ""


def list_images(root: str | Path, recursive: bool = True) -> list[Path]:
    """Sorted image files under ``root`` (PNG/JPEG/...); raises InputError if there are none."""
    root = Path(root)
    if not root.is_dir():
        raise InputError("image folder does not exist", path=root)
    it = root.rglob("*") if recursive else root.iterdir()
    # depth / mask PNGs of TartanAir-style trees are not photographs
    files = sorted(
        p
        for p in it
        if p.suffix.lower() in IMAGE_SUFFIXES
        and p.is_file()
        and not any(_not_photo(part) for part in p.relative_to(root).parts[:-1])
    )
    if not files:
        raise InputError(f"no images ({', '.join(IMAGE_SUFFIXES)}) found", path=root)
    return files


def _not_photo(folder: str) -> bool:
    f = folder.lower()
    return f.startswith(("depth", "seg_", "flow")) or "mask" in f


def split_sequences(
    root, names, *, key: str = "data.val_sequences", need_rest: bool = True
) -> tuple[list, list]:
    """(training images, validation images) of the images under ``root``: an image is held out when
    its folder path (relative to root) contains the parts of one of ``names`` as a contiguous run.

    Every name must hold out at least one image and (``need_rest``) some image must stay for training
    (ConfigError naming ``key``).
    """
    images = list_images(root)
    if not names:
        return images, []
    if isinstance(names, str):
        names = [names]
    root = Path(root)
    wanted = [tuple(Path(str(n)).parts) for n in names]
    if any(not w for w in wanted):
        raise ConfigError(f"{key}: empty name in {list(names)}")

    def holds(folder: tuple, w: tuple) -> bool:
        return any(folder[k : k + len(w)] == w for k in range(len(folder) - len(w) + 1))

    folders = [p.relative_to(root).parts[:-1] for p in images]
    hit = [[holds(f, w) for w in wanted] for f in folders]
    unused = [str(n) for k, n in enumerate(names) if not any(h[k] for h in hit)]
    if unused:
        seqs = sorted({"/".join(f) for f in folders})
        raise ConfigError(f"{key}: {unused} name no folder under {root}; folders: {seqs[:10]}")
    train = [p for p, h in zip(images, hit) if not any(h)]
    val = [p for p, h in zip(images, hit) if any(h)]
    if need_rest and not train:
        raise ConfigError(f"{key} {list(names)} hold out every image under {root}: none left to train on")
    return train, val


def _rotation(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s], [s, c]])


def sample_quads(
    rng: np.random.Generator, image_wh: Sequence[int], conf: dict
) -> tuple[np.ndarray, np.ndarray]:
    """Corners (4, 2) in source-image pixels of patch 0 and of patch 1 (order TL, TR, BR, BL).

    Patch 1's quad is patch 0's rectangle zoomed by 2**u (|u| <= d*max_scale), rotated by
    |a| <= d*max_angle_deg, each corner jittered by <= d*max_perspective of the patch side, then
    shifted by up to d*max_translation of the room left inside the image.
    """
    conf = merge_config(default_conf, conf, "homography")
    W, H = float(image_wh[0]), float(image_wh[1])
    pw, ph = float(conf["patch_wh"][0]), float(conf["patch_wh"][1])
    d = float(conf["difficulty"])
    if not 0.0 <= d <= 1.0:
        raise ConfigError(f"homography.difficulty must be in [0, 1], got {d}")
    # largest box of the patch's aspect ratio that fits, shrunk so patch 1 has room to move
    fit = min(W / pw, H / ph) * float(conf["crop_fraction"])
    bw, bh = pw * fit, ph * fit
    centre = np.array([W / 2.0, H / 2.0])
    half = np.array([[-bw, -bh], [bw, -bh], [bw, bh], [-bw, bh]]) / 2.0
    quad0 = centre + half

    angle = np.deg2rad(rng.uniform(-1.0, 1.0) * d * float(conf["max_angle_deg"]))
    zoom = 2.0 ** (rng.uniform(-1.0, 1.0) * d * float(conf["max_scale"]))
    jitter = rng.uniform(-1.0, 1.0, size=(4, 2)) * d * float(conf["max_perspective"]) * np.array([bw, bh])
    corners = (half / zoom + jitter) @ _rotation(angle).T
    # translation: as far as the quad can move while staying inside the image
    lo = -corners.min(axis=0)  # the quad's centre must stay in [lo, hi]
    hi = np.array([W - 1.0, H - 1.0]) - corners.max(axis=0)
    # symmetric range around the image centre; a quad larger than the image stays centred
    span = np.clip(np.minimum(centre - lo, hi - centre), 0.0, None)
    shift = rng.uniform(-1.0, 1.0, size=2) * d * float(conf["max_translation"]) * span
    quad1 = centre + shift + corners
    return quad0, quad1


def patch_homography(quad: np.ndarray, patch_wh: Sequence[int]) -> np.ndarray:
    """Homography mapping source pixels inside ``quad`` (4, 2) onto a (w, h) patch."""
    import cv2

    w, h = int(patch_wh[0]), int(patch_wh[1])
    dst = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], dtype=np.float64)
    return cv2.getPerspectiveTransform(quad.astype(np.float32), dst.astype(np.float32)).astype(np.float64)


def make_pair(
    image: np.ndarray, rng: np.random.Generator, conf: dict | None = None, source: str = ""
) -> HomographyPair:
    """Cut a homography pair from an RGB image (H, W, 3) uint8."""
    import cv2

    conf = merge_config(default_conf, conf, "homography")
    pw, ph = int(conf["patch_wh"][0]), int(conf["patch_wh"][1])
    quad0, quad1 = sample_quads(rng, (image.shape[1], image.shape[0]), conf)
    Hs0 = patch_homography(quad0, (pw, ph))
    Hs1 = patch_homography(quad1, (pw, ph))
    im0 = cv2.warpPerspective(image, Hs0, (pw, ph), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    im1 = cv2.warpPerspective(image, Hs1, (pw, ph), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    H_0to1 = Hs1 @ np.linalg.inv(Hs0)
    return HomographyPair(im0, im1, H_0to1 / H_0to1[2, 2], source)


class HomographyPairs:
    """Deterministic homography pairs from a folder of images.

    Pair ``i`` of epoch ``e`` depends only on (seed, e, i): reruns and resumed runs see the
    same data. ``epoch_varying=False`` gives a fixed set (validation, cached features).
    Photometric augmentation (:func:`photometric_augment`) is applied to each patch
    independently when ``augment_conf`` is given.
    """

    def __init__(
        self,
        images: Sequence[str | Path],
        conf: dict | None = None,
        *,
        seed: int = 0,
        augment_conf: dict | None = None,
        length: int | None = None,
    ):
        self.images = [Path(p) for p in images]
        if not self.images:
            raise InputError("no images given for homography pairs")
        self.conf = merge_config(default_conf, conf, "homography")
        self.seed = int(seed)
        self.augment_conf = augment_conf
        self.length = int(length) if length else len(self.images)

    def __len__(self) -> int:
        return self.length

    def get(self, i: int, epoch: int = 0) -> HomographyPair:
        rng = np.random.default_rng([self.seed, int(epoch), int(i)])
        path = self.images[i % len(self.images)]
        pair = make_pair(read_image(path), rng, self.conf, source=str(path))
        if self.augment_conf is not None:
            pair.image0 = photometric_augment(pair.image0, rng, self.augment_conf)
            pair.image1 = photometric_augment(pair.image1, rng, self.augment_conf)
        return pair

    def __getitem__(self, i: int) -> HomographyPair:
        return self.get(i, 0)
