"""The EKF engine: chi-square gates, Joseph-form update, gating leaves the state alone."""

from __future__ import annotations

import numpy as np
import pytest

from driftd.estimation.ekf import Ekf, chi2_quantile


@pytest.mark.parametrize(
    ("prob", "dof", "expected"),
    [
        (0.99, 1, 6.6349),
        (0.99, 2, 9.2103),
        (0.99, 3, 11.3449),
        (0.9999, 1, 15.1367),
        (0.9999, 3, 21.1075),
        (0.95, 4, 9.4877),
    ],
)
def test_chi2_quantiles_match_tables(prob, dof, expected):
    assert chi2_quantile(prob, dof) == pytest.approx(expected, abs=2e-3)


def test_chi2_rejects_bad_arguments():
    with pytest.raises(ValueError):
        chi2_quantile(1.0, 2)
    with pytest.raises(ValueError):
        chi2_quantile(0.9, 0)


def test_linear_update_matches_the_textbook_and_stays_symmetric():
    rng = np.random.default_rng(0)
    ekf = Ekf(4)
    A = rng.normal(size=(4, 4))
    P0 = A @ A.T + np.eye(4)
    ekf.reset(np.zeros(4), P0)
    for m in (1, 2, 3):
        H = rng.normal(size=(m, 4))
        R = np.eye(m) * 0.1
        y = rng.normal(size=m) * 0.1
        P = ekf.P.copy()
        x = ekf.x.copy()
        ok, nis = ekf.update(y, H, R, gate=1e9)
        S = H @ P @ H.T + R
        K = P @ H.T @ np.linalg.inv(S)
        assert ok and nis == pytest.approx(float(y @ np.linalg.solve(S, y)))
        np.testing.assert_allclose(ekf.x, x + K @ y, atol=1e-12)
        np.testing.assert_allclose(ekf.P, (np.eye(4) - K @ H) @ P, atol=1e-10)
        assert np.array_equal(ekf.P, ekf.P.T)


def test_many_tight_updates_keep_P_positive_definite():
    ekf = Ekf(3)
    ekf.reset(np.zeros(3), np.eye(3) * 1e4)
    H = np.array([[1.0, 1e-3, 0.0]])
    R = np.array([[1e-10]])
    for _ in range(5000):
        ekf.update(np.array([0.0]), H, R, gate=1e9)
    assert np.array_equal(ekf.P, ekf.P.T)
    assert np.linalg.eigvalsh(ekf.P).min() > -1e-12


def test_gated_measurement_leaves_the_state_untouched():
    ekf = Ekf(2)
    ekf.reset(np.array([1.0, 2.0]), np.eye(2) * 0.01)
    H = np.array([[1.0, 0.0]])
    ok, nis = ekf.update(np.array([5.0]), H, np.array([[0.01]]), gate=chi2_quantile(0.9999, 1))
    assert not ok and nis == pytest.approx(25.0 / 0.02)
    assert ekf.x.tolist() == [1.0, 2.0] and ekf.P.tolist() == [[0.01, 0.0], [0.0, 0.01]]


def test_scalar_update_is_the_joseph_form_and_exactly_symmetric() -> None:
    """m = 1 takes the rank-1 path P - v v^T: the Joseph form's result to rounding, nis the same, and P symmetric
    bit for bit (no symmetrising pass)."""
    from driftd.estimation.ekf import _inv_small

    rng = np.random.default_rng(3)
    n = 10
    for _ in range(300):
        M = rng.normal(size=(n, n))
        P, x = M @ M.T + 0.1 * np.eye(n), rng.normal(size=n)
        H = np.zeros((1, n))
        H[0, rng.choice(n, 2, replace=False)] = (1.0, rng.normal())
        R, y = np.array([[0.01 * rng.random() + 1e-4]]), 0.3 * rng.normal(size=1)
        ekf = Ekf(n)
        ekf.reset(x, P)
        P0 = ekf.P
        _, nis = ekf.update(y, H, R, 1e9)
        PHt = P0 @ H.T
        S = H @ PHt + R
        K = PHt @ _inv_small(S)
        A = P0 - K @ PHt.T
        A += (K @ R - (PHt - K @ (S - R))) @ K.T
        assert nis == pytest.approx(float(y @ _inv_small(S) @ y), rel=1e-12)
        np.testing.assert_allclose(ekf.x, x + PHt @ (_inv_small(S) @ y), rtol=0, atol=1e-12)
        np.testing.assert_allclose(ekf.P, 0.5 * (A + A.T), rtol=0, atol=1e-12 * np.abs(P0).max())
        assert np.array_equal(ekf.P, ekf.P.T)
