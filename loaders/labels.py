"""Ground-truth match labels from depth + pose or from a homography (pure numpy + scipy KD-trees).

Label values (forestbench.core.conventions): ``matches0[i] = j`` when keypoint i of image 0
corresponds to keypoint j of image 1, ``-1`` (UNMATCHED) when it certainly has no
partner, ``-2`` (IGNORED) when the geometry cannot tell. The rules (the LightGlue authors'
depth labels, github.com/cvg/glue-factory ``gluefactory/geometry/gt_generation.py``, with the
occlusion test on, plus the ForestVO/ForestGlue paper's colour filter):

* Each keypoint is reprojected into the other image: with depth, unproject with its
  bilinear depth, apply the relative pose, project; with a homography, warp. A
  reprojection is *visible* when it lands inside the other image (pixel-centre hull),
  in front of the camera and -- with ``occlusion=True`` -- its depth agrees with the
  other depth map within ``occlusion_rel_tol`` (relative).
* ``dist_ij = max(|proj0(i) - kp1_j|^2, |kp0_i - proj1(j)|^2)`` over visible pairs.
  Positive: i and j are each other's argmin and ``dist_ij < pos_th_px^2``.
* Unmatched (-1): not positive, the keypoint has valid depth (homography: always), and
  its own reprojection is farther than ``neg_th_px`` from every keypoint of the other
  image. This includes keypoints that leave the other image or are occluded there.
* Ignored (-2): everything else (no depth, or a near miss between 3 and 5 px).
* Colour filter (depth labels only, when images are given): a positive whose RGB
  Euclidean difference (0-255) between the pixel at kp0_i and at kp1_j exceeds
  ``colour_th`` becomes -2 on both sides; this removes moving leaves and other content
  that does not follow the static depth.

Positives are found without the dense N0 x N1 matrix: a positive needs
``|proj0(i) - kp1_j| < pos_th_px``, so a KD-tree radius search gives every candidate,
and the mutual argmin over candidates equals the dense one (same first-index
tie-breaking). 2048 x 2048 keypoints take a few milliseconds.

A frame's own part of that work (bilinear depth at its keypoints, their unprojection,
the KD-tree of its keypoints) does not depend on the pair: :class:`DepthFrame` holds it,
and :func:`label_depth_frames` labels a pair from two of them, so a caller labelling
every pair of a sequence does it once per frame. :func:`label_depth` is the same
computation on one pair (it builds the two frames and calls it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from forestbench.core.conventions import IGNORED, INDEX_DTYPE, UNMATCHED, inv_T
from forestbench.core.geometry import (
    MIN_Z,
    inside_image,
    project,
    sample_depth,
    sample_image,
    transform,
    unproject,
    warp_homography,
)

from .frames import SKY_DEPTH_M


# --------------------------------------------------------------------------------------------
# Reprojection
# --------------------------------------------------------------------------------------------
def clean_depth(depth) -> np.ndarray | None:
    """Depth with NaN where <= 0, non-finite or beyond the sky cut-off, so raw TartanAir arrays
    (sky ~1e4 m) and zero-filled depth maps can be passed straight in."""
    if depth is None:
        return None
    depth = np.asarray(depth)
    if depth.size and _all_valid_or_nan(depth):
        return depth
    with np.errstate(invalid="ignore"):
        bad = ~(depth > 0) | (depth > SKY_DEPTH_M)
    if not bad.any():
        return depth
    # NaN counts as bad, so equal counts mean every bad pixel is NaN already (PairSet.depth's maps).
    if depth.dtype.kind == "f" and np.count_nonzero(bad) == np.count_nonzero(np.isnan(depth)):
        return depth
    return np.where(bad, np.float32(np.nan), depth).astype(
        depth.dtype if depth.dtype.kind == "f" else np.float32
    )


#: float16 bit patterns: the sky cut-off (exactly representable), the magnitude mask, +inf.
_F16_SKY = (
    int(np.float16(SKY_DEPTH_M).view(np.uint16)) if float(np.float16(SKY_DEPTH_M)) == SKY_DEPTH_M else None
)
_F16_MAG, _F16_INF = 0x7FFF, 0x7C00


def _all_valid_or_nan(depth: np.ndarray) -> bool:
    """True when every pixel is NaN or in (0, SKY_DEPTH_M] (then clean_depth returns depth as is);
    False means "maybe not" and leaves the decision to the exact mask."""
    if depth.dtype == np.float16 and _F16_SKY is not None:
        # numpy reduces float16 one value at a time; the bit patterns answer with integer passes.
        # Positive values sort like their patterns: (0, sky] is [1, sky] (u - 1 wraps 0 to 0xFFFF),
        # and a NaN has a magnitude above +inf's pattern.
        u = depth.view(np.uint16)
        outside = (u - np.uint16(1)) >= np.uint16(_F16_SKY)
        return not (outside & ((u & np.uint16(_F16_MAG)) <= np.uint16(_F16_INF))).any()
    if depth.dtype.kind == "f":
        # Two NaN-ignoring reductions (NaN only when every pixel is NaN, which is left to the mask).
        lo, hi = np.fmin.reduce(depth, axis=None), np.fmax.reduce(depth, axis=None)
        return bool(lo > 0 and hi <= SKY_DEPTH_M)
    return False


class DepthFrame:
    """One image's keypoints unprojected with its own depth: the pair-independent half of a label.

    kpts (N, 2) pixels (stored float64); depth (H, W) metres, NaN invalid (cleaned with
    :func:`clean_depth` unless ``clean=False`` says it already is); K (3, 3).
    Attributes: ``kpts`` (N, 2) f8, ``depth``, ``K``, ``z`` (N,) bilinear depth (NaN
    invalid), ``valid`` (N,) finite depth, ``X`` (N, 3) camera coordinates, ``size_wh``;
    ``tree`` (KD-tree of kpts) is built on first use. Treat every array as read-only.
    """

    def __init__(self, kpts, depth, K, *, clean: bool = True):
        self.kpts = np.asarray(kpts, dtype=np.float64).reshape(-1, 2)
        self.depth = clean_depth(depth) if clean else depth
        self.K = K
        self.z = sample_depth(self.depth, self.kpts)
        self.valid = np.isfinite(self.z)
        self.X = unproject(self.kpts, self.z, K)
        self._tree = None
        self._colours = (None, None)

    @property
    def size_wh(self) -> tuple[int, int]:
        return (self.depth.shape[1], self.depth.shape[0])

    @property
    def tree(self):
        if self._tree is None:
            from scipy.spatial import cKDTree

            self._tree = cKDTree(self.kpts)
        return self._tree

    def colours(self, image) -> np.ndarray:
        """(N, C) float64 nearest-pixel colours of the keypoints in ``image`` (kept for the last image
        asked for: every pair of the frame filters its positives by them)."""
        src, colours = self._colours
        if src is not image:
            colours = sample_image(image, self.kpts)
            self._colours = (image, colours)
        return colours

    def subset(self, index) -> "DepthFrame":
        """The frame restricted to keypoints ``index`` (the same numbers as a frame built from them)."""
        sub = object.__new__(DepthFrame)
        sub.kpts, sub.z, sub.valid, sub.X = self.kpts[index], self.z[index], self.valid[index], self.X[index]
        sub.depth, sub.K, sub._tree, sub._colours = self.depth, self.K, None, (None, None)
        return sub


@dataclass(frozen=True, eq=False)
class FrameReprojection:
    """A frame's keypoints reprojected into another image, before any occlusion test.

    proj (N, 2) float64 pixels of image 1 (NaN behind the camera); z1 (N,) depth in camera 1;
    visible (N,) valid depth in frame 0, in front of camera 1 and inside image 1; frame0, K1,
    T_0to1 and size1_wh: what it was computed for (a reuse for anything else recomputes). Read-only.
    """

    frame0: DepthFrame
    proj: np.ndarray
    z1: np.ndarray
    visible: np.ndarray
    K1: np.ndarray
    T_0to1: np.ndarray
    size1_wh: tuple[int, int]

    def is_for(self, frame0: DepthFrame, K1, T_0to1, size1_wh) -> bool:
        return (
            frame0 is self.frame0
            and tuple(size1_wh) == self.size1_wh
            and np.array_equal(np.asarray(K1, np.float64), self.K1)
            and np.array_equal(np.asarray(T_0to1, np.float64), self.T_0to1)
        )


def reproject_frame(frame0: DepthFrame, K1, T_0to1, size1_wh) -> FrameReprojection:
    """frame0's keypoints in image 1 (size1_wh = (W, H)) through the relative pose T_0to1 (4, 4) and
    K1 (3, 3), without the occlusion test: shared by a pair's labels and its reprojection metric."""
    K1, T_0to1 = np.asarray(K1, np.float64), np.asarray(T_0to1, np.float64)
    size1_wh = (int(size1_wh[0]), int(size1_wh[1]))
    proj, z1 = project(transform(T_0to1, frame0.X), K1)
    visible = frame0.valid & (z1 > MIN_Z) & inside_image(proj, size1_wh)
    return FrameReprojection(frame0, proj, z1, visible, K1, T_0to1, size1_wh)


def _reproject_frame(
    frame0: DepthFrame, K1, T_0to1, depth1, size1_wh, occlusion, occlusion_rel_tol, reprojection=None
):
    """Return (proj (N,2) with NaN where undefined, valid (N,) depth-0 valid, visible (N,)) of frame0's
    keypoints in image 1; depth1 must be cleaned (or None). reprojection: :func:`reproject_frame`'s
    result for these K1, T_0to1 and size, when the caller has it."""
    if size1_wh is None:
        ref = depth1 if depth1 is not None else frame0.depth
        size1_wh = (ref.shape[1], ref.shape[0])
    if reprojection is None or not reprojection.is_for(frame0, K1, T_0to1, size1_wh):
        reprojection = reproject_frame(frame0, K1, T_0to1, size1_wh)
    proj, z1, visible = reprojection.proj, reprojection.z1, reprojection.visible
    if occlusion and depth1 is not None:
        d1 = sample_depth(depth1, np.where(visible[:, None], proj, 0.0))
        with np.errstate(invalid="ignore"):
            # A missing depth at the target cannot confirm visibility, so it counts as occluded.
            visible = visible & np.isfinite(d1) & (np.abs(z1 - d1) <= occlusion_rel_tol * d1)
    return proj, frame0.valid, visible


def _reproject_depth(
    kpts0, depth0, K0, K1, T_0to1, depth1, size1_wh, occlusion, occlusion_rel_tol, clean=True
):
    """Return (proj (N,2) with NaN where undefined, valid (N,) depth-0 valid, visible (N,)).

    clean=False skips clean_depth for callers whose depth is already NaN-masked (the builder).
    """
    if clean:
        depth0, depth1 = clean_depth(depth0), clean_depth(depth1)
    return _reproject_frame(
        DepthFrame(kpts0, depth0, K0, clean=False), K1, T_0to1, depth1, size1_wh, occlusion, occlusion_rel_tol
    )


def project_with_depth(
    kpts0,
    depth0,
    K0,
    K1,
    T_0to1,
    depth1=None,
    *,
    size1_wh=None,
    occlusion=True,
    occlusion_rel_tol: float = 0.1,
) -> np.ndarray:
    """Reproject image-0 keypoints into image 1 with depth 0 and the relative pose.

    kpts0: (N, 2); depth0 (H0, W0) metres NaN invalid; K0, K1 (3, 3); T_0to1 (4, 4);
    depth1 (H1, W1) for the occlusion check (or None: no check). The image-1 size is
    ``size1_wh``, else depth1's, else depth0's. Returns (N, 2) float64 with NaN rows where
    there is no valid depth, the point leaves image 1, is behind it, or is occluded.
    """
    proj, _, visible = _reproject_depth(
        kpts0, depth0, K0, K1, T_0to1, depth1, size1_wh, occlusion, occlusion_rel_tol
    )
    proj = proj.copy()
    proj[~visible] = np.nan
    return proj


def project_frame(
    frame0: DepthFrame,
    K1,
    T_0to1,
    *,
    index=None,
    size1_wh=None,
    reprojection: FrameReprojection | None = None,
) -> np.ndarray:
    """:func:`project_with_depth` without the occlusion test, from a frame's cached unprojection.

    Equals ``project_with_depth(frame0.kpts[index], depth0, frame0.K, K1, T_0to1,
    size1_wh=size1_wh, occlusion=False)`` (index None: every keypoint) without sampling the
    depth again: (M, 2) float64 with NaN rows where the projection is undefined.
    reprojection: frame0's :func:`reproject_frame` for the same K1, T_0to1 and size, when the
    caller has it (its rows at ``index``).
    """
    if (
        reprojection is not None
        and size1_wh is not None
        and reprojection.is_for(frame0, K1, T_0to1, size1_wh)
    ):
        proj, visible = reprojection.proj, reprojection.visible
        if index is not None:
            proj, visible = proj[index], visible[index]
        return np.where(visible[:, None], proj, np.nan)
    sub = frame0 if index is None else frame0.subset(index)
    proj, _, visible = _reproject_frame(sub, K1, T_0to1, None, size1_wh, False, 0.0)
    proj[~visible] = np.nan
    return proj


def reprojection_errors(
    kpts0, kpts1, depth0, K0, K1, T_0to1, depth1=None, *, occlusion=True, occlusion_rel_tol: float = 0.1
) -> np.ndarray:
    """Per-match reprojection error in pixels of image 1.

    kpts0, kpts1: (M, 2) matched points. Returns (M,) float64: |proj(kpts0) - kpts1|, NaN
    where the projection is undefined (see :func:`project_with_depth`), so callers choose
    whether such matches count as wrong or are skipped.
    """
    proj = project_with_depth(
        kpts0, depth0, K0, K1, T_0to1, depth1, occlusion=occlusion, occlusion_rel_tol=occlusion_rel_tol
    )
    return np.linalg.norm(proj - np.asarray(kpts1, dtype=np.float64).reshape(-1, 2), axis=1)


# --------------------------------------------------------------------------------------------
# Assignment (shared by depth and homography labels)
# --------------------------------------------------------------------------------------------
def assign_labels(
    kpts0,
    kpts1,
    proj0,
    proj1,
    visible0,
    visible1,
    valid0,
    valid1,
    *,
    pos_th_px: float = 3.0,
    neg_th_px: float = 5.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Mutual-nearest assignment given both reprojections.

    kpts0 (N0, 2), kpts1 (N1, 2): keypoints; proj0 (N0, 2): kpts0 in image 1 (NaN undefined);
    proj1 (N1, 2): kpts1 in image 0; visible*/valid* (N*,) bool. Returns (matches0 (N0,),
    matches1 (N1,)) int64 with -1 / -2 as described in the module docstring.
    """
    return _assign_labels(
        kpts0, kpts1, proj0, proj1, visible0, visible1, valid0, valid1, pos_th_px, neg_th_px
    )


#: Neighbours per reprojected keypoint fetched by the labels' one bounded k-NN search; a row
#: whose LABEL_KNN neighbours all lie within pos_th_px ("saturated") gets the exhaustive search.
LABEL_KNN = 8


def _assign_labels(
    kpts0,
    kpts1,
    proj0,
    proj1,
    visible0,
    visible1,
    valid0,
    valid1,
    pos_th_px,
    neg_th_px,
    tree_k0=None,
    tree_k1=None,
    unmatched1: bool = True,
    knn: int = LABEL_KNN,
):
    """:func:`assign_labels`; tree_k0/tree_k1: KD-trees of kpts0/kpts1 when the caller has them;
    unmatched1=False leaves matches1's unmatched (-1) entries at -2 (for callers that use matches0 only).

    knn > 0: one k-NN search of proj0 in kpts1's tree, bounded just above neg_th, gives both the
    unmatched test (nearest distance) and the positive candidates (neighbours within pos_th); rows
    with all knn neighbours within pos_th may have more and take the exhaustive radius search.
    knn = 0: the radius search (two KD-trees, ``sparse_distance_matrix``) for every row. Both
    give the same labels: candidates are only a superset filtered by the exact test below.
    """
    from scipy.spatial import cKDTree

    kpts0 = np.asarray(kpts0, dtype=np.float64).reshape(-1, 2)
    kpts1 = np.asarray(kpts1, dtype=np.float64).reshape(-1, 2)
    n0, n1 = len(kpts0), len(kpts1)
    m0 = np.full(n0, IGNORED, dtype=INDEX_DTYPE)
    m1 = np.full(n1, IGNORED, dtype=INDEX_DTYPE)
    if n0 == 0 or n1 == 0:
        m0[np.asarray(valid0, bool)] = UNMATCHED
        m1[np.asarray(valid1, bool)] = UNMATCHED
        return m0, m1
    fin0 = np.isfinite(proj0).all(1)
    fin1 = np.isfinite(proj1).all(1)
    tree_k1 = cKDTree(kpts1) if tree_k1 is None else tree_k1
    vis0 = np.asarray(visible0, bool) & fin0
    vis1 = np.asarray(visible1, bool) & fin1

    # Unmatched: own reprojection farther than neg_th from every keypoint (inf when undefined).
    # Only "nearer than neg_th or not" matters: a search bounded a little above neg_th prunes the
    # trees and returns the same distance wherever one is found (inf, i.e. farther, elsewhere).
    bound = neg_th_px * 1.01 + 1e-6
    near0 = np.full(n0, np.inf)
    near1 = np.full(n1, np.inf)
    rows0 = np.flatnonzero(fin0)
    cand_i = cand_j = np.zeros(0, np.int64)
    exhaustive = vis0  # rows whose positive candidates come from the radius search
    if len(rows0) and knn > 0:
        d, j = tree_k1.query(proj0[rows0], k=knn, distance_upper_bound=bound)
        d, j = d.reshape(len(rows0), knn), j.reshape(len(rows0), knn)
        near0[rows0] = d[:, 0]
        # sqrt(d^2) <= pos_th (1 + 1e-9) keeps every pair the exact test below can accept.
        within = d <= pos_th_px * (1.0 + 1e-9)
        saturated = np.zeros(n0, bool)
        saturated[rows0] = within[:, -1]
        exhaustive = vis0 & saturated
        r, c = np.nonzero(within & ~saturated[rows0][:, None] & vis0[rows0][:, None])
        cand_i, cand_j = rows0[r], j[r, c]
        keep_j = vis1[cand_j]
        cand_i, cand_j = cand_i[keep_j], cand_j[keep_j]
    elif len(rows0):
        near0[rows0] = tree_k1.query(proj0[rows0], k=1, distance_upper_bound=bound)[0]
    if fin1.any() and unmatched1:
        tree_k0 = cKDTree(kpts0) if tree_k0 is None else tree_k0
        near1[fin1] = tree_k0.query(proj1[fin1], k=1, distance_upper_bound=bound)[0]
    m0[np.asarray(valid0, bool) & (near0 > neg_th_px)] = UNMATCHED
    if unmatched1:
        m1[np.asarray(valid1, bool) & (near1 > neg_th_px)] = UNMATCHED

    # Positive candidates: visible pairs with |proj0(i) - kp1_j| <= pos_th.
    ex0 = np.flatnonzero(exhaustive)
    ex1 = np.flatnonzero(vis1)
    if len(ex0) and len(ex1):
        pairs = cKDTree(proj0[ex0]).sparse_distance_matrix(
            cKDTree(kpts1[ex1]), pos_th_px, output_type="ndarray"
        )
        cand_i = np.concatenate([cand_i, ex0[pairs["i"]]])
        cand_j = np.concatenate([cand_j, ex1[pairs["j"]]])
    if len(cand_i) == 0:
        return m0, m1
    i, j = cand_i, cand_j
    d0 = np.sum((proj0[i] - kpts1[j]) ** 2, axis=1)
    d1 = np.sum((kpts0[i] - proj1[j]) ** 2, axis=1)
    dist = np.maximum(d0, d1)
    keep = dist < pos_th_px**2
    i, j, dist = i[keep], j[keep], dist[keep]
    if len(i) == 0:
        return m0, m1
    best_j = _argmin_per_key(i, j, dist, n0)
    best_i = _argmin_per_key(j, i, dist, n1)
    pos_i = np.flatnonzero(best_j >= 0)
    pos_j = best_j[pos_i]
    mutual = best_i[pos_j] == pos_i
    pos_i, pos_j = pos_i[mutual], pos_j[mutual]
    m0[pos_i] = pos_j
    m1[pos_j] = pos_i
    return m0, m1


def _argmin_per_key(key, other, dist, n):
    """For each key in [0, n): the `other` with the smallest dist (lowest `other` on ties), or -1."""
    order = np.lexsort((other, dist, key))
    k_sorted = key[order]
    first = np.ones(len(order), dtype=bool)
    first[1:] = k_sorted[1:] != k_sorted[:-1]
    out = np.full(n, -1, dtype=INDEX_DTYPE)
    out[k_sorted[first]] = other[order][first]
    return out


# --------------------------------------------------------------------------------------------
# Public labelers
# --------------------------------------------------------------------------------------------
def label_depth(
    kpts0,
    kpts1,
    depth0,
    depth1,
    K0,
    K1,
    T_0to1,
    *,
    image0=None,
    image1=None,
    pos_th_px: float = 3.0,
    neg_th_px: float = 5.0,
    occlusion: bool = True,
    occlusion_rel_tol: float = 0.1,
    colour_th: float | None = 10.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Depth-projected, colour-filtered labels for one pair.

    kpts0 (N0, 2), kpts1 (N1, 2) pixels; depth0 (H0, W0), depth1 (H1, W1) metres, NaN invalid;
    K0, K1 (3, 3); T_0to1 (4, 4) with X_cam1 = T_0to1 @ X_cam0; image0/image1 (H, W, 3) uint8
    RGB for the colour filter (skipped when either is None or colour_th is None).
    Returns (matches0 (N0,), matches1 (N1,)) int64.
    """
    depth0 = clean_depth(depth0)
    depth1 = clean_depth(depth1)
    return label_depth_frames(
        DepthFrame(kpts0, depth0, K0, clean=False),
        DepthFrame(kpts1, depth1, K1, clean=False),
        T_0to1,
        image0=image0,
        image1=image1,
        pos_th_px=pos_th_px,
        neg_th_px=neg_th_px,
        occlusion=occlusion,
        occlusion_rel_tol=occlusion_rel_tol,
        colour_th=colour_th,
    )


def label_depth_frames(
    frame0: DepthFrame,
    frame1: DepthFrame,
    T_0to1,
    *,
    image0=None,
    image1=None,
    pos_th_px: float = 3.0,
    neg_th_px: float = 5.0,
    occlusion: bool = True,
    occlusion_rel_tol: float = 0.1,
    colour_th: float | None = 10.0,
    matches1: bool = True,
    reprojection0: FrameReprojection | None = None,
    colours0: np.ndarray | None = None,
    colours1: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """:func:`label_depth` of a pair from its two :class:`DepthFrame` (reusable across pairs).

    T_0to1 (4, 4) with X_cam1 = T_0to1 @ X_cam0; image0/image1 (H, W, 3) uint8 RGB for the
    colour filter, or instead colours0/colours1 (N0, 3), (N1, 3): ``sample_image`` of the images at
    the frames' keypoints (a features cache stores them); the same labels either way.
    Returns (matches0 (N0,), matches1 (N1,)) int64, identical to label_depth;
    matches1=False returns (matches0, None) and skips the work only matches1 needs.
    reprojection0: ``reproject_frame(frame0, frame1.K, T_0to1, frame1.size_wh)`` when the
    caller has it (the runner shares it with the reprojection metric); the same labels.
    """
    T_0to1 = np.asarray(T_0to1, dtype=np.float64)
    proj0, valid0, vis0 = _reproject_frame(
        frame0, frame1.K, T_0to1, frame1.depth, frame1.size_wh, occlusion, occlusion_rel_tol, reprojection0
    )
    proj1, valid1, vis1 = _reproject_frame(
        frame1, frame0.K, inv_T(T_0to1), frame0.depth, frame0.size_wh, occlusion, occlusion_rel_tol
    )
    m0, m1 = _assign_labels(
        frame0.kpts,
        frame1.kpts,
        proj0,
        proj1,
        vis0,
        vis1,
        valid0,
        valid1,
        pos_th_px,
        neg_th_px,
        tree_k0=frame0.tree,
        tree_k1=frame1.tree,
        unmatched1=matches1,
    )
    if colour_th is not None:
        if colours0 is None or colours1 is None:
            images = image0 is not None and image1 is not None
            colours0, colours1 = (frame0.colours(image0), frame1.colours(image1)) if images else (None, None)
        if colours0 is not None:
            colour_filter(
                m0, m1, frame0.kpts, frame1.kpts, None, None, colour_th, colours0=colours0, colours1=colours1
            )
    return m0, (m1 if matches1 else None)


def colour_filter(
    m0: np.ndarray,
    m1: np.ndarray,
    kpts0,
    kpts1,
    image0,
    image1,
    colour_th: float,
    *,
    colours0: np.ndarray | None = None,
    colours1: np.ndarray | None = None,
) -> None:
    """In place: positives whose RGB (0-255) Euclidean difference exceeds colour_th become -2 on both sides.

    colours0/colours1 (optional): ``sample_image`` of image0/image1 at every keypoint, when the
    caller has them (:meth:`DepthFrame.colours`); the same numbers as sampling the positives here.
    """
    i = np.flatnonzero(m0 >= 0)
    if len(i) == 0:
        return
    j = m0[i]
    c0 = (
        sample_image(image0, np.asarray(kpts0, dtype=np.float64).reshape(-1, 2)[i])
        if colours0 is None
        else colours0[i]
    )
    c1 = (
        sample_image(image1, np.asarray(kpts1, dtype=np.float64).reshape(-1, 2)[j])
        if colours1 is None
        else colours1[j]
    )
    bad = np.linalg.norm(c0 - c1, axis=1) > colour_th
    m0[i[bad]] = IGNORED
    m1[j[bad]] = IGNORED


def label_homography(
    H_0to1, kpts0, kpts1, size0_wh, size1_wh, *, pos_th_px: float = 3.0, neg_th_px: float = 5.0
) -> tuple[np.ndarray, np.ndarray]:
    """Labels for a homography pair (pre-training), same assignment as :func:`label_depth`.

    H_0to1 (3, 3) maps image-0 pixels to image-1 pixels; kpts0 (N0, 2), kpts1 (N1, 2);
    size*_wh (width, height). Every keypoint counts as having "depth", so a keypoint that
    warps outside the other image (or farther than neg_th_px from every keypoint there)
    is -1; near misses are -2. Returns (matches0 (N0,), matches1 (N1,)) int64.
    """
    H = np.asarray(H_0to1, dtype=np.float64)
    kpts0 = np.asarray(kpts0, dtype=np.float64).reshape(-1, 2)
    kpts1 = np.asarray(kpts1, dtype=np.float64).reshape(-1, 2)
    proj0 = warp_homography(H, kpts0)
    proj1 = warp_homography(np.linalg.inv(H), kpts1)
    vis0 = inside_image(proj0, size1_wh)
    vis1 = inside_image(proj1, size0_wh)
    return assign_labels(
        kpts0,
        kpts1,
        proj0,
        proj1,
        vis0,
        vis1,
        np.ones(len(kpts0), bool),
        np.ones(len(kpts1), bool),
        pos_th_px=pos_th_px,
        neg_th_px=neg_th_px,
    )


# --------------------------------------------------------------------------------------------
# What the colour filter costs
# --------------------------------------------------------------------------------------------
#: Default of the colour-filter measurement: gaps of "static" pairs, corners per image.
COLOUR_COST_MAX_GAP = 3
COLOUR_COST_KEYPOINTS = 512


def corner_keypoints(image, n: int = COLOUR_COST_KEYPOINTS, min_distance_px: int = 3) -> np.ndarray:
    """(K, 2) float32 Shi-Tomasi corners of an RGB image, strongest first: a detector-independent
    stand-in for learned keypoints, which also sit on strong gradients."""
    import cv2

    gray = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
    pts = cv2.goodFeaturesToTrack(
        gray, maxCorners=int(n), qualityLevel=1e-3, minDistance=int(min_distance_px)
    )
    return np.zeros((0, 2), np.float32) if pts is None else pts.reshape(-1, 2).astype(np.float32)


def colour_filter_cost(
    ps,
    *,
    colour_th: float = 10.0,
    max_gap: int = COLOUR_COST_MAX_GAP,
    max_pairs: int = 20,
    n_keypoints: int = COLOUR_COST_KEYPOINTS,
    keypoints=corner_keypoints,
) -> dict:
    """Share of the geometrically exact positives (depth + pose + occlusion) that the colour filter
    removes, on up to ``max_pairs`` pairs of a pair set with gap <= ``max_gap``, spread evenly.

    ``ps``: a PairSet with depth; ``keypoints(image, n)``: the detector (default Shi-Tomasi).
    Returns {"pairs", "positives" (before the filter), "removed", "fraction", "colour_th", "max_gap"}.
    """
    gaps = np.asarray(ps.gap)
    candidates = np.flatnonzero(gaps <= int(max_gap))
    if len(candidates) > int(max_pairs):
        candidates = candidates[np.linspace(0, len(candidates) - 1, int(max_pairs)).round().astype(int)]
    positives = removed = 0
    for i in candidates:
        p = ps[int(i)]
        k0, k1 = keypoints(p.image0, n_keypoints), keypoints(p.image1, n_keypoints)
        geometric, _ = ps.label(int(i), k0, k1, colour_th=None)
        filtered, _ = ps.label(int(i), k0, k1, colour_th=float(colour_th))
        positives += int((geometric >= 0).sum())
        removed += int(((geometric >= 0) & (filtered < 0)).sum())
    return {
        "pairs": int(len(candidates)),
        "positives": positives,
        "removed": removed,
        "fraction": removed / positives if positives else float("nan"),
        "colour_th": float(colour_th),
        "max_gap": int(max_gap),
    }
