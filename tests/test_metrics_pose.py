"""Pose errors and AUC against hand-computed values."""

import numpy as np
import pytest

from forestbench.metrics import angle_error_R, angle_error_t, pose_auc, pose_error


def Rz(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def Rx(deg):
    a = np.radians(deg)
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


def test_rotation_angle_error():
    assert angle_error_R(Rz(30), np.eye(3)) == pytest.approx(30.0)
    assert angle_error_R(Rz(10) @ Rx(5), Rz(10) @ Rx(5)) == pytest.approx(0.0, abs=1e-6)
    assert angle_error_R(Rx(-170), np.eye(3)) == pytest.approx(170.0)
    assert angle_error_R(Rz(180), np.eye(3)) == pytest.approx(180.0)


def test_translation_angle_fold():
    t = np.array([1.0, 0, 0])
    assert angle_error_t(2 * t, t) == pytest.approx(0.0)
    assert angle_error_t(-t, t) == pytest.approx(0.0)  # the 180-degree sign ambiguity folds to 0
    a = np.radians(100)
    assert angle_error_t([np.cos(a), np.sin(a), 0], t) == pytest.approx(80.0)
    assert angle_error_t([0, 1, 0], t) == pytest.approx(90.0)
    assert angle_error_t([1, 1, 0], t) == pytest.approx(45.0)
    assert angle_error_t([1, 0, 0], [0, 0, 0]) == 0.0  # pure rotation: no direction to miss


def test_pose_error_is_max_and_inf_on_failure():
    T = np.eye(4)
    T[:3, :3] = Rz(10)
    T[:3, 3] = [0, 0, 1]
    a = np.radians(3)
    R_err, t_err, err = pose_error(Rz(12), np.array([np.sin(a), 0, np.cos(a)]), T)
    assert R_err == pytest.approx(2.0) and t_err == pytest.approx(3.0) and err == pytest.approx(3.0)
    assert pose_error(None, None, T, success=False) == (np.inf, np.inf, np.inf)
    assert pose_error(Rz(10), np.array([0, 0, 1.0]), T, success=False)[2] == np.inf


def test_auc_hand_cases():
    # sorted [1,2,3,100] -> curve (0,0)(1,.25)(2,.5)(3,.75) then flat to 5: area 2.625, / 5
    assert pose_auc([3, 100, 1, 2], [5])["pose_auc@5deg"] == pytest.approx(0.525)
    # one pair at 2 deg, threshold 4: triangle 1 + rectangle 2 = 3, / 4
    assert pose_auc([2.0], [4])["pose_auc@4deg"] == pytest.approx(0.75)
    assert pose_auc([0.0, 0.0], [5, 10]) == {"pose_auc@5deg": 1.0, "pose_auc@10deg": 1.0}
    assert pose_auc([np.inf, np.inf])["pose_auc@20deg"] == 0.0
    # a failure halves the recall
    assert pose_auc([0.0, np.inf], [10])["pose_auc@10deg"] == pytest.approx(0.5)
    aucs = pose_auc([1, 4, 8, 30])
    assert set(aucs) == {"pose_auc@5deg", "pose_auc@10deg", "pose_auc@20deg"}
    # (0,0)(1,.25)(4,.5)(8,.75); @10: .125+1.125+2.5+1.5=5.25 -> 0.525
    assert aucs["pose_auc@10deg"] == pytest.approx(0.525)
    assert "pose_auc@2.5deg" in pose_auc([1.0], [2.5, 7.5])


def test_auc_against_dense_integration():
    rng = np.random.default_rng(0)
    errs = np.r_[rng.exponential(6.0, 200), [np.inf] * 10]
    for T in (5.0, 10.0, 20.0):
        x = np.linspace(0, T, 400001)
        s = np.sort(errs)
        # piecewise-linear recall curve through (s_i, (i+1)/n), starting at (0, 0),
        # flat after the last point < T
        xp = np.r_[0.0, s[s < T]]
        fp = np.r_[0.0, (np.arange(len(xp) - 1) + 1) / len(errs)]
        y = np.interp(x, xp, fp)
        ref = np.trapezoid(y, x) / T
        assert pose_auc(errs, [T])[f"pose_auc@{T:g}deg"] == pytest.approx(ref, abs=1e-6)


def test_auc_empty_and_nan():
    assert np.isnan(pose_auc([], [5])["pose_auc@5deg"])
    with pytest.raises(ValueError):
        pose_auc([1.0, np.nan])
