"""Wheel speed <-> ERPM and steering <-> servo conversions, the command choice, back-off."""

from __future__ import annotations

import itertools
import math

import pytest

from drivers.vesc.link import backoff_delays, motor_command
from drivers.vesc.units import VescUnits
from hal.params import validate
from hal.samples import ActuatorCommand


def test_erpm_formula_and_forward_sign() -> None:
    u = VescUnits(gear_ratio=10.0, pole_pairs=3, forward_sign=1, erpm_limit=1e6)
    # one wheel revolution per second = 10 motor rev/s = 600 rpm = 1800 ERPM
    assert u.wheel_to_erpm(2 * math.pi) == pytest.approx(1800.0)
    assert u.erpm_to_wheel(1800.0) == pytest.approx(2 * math.pi)
    rev = VescUnits(gear_ratio=10.0, pole_pairs=3, forward_sign=-1, erpm_limit=1e6)
    assert rev.wheel_to_erpm(2 * math.pi) == pytest.approx(-1800.0)
    assert rev.erpm_to_wheel(-1800.0) == pytest.approx(2 * math.pi)


def test_defaults_match_f1tenth_speed_gain() -> None:
    u = VescUnits()
    wheel_radius_m = 0.0565  # docs/vehicle-model.md
    erpm_per_m_s = u.wheel_to_erpm(1.0 / wheel_radius_m)
    assert erpm_per_m_s == pytest.approx(4614, rel=0.01)


def test_erpm_is_clamped() -> None:
    u = VescUnits(erpm_limit=20000.0)
    assert u.wheel_to_erpm(1e4) == 20000.0 and u.wheel_to_erpm(-1e4) == -20000.0


def test_servo_mapping_clamps_and_inverts() -> None:
    u = VescUnits()
    assert u.steering_to_servo(0.0) == pytest.approx(0.5304)
    left = u.steering_to_servo(0.2)
    assert left < 0.5304  # negative gain: left steering is a smaller position on the F1TENTH servo
    assert u.servo_to_steering(left) == pytest.approx(0.2)
    assert u.steering_to_servo(5.0) == 0.15 and u.steering_to_servo(-5.0) == 0.85


def test_bad_units_are_refused_with_a_message() -> None:
    with pytest.raises(ValueError, match="servo_min"):
        VescUnits(servo_min=0.9, servo_max=0.1)
    with pytest.raises(ValueError, match="servo_offset"):
        VescUnits(servo_offset=0.95)
    problems = validate(VescUnits(gear_ratio=-1.0, forward_sign=2))
    assert any("gear_ratio" in x for x in problems) and any("forward_sign" in x for x in problems)


def test_motor_command_choice() -> None:
    u = VescUnits()
    assert motor_command(ActuatorCommand(0, 0.1, 100.0, brake=True), u, 20.0) == ("brake", 20.0)
    assert motor_command(ActuatorCommand.neutral(0), u, 20.0) == ("current", 0.0)
    assert motor_command(ActuatorCommand(0, 0.0, float("nan")), u, 20.0) == ("current", 0.0)
    kind, erpm = motor_command(ActuatorCommand(0, 0.0, 100.0), u, 20.0)
    assert kind == "rpm" and erpm == pytest.approx(u.wheel_to_erpm(100.0))


def test_backoff_doubles_to_the_cap() -> None:
    assert list(itertools.islice(backoff_delays(0.1, 1.0), 6)) == [0.1, 0.2, 0.4, 0.8, 1.0, 1.0]
