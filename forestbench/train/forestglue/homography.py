"""Synthetic homography pairs for matcher pre-training.

A pair is two patches cut from one source image: patch 0 from an axis-aligned
rectangle, patch 1 from the same rectangle moved by a random similarity plus a
perspective jitter. ``H_0to1`` maps pixels of patch 0 to pixels of patch 1
(``x1 ~ H_0to1 @ [x0, y0, 1]``), pixel centres at integer coordinates (OpenCV's
convention, also forestbench's keypoint convention).

``difficulty`` in [0, 1] scales every range linearly (rotation, translation,
scale, perspective), as in the paper (0.5, with a 10 degree maximum angle).

Photometric augmentation (:func:`photometric_augment`) of each patch: every operation fires with
its own probability ``p`` and draws its strength from the pair's generator, so a seeded generator
reproduces the same image. The order is fixed: brightness/contrast, gamma, HSV, CLAHE, blur,
motion blur, noise, JPEG (compression last, as a camera pipeline would).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from forestbench.errors import ConfigError, InputError
from forestbench.loaders.frames import read_image
from forestbench.registry import merge_config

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

augment_default_conf = {  # photometric augmentation: each operation fires with probability p
    "brightness_contrast": {"p": 0.5,  # probability of the operation
                            "brightness": 0.2,  # additive shift range, fraction of 255
                            "contrast": 0.3},  # multiplicative range: factor in [1-c, 1+c]
    "gamma": {"p": 0.3,  # probability
              "range": [0.7, 1.5]},  # gamma exponent range (on [0, 1] intensities)
    "hsv": {"p": 0.3,  # probability
            "hue_deg": 10.0,  # hue shift range +- degrees
            "saturation": 0.3,  # saturation factor in [1-s, 1+s]
            "value": 0.2},  # value factor in [1-v, 1+v]
    "clahe": {"p": 0.1,  # probability
              "clip_limit": [1.0, 4.0],  # CLAHE clip limit range
              "tile": 8},  # tiles per side
    "blur": {"p": 0.2,  # probability of a Gaussian blur
             "sigma": [0.3, 1.5]},  # sigma range in pixels
    "motion_blur": {"p": 0.2,  # probability of a linear motion blur
                    "max_kernel": 7},  # longest kernel in pixels (odd)
    "noise": {"p": 0.3,  # probability of additive Gaussian noise
              "sigma": [2.0, 10.0]},  # standard deviation range on the 0-255 scale
    "jpeg": {"p": 0.2,  # probability of a JPEG round trip
             "quality": [40, 95]},  # JPEG quality range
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
    files = sorted(p for p in it if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()
                   and not any(_not_photo(part) for part in p.relative_to(root).parts[:-1]))
    if not files:
        raise InputError(f"no images ({', '.join(IMAGE_SUFFIXES)}) found", path=root)
    return files


def _not_photo(folder: str) -> bool:
    f = folder.lower()
    return f.startswith(("depth", "seg_", "flow")) or "mask" in f


def _rotation(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s], [s, c]])


def sample_quads(rng: np.random.Generator, image_wh: Sequence[int], conf: dict) -> tuple[np.ndarray, np.ndarray]:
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


def make_pair(image: np.ndarray, rng: np.random.Generator, conf: dict | None = None,
              source: str = "") -> HomographyPair:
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


def read_rgb(path: str | Path) -> np.ndarray:
    """An image file as (H, W, 3) uint8 RGB; InputError if unreadable."""
    return read_image(path)


class HomographyPairs:
    """Deterministic homography pairs from a folder of images.

    Pair ``i`` of epoch ``e`` depends only on (seed, e, i): reruns and resumed runs see the
    same data. ``epoch_varying=False`` gives a fixed set (validation, cached features).
    Photometric augmentation (:func:`photometric_augment`) is applied to each patch
    independently when ``augment_conf`` is given.
    """

    def __init__(self, images: Sequence[str | Path], conf: dict | None = None, *, seed: int = 0,
                 augment_conf: dict | None = None, length: int | None = None):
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
        pair = make_pair(read_rgb(path), rng, self.conf, source=str(path))
        if self.augment_conf is not None:
            pair.image0 = photometric_augment(pair.image0, rng, self.augment_conf)
            pair.image1 = photometric_augment(pair.image1, rng, self.augment_conf)
        return pair

    def __getitem__(self, i: int) -> HomographyPair:
        return self.get(i, 0)


def _u(rng: np.random.Generator, lohi) -> float:
    return float(rng.uniform(float(lohi[0]), float(lohi[1])))


def photometric_augment(image: np.ndarray, rng: np.random.Generator, conf: dict | None = None) -> np.ndarray:
    """Augment an (H, W, 3) uint8 RGB image; returns a new uint8 array of the same shape."""
    import cv2

    conf = merge_config(augment_default_conf, conf, "augment")
    img = image.astype(np.float32)

    def fire(name: str) -> bool:
        return bool(rng.random() < float(conf[name]["p"]))

    if fire("brightness_contrast"):
        c = conf["brightness_contrast"]
        factor = 1.0 + rng.uniform(-1, 1) * float(c["contrast"])
        shift = rng.uniform(-1, 1) * float(c["brightness"]) * 255.0
        mean = img.mean()
        img = (img - mean) * factor + mean + shift
    if fire("gamma"):
        g = _u(rng, conf["gamma"]["range"])
        img = 255.0 * (np.clip(img, 0, 255) / 255.0) ** g
    if fire("hsv"):
        c = conf["hsv"]
        hsv = cv2.cvtColor(np.clip(img, 0, 255).astype(np.uint8), cv2.COLOR_RGB2HSV).astype(np.float32)
        hsv[..., 0] = (hsv[..., 0] + rng.uniform(-1, 1) * float(c["hue_deg"]) / 2.0) % 180.0  # OpenCV hue is deg/2
        hsv[..., 1] *= 1.0 + rng.uniform(-1, 1) * float(c["saturation"])
        hsv[..., 2] *= 1.0 + rng.uniform(-1, 1) * float(c["value"])
        hsv[..., 1:] = np.clip(hsv[..., 1:], 0, 255)
        img = cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB).astype(np.float32)
    if fire("clahe"):
        c = conf["clahe"]
        clahe = cv2.createCLAHE(clipLimit=_u(rng, c["clip_limit"]), tileGridSize=(int(c["tile"]), int(c["tile"])))
        lab = cv2.cvtColor(np.clip(img, 0, 255).astype(np.uint8), cv2.COLOR_RGB2LAB)
        lab[..., 0] = clahe.apply(lab[..., 0])
        img = cv2.cvtColor(lab, cv2.COLOR_LAB2RGB).astype(np.float32)
    if fire("blur"):
        s = _u(rng, conf["blur"]["sigma"])
        img = cv2.GaussianBlur(img, (0, 0), sigmaX=s, sigmaY=s)
    if fire("motion_blur"):
        kmax = max(3, int(conf["motion_blur"]["max_kernel"]) | 1)
        k = int(rng.integers(1, kmax // 2 + 1)) * 2 + 1
        kernel = np.zeros((k, k), np.float32)
        kernel[k // 2, :] = 1.0
        rot = cv2.getRotationMatrix2D((k / 2 - 0.5, k / 2 - 0.5), float(rng.uniform(0, 180)), 1.0)
        kernel = cv2.warpAffine(kernel, rot, (k, k))
        if kernel.sum() > 0:
            img = cv2.filter2D(img, -1, kernel / kernel.sum())
    if fire("noise"):
        s = _u(rng, conf["noise"]["sigma"])
        img = img + rng.normal(0.0, s, size=img.shape).astype(np.float32)
    out = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    if fire("jpeg"):
        q = int(round(_u(rng, conf["jpeg"]["quality"])))
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(out, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, q])
        if ok:
            out = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    return out
