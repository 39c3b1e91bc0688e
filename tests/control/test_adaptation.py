"""Control on a car that is not the model (issue 15, item 3): the steering integral learns the car's steady
difference from the feed-forward (inside its band, held at the limits), the entry hands over without a bump, and the
feed-forward is solved from the model when a reference is accepted, never on the tick. Loops tuned as the onboard
config (sim.toml's [controller.*]); physics on truth (drift_sim) or synthetic estimates (bench_car)."""

from __future__ import annotations

import math
import statistics
from dataclasses import replace

import pytest
from bench_car import Bench
from drift_sim import ClosedLoop, engage, prefill_circle

from driftd.config import load
from driftd.control.controller import ControllerParams
from driftd.control.feedforward import equilibrium_feedforward
from driftd.control.modes import Mode
from driftd.control.pid import Pid
from hal.vehicle.equilibrium import equilibrium_state, solve_equilibrium
from hal.vehicle.model import VehicleParams, VehicleState

ONBOARD: ControllerParams = load().component("controller")
NOMINAL = VehicleParams()


@pytest.fixture(scope="module")
def eq():
    return solve_equilibrium(NOMINAL, radius_m=1.0, beta_rad=-1.4)


def _onboard(eq, **kw) -> ControllerParams:
    return replace(ONBOARD, delta_ff_rad=eq.delta_ff_rad, omega_ff_rad_s=eq.omega_ff_rad_s, **kw)


class CountingModel:
    """A cheap stand-in for the model: steering 0.1 rad/m, wheel speed 100 rad/s per m of radius, plus 0.5 rad and
    200 rad/s per rad of sideslip above -1.4; counts its calls."""

    def __init__(self) -> None:
        self.calls: list[tuple[float, float]] = []

    def __call__(self, radius_m: float, beta_ref_rad: float) -> tuple[float, float]:
        self.calls.append((radius_m, beta_ref_rad))
        if beta_ref_rad < -1.5:
            raise ValueError("no solution")
        return 0.1 * radius_m + 0.5 * (beta_ref_rad + 1.4), 100.0 * radius_m + 200.0 * (beta_ref_rad + 1.4)


# -- the integral -------------------------------------------------------------------------------------------------

def test_the_steering_integral_moves_only_near_the_reference() -> None:
    s = ONBOARD.steering
    pid = Pid(s)
    pid.update(1.5 * s.integral_band, 0.01)
    assert pid.integral == 0.0  # a transient's error is not the steady offset
    pid.update(0.5 * s.integral_band, 0.01)
    assert pid.integral == pytest.approx(s.ki * 0.5 * s.integral_band * 0.01)


def test_the_steering_integral_winds_neither_past_the_lock_nor_past_its_bounds() -> None:
    s = ONBOARD.steering
    pid = Pid(s)
    small = 0.5 * s.integral_band
    for _ in range(100):  # the feed-forward alone holds the output at the lock: pushing further is not integrated
        assert pid.update(small, 0.01, feedforward=s.out_max) == s.out_max
    assert pid.integral == 0.0
    pid.update(-small, 0.01, feedforward=s.out_max)  # back from the lock: at once
    assert pid.integral < 0.0
    pid.reset()
    for _ in range(100_000):
        pid.update(small, 0.01)
    assert pid.integral == s.integral_max


def test_the_integral_removes_the_sideslip_offset_of_a_car_with_less_grip(eq) -> None:
    car = replace(NOMINAL, tyre_d=NOMINAL.tyre_d * 0.8)  # the true car; the controller keeps the nominal model
    true_eq = solve_equilibrium(car, radius_m=1.0, beta_rad=-1.4)

    def median_beta_error(params: ControllerParams) -> float:
        loop = ClosedLoop(equilibrium_state(true_eq), params, vehicle=car)
        prefill_circle(loop, (0.0, 0.0), 1.0, true_eq.speed_m_s)
        engage(loop)
        tr = loop.run(25.0)
        assert loop.ctl.mode == Mode.DRIFT
        return statistics.median(abs(b + 1.4) for t, b in zip(tr.t_s, tr.beta_rad, strict=True) if t >= 15.0)

    without = median_beta_error(_onboard(eq, steering=replace(ONBOARD.steering, ki=0.0)))
    with_integral = median_beta_error(_onboard(eq))
    print(f"median |beta error| after 15 s: without the integral {without:.4f} rad, with {with_integral:.4f} rad")
    assert without > 0.005
    assert with_integral < 0.2 * without


# -- the hand-over from the entry ---------------------------------------------------------------------------------

def test_the_handover_from_the_entry_is_bumpless_and_leaves_no_transient_in_the_integral(eq) -> None:
    loop = ClosedLoop(VehicleState(x_m=1.0, y_m=0.0, psi_rad=math.pi / 2), _onboard(eq))
    ctl = loop.ctl
    ctl.tick(loop.estimate(), loop.now_ns)
    assert ctl.command("arm", loop.now_ns).ok and ctl.command("start", loop.now_ns).mode == Mode.ENTRY
    seen: list[tuple[Mode, float, float, float]] = []  # mode, steering, entry's D term, drift integral

    def on_tick(lp, est) -> None:
        if lp.command is not None and (not seen or seen[-1][0] != Mode.DRIFT):
            seen.append((lp.ctl.mode, lp.command.steering_rad, lp.ctl.entry.steering_loop.terms.d,
                         lp.ctl.steering.integral))

    loop.run(12.0, on_tick=on_tick)
    assert ctl.mode == Mode.DRIFT
    k = next(i for i, s in enumerate(seen) if s[0] == Mode.DRIFT)
    steps = [abs(seen[i][1] - seen[i - 1][1]) for i in range(max(1, k - 50), k)]
    bump = abs(seen[k][1] - seen[k - 1][1])  # the first drift command against the entry's last
    print(f"hand-over step {bump:.4f} rad (entry's last 50 ticks: max {max(steps):.4f}), entry D term at the "
          f"hand-over {seen[k - 1][2]:.4f} rad, drift integral after its first tick {ctl.steering.integral:.5f}")
    assert bump <= max(steps) + 1e-3
    # The entry's loop has the drift loop's kp and no integral: nothing but a tick's integration may be preset.
    assert ONBOARD.entry.steer_kp == ONBOARD.steering.kp and ONBOARD.entry.steer_ki == 0.0
    assert abs(seen[k][3]) <= ONBOARD.steering.ki * ONBOARD.steering.integral_band * 0.02


# -- the feed-forward ---------------------------------------------------------------------------------------------

def test_the_feedforward_is_solved_on_set_reference_and_not_on_the_tick() -> None:
    model = CountingModel()
    b = Bench(ControllerParams(), feedforward=model)
    assert model.calls == [(1.0, -1.4)]  # the configured reference, once
    b.tick()
    assert b.cmd("arm").ok and b.cmd("start").ok
    for _ in range(100):
        out = b.tick()
    assert b.mode == Mode.DRIFT and len(model.calls) == 1
    assert out.diagnostics.delta_ff_rad == pytest.approx(0.1) and out.diagnostics.omega_ff_rad_s == pytest.approx(100)
    assert b.cmd("set_reference", centre_x_m=0.1).ok
    assert len(model.calls) == 1  # a centre move keeps the radius and sideslip: nothing to solve
    assert b.cmd("set_reference", radius_m=1.5).ok
    assert model.calls[1:] == [(1.5, -1.4)]
    ffs = [b.tick().diagnostics.omega_ff_rad_s for _ in range(1200)]  # 0.5 m at 0.05 m/s: 10 s
    assert len(model.calls) == 2
    steps = [y - x for x, y in zip([100.0, *ffs], ffs, strict=False)]
    assert all(0.0 <= s <= 0.06 for s in steps), max(steps)  # follows the active radius: no step, never back
    assert ffs[-1] == pytest.approx(150.0)
    # A new target half-way through a move starts from where the feed-forward is, not from the old target.
    assert b.cmd("set_reference", radius_m=1.0).ok
    for _ in range(200):
        b.tick()
    mid = b.tick().diagnostics.omega_ff_rad_s
    assert b.cmd("set_reference", radius_m=0.5, beta_ref_rad=-1.2).ok
    assert abs(b.tick().diagnostics.omega_ff_rad_s - mid) < 0.1


def test_a_reference_without_a_steady_drift_on_the_model_is_refused() -> None:
    model = CountingModel()
    b = Bench(ControllerParams(), feedforward=model)
    res = b.cmd("set_reference", beta_ref_rad=-1.52)
    assert not res.ok and "no steady drift at radius 1.0 m, beta -1.52 rad" in res.reason
    assert b.ctl.planner.target.beta_ref_rad == -1.4 and b.ctl.ff.target.beta_ref_rad == -1.4
    res = b.cmd("set_reference", radius_m=99.0)
    assert not res.ok and "radius_m 99.0" in res.reason
    assert len(model.calls) == 2  # a reference the planner refuses is not solved


def test_the_nominal_model_gives_the_equilibrium_feedforward() -> None:
    ff = equilibrium_feedforward(NOMINAL)
    small = solve_equilibrium(NOMINAL, radius_m=0.8, beta_rad=-1.4)
    assert ff(0.8, -1.4) == (small.delta_ff_rad, small.omega_ff_rad_s)
    with pytest.raises(ValueError, match="no drift equilibrium"):
        ff(1.0, -1.5)


def test_a_clockwise_circle_uses_the_anticlockwise_feedforward_mirrored(eq) -> None:
    cw = solve_equilibrium(NOMINAL, radius_m=1.0, beta_rad=-1.4, direction=-1)
    params = replace(ONBOARD, planner=replace(ONBOARD.planner, direction="cw"))
    loop = ClosedLoop(equilibrium_state(cw), params, feedforward=equilibrium_feedforward(NOMINAL))
    prefill_circle(loop, (0.0, 0.0), 1.0, cw.speed_m_s, direction=-1)
    engage(loop)
    tr = loop.run(15.0, keep_outputs=True)
    assert loop.ctl.mode == Mode.DRIFT
    assert tr.outputs[-1].diagnostics.delta_ff_rad == pytest.approx(eq.delta_ff_rad)
    assert statistics.median(abs(b - 1.4) for t, b in zip(tr.t_s, tr.beta_rad, strict=True) if t >= 10.0) <= 0.01
