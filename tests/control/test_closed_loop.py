"""The controller on TRUTH: vehicle model (hal.vehicle.model, RK4 at 200 Hz), controller at 100 Hz, radius from a
Kasa fit over 1.5 s of true positions. Targets: docs/control.md (Closed loop on truth) and issue 5."""

from __future__ import annotations

import math
import random
import statistics
from dataclasses import replace

import pytest
from drift_sim import ClosedLoop, engage, laps, prefill_circle

from driftd.control.controller import ControllerParams
from driftd.control.modes import Mode
from driftd.control.planner import PlannerParams, Reference
from hal.vehicle.equilibrium import equilibrium_state, solve_equilibrium
from hal.vehicle.model import VehicleParams, VehicleState

VEHICLE = VehicleParams()


@pytest.fixture(scope="module")
def eq():
    return solve_equilibrium(VEHICLE, radius_m=1.0, beta_rad=-1.4)


def _params(eq, **kw) -> ControllerParams:
    return ControllerParams(delta_ff_rad=eq.delta_ff_rad, omega_ff_rad_s=eq.omega_ff_rad_s, **kw)


def test_sixty_seconds_from_the_equilibrium_off_centre(eq) -> None:
    offset = (0.2, 0.0)
    loop = ClosedLoop(equilibrium_state(eq, offset_xy_m=offset), _params(eq))
    prefill_circle(loop, offset, 1.0, eq.speed_m_s)
    engage(loop)
    tr = loop.run(60.0)
    assert loop.ctl.mode == Mode.DRIFT
    idx = [i for i, t in enumerate(tr.t_s) if t >= 10.0]
    dist_err = statistics.median(abs(math.hypot(tr.x_m[i], tr.y_m[i]) - 1.0) for i in idx)
    beta_err = statistics.median(abs(tr.beta_rad[i] + 1.4) for i in idx)
    circles = laps([tr.x_m[i] for i in idx], [tr.y_m[i] for i in idx])
    print(f"median |d - r0| {dist_err:.4f} m, median |beta - beta_ref| {beta_err:.5f} rad, {circles:.2f} circles")
    assert dist_err <= 0.08
    assert beta_err <= 0.008
    assert circles >= 10.5
    # A stop from the drift brings the car to rest and re-arms.
    assert loop.ctl.command("stop", loop.now_ns).ok
    loop.run(5.0)
    assert loop.ctl.mode == Mode.ARMED
    assert math.hypot(loop.state.v_fwd_m_s, loop.state.v_right_m_s) < 0.15


def test_centre_moved_while_drifting(eq) -> None:
    loop = ClosedLoop(equilibrium_state(eq), _params(eq))
    prefill_circle(loop, (0.0, 0.0), 1.0, eq.speed_m_s)
    engage(loop)
    loop.run(5.0)
    res = loop.ctl.set_reference(loop.now_ns, Reference(centre_x_m=0.5, centre_y_m=0.0))
    assert res.ok
    tr = loop.run(36.0)
    t_cmd = tr.t_s[500]
    err = [abs(math.hypot(x - 0.5, y) - 1.0) for x, y in zip(tr.x_m[500:], tr.y_m[500:], strict=True)]
    last_bad = max((i for i, e in enumerate(err) if e >= 0.1), default=-1)
    settle_s = tr.t_s[500 + last_bad + 1] - t_cmd
    print(f"back within 0.1 m of the new circle after {settle_s:.1f} s")
    assert settle_s <= 30.0
    assert tr.t_s[-1] - t_cmd - settle_s >= 5.0  # and stayed there for more than a lap
    assert loop.ctl.mode == Mode.DRIFT


def test_clockwise_circle_is_held(eq) -> None:
    cw = solve_equilibrium(VEHICLE, radius_m=1.0, beta_rad=-1.4, direction=-1)
    params = ControllerParams(delta_ff_rad=abs(cw.delta_ff_rad), omega_ff_rad_s=cw.omega_ff_rad_s,
                              planner=PlannerParams(direction="cw"))
    loop = ClosedLoop(equilibrium_state(cw, offset_xy_m=(0.0, 0.1)), params)
    prefill_circle(loop, (0.0, 0.1), 1.0, cw.speed_m_s, direction=-1)
    engage(loop)
    tr = loop.run(20.0)
    assert loop.ctl.mode == Mode.DRIFT
    idx = [i for i, t in enumerate(tr.t_s) if t >= 10.0]
    assert statistics.median(abs(tr.beta_rad[i] - 1.4) for i in idx) <= 0.01  # mirrored sideslip +1.4
    assert statistics.median(abs(math.hypot(tr.x_m[i], tr.y_m[i]) - 1.0) for i in idx) <= 0.1
    assert laps([tr.x_m[i] for i in idx], [tr.y_m[i] for i in idx]) < -1.5  # clockwise


def _entry_run(seed: int, eq, duration_s: float = 15.0) -> tuple[bool, str]:
    rng = random.Random(seed)
    # Perturbed start (pose) and perturbed world: floor friction +/-5 %, feed-forward errors.
    state = VehicleState(x_m=1.0 + rng.uniform(-0.1, 0.1), y_m=rng.uniform(-0.1, 0.1),
                         psi_rad=math.pi / 2 + rng.uniform(-0.1, 0.1))
    vehicle = replace(VEHICLE, tyre_d=VEHICLE.tyre_d * (1.0 + rng.uniform(-0.05, 0.05)))
    params = ControllerParams(delta_ff_rad=eq.delta_ff_rad + rng.uniform(-0.02, 0.02),
                              omega_ff_rad_s=eq.omega_ff_rad_s * (1.0 + rng.uniform(-0.05, 0.05)))
    loop = ClosedLoop(state, params, vehicle=vehicle)
    ctl = loop.ctl
    ctl.tick(loop.estimate(), loop.now_ns)
    assert ctl.command("arm", loop.now_ns).ok
    res = ctl.command("start", loop.now_ns)
    assert res.ok and res.mode == Mode.ENTRY
    loop.run(duration_s)
    # Drift is only entered through entry_done and never re-entered without a command: ending in drift means the
    # hand-over happened and no failsafe (spin-out, geofence ...) fired after it.
    return ctl.mode == Mode.DRIFT, f"seed {seed}: {ctl.mode} ({ctl.supervisor.reason})"


def test_entry_from_rest_reaches_drift(eq) -> None:
    results = [_entry_run(seed, eq) for seed in range(5)]
    print("; ".join(r[1] for r in results))
    assert sum(ok for ok, _ in results) >= 4


def test_handover_without_steering_integral_leaves_no_offset(eq) -> None:
    # sim.toml's onboard steering loop has ki = 0: a hand-over integral would never decay (measured on the onboard
    # pipeline: a -0.27 rad steering offset for good, the drift lost within 2 s), so it must start at 0.
    steering = replace(_params(eq).steering, ki=0.0)
    loop = ClosedLoop(VehicleState(x_m=1.0, y_m=0.0, psi_rad=math.pi / 2), _params(eq, steering=steering))
    ctl = loop.ctl
    ctl.tick(loop.estimate(), loop.now_ns)
    assert ctl.command("arm", loop.now_ns).ok and ctl.command("start", loop.now_ns).mode == Mode.ENTRY
    seen: list[float] = []

    def on_tick(lp, est) -> None:
        if lp.ctl.mode == Mode.DRIFT and not seen:
            seen.append(lp.ctl.steering.integral)

    loop.run(6.0, on_tick=on_tick)
    assert seen == [0.0], seen  # handed over, and with no integral preset
