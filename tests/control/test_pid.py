"""PID: terms, anti-windup (both kinds), filtered derivative, limits, slew, dt handling, bad input."""

from __future__ import annotations

import math

import pytest

from driftd.control.pid import Pid, PidParams


def test_pi_terms() -> None:
    pid = Pid(PidParams(kp=2.0, ki=0.5))
    u = pid.update(1.0, 0.1, feedforward=0.3)
    assert u == pytest.approx(0.3 + 2.0 + 0.05)
    u = pid.update(1.0, 0.1, feedforward=0.3)
    assert u == pytest.approx(0.3 + 2.0 + 0.1)


def test_filtered_derivative_step_response() -> None:
    tau, kd = 0.03, 0.4
    pid = Pid(PidParams(kd=kd, derivative_tau_s=tau))
    pid.update(0.0, 0.01)
    d1 = pid.update(1.0, 0.01)  # error step of 1
    assert d1 == pytest.approx(kd / (tau + 0.01))  # bounded kick, not kd / dt
    # Then it decays with the filter time constant.
    d = d1
    for _ in range(3):
        d_next = pid.update(1.0, 0.01)
        assert d_next == pytest.approx(d * tau / (tau + 0.01))
        d = d_next


def test_derivative_restarts_after_a_long_gap() -> None:
    pid = Pid(PidParams(kd=1.0, max_dt_s=0.1))
    pid.update(0.0, 0.01)
    assert pid.update(5.0, 0.5) == pytest.approx(0.0)


def test_skipped_ticks_integrate_the_elapsed_time() -> None:
    a, b = Pid(PidParams(ki=1.0)), Pid(PidParams(ki=1.0))
    for _ in range(3):
        a.update(1.0, 0.01)
    b.update(1.0, 0.03)
    assert a.integral == pytest.approx(b.integral)


def test_repeated_tick_holds_output() -> None:
    pid = Pid(PidParams(kp=1.0, ki=1.0))
    u = pid.update(1.0, 0.01)
    assert pid.update(7.0, 0.0) == u


@pytest.mark.parametrize("aw", ["clamp", "backcalc"])
def test_antiwindup_limits_the_integral(aw: str) -> None:
    params = PidParams(kp=1.0, ki=5.0, out_min=-1.0, out_max=1.0, antiwindup=aw, tracking_time_s=0.05)
    pid, free = Pid(params), Pid(PidParams(kp=1.0, ki=5.0))
    for _ in range(300):  # 3 s pushing into the limit
        assert pid.update(2.0, 0.01) <= 1.0
        free.update(2.0, 0.01)
    assert free.integral > 10.0
    assert pid.integral < 1.0
    # Recovers at once when the error reverses (no wind-down delay).
    ticks = 0
    while pid.update(-0.5, 0.01) >= 0.99:
        ticks += 1
        assert ticks < 20


def test_output_limits_include_feedforward() -> None:
    pid = Pid(PidParams(kp=1.0, out_min=-0.46, out_max=0.46))
    assert pid.update(0.4, 0.01, feedforward=0.3) == pytest.approx(0.46)


def test_slew_limit() -> None:
    pid = Pid(PidParams(kp=1.0, slew_per_s=10.0))
    pid.update(0.0, 0.01)
    assert pid.update(5.0, 0.01) == pytest.approx(0.1)
    assert pid.update(5.0, 0.02) == pytest.approx(0.3)
    assert pid.terms.saturated


def test_integral_bounds() -> None:
    pid = Pid(PidParams(ki=1.0, integral_min=-0.2, integral_max=0.2))
    for _ in range(100):
        pid.update(1.0, 0.01)
    assert pid.integral == pytest.approx(0.2)


def test_negative_gain_direction() -> None:
    # The radius loop: negative gains lower the output when the error is positive.
    pid = Pid(PidParams(kp=-500.0, ki=-100.0, out_min=0.0, out_max=350.0))
    assert pid.update(0.1, 0.01, feedforward=178.4) == pytest.approx(178.4 - 50.0 - 0.1)


def test_reset_presets_for_a_bumpless_handover() -> None:
    pid = Pid(PidParams(kp=2.0, ki=0.5, slew_per_s=1.0))
    pid.reset(integral=0.1, last_output=0.2)
    assert pid.update(0.0, 0.01, feedforward=0.1) == pytest.approx(0.2)  # continues where the other left off
    pid.reset(integral=0.0, last_output=0.2)
    assert pid.update(0.0, 0.01, feedforward=0.1) == pytest.approx(0.19)  # the slew limit starts from last_output


@pytest.mark.parametrize("error, dt", [(math.nan, 0.01), (math.inf, 0.01), (1.0, -0.01), (1.0, math.nan)])
def test_bad_input_is_a_clear_error(error: float, dt: float) -> None:
    pid = Pid(PidParams(kp=1.0))
    with pytest.raises(ValueError, match="pid update"):
        pid.update(error, dt)


def test_bad_params_are_refused() -> None:
    with pytest.raises(ValueError, match="out_min"):
        Pid(PidParams(out_min=1.0, out_max=0.0))
