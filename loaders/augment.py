"""Photometric augmentation of an RGB image (the homography pairs of ``loaders/homography.py``).

Every operation fires with its own probability ``p`` and draws its strength from the caller's
generator, so a seeded generator reproduces the same image. The order is fixed: brightness/contrast,
gamma, HSV, CLAHE, blur, motion blur, noise, JPEG (compression last, as a camera pipeline would).
"""

from __future__ import annotations

import numpy as np

from forestbench.core.registry import merge_config

default_conf = {  # each operation fires with probability p
    "brightness_contrast": {
        "p": 0.5,  # probability of the operation
        "brightness": 0.2,  # additive shift range, fraction of 255
        "contrast": 0.3,
    },  # multiplicative range: factor in [1-c, 1+c]
    "gamma": {
        "p": 0.3,  # probability
        "range": [0.7, 1.5],
    },  # gamma exponent range (on [0, 1] intensities)
    "hsv": {
        "p": 0.3,  # probability
        "hue_deg": 10.0,  # hue shift range +- degrees
        "saturation": 0.3,  # saturation factor in [1-s, 1+s]
        "value": 0.2,
    },  # value factor in [1-v, 1+v]
    "clahe": {
        "p": 0.1,  # probability
        "clip_limit": [1.0, 4.0],  # CLAHE clip limit range
        "tile": 8,
    },  # tiles per side
    "blur": {
        "p": 0.2,  # probability of a Gaussian blur
        "sigma": [0.3, 1.5],
    },  # sigma range in pixels
    "motion_blur": {
        "p": 0.2,  # probability of a linear motion blur
        "max_kernel": 7,
    },  # longest kernel in pixels (odd)
    "noise": {
        "p": 0.3,  # probability of additive Gaussian noise
        "sigma": [2.0, 10.0],
    },  # standard deviation range on the 0-255 scale
    "jpeg": {
        "p": 0.2,  # probability of a JPEG round trip
        "quality": [40, 95],
    },  # JPEG quality range
}


def _u(rng: np.random.Generator, lohi) -> float:
    return float(rng.uniform(float(lohi[0]), float(lohi[1])))


def photometric_augment(image: np.ndarray, rng: np.random.Generator, conf: dict | None = None) -> np.ndarray:
    """Augment an (H, W, 3) uint8 RGB image; returns a new uint8 array of the same shape."""
    import cv2

    conf = merge_config(default_conf, conf, "augment")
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
        hsv[..., 0] = (
            hsv[..., 0] + rng.uniform(-1, 1) * float(c["hue_deg"]) / 2.0
        ) % 180.0  # OpenCV hue is deg/2
        hsv[..., 1] *= 1.0 + rng.uniform(-1, 1) * float(c["saturation"])
        hsv[..., 2] *= 1.0 + rng.uniform(-1, 1) * float(c["value"])
        hsv[..., 1:] = np.clip(hsv[..., 1:], 0, 255)
        img = cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB).astype(np.float32)
    if fire("clahe"):
        c = conf["clahe"]
        clahe = cv2.createCLAHE(
            clipLimit=_u(rng, c["clip_limit"]), tileGridSize=(int(c["tile"]), int(c["tile"]))
        )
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
