"""The drift's state feedback (driftd/control/statefeedback.py, ``controller.law = "state_feedback"``): the LQR design
on the nominal model, the washout that keeps it out of the steady state, the damping of a floor whose grip varies,
gains solved per reference and never on the tick; and the entry's kick point (driftd/control/entry.py
``kick_lead_m``). Physics on truth (drift_sim)."""

from __future__ import annotations

import math
import statistics
from dataclasses import replace

import numpy as np
import pytest
from drift_sim import ClosedLoop, engage, prefill_circle

from driftd.config import load
from driftd.control.controller import ControllerParams, DriftController
from driftd.control.entry import EntryManeuver, EntryParams
from driftd.control.feedforward import equilibrium_feedforward
from driftd.control.modes import Mode
from driftd.control.statefeedback import StateFeedback, StateFeedbackParams, design, model_gains
from hal.sim.imperfections import GripField
from hal.vehicle.equilibrium import equilibrium_state, solve_equilibrium
from hal.vehicle.model import VehicleParams

ONBOARD: ControllerParams = load().component("controller")
NOMINAL = VehicleParams()
PARAMS = StateFeedbackParams()


@pytest.fixture(scope="module")
def eq():
    return solve_equilibrium(NOMINAL, radius_m=1.0, beta_rad=-1.4)


def _closed_loop_spectral_radius(gains, eq) -> float:
    """Rebuild the augmented discrete model as design() does and apply its gain."""
    from driftd.control import statefeedback as sf
    from hal.vehicle.model import accel_forward_left, constants

    k = constants(NOMINAL)
    b0, v0, r0 = eq.beta_rad, eq.speed_m_s, eq.yaw_rate_rad_s
    x0 = np.array([v0 * math.cos(b0), v0 * math.sin(b0), r0, eq.delta_ff_rad, eq.omega_ff_rad_s])

    def f(x, u):
        ax, ay, ar = accel_forward_left(k, *x)
        return np.array([ax, ay, ar, (u[0] - x[3]) / NOMINAL.servo_tau_s, (u[1] - x[4]) / NOMINAL.esc_tau_s])

    a = sf._jacobian(lambda x: f(x, x0[3:]), x0, (1e-5, 1e-5, 1e-5, 1e-6, 1e-3))
    b = sf._jacobian(lambda u: f(x0, u), x0[3:], (1e-6, 1e-3))
    ad, bd = sf._discretise(a, b, 0.01)
    return max(abs(np.linalg.eigvals(ad[:5, :5] - bd @ np.array(gains.k)[:, :5])))


def test_the_design_stabilises_the_nominal_drift_and_damps_it_more_than_the_open_loop(eq) -> None:
    gains = design(NOMINAL, eq, PARAMS, 0.01)
    open_loop = max(abs(z) for z in np.exp(np.array(eq.eigenvalues) * 0.01))
    closed = _closed_loop_spectral_radius(gains, eq)
    print(f"spectral radius per 10 ms: open loop {open_loop:.5f}, with the state gains {closed:.5f}")
    assert closed < open_loop < 1.0
    assert all(math.isfinite(v) for row in gains.k for v in row) and len(gains.k[0]) == 7


def test_the_damping_is_zero_in_a_steady_state_and_opposes_a_deviation(eq) -> None:
    gains = design(NOMINAL, eq, PARAMS, 0.01)
    sf = StateFeedback(PARAMS, gains)
    v = (eq.speed_m_s * math.cos(eq.beta_rad), eq.speed_m_s * math.sin(eq.beta_rad), eq.yaw_rate_rad_s)
    sf.reset(eq.delta_ff_rad, eq.omega_ff_rad_s, v)
    for _ in range(500):  # a steady car (the state at its own mean): no command, whatever that state is
        assert sf.damping(v, 0.01) == (0.0, 0.0)
        sf.applied(eq.delta_ff_rad, eq.omega_ff_rad_s, 0.01)
    faster_yaw = (v[0], v[1], v[2] + 0.1)
    d_steer, d_wheel = sf.damping(faster_yaw, 0.01)
    fresh = 0.1 * (1.0 - 0.01 / PARAMS.washout_s)  # the mean has moved one tick's share towards the new state
    assert d_steer == pytest.approx(-PARAMS.steering_gain_scale * gains.k[0][2] * fresh)
    assert d_wheel == pytest.approx(-PARAMS.wheel_gain_scale * gains.k[1][2] * fresh)
    for _ in range(round(10 * PARAMS.washout_s / 0.01)):  # held: the washout's mean follows, the damping fades
        d_steer, d_wheel = sf.damping(faster_yaw, 0.01)
    assert abs(d_steer) < 1e-4 * abs(gains.k[0][2]) and abs(d_wheel) < 1e-4 * abs(gains.k[1][2])


def _patch_run(eq, law: str, seconds: float = 20.0) -> float:
    """Median |beta error| over the last 10 s, nominal car on a floor with +/-15 % grip patches (truth feedback)."""
    params = replace(ONBOARD, law=law, delta_ff_rad=eq.delta_ff_rad, omega_ff_rad_s=eq.omega_ff_rad_s)
    floor = GripField(0.15, 0.75, 1)
    loop = ClosedLoop(equilibrium_state(eq), params, feedforward=equilibrium_feedforward(NOMINAL),
                      gains=model_gains(NOMINAL, params.state_feedback, params.nominal_period_s),
                      grip=floor.scale_at)
    prefill_circle(loop, (0.0, 0.0), 1.0, eq.speed_m_s)
    engage(loop)
    tr = loop.run(seconds)
    assert loop.ctl.mode == Mode.DRIFT
    return statistics.median(abs(b + 1.4) for t, b in zip(tr.t_s, tr.beta_rad, strict=True) if t >= seconds - 10.0)


def test_the_state_feedback_holds_the_sideslip_on_grip_patches_better_than_the_pid_loops(eq) -> None:
    pid, sf = _patch_run(eq, "pid"), _patch_run(eq, "state_feedback")
    print(f"median |beta error| on +/-15 % grip patches: pid {pid:.4f} rad, state feedback {sf:.4f} rad")
    assert sf < 0.6 * pid


def test_a_clockwise_circle_is_held_with_the_state_feedback() -> None:
    cw = solve_equilibrium(NOMINAL, radius_m=1.0, beta_rad=-1.4, direction=-1)
    params = replace(ONBOARD, law="state_feedback", planner=replace(ONBOARD.planner, direction="cw"))
    loop = ClosedLoop(equilibrium_state(cw), params, feedforward=equilibrium_feedforward(NOMINAL),
                      gains=model_gains(NOMINAL, params.state_feedback, params.nominal_period_s))
    prefill_circle(loop, (0.0, 0.0), 1.0, cw.speed_m_s, direction=-1)
    engage(loop)
    tr = loop.run(15.0)
    assert loop.ctl.mode == Mode.DRIFT
    assert statistics.median(abs(b - 1.4) for t, b in zip(tr.t_s, tr.beta_rad, strict=True) if t >= 10.0) <= 0.01


def test_the_law_without_a_model_is_refused_in_one_line() -> None:
    with pytest.raises(ValueError, match='state_feedback" needs the nominal model'):
        DriftController(replace(ONBOARD, law="state_feedback"))


def test_the_gains_are_designed_on_set_reference_and_not_on_the_tick(eq) -> None:
    calls: list[tuple[float, float]] = []
    inner = model_gains(NOMINAL, PARAMS, 0.01)

    def counting(radius_m: float, beta_ref_rad: float):
        calls.append((radius_m, beta_ref_rad))
        return inner(radius_m, beta_ref_rad)

    params = replace(ONBOARD, law="state_feedback")
    loop = ClosedLoop(equilibrium_state(eq), params, feedforward=equilibrium_feedforward(NOMINAL), gains=counting)
    prefill_circle(loop, (0.0, 0.0), 1.0, eq.speed_m_s)
    engage(loop)
    loop.run(2.0)
    assert calls == [(1.0, -1.4)]
    assert loop.ctl.command("set_reference", loop.now_ns, {"centre_x_m": 0.1}).ok
    assert len(calls) == 1  # a centre move keeps the radius and sideslip: the same gains
    assert loop.ctl.command("set_reference", loop.now_ns, {"radius_m": 0.9}).ok
    assert calls[-1] == (0.9, -1.4) and loop.ctl.state_feedback.gains.radius_m == 0.9
    loop.run(2.0)
    assert len(calls) == 2


# -- the entry's kick point -----------------------------------------------------------------------------------------

def _entry(**kw) -> EntryManeuver:
    e = EntryManeuver(EntryParams(**kw), 0.46, 100.0, 350.0)
    e.start(0)
    return e


def test_the_entry_rolls_to_its_kick_point_stops_and_kicks_from_rest() -> None:
    e = _entry(roll_to_circle=True, kick_lead_m=0.5, roll_timeout_s=10.0, halt_speed_m_s=0.05)
    args = dict(e_beta_rad=1.4, delta_ff_rad=0.09, omega_ff_rad_s=178.0, radius_ready=False, radius_m=math.nan,
                r0_m=1.0)
    s = e.step(10_000_000, 0.01, speed_m_s=0.4, to_kick_point_m=2.0, **args)
    assert s.phase == "roll" and s.steering_rad == 0.0 and s.wheel_speed_rad_s > 0.0
    s = e.step(20_000_000, 0.01, speed_m_s=0.4, to_kick_point_m=0.4, **args)
    assert s.phase == "halt" and s.steering_rad == 0.0
    s = e.step(30_000_000, 0.01, speed_m_s=0.3, to_kick_point_m=0.1, **args)
    assert s.phase == "halt" and s.wheel_speed_rad_s == 0.0
    s = e.step(40_000_000, 0.01, speed_m_s=0.01, to_kick_point_m=0.0, **args)
    assert s.phase == "kick" and s.steering_rad > 0.0 and s.wheel_speed_rad_s > 0.0


def test_without_roll_to_circle_the_entry_kicks_where_it_starts() -> None:
    e = _entry()
    s = e.step(10_000_000, 0.01, speed_m_s=0.0, e_beta_rad=1.4, delta_ff_rad=0.09, omega_ff_rad_s=178.0,
               radius_ready=False, radius_m=math.nan, r0_m=1.0, to_kick_point_m=5.0)
    assert s.phase == "kick"
