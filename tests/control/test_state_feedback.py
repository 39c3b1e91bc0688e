"""The drift's state feedback (driftd/control/statefeedback.py, ``controller.law = "state_feedback"``): the LQR design
on the nominal model, the washout that keeps it out of the steady state, the damping of a floor whose grip varies,
gains solved per reference and never on the tick, the steering following the radius integral, the feed-forward
starting at the fitted circle. Physics on truth (drift_sim) or synthetic estimates (bench_car)."""

from __future__ import annotations

import math
import statistics
from dataclasses import replace

import numpy as np
import pytest
from drift_sim import ClosedLoop, engage, prefill_circle

from driftd.config import load
from driftd.control.controller import ControllerParams, DriftController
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


# -- the radius integral's coupling and the feed-forward at the drift's start ---------------------------------------

def _zero_gains(steer_per_wheel: float):
    from driftd.control.statefeedback import Gains

    def gains(radius_m: float, beta_ref_rad: float) -> Gains:
        return Gains(k=((0.0,) * 7, (0.0,) * 7), steer_per_wheel=steer_per_wheel, servo_tau_s=0.05, esc_tau_s=0.05,
                     radius_m=radius_m, beta_ref_rad=beta_ref_rad)

    return gains


def test_the_steering_follows_the_radius_integral_by_the_models_slope() -> None:
    from bench_car import Bench, drifting

    def steering_with(slope: float) -> tuple[float, float]:
        b = Bench()
        b.ctl = DriftController(replace(ControllerParams(), law="state_feedback"), gains=_zero_gains(slope))
        b.tick()
        assert b.cmd("arm").ok and b.cmd("start").ok
        b.tick()
        assert b.mode == Mode.DRIFT
        b.ctl.radius.reset(integral=40.0, last_output=ControllerParams().omega_ff_rad_s + 40.0)
        out = b.ctl.tick(drifting(b.now_ns + 10_000_000), b.now_ns + 10_000_000)
        return out.command.steering_rad, out.diagnostics.delta_ff_rad

    plain, ff = steering_with(0.0)
    coupled, _ = steering_with(-0.0005)
    assert plain == pytest.approx(ff, abs=1e-9)  # no error anywhere: the feed-forward alone
    assert coupled - plain == pytest.approx(-0.0005 * 40.0, abs=1e-9)


def test_the_model_slope_is_the_steady_drifts_steering_per_wheel_speed() -> None:
    g = model_gains(NOMINAL, PARAMS, 0.01)(1.0, -1.4)
    a = solve_equilibrium(NOMINAL, radius_m=1.0, beta_rad=-1.4)
    b = solve_equilibrium(NOMINAL, radius_m=1.05, beta_rad=-1.4)
    assert g.steer_per_wheel == pytest.approx((b.delta_ff_rad - a.delta_ff_rad) / (b.omega_ff_rad_s - a.omega_ff_rad_s),
                                              rel=1e-6)
    assert g.steer_per_wheel < 0.0  # a wider circle: more wheel speed, less steering (docs/control.md)


def test_the_feedforward_starts_at_the_fitted_circle_and_follows_the_planner_in() -> None:
    from bench_car import Bench, drifting

    calls: list[tuple[float, float]] = []

    def model(radius_m: float, beta_ref_rad: float) -> tuple[float, float]:
        calls.append((radius_m, beta_ref_rad))
        return 0.1 * radius_m, 100.0 * radius_m

    b = Bench(ControllerParams(), feedforward=model)
    wide = {"radius_m": 1.5, "x_m": 1.5}
    b.tick(drifting(b.now_ns + 10_000_000, **wide))
    assert b.cmd("arm").ok and b.cmd("start").ok
    out = b.tick(drifting(b.now_ns + 10_000_000, **wide))
    assert b.mode == Mode.DRIFT and calls[-1] == (1.5, -1.4)
    assert out.diagnostics.delta_ff_rad == pytest.approx(0.15) and out.diagnostics.omega_ff_rad_s == pytest.approx(150)
    for _ in range(1200):  # the planner takes the radius back to 1 m at 0.05 m/s
        out = b.tick(drifting(b.now_ns + 10_000_000, **wide))
    assert out.diagnostics.delta_ff_rad == pytest.approx(0.1) and out.diagnostics.omega_ff_rad_s == pytest.approx(100)
    assert len(calls) == 2  # the reference's and the fitted circle's: none on the ticks
