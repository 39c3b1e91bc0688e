"""The drift equilibrium against the reference figures (docs/vehicle-model.md), within 2 %."""

from __future__ import annotations

import dataclasses
import math

import pytest

from hal.units import wrap_angle
from hal.vehicle.equilibrium import equilibrium_state, solve_equilibrium, track_equilibrium
from hal.vehicle.model import VehicleParams, beta_rad, body_accelerations, ground_velocity


def test_paper_operating_point_4wd_d020() -> None:
    eq = solve_equilibrium(VehicleParams(), radius_m=1.0, beta_rad=-1.4)
    assert eq.delta_ff_rad == pytest.approx(0.0895, rel=0.02)
    assert eq.omega_ff_rad_s == pytest.approx(178.4, rel=0.02)
    assert eq.speed_m_s == pytest.approx(1.382, rel=0.02)
    assert eq.yaw_rate_rad_s == pytest.approx(1.382, rel=0.02)
    assert eq.stable
    assert eq.residual < 1e-8
    reals = sorted(z.real for z in eq.eigenvalues)
    assert reals[0] == pytest.approx(-20.0, rel=0.02)  # the ESC pole
    assert max(abs(z.imag) for z in eq.eigenvalues) == pytest.approx(1.404, rel=0.02)
    assert reals[-1] == pytest.approx(-0.047, rel=0.1)


def test_grippy_floor_is_faster_and_unstable() -> None:
    eq = solve_equilibrium(dataclasses.replace(VehicleParams(), tyre_d=0.382))
    assert eq.speed_m_s == pytest.approx(1.91, rel=0.02)
    assert not eq.stable
    assert max(z.real for z in eq.eigenvalues) == pytest.approx(0.20, rel=0.1)


def test_rwd_has_no_equilibrium_at_beta_minus_1_4() -> None:
    with pytest.raises(ValueError, match="no drift equilibrium"):
        solve_equilibrium(dataclasses.replace(VehicleParams(), drive="rwd"))


def test_clockwise_is_the_mirror_image() -> None:
    ccw = solve_equilibrium()
    cw = solve_equilibrium(direction=-1)
    assert cw.delta_ff_rad == pytest.approx(-ccw.delta_ff_rad)
    assert cw.omega_ff_rad_s == pytest.approx(ccw.omega_ff_rad_s)
    assert cw.yaw_rate_rad_s == pytest.approx(-ccw.yaw_rate_rad_s)
    assert cw.beta_rad == pytest.approx(1.4)
    s = equilibrium_state(cw, (0.0, 0.0), phase_rad=0.0)
    _, vy = ground_velocity(s)
    assert vy < 0.0  # at phase 0 (east of centre), clockwise means heading south
    assert beta_rad(s) == pytest.approx(1.4)
    acc = body_accelerations(s.v_right_m_s, s.v_fwd_m_s, s.yaw_rate_rad_s, s.steering_rad, s.wheel_speed_rad_s,
                             VehicleParams())
    assert max(map(abs, acc)) < 1e-6


def test_equilibrium_state_geometry() -> None:
    eq = solve_equilibrium()
    s = equilibrium_state(eq, centre_xy=(1.0, 2.0), phase_rad=math.pi / 2, offset_xy_m=(0.0, 0.2))
    assert (s.x_m, s.y_m) == pytest.approx((1.0, 3.2))
    vx, vy = ground_velocity(s)
    assert abs(wrap_angle(math.atan2(vy, vx) - math.pi)) < 1e-9  # anticlockwise at the top of the circle: going west
    assert beta_rad(s) == pytest.approx(-1.4)
    assert s.steering_rad == eq.delta_ff_rad and s.wheel_speed_rad_s == eq.omega_ff_rad_s


@pytest.mark.parametrize("kwargs, word", [(dict(radius_m=-1.0), "radius_m"), (dict(beta_rad=2.0), "beta_rad"),
                                          (dict(direction=0), "direction")])
def test_bad_arguments_name_the_argument(kwargs: dict, word: str) -> None:
    with pytest.raises(ValueError, match=word):
        solve_equilibrium(**kwargs)


def test_tracking_from_a_solved_point_finds_the_full_solve_s_equilibrium():
    # The controller's set_reference: one Newton run from the previous point, the same answer as the 60-start search.
    p = VehicleParams()
    near = solve_equilibrium(p, 1.0, -1.4)
    for radius_m, beta_ref_rad in ((0.8, -1.4), (1.2, -1.4), (1.0, -1.2), (1.5, -1.3)):
        tracked, full = track_equilibrium(p, near, radius_m, beta_ref_rad), solve_equilibrium(p, radius_m, beta_ref_rad)
        assert tracked.stable == full.stable and tracked.radius_m == radius_m and tracked.beta_rad == beta_ref_rad
        assert abs(tracked.delta_ff_rad - full.delta_ff_rad) < 1e-9
        assert abs(tracked.omega_ff_rad_s - full.omega_ff_rad_s) < 1e-6
        assert abs(tracked.speed_m_s - full.speed_m_s) < 1e-9
