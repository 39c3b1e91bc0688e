"""SimWorld: lazy deterministic physics, commands at their exact time, ESC time-out, truth, parameters."""

from __future__ import annotations

import dataclasses
import math

import pytest

from hal.anchors import AnchorSpec
from hal.clock import MonotonicClock, VirtualClock
from hal.sim.world import SimWorld, WorldParams
from hal.vehicle.model import VehicleParams, step

MS = 1_000_000


def test_answers_do_not_depend_on_how_often_the_world_is_asked() -> None:
    a, b = SimWorld(), SimWorld()
    for k in range(1, 3001):  # every ms, off-grid
        a.state_at(a.t0_ns + k * MS - 300)
    end = a.t0_ns + 3000 * MS
    assert a.state_at(end) == b.state_at(end)  # b asked once: the committed grid is the same


def test_never_backwards() -> None:
    w = SimWorld()
    late = w.state_at(w.t0_ns + 500 * MS)
    w.apply_command(w.t0_ns + 500 * MS, 0.0, 100.0)  # commits the state at 500 ms
    assert w.time_ns == w.t0_ns + 500 * MS
    assert w.state_at(w.t0_ns + 100 * MS) == late
    assert w.truth_at(w.t0_ns + 100 * MS).t_ns == w.t0_ns + 500 * MS


def test_command_takes_effect_at_its_exact_time() -> None:
    w = SimWorld(WorldParams(start="rest"))
    t_cmd = w.t0_ns + 12_345_678
    w.apply_command(t_cmd, 0.2, 60.0)
    s = w.state_at(t_cmd)
    got = w.state_at(t_cmd + 200 * MS)
    p = w.vehicle_params
    for _ in range(40):
        s = step(s, 0.2, 60.0, 0.005, p)
    assert got == s


def test_equilibrium_start_holds_the_circle_while_commanded() -> None:
    w = SimWorld()
    eq = w.equilibrium
    assert eq is not None and eq.stable
    worst = 0.0
    for k in range(1, 1001):
        t = w.t0_ns + k * 10 * MS
        w.apply_command(t, eq.delta_ff_rad, eq.omega_ff_rad_s)
        tr = w.truth_at(t)
        worst = max(worst, abs(math.hypot(tr.x_m, tr.y_m) - 1.0))
    assert worst < 0.05
    assert tr.beta_rad == pytest.approx(-1.4, abs=0.01)
    assert not w.motor_released and w.timeouts == 0


def test_esc_timeout_releases_the_motor_exactly_after_1_s() -> None:
    w = SimWorld()
    eq = w.equilibrium
    t_last = w.t0_ns + 500 * MS
    w.apply_command(t_last, eq.delta_ff_rad, eq.omega_ff_rad_s)
    w.state_at(t_last + 999 * MS)
    assert not w.motor_released
    w.state_at(t_last + 1001 * MS)
    assert w.motor_released and w.timeouts == 1
    # Released: the wheels spin down to the ground speed and the car slows, nothing drives it.
    later = w.state_at(t_last + 4000 * MS)
    assert later.wheel_speed_rad_s < 0.2 * eq.omega_ff_rad_s
    assert math.hypot(later.v_fwd_m_s, later.v_right_m_s) < 0.8 * eq.speed_m_s
    # A new command re-engages.
    w.apply_command(t_last + 4000 * MS, 0.0, 50.0)
    assert not w.motor_released


def test_equilibrium_start_times_out_without_any_command() -> None:
    w = SimWorld()
    w.state_at(w.t0_ns + 1500 * MS)
    assert w.motor_released


def test_neutral_command_coasts_instead_of_holding_zero_wheel_speed() -> None:
    w = SimWorld(WorldParams(start="rest"))
    w.apply_command(w.t0_ns, 0.0, 40.0)
    w.apply_command(w.t0_ns + 2000 * MS, 0.0, 0.0)  # ActuatorCommand.neutral
    assert w.motor_released
    before = w.state_at(w.t0_ns + 2000 * MS)
    s = w.state_at(w.t0_ns + 2500 * MS)
    # Coasting: the wheels follow the ground (not 0 rad/s) and the car keeps most of its speed.
    assert s.wheel_speed_rad_s == pytest.approx(s.v_fwd_m_s / w.vehicle_params.wheel_radius_m / 1.05, rel=0.02)
    assert 0.8 * before.v_fwd_m_s < s.v_fwd_m_s < before.v_fwd_m_s


def test_rest_start_stays_put_and_brake_is_not_released() -> None:
    w = SimWorld(WorldParams(start="rest", start_x_m=2.0, start_y_m=-1.0, start_psi_rad=0.5))
    s = w.state_at(w.t0_ns + 2000 * MS)
    assert (s.x_m, s.y_m, s.psi_rad) == pytest.approx((2.0, -1.0, 0.5))
    assert w.motor_released and w.equilibrium is None
    w.apply_command(w.t0_ns + 2000 * MS, 0.0, 0.0, brake=True)
    assert not w.motor_released


def test_truth_is_consistent() -> None:
    w = SimWorld(WorldParams(centre_x_m=1.0, centre_y_m=2.0, start_phase_rad=math.pi))
    tr = w.truth_at(w.t0_ns)
    assert (tr.x_m, tr.y_m) == pytest.approx((0.0, 2.0))
    assert math.atan2(tr.vy_m_s, tr.vx_m_s) == pytest.approx(-math.pi / 2)  # anticlockwise at the west point
    assert tr.beta_rad == pytest.approx(-1.4)
    assert math.hypot(tr.vx_m_s, tr.vy_m_s) == pytest.approx(w.equilibrium.speed_m_s)
    assert tr.yaw_rate_rad_s == pytest.approx(w.equilibrium.yaw_rate_rad_s)


def test_floor_friction_scale_sets_the_drift_speed() -> None:
    slow = SimWorld(WorldParams(floor_friction_scale=1.0)).equilibrium
    fast = SimWorld(WorldParams(vehicle=VehicleParams(tyre_d=0.382 / 2), floor_friction_scale=2.0)).equilibrium
    assert fast.speed_m_s == pytest.approx(1.91, rel=0.02)
    assert slow.speed_m_s == pytest.approx(1.382, rel=0.02)


def test_clockwise_world() -> None:
    w = SimWorld(WorldParams(direction=-1))
    tr = w.truth_at(w.t0_ns + 300 * MS)
    assert tr.yaw_rate_rad_s < 0 and tr.beta_rad == pytest.approx(1.4, abs=0.01)


def test_default_anchor_and_validation_messages() -> None:
    w = SimWorld()
    (a,) = w.anchors
    assert (a.x_m, a.y_m, a.bottom_height_m, a.height_m, a.diameter_m) == (0.0, 0.0, 0.30, 0.40, 0.30)
    with pytest.raises(ValueError, match="radius_m"):
        SimWorld(WorldParams(radius_m=0.0))
    with pytest.raises(ValueError, match=r"anchors\[1\]\.diameter_m"):
        SimWorld(WorldParams(anchors=(AnchorSpec(), AnchorSpec(diameter_m=-1.0))))
    with pytest.raises(ValueError, match=r"vehicle\.mass_kg"):
        SimWorld(WorldParams(vehicle=dataclasses.replace(VehicleParams(), mass_kg=0.0)))
    with pytest.raises(ValueError, match="steering_rad"):
        w.apply_command(w.t0_ns, math.nan, 0.0)


def test_real_time_clock_works() -> None:
    clock = MonotonicClock()
    w = SimWorld(WorldParams(), clock)
    s = w.now()
    assert math.isfinite(s.x_m) and w.time_ns >= w.t0_ns
    assert w.truth_at(clock.now_ns()).t_ns >= w.t0_ns


def test_virtual_clock_default() -> None:
    w = SimWorld()
    assert isinstance(w.clock, VirtualClock)
