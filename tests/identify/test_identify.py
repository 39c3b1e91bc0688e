"""driftd identify's pure parts on synthetic data: the ESC fit, the chassis fit on a simulated drift's own states,
the excitation schedule, the recording extraction's refusals, the [vehicle] snippet."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from driftd.config import from_table
from driftd.identify.cli import vehicle_toml
from driftd.identify.data import DriftSeries, IdentifyError, drift_series
from driftd.identify.excitation import Excitation, IdentifyParams
from driftd.identify.fit import first_order, fit_chassis, fit_esc
from hal.samples import ActuatorCommand
from hal.vehicle.equilibrium import equilibrium_state, solve_equilibrium
from hal.vehicle.model import VehicleParams, step

DT_S = 0.01


def _drift(true: VehicleParams, trim_rad: float, seconds: float, seed: int = 0, lift_every_s: float = 0.0
           ) -> DriftSeries:
    """The true car in its steady drift, its steering command dithered +/-0.02 rad (1 s square wave) and its
    wheel command dithered +/-10 rad/s, open loop for ``seconds``: the states are the model's own (no estimator).
    ``lift_every_s``: the wheel command cut to 10 % for the last 0.3 s of every such period (0: never)."""
    eq = solve_equilibrium(true)
    s = equilibrium_state(eq)
    rng = np.random.default_rng(seed)
    rows = []
    for k in range(int(seconds / DT_S)):
        t = k * DT_S
        steer = eq.delta_ff_rad - trim_rad + (0.02 if int(2 * t) % 2 == 0 else -0.02)
        wheel = eq.omega_ff_rad_s + 10.0 * math.sin(2.0 * math.pi * 0.7 * t)
        if lift_every_s and t % lift_every_s >= lift_every_s - 0.3:
            wheel *= 0.1
        rows.append((t, s.v_fwd_m_s, -s.v_right_m_s, s.yaw_rate_rad_s, s.wheel_speed_rad_s, steer, wheel))
        for _ in range(2):
            s = step(s, steer + trim_rad, wheel, DT_S / 2, true)
    a = np.array(rows)
    return DriftSeries(t_s=a[:, 0], segment=np.zeros(len(a), dtype=int), v_fwd_m_s=a[:, 1], v_left_m_s=a[:, 2],
                       yaw_rate_rad_s=a[:, 3], wheel_speed_rad_s=a[:, 4] + rng.normal(0.0, 0.5, len(a)),
                       steering_cmd_rad=a[:, 5], wheel_cmd_rad_s=a[:, 6])


def test_first_order_reaches_63_percent_after_one_time_constant():
    y = first_order(np.ones(11), np.full(11, 0.01), 0.1, 0.0)
    assert y[10] == pytest.approx(1.0 - math.exp(-1.0), rel=1e-9)


def test_esc_fit_finds_the_lag_of_a_car_not_the_model():
    true = dataclasses.replace(VehicleParams(), esc_tau_s=0.08)
    fit = fit_esc(_drift(true, 0.0, 6.0))
    assert fit.tau_s == pytest.approx(0.08, rel=0.05)
    assert fit.gain == pytest.approx(1.0, abs=0.01)


def test_chassis_fit_recovers_grip_trim_and_servo_lag_from_a_drift():
    true = dataclasses.replace(VehicleParams(), tyre_d=0.23, servo_tau_s=0.08)
    fit = fit_chassis(_drift(true, -0.02, 12.0), VehicleParams(), window_s=0.2)  # exact states: short windows
    assert fit.values["tyre_d"] == pytest.approx(0.23, rel=0.05)
    assert fit.values["steering_trim_rad"] == pytest.approx(-0.02, abs=0.005)
    assert fit.values["servo_tau_s"] == pytest.approx(0.08, rel=0.2)


def test_throttle_lifts_separate_the_peak_friction_from_b_and_c():
    # B and C off the nominal car in opposite senses: on the drift's slips alone (~1) D trades against them.
    true = dataclasses.replace(VehicleParams(), tyre_b=0.9 * 0.85, tyre_c=2.13 * 1.15, tyre_d=0.23)
    fit = fit_chassis(_drift(true, 0.0, 12.0, lift_every_s=3.0), VehicleParams(), window_s=0.2)
    assert fit.values["tyre_d"] == pytest.approx(0.23, rel=0.02)
    assert fit.values["tyre_b"] == pytest.approx(true.tyre_b, rel=0.05)  # without the lifts: 0.89 for 0.77
    assert fit.sigma["tyre_d"] < 0.002  # without the lifts: 0.02


def test_excitation_is_off_by_default_and_leaves_commands_alone():
    ex = Excitation(IdentifyParams())
    cmd = ActuatorCommand(t_ns=0, steering_rad=0.1, wheel_speed_rad_s=170.0)
    assert ex.reference_at(10**10, True) is None
    assert ex.apply(cmd, 10**10, True) is cmd


def test_excitation_sweeps_once_drifting_then_stops():
    p = IdentifyParams(excite=True, start_after_s=1.0, beta_steps_rad=(-1.2, -1.4), step_s=2.0, dither_rad=0.02,
                       cut_count=0)
    ex = Excitation(p)
    s = 10**9
    assert ex.reference_at(0, False) is None  # not drifting: the clock has not started
    assert ex.reference_at(0, True) is None  # drift begins at 0; the sweep at 1 s
    assert ex.dither_rad(s // 2, True) == 0.0
    assert ex.reference_at(1 * s, True) == -1.2
    assert ex.reference_at(1 * s + 10**7, True) is None  # commanded once
    assert abs(ex.dither_rad(1 * s, True)) == 0.02
    assert ex.reference_at(3 * s, True) == -1.4
    assert ex.reference_at(5 * s, True) is None and ex.dither_rad(5 * s, True) == 0.0


def test_excitation_lifts_the_throttle_at_the_end_of_each_period_then_sweeps():
    p = IdentifyParams(excite=True, start_after_s=1.0, beta_steps_rad=(-1.3,), step_s=2.0, cut_count=2,
                       cut_period_s=1.0, cut_s=0.25, cut_fraction=0.1)
    ex = Excitation(p)
    ms = 10**6
    ex.reference_at(0, True)  # drift begins at 0; the lifts at 1 s
    cmd = ActuatorCommand(t_ns=0, steering_rad=0.1, wheel_speed_rad_s=170.0)
    assert ex.apply(cmd, 1500 * ms, True) is cmd  # mid-period: no lift, no dither
    lifted = ex.apply(cmd, 1800 * ms, True)
    assert lifted.wheel_speed_rad_s == pytest.approx(17.0) and lifted.steering_rad == 0.1
    assert ex.wheel_scale(2900 * ms, True) == 0.1  # the second lift, the last 0.25 s of the second period
    assert ex.wheel_scale(1800 * ms, False) == 1.0  # not drifting: nothing
    assert ex.reference_at(2900 * ms, True) is None  # the sweep waits for the lifts
    assert ex.reference_at(3000 * ms, True) == -1.3 and ex.wheel_scale(3900 * ms, True) == 1.0
    assert abs(ex.dither_rad(3000 * ms, True)) == 0.02


def test_excitation_refuses_a_sideslip_outside_the_planner_range():
    assert IdentifyParams(beta_steps_rad=(-1.7,)).problems()


def test_a_recording_without_drift_is_refused_in_one_line():
    fb = [{"t_ns": 0, "wheel_speed_rad_s": 0.0}, {"t_ns": 10**9, "wheel_speed_rad_s": 0.0}]
    with pytest.raises(IdentifyError, match="of drift"):
        drift_series([], [], [], fb, 0.01)
    with pytest.raises(IdentifyError, match="wheel-speed feedback"):
        drift_series([], [], [], [], 0.01)


def test_vehicle_snippet_is_a_vehicle_table_the_config_takes():
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib
    values = {"tyre_d": 0.21, "tyre_b": 0.9, "tyre_c": 2.1, "servo_tau_s": 0.06, "esc_tau_s": 0.04,
              "steering_trim_rad": -0.012}
    table = tomllib.loads(vehicle_toml({"vehicle": values}, "r.mcap"))["vehicle"]
    assert table == values
    cfg = from_table({"commands": {"allow_unauthenticated": True}, "vehicle": table})
    assert cfg.vehicle.steering_trim_rad == -0.012 and cfg.vehicle.tyre_d == 0.21
