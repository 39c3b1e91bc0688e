"""Circle planner: phi, r_ref law and clamps, mirroring, rate-limited reference moves, validation."""

from __future__ import annotations

import math

import pytest

from driftd.control.planner import CirclePlanner, PlannerParams, Reference
from hal.units import wrap_angle


def test_on_the_circle_phi_is_half_pi_and_r_ref_is_r0() -> None:
    pl = CirclePlanner()
    for phase in (0.0, 1.0, 2.5, -2.0):
        x, y = math.cos(phase), math.sin(phase)
        plan = pl.plan(x, y, phase + math.pi / 2)  # anticlockwise tangent
        assert plan.phi_rad == pytest.approx(math.pi / 2)
        assert plan.r_ref_m == pytest.approx(1.0)
        assert plan.distance_m == pytest.approx(1.0)


def test_r_ref_law_and_sign() -> None:
    pl = CirclePlanner(PlannerParams(gamma_m_per_rad=0.3))
    # Heading inwards (phi > pi/2): r_ref > r0; outwards: r_ref < r0 (paper eq. r_ref).
    inward = pl.plan(1.0, 0.0, math.pi / 2 + 0.2)
    outward = pl.plan(1.0, 0.0, math.pi / 2 - 0.2)
    assert inward.phi_rad == pytest.approx(math.pi / 2 + 0.2)
    assert inward.r_ref_m == pytest.approx(1.0 + 0.3 * 0.2)
    assert outward.r_ref_m == pytest.approx(1.0 - 0.3 * 0.2)


def test_r_ref_clamped() -> None:
    pl = CirclePlanner(PlannerParams(gamma_m_per_rad=0.3, r_ref_span_m=0.4, r_ref_min_m=0.7))
    backwards = pl.plan(1.0, 0.0, -math.pi / 2)  # going the wrong way: phi = -pi/2 -> 1 - 0.3 pi
    assert backwards.r_ref_m == pytest.approx(0.7)
    big = CirclePlanner(PlannerParams(gamma_m_per_rad=2.0, r_ref_span_m=0.4)).plan(1.0, 0.0, math.pi)
    assert big.r_ref_m == pytest.approx(1.4)


def test_clockwise_is_the_mirror_image() -> None:
    ccw = CirclePlanner()
    cw = CirclePlanner(PlannerParams(direction="cw"))
    for x, y, th in ((1.2, 0.3, 1.4), (-0.4, 0.8, -2.9), (0.1, -1.1, 0.3)):
        a = ccw.plan(x, y, th)
        b = cw.plan(x, -y, -th)  # reflect ground Y
        assert b.phi_rad == pytest.approx(a.phi_rad)
        assert b.r_ref_m == pytest.approx(a.r_ref_m)
        assert b.sign == -1 and a.sign == 1
    # On a clockwise circle the tangent is phase - pi/2 and phi is pi/2 again.
    assert cw.plan(0.0, 1.0, 0.0).phi_rad == pytest.approx(math.pi / 2)


def test_reference_moves_at_bounded_rates() -> None:
    pl = CirclePlanner(PlannerParams(centre_rate_m_s=0.1, radius_rate_m_s=0.05, beta_rate_rad_s=0.1))
    assert pl.set_reference(Reference(0.3, 0.4, 1.2, -1.3, "ccw")) is None
    assert pl.active == Reference()  # not applied at once
    pl.advance(1.0)
    a = pl.active
    assert math.hypot(a.centre_x_m, a.centre_y_m) == pytest.approx(0.1)
    assert a.centre_y_m / a.centre_x_m == pytest.approx(0.4 / 0.3)  # straight towards the target
    assert a.radius_m == pytest.approx(1.05)
    assert a.beta_ref_rad == pytest.approx(-1.3)
    for _ in range(10):
        pl.advance(1.0)
    assert pl.active == pl.target


def test_skipped_ticks_move_proportionally() -> None:
    a, b = CirclePlanner(), CirclePlanner()
    for pl in (a, b):
        pl.set_reference(Reference(0.5, 0.0))
    for _ in range(4):
        a.advance(0.01)
    b.advance(0.04)
    assert a.active.centre_x_m == pytest.approx(b.active.centre_x_m)


@pytest.mark.parametrize("bad, word", [
    (Reference(radius_m=0.1), "radius_m"),
    (Reference(centre_x_m=math.nan), "centre_x_m"),
    (Reference(centre_y_m=1e300), "centre_y_m"),  # finite but absurd: a signed command found by the fuzzing
    (Reference(beta_ref_rad=0.5), "beta_ref_rad"),
    (Reference(direction="up"), "direction"),
])
def test_bad_reference_is_refused_and_changes_nothing(bad: Reference, word: str) -> None:
    pl = CirclePlanner()
    problem = pl.set_reference(bad)
    assert problem is not None and word in problem
    assert pl.target == Reference()


def test_direction_change_applies_at_once() -> None:
    pl = CirclePlanner()
    pl.set_reference(Reference(1.0, 0.0, 1.0, -1.4, "cw"))
    assert pl.active.direction == "cw" and pl.active.centre_x_m == 1.0


def test_wrap_angle() -> None:
    assert wrap_angle(math.pi) == pytest.approx(math.pi)
    assert wrap_angle(-math.pi) == pytest.approx(math.pi)
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
