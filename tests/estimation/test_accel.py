"""The accelerometer: its measurement (cross-track specific force), its fuser, its use across the fusion horizon,
the simulated world's specific force and the mock IMU's stream."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_models import numeric_jacobian

from driftd.estimation.core import EstimatorCore
from driftd.estimation.models import AF, AL, BR, PSI, VX, VY, DriftModel, W
from driftd.estimation.params import EstimatorParams
from driftd.queue import MeasurementQueue
from hal.samples import AccelSample, GyroSample
from hal.sim.world import SimWorld, WorldParams
from hal.units import NS_PER_S

# A kinematic circle: centre (0, 0), radius 1 m, counter-clockwise at 1.382 m/s; the car at (1, 0) moving north,
# heading 1.4 rad to the left of the velocity (beta = -1.4), turning at v / r; bias states 0.05, -0.02.
V, R_M, BETA = 1.382, 1.0, -1.4
X0 = np.zeros(14)
X0[0], X0[VX], X0[VY] = 1.0, 0.0, V
X0[PSI] = math.pi / 2 - BETA
X0[W] = V / R_M
X0[AF], X0[AL] = 0.05, -0.02


def _centripetal_body(x: np.ndarray, extra_m_s2: float = 0.0) -> tuple[float, float]:
    """The specific force of the circle (towards the centre, v^2 / r) in body axes, plus ``extra`` across."""
    gx, gy = -(V * V / R_M + extra_m_s2), 0.0  # at (1, 0) the centre is to the west
    c, s = math.cos(x[PSI]), math.sin(x[PSI])
    return c * gx + s * gy + x[AF], -s * gx + c * gy + x[AL]


def test_the_true_circle_has_no_innovation_and_a_force_error_shows_as_br():
    m = DriftModel(EstimatorParams(use_accel=True, vehicle_model=False))
    assert m.n == 14
    y, H, R = m.accel(X0, *_centripetal_body(X0))
    assert y[0] == pytest.approx(0.0, abs=1e-12)
    assert R[0, 0] == pytest.approx(0.3**2)
    # 0.2 m/s^2 more towards the centre is a faster turn of the velocity: br = 0.2 / v
    y, H, _ = m.accel(X0, *_centripetal_body(X0, 0.2))
    assert y[0] / H[0, BR] == pytest.approx(0.2 / V, rel=1e-9)


def test_jacobian_on_the_turn_rate_and_bias_states_and_nothing_else():
    """h's dependence on the velocity (speed, direction) is left out on purpose: the accelerometer is fused as a
    measurement of the turn rate and the bias, not of the speed."""
    m = DriftModel(EstimatorParams(use_accel=True, vehicle_model=False))
    f = _centripetal_body(X0, 0.1)
    _, H, _ = m.accel(X0, *f)
    J = numeric_jacobian(lambda x: -m.accel(x, *f)[0], X0)  # y = z - h(x): dy/dx = -H
    for i in (W, BR, AF, AL):
        assert H[0, i] == pytest.approx(J[0, i], abs=1e-6)
    assert H[0, VX] == H[0, VY] == H[0, PSI] == 0.0


def test_no_measurement_without_a_direction():
    m = DriftModel(EstimatorParams(use_accel=True))
    x = X0.copy()
    x[VX] = x[VY] = 0.1
    assert m.accel(x, 0.0, 0.0) is None


def test_without_use_accel_the_model_keeps_its_12_states():
    assert DriftModel(EstimatorParams()).n == 12


def _started_core(**over) -> EstimatorCore:
    core = EstimatorCore(EstimatorParams(use_accel=True, vehicle_model=False, **over))
    P = np.eye(14) * 1e-4
    P[BR, BR] = 0.05**2
    core.start(0, X0.copy(), P)
    return core


def test_the_fuser_ignores_bad_and_disabled_samples():
    core = _started_core()
    assert core.fuse(AccelSample(1_000_000, 1_000_000, math.nan, 0.0)) == "ignored"
    assert core.ignore_reasons["accel.non_finite"] == 1
    off = EstimatorCore(EstimatorParams())
    assert off.fuse(AccelSample(1_000_000, 1_000_000, 0.0, 0.0)) == "ignored"
    assert off.ignore_reasons["accel.disabled"] == 1


def test_a_fused_force_error_moves_br():
    core = _started_core()
    for k in range(1, 11):
        t = k * 10_000_000
        core.fuse(GyroSample(t, t, float(X0[W])))
        assert core.fuse(AccelSample(t, t, *_centripetal_body(core.ekf.x, 0.3))) == "fused"
    assert core.ekf.x[BR] > 0.05  # 0.3 m/s^2 across = +0.22 rad/s of turn, partly taken up already


def test_fresh_samples_move_the_prediction_not_the_filter():
    core = _started_core()
    now = 80_000_000
    fresh = [AccelSample(t, t, *_centripetal_body(X0, 0.5)) for t in range(10_000_000, now + 1, 10_000_000)]
    x_before, P_before = core.ekf.x.copy(), core.ekf.P.copy()
    plain = core.estimate(now)
    aided = core.estimate(now, fresh)
    assert np.array_equal(core.ekf.x, x_before) and np.array_equal(core.ekf.P, P_before)
    # more force towards the centre: the velocity turned further left than the held prediction says
    assert math.remainder(aided.theta_rad - plain.theta_rad, math.tau) > 0.002
    # a sample after now, or one at or before the fused time, is not used
    assert core.estimate(now, [AccelSample(now + 1, now + 1, 0.0, 0.0)]) == plain
    assert core.estimate(now, [AccelSample(0, 0, 0.0, 0.0)]) == plain


def test_fresh_samples_change_nothing_without_use_accel():
    core = EstimatorCore(EstimatorParams(vehicle_model=False))
    core.start(0, X0[:12].copy(), np.eye(12) * 1e-4)
    fresh = [AccelSample(10_000_000, 10_000_000, 5.0, 5.0)]
    assert core.estimate(80_000_000, fresh) == core.estimate(80_000_000)


def test_queue_pending_lists_one_source_in_time_order_and_keeps_it():
    q = MeasurementQueue()
    q.push(GyroSample(25_000_000, 25_000_000, 0.0), 40_000_000)
    for t in (10, 20, 30):
        q.push(AccelSample(t * 1_000_000, t * 1_000_000, 0.0, float(t)), 40_000_000)
    assert [m.left_m_s2 for m in q.pending(AccelSample.SOURCE)] == [10.0, 20.0, 30.0]
    assert len(q) == 4


def test_the_world_feels_the_circle_towards_its_centre():
    w = SimWorld(WorldParams())  # an equilibrium start: the steady drift on the configured circle
    t = w.t0_ns + NS_PER_S // 2
    s = w.state_at(t)
    fwd, left = w.specific_force_at(t)
    c, sn = math.cos(s.psi_rad), math.sin(s.psi_rad)
    gx, gy = c * fwd - sn * left, sn * fwd + c * left
    v2 = s.v_fwd_m_s**2 + s.v_right_m_s**2
    r = w.params.radius_m
    assert math.hypot(gx, gy) == pytest.approx(v2 / r, rel=0.02)
    cx, cy = w.params.centre_x_m, w.params.centre_y_m
    to_centre = math.atan2(cy - s.y_m, cx - s.x_m)
    assert abs(math.remainder(math.atan2(gy, gx) - to_centre, math.tau)) < 0.05
