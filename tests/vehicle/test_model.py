"""The vehicle model: open-loop drift, step-size convergence, limits, lags, frames."""

from __future__ import annotations

import dataclasses
import math
import random

import pytest

from hal.units import wrap_angle
from hal.vehicle.equilibrium import equilibrium_state, solve_equilibrium
from hal.vehicle.model import (
    DRIVES,
    VehicleParams,
    VehicleState,
    accel_forward_left,
    accel_forward_left_jacobian,
    beta_rad,
    constants,
    ground_velocity,
    step,
)

P = VehicleParams()


def _run(state: VehicleState, steer: float, wheel: float | None, dt: float, t_s: float, brake: bool = False,
         params: VehicleParams = P) -> VehicleState:
    for _ in range(round(t_s / dt)):
        state = step(state, steer, wheel, dt, params, brake=brake)
    return state


def test_open_loop_equilibrium_stays_on_the_circle_for_10_s() -> None:
    eq = solve_equilibrium()
    s = equilibrium_state(eq, centre_xy=(2.0, -1.0), phase_rad=0.7)
    worst_r = worst_beta = 0.0
    for _ in range(2000):
        s = step(s, eq.delta_ff_rad, eq.omega_ff_rad_s, 0.005, P)
        worst_r = max(worst_r, abs(math.hypot(s.x_m - 2.0, s.y_m + 1.0) - 1.0))
        worst_beta = max(worst_beta, abs(beta_rad(s) + 1.4))
    assert worst_r < 0.05
    assert worst_beta < 0.01
    # Anticlockwise: about 10 s * 1.382 rad/s of yaw travelled; ground speed kept.
    assert math.hypot(*ground_velocity(s)) == pytest.approx(1.382, rel=0.02)


def test_200_hz_matches_1_khz_after_a_transient() -> None:
    eq = solve_equilibrium()
    s0 = dataclasses.replace(equilibrium_state(eq), v_fwd_m_s=0.6, steering_rad=0.0, wheel_speed_rad_s=100.0)
    a = _run(s0, eq.delta_ff_rad, eq.omega_ff_rad_s, 0.005, 5.0)
    b = _run(s0, eq.delta_ff_rad, eq.omega_ff_rad_s, 0.001, 5.0)
    assert math.hypot(a.x_m - b.x_m, a.y_m - b.y_m) < 1e-4
    assert abs(wrap_angle(a.psi_rad - b.psi_rad)) < 1e-4


def test_launch_from_rest_drives_forward_and_brake_stops() -> None:
    s = _run(VehicleState(), 0.0, 40.0, 0.005, 3.0)
    assert s.v_fwd_m_s == pytest.approx(40.0 * P.wheel_radius_m, rel=0.05)
    assert abs(s.v_right_m_s) < 1e-9 and abs(s.y_m) < 1e-9  # straight along ground X (psi 0)
    assert s.x_m > 3.0
    stopped = _run(s, 0.0, 40.0, 0.005, 4.0, brake=True)
    assert abs(stopped.v_fwd_m_s) < 0.05
    assert stopped.wheel_speed_rad_s == pytest.approx(0.0, abs=1e-3)


def test_released_motor_coasts_down_not_up() -> None:
    s = _run(VehicleState(), 0.0, 40.0, 0.005, 3.0)
    coasted = _run(s, 0.0, None, 0.005, 2.0)
    assert 0.2 * s.v_fwd_m_s < coasted.v_fwd_m_s < s.v_fwd_m_s
    assert coasted.wheel_speed_rad_s < coasted.v_fwd_m_s / P.wheel_radius_m


def test_servo_and_esc_are_first_order_with_their_time_constants() -> None:
    s = step(VehicleState(), 0.3, 0.0, 0.001, P)
    for _ in range(49):
        s = step(s, 0.3, 0.0, 0.001, P)
    # After one tau (50 ms): 1 - 1/e of the step.
    assert s.steering_rad == pytest.approx(0.3 * (1 - math.exp(-1)), rel=1e-3)
    w = _run(VehicleState(), 0.0, 100.0, 0.001, 0.05)
    assert w.wheel_speed_rad_s == pytest.approx(100.0 * (1 - math.exp(-1)), rel=1e-3)


def test_commands_are_clamped_to_lock_and_wheel_speed_limit() -> None:
    s = _run(VehicleState(), 5.0, 1e4, 0.005, 1.0)
    assert s.steering_rad == pytest.approx(P.steering_lock_rad, rel=1e-3)
    assert s.wheel_speed_rad_s == pytest.approx(P.wheel_speed_max_rad_s, rel=1e-3)
    s = _run(VehicleState(), -5.0, 0.0, 0.005, 1.0)
    assert s.steering_rad == pytest.approx(-P.steering_lock_rad, rel=1e-3)


def test_left_steer_turns_anticlockwise_in_project_frames() -> None:
    s = _run(VehicleState(psi_rad=math.pi / 2), 0.0, 30.0, 0.005, 1.0)  # heading north
    s = _run(s, 0.3, 30.0, 0.005, 0.5)
    assert s.yaw_rate_rad_s > 0.0  # CCW
    assert s.psi_rad > math.pi / 2
    vx, vy = ground_velocity(s)
    assert vx < 0.0 < vy  # turning towards west


def test_rwd_is_selectable_and_differs() -> None:
    rwd = dataclasses.replace(P, drive="rwd")
    s0 = _run(VehicleState(), 0.0, 40.0, 0.005, 2.0)
    a = _run(s0, 0.3, 100.0, 0.005, 1.0)
    b = _run(s0, 0.3, 100.0, 0.005, 1.0, params=rwd)
    assert abs(a.x_m - b.x_m) + abs(a.y_m - b.y_m) > 0.01


def test_frame_helpers() -> None:
    s = VehicleState(psi_rad=0.3, v_right_m_s=-1.0, v_fwd_m_s=0.0)  # sliding to the left
    assert beta_rad(s) == pytest.approx(math.pi / 2)
    vx, vy = ground_velocity(s)
    assert math.atan2(vy, vx) == pytest.approx(0.3 + math.pi / 2)
    assert wrap_angle(math.pi) == pytest.approx(math.pi)
    assert wrap_angle(-math.pi) == pytest.approx(math.pi)
    assert wrap_angle(7.0) == pytest.approx(7.0 - 2 * math.pi)


@pytest.mark.parametrize("bad", [dict(dt_s=0.0), dict(dt_s=0.2), dict(steering_cmd_rad=math.nan),
                                 dict(wheel_cmd_rad_s=math.inf)])
def test_bad_input_names_the_argument(bad: dict) -> None:
    kwargs = dict(state=VehicleState(), steering_cmd_rad=0.0, wheel_cmd_rad_s=0.0, dt_s=0.005, params=P)
    kwargs.update(bad)
    with pytest.raises(ValueError, match=next(iter(bad))):
        step(**kwargs)


@pytest.mark.parametrize("drive", DRIVES)
def test_analytic_jacobian_matches_the_model_and_its_central_differences(drive):
    """``accel_forward_left_jacobian``: the model's values bit for bit, and its derivatives on (vx, vy, r) those of
    central differences, away from the kinks (the slip floors) where a difference straddles two branches."""
    k = constants(VehicleParams(drive=drive))
    rng = random.Random(7)
    checked = 0
    while checked < 300:
        a = [rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-6, 6), rng.uniform(-0.4, 0.4), rng.uniform(-50, 300)]
        vxw = a[0] * math.cos(a[3]) + (a[1] + k.lf * a[2]) * math.sin(a[3])
        if min(abs(abs(vxw) - k.eps), abs(abs(a[4] * k.rw) - k.eps)) < 0.01:
            continue
        values, rows = accel_forward_left_jacobian(k, *a)
        assert values == accel_forward_left(k, *a)
        for j in range(3):
            hi, lo = list(a), list(a)
            hi[j] += 1e-6
            lo[j] -= 1e-6
            fh, fl = accel_forward_left(k, *hi), accel_forward_left(k, *lo)
            for i in range(3):
                assert rows[i][j] == pytest.approx((fh[i] - fl[i]) / 2e-6, rel=1e-6, abs=1e-6)
        checked += 1
