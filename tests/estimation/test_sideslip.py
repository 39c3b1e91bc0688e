"""The paper's resilient sideslip: accept smooth velocity angles, predict through jumps, wrap everything."""

from __future__ import annotations

import math

import pytest

from driftd.estimation.sideslip import ResilientSideslip

W = 1.382  # rad/s
DT_NS = 10_000_000


def feed(est, n, theta0=0.0, beta=-1.4, jump_at=(), jump=0.0):
    out = []
    for k in range(n):
        theta = theta0 + W * k * 0.01
        vtheta = theta + (jump if k in jump_at else 0.0)
        psi = theta - beta
        out.append(est.update(k * DT_NS, 1.382 * math.cos(vtheta), 1.382 * math.sin(vtheta), psi, W))
    return out


def test_steady_drift_is_accepted_across_the_pi_seam():
    est = ResilientSideslip(h_rad_s=5.0)
    betas = feed(est, 600, theta0=2.5)  # theta crosses +pi -> -pi
    assert all(b == pytest.approx(-1.4, abs=1e-9) for b in betas)
    assert est.predicted == 0


def test_a_velocity_outlier_is_replaced_by_the_circular_prediction():
    est = ResilientSideslip(h_rad_s=5.0)
    betas = feed(est, 100, jump_at={50}, jump=0.3)
    assert est.predicted == 2  # the jump in and the jump back out
    assert all(b == pytest.approx(-1.4, abs=1e-6) for b in betas)


def test_h_below_the_turn_rate_predicts_everything():
    est = ResilientSideslip(h_rad_s=1.0)
    betas = feed(est, 50)
    assert est.predicted == 49 and betas[-1] == pytest.approx(-1.4, abs=1e-6)


def test_rejects_bad_h():
    with pytest.raises(ValueError, match="h_rad_s"):
        ResilientSideslip(h_rad_s=0.0)
