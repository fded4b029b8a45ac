"""Match-quality metrics against ground-truth geometry (pure numpy).

Definitions follow docs/results.md and the LightGlue authors' evaluation, which
the ForestVO/ForestGlue paper follows (github.com/cvg/glue-factory,
``gluefactory/geometry/epipolar.py`` and ``gluefactory/eval``):

* the symmetric epipolar error of a match lives in *normalised* camera
  coordinates and uses ``E = [t]x R`` with the translation NOT normalised, so
  its scale depends on the metric baseline of the pair (as in the paper);
* precisions are fractions of matches below a threshold, NaN for a pair with
  no match (a mean over nothing is undefined, not 0 or 1);
* label precision/recall compare sparse matches with the depth-projected labels
  of the pair set (``forestbench.core.conventions.UNMATCHED`` / ``IGNORED``).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from forestbench.core.conventions import IGNORED

#: The paper's epipolar thresholds (normalised image coordinates).
EPI_THRESHOLDS: tuple[float, ...] = (1e-4, 5e-4, 1e-3, 5e-3, 1e-2)
#: Reprojection thresholds in pixels (pairs with depth only).
REPROJ_THRESHOLDS_PX: tuple[float, ...] = (1.0, 3.0, 5.0)


def format_threshold(th: float) -> str:
    """``1e-4 -> "1e-4"``, ``5e-3 -> "5e-3"``: the spelling used in metric names."""
    mantissa, exponent = f"{th:.0e}".split("e")
    if float(mantissa) * 10 ** int(exponent) != th:
        # Thresholds that one significant digit cannot spell keep Python's short form.
        return f"{th:g}"
    return f"{mantissa}e{int(exponent)}"


def epi_metric_name(th: float) -> str:
    return f"epi_prec@{format_threshold(th)}"


def reproj_metric_name(th_px: float) -> str:
    return f"reproj_prec@{th_px:g}px"


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrix of a 3-vector: ``skew(a) @ b == np.cross(a, b)``."""
    x, y, z = np.asarray(v, dtype=np.float64).reshape(3)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def essential_from_T(T_0to1: np.ndarray) -> np.ndarray:
    """Essential matrix ``E = [t]x R`` (3, 3) of the relative pose T_0to1 (4, 4); t keeps its length.

    For normalised homogeneous points of one 3D point, ``x1^T E x0 = 0``.
    """
    T = np.asarray(T_0to1, dtype=np.float64)
    return skew(T[:3, 3]) @ T[:3, :3]


def to_normalised(kpts: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) -> homogeneous normalised camera coordinates (N, 3) ``K^-1 [u, v, 1]``."""
    kpts = np.asarray(kpts, dtype=np.float64).reshape(-1, 2)
    K = np.asarray(K, dtype=np.float64)
    xn = (kpts - K[[0, 1], [2, 2]]) / K[[0, 1], [0, 1]]
    # A skewed K is inverted fully; the common zero-skew case above avoids a solve.
    if K[0, 1] != 0.0:
        h = np.concatenate([kpts, np.ones((len(kpts), 1))], axis=1)
        return h @ np.linalg.inv(K).T
    return np.concatenate([xn, np.ones((len(kpts), 1))], axis=1)


def sym_epipolar_error(
    kpts0: np.ndarray, kpts1: np.ndarray, K0: np.ndarray, K1: np.ndarray, T_0to1: np.ndarray
) -> np.ndarray:
    """Symmetric point-to-epipolar-line distance (M,) of matches, in normalised coordinates.

    ``|x1^T E x0| * (1/|(E x0)_{1,2}| + 1/|(E^T x1)_{1,2}|) / 2`` with x0, x1 the
    normalised homogeneous points. kpts0, kpts1: (M, 2) pixels. A zero-baseline
    pair (t = 0) has no epipolar geometry and gives NaN.
    """
    x0 = to_normalised(kpts0, K0)
    x1 = to_normalised(kpts1, K1)
    E = essential_from_T(T_0to1)
    Ex0 = x0 @ E.T
    Etx1 = x1 @ E
    num = np.abs(np.sum(x1 * Ex0, axis=1))
    with np.errstate(divide="ignore", invalid="ignore"):
        d = num * (1.0 / np.linalg.norm(Ex0[:, :2], axis=1) + 1.0 / np.linalg.norm(Etx1[:, :2], axis=1)) / 2.0
    return d


def precision_at(
    errors: np.ndarray, thresholds: Iterable[float] = EPI_THRESHOLDS, name=epi_metric_name
) -> dict[str, float]:
    """Fraction of errors strictly below each threshold; NaN when there are no errors at all.

    NaN errors (undefined geometry) count as wrong: they stay in the denominator.
    """
    errors = np.asarray(errors, dtype=np.float64).reshape(-1)
    out = {}
    for th in thresholds:
        if len(errors) == 0:
            out[name(th)] = float("nan")
        else:
            with np.errstate(invalid="ignore"):
                out[name(th)] = float(np.mean(errors < th))
    return out


def epipolar_precision(
    kpts0, kpts1, K0, K1, T_0to1, thresholds: Iterable[float] = EPI_THRESHOLDS
) -> dict[str, float]:
    """``epi_prec@<th>`` for each threshold: precision of the matches under the epipolar error."""
    return precision_at(sym_epipolar_error(kpts0, kpts1, K0, K1, T_0to1), thresholds, epi_metric_name)


def reprojection_error(kpts1: np.ndarray, proj0_in_1: np.ndarray) -> np.ndarray:
    """Pixel distance (M,) between matched points in image 1 and the GT projection of their partners.

    proj0_in_1: (M, 2) projection of kpts0 into image 1 with depth 0 and T_0to1, NaN
    where the point has no valid depth or lands behind/outside camera 1.
    """
    kpts1 = np.asarray(kpts1, dtype=np.float64).reshape(-1, 2)
    proj = np.asarray(proj0_in_1, dtype=np.float64).reshape(-1, 2)
    if len(kpts1) != len(proj):
        raise ValueError(f"reprojection_error: {len(kpts1)} points but {len(proj)} projections")
    return np.linalg.norm(kpts1 - proj, axis=1)


def reprojection_precision(
    kpts1: np.ndarray, proj0_in_1: np.ndarray, thresholds_px: Iterable[float] = REPROJ_THRESHOLDS_PX
) -> dict[str, float]:
    """``reproj_prec@<th>px``: among matches whose keypoint 0 projects validly, the fraction within th px.

    Matches without a valid projection (no depth, sky, behind or outside camera 1)
    are left out of the denominator because their correctness is unknown; NaN when
    no match has a valid projection.
    """
    err = reprojection_error(kpts1, proj0_in_1)
    return precision_at(err[np.isfinite(err)], thresholds_px, reproj_metric_name)


def label_precision_recall(
    idx0: np.ndarray, idx1: np.ndarray, gt_matches0: np.ndarray
) -> tuple[float, float]:
    """Precision and recall of sparse matches (idx0[k], idx1[k]) against GT labels.

    gt_matches0: (N0,) int64, for every keypoint of image 0 its GT partner in image 1,
    ``UNMATCHED`` (-1) or ``IGNORED`` (-2). A match is correct when
    ``gt_matches0[idx0] == idx1``. Precision = correct / predicted matches whose
    keypoint 0 is not ignored (the label cannot judge those); recall = GT positives
    recovered / GT positives. Each is NaN when its denominator is 0.
    """
    idx0 = np.asarray(idx0, dtype=np.int64).reshape(-1)
    idx1 = np.asarray(idx1, dtype=np.int64).reshape(-1)
    gt0 = np.asarray(gt_matches0, dtype=np.int64).reshape(-1)
    gt_at = gt0[idx0] if len(idx0) else np.zeros(0, np.int64)
    correct = gt_at == idx1
    judged = gt_at != IGNORED
    n_judged = int(judged.sum())
    precision = float(correct[judged].sum() / n_judged) if n_judged else float("nan")
    n_pos = int((gt0 >= 0).sum())
    # Count each GT positive once even if a matcher returned a duplicate of it.
    recovered = len(np.unique(idx0[correct]))
    recall = float(recovered / n_pos) if n_pos else float("nan")
    return precision, recall
