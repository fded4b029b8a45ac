"""Loss terms of ForestGlue training on hand-built assignment matrices."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from forestbench.train.forestglue.losses import (
    confidence_bce,
    epipolar_hinge,
    lightglue_loss,
    lightglue_nll,
    predicted_matches,
    superglue_nll,
    symmetric_epipolar_error,
)


def _la(rows):
    return torch.tensor([rows], dtype=torch.float64)


# M = N = 2; last row/column are dustbins.
LA = [[-0.1, -2.0, -3.0], [-4.0, -5.0, -0.7], [-0.3, -6.0, 0.0]]
GT0 = torch.tensor([[1, -1]])  # keypoint 0 <-> 1; keypoint 1 unmatched
GT1 = torch.tensor([[-1, 0]])  # keypoint 0 of image 1 unmatched


def test_lightglue_nll_by_hand():
    got = lightglue_nll(_la(LA), GT0, GT1)
    # 0.5 * mean over positives (-la[0,1]) + 0.5 * mean over unmatched (-la[1,2], -la[2,0])
    want = 0.5 * 2.0 + 0.5 * (0.7 + 0.3) / 2
    assert got.shape == (1,)
    assert float(got) == pytest.approx(want)


def test_lightglue_nll_ignores_minus_two_and_padding():
    gt0 = torch.tensor([[1, -2]])
    got = lightglue_nll(_la(LA), gt0, GT1)
    assert float(got) == pytest.approx(0.5 * 2.0 + 0.5 * 0.3)
    # a padded third keypoint labelled unmatched must not count
    la = torch.full((1, 4, 3), -50.0, dtype=torch.float64)
    la[0, :2, :] = torch.tensor(LA[:2], dtype=torch.float64)
    la[0, 3, :] = torch.tensor(LA[2], dtype=torch.float64)
    gt0p = torch.tensor([[1, -1, -1]])
    mask0 = torch.tensor([[True, True, False]])
    assert float(lightglue_nll(la, gt0p, GT1, mask0=mask0)) == pytest.approx(0.5 * 2.0 + 0.5 * 0.5)


def test_superglue_nll_pools_all_terms():
    got = superglue_nll(_la(LA), GT0, GT1)
    assert float(got) == pytest.approx((2.0 + 0.7 + 0.3) / 3)


def test_nll_without_positives_is_finite():
    got = lightglue_nll(_la(LA), torch.tensor([[-1, -1]]), torch.tensor([[-1, -1]]))
    assert float(got) == pytest.approx(0.5 * (0.0) + 0.5 * (3.0 + 0.7 + 0.3 + 6.0) / 4)


def test_confidence_bce_by_hand():
    final = _la(
        LA
    )  # row argmax: row0 -> 0, row1 -> dustbin(2); col argmax: col0 -> row 2? no: -0.1 > -4 -> 0
    layer = _la(
        [
            [-3.0, -0.1, -3.0],  # row0 -> 1 (differs from final's 0)
            [-4.0, -5.0, -0.7],  # row1 -> dustbin (same)
            [-0.3, -6.0, 0.0],
        ]
    )
    # columns (dustbin row included): final col0 -> row 0, col1 -> row 0 (-2.0 vs -5, -6);
    # layer col0 -> row 2 (-0.3), col1 -> row 0 (-0.1)
    t0 = torch.tensor([[0.8, 0.3]], dtype=torch.float64)
    t1 = torch.tensor([[0.6, 0.9]], dtype=torch.float64)
    got = confidence_bce(t0, t1, layer, final)
    # targets: image0 [0, 1], image1 [0, 1]
    want = -(math.log(0.2) + math.log(0.3) + math.log(0.4) + math.log(0.9)) / 4
    assert float(got) == pytest.approx(want, rel=1e-6)


def test_lightglue_loss_deep_supervision_means_layers():
    l1 = _la(LA)
    l2 = _la(LA) - 1.0
    t = (torch.tensor([[0.5, 0.5]], dtype=torch.float64), torch.tensor([[0.5, 0.5]], dtype=torch.float64))
    out = lightglue_loss([l1, l2], [t], GT0, GT1, conf_weight=2.0)
    n1, n2 = lightglue_nll(l1, GT0, GT1), lightglue_nll(l2, GT0, GT1)
    assert float(out["nll"]) == pytest.approx(float(n1 + n2) / 2)
    assert float(n2 - n1) == pytest.approx(1.0)  # every term shifted by one
    assert float(out["conf"]) == pytest.approx(math.log(2.0))  # BCE of 0.5 whatever the target
    assert float(out["total"]) == pytest.approx(float(out["nll"]) + 2.0 * math.log(2.0))


def test_epipolar_error_matches_metrics_module():
    from forestbench.metrics.matching import sym_epipolar_error

    rng = np.random.default_rng(0)
    K = np.array([[300.0, 0, 160], [0, 310.0, 120], [0, 0, 1]])
    ang = 0.1
    T = np.eye(4)
    T[:3, :3] = [[np.cos(ang), 0, np.sin(ang)], [0, 1, 0], [-np.sin(ang), 0, np.cos(ang)]]
    T[:3, 3] = [0.3, -0.1, 0.05]
    k0, k1 = rng.uniform(0, 300, (7, 2)), rng.uniform(0, 300, (7, 2))
    want = sym_epipolar_error(k0, k1, K, K, T)
    got = symmetric_epipolar_error(
        torch.tensor(k0)[None],
        torch.tensor(k1)[None],
        torch.tensor(K)[None],
        torch.tensor(K)[None],
        torch.tensor(T)[None],
    )[0].numpy()
    np.testing.assert_allclose(got, want, rtol=1e-9)


def _hinge_case():
    """K = I and a pure x-translation: the epipolar error of a match is |y0 - y1|."""
    K = torch.eye(3, dtype=torch.float64)[None]
    T = torch.eye(4, dtype=torch.float64)[None]
    T[0, 0, 3] = 1.0
    kpts0 = torch.tensor([[[0.0, 0.0], [0.5, 0.2], [0.1, 0.1]]], dtype=torch.float64)
    kpts1 = torch.tensor([[[9.0, 0.7], [3.0, 0.1], [0.0, 0.3]]], dtype=torch.float64)
    # row 0 -> predicted partner 1 (not index 0), row 1 -> partner 0, row 2 -> dustbin (not a match)
    la = torch.tensor(
        [
            [
                [-3.0, -0.2, -4.0, -3.0],
                [-1.0, -5.0, -6.0, -3.0],
                [-4.0, -4.0, -3.0, -0.1],
                [-1.0, -1.0, -1.0, 0.0],
            ]
        ],
        dtype=torch.float64,
        requires_grad=True,
    )
    return la, kpts0, kpts1, K, T


def test_predicted_matches_uses_predicted_partner():
    la, *_ = _hinge_case()
    partner, log_conf, valid = predicted_matches(la)
    assert partner.tolist() == [[1, 0, 2]]
    assert valid.tolist() == [[True, True, False]]
    np.testing.assert_allclose(log_conf.detach().numpy(), [[-0.2, -1.0, -3.0]])


def test_epipolar_hinge_by_hand_and_gradients_reach_confidences():
    la, kpts0, kpts1, K, T = _hinge_case()
    E = np.array([abs(0.0 - 0.1), abs(0.2 - 0.7)])  # (kp0_0, kp1_1), (kp0_1, kp1_0)
    C = np.exp([-0.2, -1.0])
    w = np.log1p(C)
    want = float(np.mean(E * w / w.max()))
    big = torch.tensor(100.0, dtype=torch.float64)
    got = epipolar_hinge(la, kpts0, kpts1, K, K, T, big)
    assert float(got.detach()) == pytest.approx(want, rel=1e-9)
    got.sum().backward()
    g = la.grad[0].numpy()
    # w_0 is the max: term = (E0 + E1 * w1 / w0) / 2
    dw1 = C[1] / (1 + C[1])
    dw0 = C[0] / (1 + C[0])
    assert g[1, 0] == pytest.approx(E[1] / (2 * w[0]) * dw1, rel=1e-7)
    assert g[0, 1] == pytest.approx(-E[1] * w[1] / (2 * w[0] ** 2) * dw0, rel=1e-7)
    assert g[2].tolist() == [0.0] * 4  # the dustbin-assigned keypoint is no predicted match
    assert np.count_nonzero(g) == 2


def test_epipolar_hinge_clipped_and_pose_less_pairs():
    la, kpts0, kpts1, K, T = _hinge_case()
    main = torch.tensor(0.5, dtype=torch.float64, requires_grad=True)
    got = epipolar_hinge(la, kpts0, kpts1, K, K, T, main, alpha=0.2)
    assert float(got.detach()) == pytest.approx(0.1)  # min(0.181, 0.2 * 0.5)
    got.sum().backward()
    assert float(la.grad.abs().sum()) == 0.0  # clipped: no push on the confidences
    assert main.grad is None or float(main.grad) == 0.0  # the cap is detached
    none = epipolar_hinge(la, kpts0, kpts1, K, K, T, torch.tensor(9.0), pair_valid=torch.tensor([False]))
    assert float(none.detach()) == 0.0
