"""A run's optional resize (``resize_long_side``): the model sees a smaller image, every metric stays in
the frame's native pixels. Images are area-averaged, depth takes the nearest value, K follows the
resize; keypoints and matches found in the resized view are mapped back before they are stored."""

from __future__ import annotations

import numpy as np

from .geometry import apply_affine, resize_matrix, resized_size_wh
from .types import Features, Matches, View


def resize_view(view: View, long_side: int | None) -> View:
    """The view with its images brought down to ``long_side`` pixels on the long side (area
    averaging; depth: nearest value) and K to match; the view itself when it is not larger."""
    if long_side is None:
        return view
    import cv2  # deferred: OpenCV only where a frame is resized

    h, w = view.image.shape[:2]
    wh = resized_size_wh((w, h), long_side)
    if wh == (w, h):
        return view
    A = resize_matrix((w, h), wh)

    def area(img):
        return None if img is None else cv2.resize(img, wh, interpolation=cv2.INTER_AREA)

    depth = None if view.depth is None else cv2.resize(view.depth, wh, interpolation=cv2.INTER_NEAREST)
    K = None if view.K is None else A @ view.K
    return View(area(view.image), K, depth, area(view.image_right), view.name)


def _resize_of(view: View, size_wh) -> np.ndarray | None:
    """The resize matrix from the frame's original image (``size_wh``) to the view's; None when equal."""
    seen, size = (view.image.shape[1], view.image.shape[0]), (int(size_wh[0]), int(size_wh[1]))
    return None if seen == size else resize_matrix(size, seen)


def _to_native(A: np.ndarray | None, kpts: np.ndarray) -> np.ndarray:
    return kpts if A is None else apply_affine(np.linalg.inv(A), kpts)


def native_features(feats: Features, view: View, size_wh) -> Features:
    """Features found in ``view`` with their keypoints in the pixels of the frame's original image
    of ``size_wh`` (the features themselves when the view was not resized). Descriptors, scores and
    ``extra`` stay as the model gave them (no matcher here reads a length from ``extra``)."""
    A = _resize_of(view, size_wh)
    if A is None:
        return feats
    size = (int(size_wh[0]), int(size_wh[1]))
    return Features(_to_native(A, feats.keypoints), feats.scores, feats.descriptors, size, feats.extra)


def native_matches(m: Matches, views, sizes_wh) -> Matches:
    """Matches found in two views with their points in the pixels of the frames' original images."""
    A0, A1 = (_resize_of(v, wh) for v, wh in zip(views, sizes_wh))
    if A0 is None and A1 is None:
        return m
    return Matches(_to_native(A0, m.kpts0), _to_native(A1, m.kpts1), m.scores, m.idx0, m.idx1)
