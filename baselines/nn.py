"""Nearest-neighbour descriptor matching: mutual check, Lowe's ratio test, distance cut-off.

Pure numpy (one BLAS matrix product per pair), so the classical baselines never import torch.
Distances:

* ``"l2"``: Euclidean distance between float descriptors.
* ``"hamming"``: number of differing bits between packed binary descriptors (uint8, as OpenCV's ORB).

Scores are confidences in (0, 1], higher is better: ``1 / (1 + d)`` for L2 and ``1 - d / n_bits``
for Hamming, so one threshold direction serves every baseline.
"""

from __future__ import annotations

import numpy as np

from forestbench.core.conventions import INDEX_DTYPE
from forestbench.core.errors import ConfigError
from forestbench.core.types import Matches


def l2_distance_matrix(desc0: np.ndarray, desc1: np.ndarray) -> np.ndarray:
    """Pairwise Euclidean distances (N0, N1) float32 between (N0, D) and (N1, D) descriptors."""
    a = np.asarray(desc0, dtype=np.float32)
    b = np.asarray(desc1, dtype=np.float32)
    # |a-b|^2 = |a|^2 + |b|^2 - 2ab: one matrix product instead of an (N0, N1, D) tensor.
    d2 = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * (a @ b.T)
    return np.sqrt(np.maximum(d2, 0.0, out=d2), out=d2)


def hamming_distance_matrix(desc0: np.ndarray, desc1: np.ndarray) -> np.ndarray:
    """Pairwise Hamming distances (N0, N1) float32 between packed uint8 descriptors (N0, B) and (N1, B)."""
    a = np.unpackbits(np.asarray(desc0, dtype=np.uint8), axis=1).astype(np.float32)
    b = np.unpackbits(np.asarray(desc1, dtype=np.uint8), axis=1).astype(np.float32)
    # Bits differ where exactly one is set: popcount(a) + popcount(b) - 2 * popcount(a & b).
    return a.sum(1)[:, None] + b.sum(1)[None, :] - 2.0 * (a @ b.T)


def match_nearest_neighbour(
    desc0: np.ndarray,
    desc1: np.ndarray,
    *,
    distance: str = "l2",
    mutual: bool = True,
    ratio_th: float | None = None,
    max_distance: float | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Match two descriptor sets by nearest neighbour.

    Args:
        desc0: (N0, D) float descriptors, or (N0, B) uint8 packed bits for ``distance="hamming"``.
        desc1: (N1, D) or (N1, B), same kind as ``desc0``.
        distance: "l2" or "hamming".
        mutual: keep a match only if each is the other's nearest neighbour.
        ratio_th: Lowe's ratio test: keep i when d(nearest) < ratio_th * d(second nearest) in image 1;
            None disables it. With a single candidate the test passes.
        max_distance: drop matches whose distance is not below this; None disables it.

    Returns:
        idx0 (M,) int64, idx1 (M,) int64, scores (M,) float32, sorted by idx0.
    """
    n0, n1 = len(desc0), len(desc1)
    empty = (np.empty(0, INDEX_DTYPE), np.empty(0, INDEX_DTYPE), np.empty(0, np.float32))
    if n0 == 0 or n1 == 0:
        return empty
    if distance == "l2":
        dist = l2_distance_matrix(desc0, desc1)
    elif distance == "hamming":
        dist = hamming_distance_matrix(desc0, desc1)
    else:
        raise ConfigError(f"unknown descriptor distance {distance!r}; valid: hamming, l2")

    nn01 = dist.argmin(1)
    rows = np.arange(n0)
    d_best = dist[rows, nn01]
    keep = np.ones(n0, dtype=bool)
    if mutual:
        nn10 = dist.argmin(0)
        keep &= nn10[nn01] == rows
    if ratio_th is not None and n1 >= 2:
        # The second smallest of each row, without sorting the whole row.
        d_second = np.partition(dist, 1, axis=1)[:, 1]
        keep &= d_best < ratio_th * d_second
    if max_distance is not None:
        keep &= d_best < max_distance
    idx0 = rows[keep].astype(INDEX_DTYPE)
    idx1 = nn01[keep].astype(INDEX_DTYPE)
    d = d_best[keep]
    if distance == "l2":
        scores = 1.0 / (1.0 + d)
    else:
        n_bits = 8 * np.asarray(desc0).shape[1]
        scores = 1.0 - d / n_bits
    return idx0, idx1, scores.astype(np.float32)


class NearestNeighbourMatching:
    """Mixin giving a sparse baseline ``match()`` by (mutual, ratio-tested) nearest neighbour.

    The baseline's conf must hold ``mutual``, ``ratio_th`` and ``max_distance``;
    ``nn_distance`` says how descriptors compare ("l2" or "hamming").
    """

    nn_distance = "l2"

    def match(self, f0, f1):
        c = self.conf
        idx0, idx1, scores = match_nearest_neighbour(
            f0.descriptors,
            f1.descriptors,
            distance=self.nn_distance,
            mutual=bool(c["mutual"]),
            ratio_th=c["ratio_th"],
            max_distance=c["max_distance"],
        )
        return Matches.from_indices(f0, f1, idx0, idx1, scores)
