"""Nearest-neighbour matching helpers against hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest

from forestbench.baselines.nn import hamming_distance_matrix, l2_distance_matrix, match_nearest_neighbour
from forestbench.core.errors import ConfigError


def test_l2_distance_matrix_matches_hand_values():
    a = np.array([[0.0, 0.0], [3.0, 4.0]], np.float32)
    b = np.array([[0.0, 0.0], [6.0, 8.0], [3.0, 0.0]], np.float32)
    d = l2_distance_matrix(a, b)
    np.testing.assert_allclose(d, [[0, 10, 3], [5, 5, 4]], atol=1e-5)


def test_hamming_distance_counts_bits():
    a = np.array([[0b00000000, 0b11111111], [0b10101010, 0b00000000]], np.uint8)
    b = np.array([[0b00000001, 0b11111111], [0b01010101, 0b00000011]], np.uint8)
    d = hamming_distance_matrix(a, b)
    # a0^b0 = 1 bit; a0^b1 = 4 + 6 = 10; a1^b0 = 5 + 8 = 13 (0xAA ^ 0x01 = 0xAB, 5 bits); a1^b1 = 8 + 2.
    np.testing.assert_array_equal(d, [[1, 10], [13, 10]])


def test_mutual_check_drops_one_sided_matches():
    # b0 is the nearest of both a0 and a1, but a0 is nearer to b0: only (0, 0) and (2, 1) are mutual.
    a = np.array([[0.0], [0.4], [5.0]], np.float32)
    b = np.array([[0.1], [5.2]], np.float32)
    idx0, idx1, scores = match_nearest_neighbour(a, b, mutual=True)
    assert idx0.tolist() == [0, 2] and idx1.tolist() == [0, 1]
    assert idx0.dtype == np.int64 and scores.dtype == np.float32
    np.testing.assert_allclose(scores, [1 / 1.1, 1 / 1.2], rtol=1e-5)
    idx0, idx1, _ = match_nearest_neighbour(a, b, mutual=False)
    assert idx0.tolist() == [0, 1, 2] and idx1.tolist() == [0, 0, 1]


def test_ratio_test_keeps_only_distinctive_matches():
    a = np.array([[0.0], [10.0]], np.float32)
    # a0: nearest 1 (b0), second 9 (b1) -> ratio 0.11 kept;
    # a1: nearest 1 (b1), second 1.5 (b2) -> 0.67 dropped at 0.6.
    b = np.array([[1.0], [9.0], [11.5]], np.float32)
    idx0, idx1, _ = match_nearest_neighbour(a, b, mutual=False, ratio_th=0.6)
    assert idx0.tolist() == [0] and idx1.tolist() == [0]
    idx0, _, _ = match_nearest_neighbour(a, b, mutual=False, ratio_th=0.7)
    assert idx0.tolist() == [0, 1]


def test_max_distance_and_empty_inputs():
    a = np.array([[0.0], [10.0]], np.float32)
    b = np.array([[0.5], [13.0]], np.float32)
    idx0, idx1, _ = match_nearest_neighbour(a, b, max_distance=1.0)
    assert idx0.tolist() == [0] and idx1.tolist() == [0]
    for x, y in ((a[:0], b), (a, b[:0])):
        i0, i1, s = match_nearest_neighbour(x, y)
        assert len(i0) == len(i1) == len(s) == 0 and i0.dtype == np.int64


def test_hamming_scores_and_single_candidate_ratio():
    a = np.array([[0b11110000] * 4], np.uint8)
    b = np.array([[0b11110001] + [0b11110000] * 3], np.uint8)
    idx0, idx1, scores = match_nearest_neighbour(a, b, distance="hamming", ratio_th=0.8)
    assert idx0.tolist() == [0] and idx1.tolist() == [0]
    np.testing.assert_allclose(scores, [1 - 1 / 32])


def test_matches_random_descriptors_against_brute_force():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(40, 16)).astype(np.float32)
    b = np.concatenate([a[:25] + 0.01 * rng.normal(size=(25, 16)), rng.normal(size=(30, 16))]).astype(
        np.float32
    )
    idx0, idx1, _ = match_nearest_neighbour(a, b, ratio_th=0.8)
    d = np.linalg.norm(a[:, None] - b[None], axis=2)
    expect = []
    for i in range(len(a)):
        j = int(d[i].argmin())
        s = np.sort(d[i])
        if int(d[:, j].argmin()) == i and s[0] < 0.8 * s[1]:
            expect.append((i, j))
    assert list(zip(idx0.tolist(), idx1.tolist())) == expect
    assert {(i, i) for i in range(25)} <= set(expect)


def test_unknown_distance_is_config_error():
    with pytest.raises(ConfigError, match="hamming, l2"):
        match_nearest_neighbour(np.zeros((1, 2)), np.zeros((1, 2)), distance="cosine")
