"""The vehicle-model prediction (vehicle_model): physics at the drift equilibrium, Jacobians, servo lag, counting."""

from __future__ import annotations

import math

import numpy as np
from test_models import numeric_jacobian

from driftd.estimation.core import EstimatorCore
from driftd.estimation.models import DriftModel
from driftd.estimation.params import EstimatorParams
from driftd.estimation.vehicle_input import ActuatorInput, ground_accel, ground_accel_jacobian
from hal.samples import ActuatorFeedback
from hal.vehicle.equilibrium import equilibrium_state, solve_equilibrium
from hal.vehicle.model import VehicleParams, ground_velocity

VP = VehicleParams()
EQ = solve_equilibrium(VP, 1.0, -1.4, 1)
ST = equilibrium_state(EQ, (0.0, 0.0), 1.0, 0.0, (0.0, 0.0))


def test_steady_drift_accelerates_towards_the_centre_with_no_yaw_acceleration():
    vx, vy = ground_velocity(ST)
    ax, ay, dw = ground_accel(vx, vy, ST.psi_rad, ST.yaw_rate_rad_s, ST.steering_rad, ST.wheel_speed_rad_s, VP)
    v2 = vx * vx + vy * vy
    # the car is at (1, 0) on a 1 m circle: centripetal v^2 / r towards -X
    assert math.isclose(ax, -v2 / 1.0, rel_tol=1e-3)
    assert abs(ay) < 1e-6 and abs(dw) < 1e-6


def test_more_steering_changes_the_yaw_acceleration():
    vx, vy = ground_velocity(ST)
    dw0 = ground_accel(vx, vy, ST.psi_rad, ST.yaw_rate_rad_s, ST.steering_rad, ST.wheel_speed_rad_s, VP)[2]
    dw1 = ground_accel(vx, vy, ST.psi_rad, ST.yaw_rate_rad_s, ST.steering_rad + 0.1, ST.wheel_speed_rad_s, VP)[2]
    assert abs(dw1 - dw0) > 0.1


def test_vehicle_transition_jacobian_matches_finite_differences():
    m = DriftModel(EstimatorParams(vehicle_model=True))
    u = ActuatorInput(VP.servo_tau_s)
    u.set(ST.steering_rad + 0.05, ST.wheel_speed_rad_s)
    m.u = u
    vx, vy = ground_velocity(ST)
    x0 = np.array([ST.x_m, ST.y_m, vx, vy, ST.psi_rad, ST.yaw_rate_rad_s, 0.004, 0.02, -0.03, 0.01, 0.05, 0.0])
    F = np.eye(m.n)
    out = m.transition(x0, 0.01, F)
    assert out[5] != x0[5]  # the yaw rate moved: the vehicle branch ran
    J = numeric_jacobian(lambda x: m.transition(x, 0.01, np.eye(m.n)), x0, eps=1e-6)
    np.testing.assert_allclose(F, J, atol=2e-5)
    _, Ja = ground_accel_jacobian(vx, vy, ST.psi_rad, ST.yaw_rate_rad_s, u.servo_rad, u.wheel_rad_s, VP)
    assert np.isfinite(Ja).all()


def test_servo_lag_is_first_order():
    u = ActuatorInput(0.05)
    u.set(0.0, 100.0)
    u.set(0.2, 100.0)
    u.advance(0.05)
    assert math.isclose(u.servo_rad, 0.2 * (1.0 - math.exp(-1.0)), rel_tol=1e-12)
    v = u.copy()
    v.advance(1.0)
    assert u.servo_rad < 0.2 * 0.64 and math.isclose(v.servo_rad, 0.2, abs_tol=1e-6)


def test_feedback_is_counted_fused_only_with_the_vehicle_model():
    fb = ActuatorFeedback(1_000, 1_000, 178.0, 0.09)
    off = EstimatorCore(EstimatorParams())
    assert off.fuse(fb) == "ignored" and off.ignore_reasons == {"wheel.not_modelled": 1}
    on = EstimatorCore(EstimatorParams(vehicle_model=True))
    assert on.fuse(fb) == "ignored" and on.ignore_reasons == {"wheel.not_initialised": 1}
    assert on.actuator is not None and on.actuator.ready  # kept for after initialisation
    nan = ActuatorFeedback(2_000, 2_000, math.nan, math.nan)
    assert on.fuse(nan) == "ignored" and on.ignore_reasons["wheel.non_finite"] == 1


def test_reused_jacobian_changes_only_f_not_the_predicted_state():
    m = DriftModel(EstimatorParams(vehicle_model=True))
    u = ActuatorInput(VP.servo_tau_s)
    u.set(ST.steering_rad, ST.wheel_speed_rad_s)
    m.u = u
    vx, vy = ground_velocity(ST)
    x = np.zeros(m.n)
    x[:6] = (ST.x_m, ST.y_m, vx, vy, ST.psi_rad, ST.yaw_rate_rad_s)
    F0, F1, F2 = np.eye(m.n), np.eye(m.n), np.eye(m.n)
    x1 = m.transition(x, 0.02, F0)
    x2r = m.transition(x1, 0.02, F2, reuse_jacobian=True)  # x's Jacobian again
    x2 = m.transition(x1, 0.02, F1)  # fresh Jacobian at x1
    assert np.array_equal(x2, x2r)
    assert not np.array_equal(F1, F2)
    np.testing.assert_allclose(F1, F2, atol=2e-3)  # 20 ms of turning (0.03 rad) apart
