"""Each failsafe injected on data: the reaction, its latency in ticks, the debounce, the latch."""

from __future__ import annotations

import itertools
import math
from dataclasses import replace

import pytest
from bench_car import PERIOD_NS, at_rest, drifting, drive_to

from driftd.control.controller import ControllerParams
from driftd.control.modes import Mode
from driftd.control.supervisor import FAILSAFES, SupervisorParams

MS = 1_000_000


def _first(outs, pred) -> int:
    return next(i for i, o in enumerate(outs) if pred(o))


def test_stale_estimate_neutral_on_the_first_stale_tick() -> None:
    b = drive_to(Mode.DRIFT)
    last = drifting(b.now_ns)  # the estimator stops here
    outs = [b.tick(last) for _ in range(6)]
    ages = [(o.t_ns - last.t_ns) / 1e9 for o in outs]
    first_stale = next(i for i, a in enumerate(ages) if a > 0.03)
    trip = _first(outs, lambda o: o.command.is_safe)
    assert trip == first_stale  # 0 ticks after the age crosses the threshold
    assert trip + 1 <= 4  # <= 4 ticks after the last estimate (30 ms / 10 ms + 1)
    o = outs[trip]
    assert o.mode == Mode.FAULT and o.reason == "stale_estimate" and not o.command.brake
    assert o.command.wheel_speed_rad_s == 0.0 and o.command.steering_rad == 0.0
    assert all(not x.command.is_safe for x in outs[:trip])
    # Latched: fresh estimates do not bring the drive back.
    assert b.tick().command.is_safe and b.mode == Mode.FAULT


@pytest.mark.parametrize("bad", [
    {"est": None},
    {"valid": False},
    {"future_ms": 20},
])
def test_missing_invalid_or_future_estimate_is_stale(bad: dict) -> None:
    b = drive_to(Mode.DRIFT)
    t = b.now_ns + PERIOD_NS
    if "est" in bad:
        est = None
    elif "valid" in bad:
        est = drifting(t, valid=False)
    else:
        est = drifting(t + bad["future_ms"] * MS)
    out = b.tick(est) if est is not None else b.ctl.tick(None, t)
    assert out.command.is_safe and out.mode == Mode.FAULT and out.reason == "stale_estimate"


def test_position_lost_starts_a_controlled_stop_within_0_3_s() -> None:
    b = drive_to(Mode.DRIFT)
    last_fix = b.now_ns
    outs = [b.tick(drifting(b.now_ns + PERIOD_NS, last_fix_ns=last_fix)) for _ in range(40)]
    i = _first(outs, lambda o: o.mode == Mode.STOPPING)
    t_trip = (outs[i].t_ns - last_fix) / 1e9
    assert 0.2 < t_trip <= 0.3
    assert outs[i].reason == "position_lost"
    # The stop: wheel speed ramps down (never up), steering moves towards centre, then neutral and fault.
    wheels = [o.command.wheel_speed_rad_s for o in outs[i:]]
    assert all(w1 <= w0 for w0, w1 in itertools.pairwise(wheels))
    assert wheels[0] > 0.0
    rest = [b.tick(at_rest(b.now_ns + PERIOD_NS, last_fix_ns=last_fix)) for _ in range(150)]
    assert rest[-1].mode == Mode.FAULT and rest[-1].command.is_safe
    assert b.ctl.supervisor.fault_reason == "position_lost"
    assert b.cmd("reset").ok and b.mode == Mode.DISARMED


def test_position_uncertain_debounced_then_a_controlled_stop() -> None:
    b = drive_to(Mode.DRIFT)
    sure = [b.tick(drifting(b.now_ns + PERIOD_NS, pos_var_m2=0.29**2)) for _ in range(100)]
    assert all(o.mode == Mode.DRIFT for o in sure)  # fixes every tick, std under the bound: drive on
    t0 = b.now_ns
    outs = [b.tick(drifting(b.now_ns + PERIOD_NS, pos_var_m2=0.31**2)) for _ in range(80)]
    i = _first(outs, lambda o: o.mode == Mode.STOPPING)
    assert outs[i].reason == "position_uncertain"
    assert 0.5 <= (outs[i].t_ns - t0) / 1e9 <= 0.52  # the 0.5 s debounce, then the next tick
    assert all(o.command.wheel_speed_rad_s <= outs[i].command.wheel_speed_rad_s for o in outs[i:])


def test_spin_out_debounced_then_brake_then_neutral() -> None:
    p = ControllerParams(supervisor=SupervisorParams(spin_debounce_s=0.3, brake_hold_s=0.5))
    b = drive_to(Mode.DRIFT, p)
    # A 0.2 s excursion of the sideslip error does not trip (debounce) ...
    for _ in range(20):
        assert b.tick(drifting(b.now_ns + PERIOD_NS, beta_rad=-2.3)).mode == Mode.DRIFT
    b.tick()
    # ... one that lasts does, 0.3 s after it began (30 ticks: the onset tick plus 30 periods).
    outs = [b.tick(drifting(b.now_ns + PERIOD_NS, beta_rad=-2.3)) for _ in range(40)]
    i = _first(outs, lambda o: o.mode == Mode.FAULT)
    assert i == 30
    assert outs[i].reason == "spin_out" and outs[i].command.brake
    assert "beta error" in outs[i].events[0].detail
    holds = [b.tick(kind="rest") for _ in range(60)]
    braking = sum(o.command.brake for o in outs[i:] + holds)
    assert 49 <= braking <= 51  # brake_hold_s 0.5 at 100 Hz
    assert not holds[-1].command.brake and holds[-1].command.is_safe


def test_yaw_rate_spin_out() -> None:
    b = drive_to(Mode.DRIFT)
    outs = [b.tick(drifting(b.now_ns + PERIOD_NS, yaw_rate_rad_s=12.0)) for _ in range(40)]
    assert outs[-1].mode == Mode.FAULT and outs[-1].reason == "spin_out"


def test_geofence_stops() -> None:
    b = drive_to(Mode.DRIFT)
    outs = [b.tick(drifting(b.now_ns + PERIOD_NS, x_m=3.5)) for _ in range(10)]
    i = _first(outs, lambda o: o.mode == Mode.STOPPING)
    assert i == 5  # 0.05 s debounce
    assert outs[i].reason == "geofence"


def test_deadline_misses() -> None:
    b = drive_to(Mode.DRIFT)
    assert b.tick(consecutive_misses=2).mode == Mode.DRIFT
    out = b.tick(consecutive_misses=3)
    assert out.mode == Mode.STOPPING and out.reason == "deadline_misses"
    assert not out.command.is_safe  # the controlled stop itself still drives the ramp


def test_actuator_link_lost_debounced() -> None:
    b = drive_to(Mode.DRIFT)
    assert b.tick(actuator_ok=False).mode == Mode.DRIFT  # one tick: a blip
    b.tick()
    outs = [b.tick(actuator_ok=False) for _ in range(6)]
    i = _first(outs, lambda o: o.mode == Mode.FAULT)
    assert i == 3  # 0.03 s debounce
    assert outs[i].reason == "actuator_link_lost" and outs[i].command.is_safe and not outs[i].command.brake


@pytest.mark.parametrize("field", ["beta_rad", "x_m", "yaw_rate_rad_s", "radius_m"])
def test_nonfinite_estimate_brakes_at_once(field: str) -> None:
    b = drive_to(Mode.DRIFT)
    out = b.tick(drifting(b.now_ns + PERIOD_NS, **{field: math.nan}))
    assert out.mode == Mode.FAULT and out.reason == "nonfinite_estimate" and out.command.brake
    assert field in out.events[0].detail


def test_nonfinite_command_brakes_at_once() -> None:
    b = drive_to(Mode.DRIFT)

    class NanPid:
        integral = 0.0
        terms = type("T", (), {"p": 0.0, "i": 0.0, "d": 0.0})()

        def update(self, *a, **k):
            return math.nan

        def reset(self, *a, **k):
            pass

    b.ctl.steering = NanPid()
    out = b.tick()
    assert out.mode == Mode.FAULT and out.reason == "nonfinite_command" and out.command.brake
    assert math.isfinite(out.command.steering_rad)


def test_failsafes_not_watched_while_disarmed() -> None:
    b = drive_to(Mode.DISARMED)
    for kw in ({"actuator_ok": False}, {"consecutive_misses": 10}):
        for _ in range(10):
            b.tick(kind="rest", **kw)
    b.tick(drifting(b.now_ns, beta_rad=math.nan))
    assert b.mode == Mode.DISARMED


def test_entry_over_rotation_is_a_spin_out() -> None:
    b = drive_to(Mode.ENTRY)
    outs = [b.tick(drifting(b.now_ns + PERIOD_NS, beta_rad=-2.3)) for _ in range(40)]
    assert outs[-1].mode == Mode.FAULT and outs[-1].reason == "spin_out"
    assert "over-rotated" in next(e.detail for o in outs for e in o.events)


def test_entry_timeout_stops_and_rearms() -> None:
    p = ControllerParams()
    p = replace(p, entry=replace(p.entry, timeout_s=0.5))
    b = drive_to(Mode.ENTRY, p)
    outs = [b.tick(kind="rest") for _ in range(200)]
    assert any(o.mode == Mode.STOPPING and o.reason == "entry_failed" for o in outs)
    assert outs[-1].mode == Mode.ARMED


def test_every_failsafe_has_a_documented_reaction() -> None:
    assert {f.reaction for f in FAILSAFES.values()} <= {"neutral", "stop", "brake"}
    assert set(FAILSAFES) == {"nonfinite_estimate", "nonfinite_command", "stale_estimate", "actuator_link_lost",
                              "position_lost", "position_uncertain", "deadline_misses", "spin_out", "geofence"}
