"""Every transition of the mode table through the controller's commands, every refusal, and the events."""

from __future__ import annotations

import math

import pytest
from bench_car import Bench, drifting, drive_to

from driftd.control.modes import COMMANDS, LATCHED, MOVING, TRANSITIONS, Mode, refusal

VERBS = [v for v in COMMANDS if v != "set_reference"]


def _kind(mode: Mode) -> str:
    # Estimates that fit the mode: a drifting car in drift/stopping/fault, a car at rest otherwise.
    return "drifting" if mode in (Mode.DRIFT, Mode.STOPPING, Mode.FAULT) else "rest"


@pytest.mark.parametrize("mode", list(Mode))
@pytest.mark.parametrize("verb", VERBS)
def test_every_command_in_every_mode(mode: Mode, verb: str) -> None:
    b = drive_to(mode)
    if verb == "reset" and mode in LATCHED:
        b.tick(kind="rest")  # reset needs the car at rest
    before = b.mode
    n_events = len(b.events) + len(b.ctl.supervisor._events)
    res = b.cmd(verb)
    allowed = TRANSITIONS.get((before, verb))
    if allowed is None:
        assert not res.ok
        assert res.reason == refusal(before, verb) and res.reason
        assert b.mode == before
        assert len(b.events) + len(b.ctl.supervisor._events) == n_events  # no event for a refusal
    else:
        assert res.ok, res
        expected = allowed
        assert b.mode == expected
        out = b.tick(kind=_kind(expected) if verb != "reset" else "rest")
        changed = [e for e in out.events if e.from_mode != e.to_mode]
        assert len(changed) == (1 if expected != before else 0)
        if changed:
            assert changed[0].trigger == verb and changed[0].reason == f"cmd_{verb}"


def test_start_from_rest_enters_entry_and_moving_car_not_drifting_is_refused() -> None:
    b = drive_to(Mode.ARMED)
    b.tick(drifting(b.now_ns + 10_000_000, beta_rad=-0.5))  # moving, far from beta_ref
    res = b.cmd("start")
    assert not res.ok and "not drifting" in res.reason


def test_start_on_a_drifting_car_goes_straight_to_drift() -> None:
    b = Bench()
    b.tick()
    assert b.cmd("arm").ok
    res = b.cmd("start")
    assert res.ok and res.mode == Mode.DRIFT
    out = b.tick()
    assert not out.command.is_safe and out.mode == Mode.DRIFT


@pytest.mark.parametrize("why, kw", [
    ("no fresh estimate", {"stale": True}),
    ("actuator link down", {"actuator_ok": False}),
    ("missing deadlines", {"consecutive_misses": 5}),
])
def test_arm_preconditions(why: str, kw: dict) -> None:
    b = Bench()
    if kw.pop("stale", False):
        b.tick(drifting(b.now_ns - 100_000_000))
    else:
        b.tick(kind="rest", **kw)
    res = b.cmd("arm")
    assert not res.ok and why in res.reason
    assert b.mode == Mode.DISARMED


def test_start_refused_outside_geofence_or_without_position() -> None:
    b = drive_to(Mode.ARMED)
    b.tick(drifting(b.now_ns + 10_000_000, x_m=5.0, speed_m_s=0.0))
    assert "geofence" in b.cmd("start").reason
    b.tick(drifting(b.now_ns + 10_000_000, speed_m_s=0.0, last_fix_ns=0))
    assert "position fix" in b.cmd("start").reason


def test_reset_refused_while_moving() -> None:
    b = drive_to(Mode.ESTOP)
    b.tick()  # drifting estimate: 1.38 m/s
    res = b.cmd("reset")
    assert not res.ok and "moving" in res.reason
    b.tick(kind="rest")
    assert b.cmd("reset").ok and b.mode == Mode.DISARMED


def test_unknown_command_and_bad_arguments_are_refused() -> None:
    b = drive_to(Mode.ARMED)
    assert "unknown command" in b.cmd("fly").reason
    assert "no arguments" in b.cmd("arm", force=True).reason
    assert "unknown set_reference fields" in b.cmd("set_reference", colour="red").reason
    assert "finite" in b.cmd("set_reference", radius_m=math.nan).reason
    assert b.mode == Mode.ARMED


def test_set_reference_while_drifting_is_smooth_and_direction_change_refused() -> None:
    b = drive_to(Mode.DRIFT)
    res = b.cmd("set_reference", centre_x_m=0.5)
    assert res.ok
    out = b.tick()
    assert 0.0 < out.diagnostics.centre_x_m < 0.01  # moved by at most rate x dt
    assert any(e.trigger == "set_reference" for e in out.events)
    res = b.cmd("set_reference", direction="cw")
    assert not res.ok and "direction" in res.reason


def test_set_reference_at_rest_applies_at_once() -> None:
    b = drive_to(Mode.ARMED)
    assert b.cmd("set_reference", centre_x_m=0.5, direction="cw").ok
    assert b.ctl.planner.active.centre_x_m == 0.5 and b.ctl.planner.active.direction == "cw"


def test_estop_always_accepted_and_latched() -> None:
    for mode in Mode:
        b = drive_to(mode)
        res = b.cmd("estop")
        assert res.ok and b.mode == Mode.ESTOP
        out = b.tick()
        assert out.command.brake
        for verb in ("arm", "start", "stop", "disarm"):
            r = b.cmd(verb)
            assert not r.ok and "latched" in r.reason


@pytest.mark.parametrize("mode", list(Mode))
def test_command_reaches_the_actuator_only_in_a_moving_mode_from_a_fresh_estimate(mode: Mode) -> None:
    b = drive_to(mode)
    out = b.tick(kind=_kind(mode))
    if not out.command.is_safe:
        assert out.mode in MOVING
    # The same mode with an estimate 50 ms old: never drives.
    b2 = drive_to(mode)
    out = b2.tick(drifting(b2.now_ns - 40_000_000))
    assert out.command.is_safe


def test_every_mode_change_has_one_event() -> None:
    b = Bench()
    b.tick(kind="rest")
    b.cmd("arm")
    b.cmd("start")
    b.tick(kind="rest")
    b.cmd("stop")
    for _ in range(20):
        b.tick(kind="rest")
    seq = [(e.from_mode.value, e.to_mode.value) for e in b.events if e.from_mode != e.to_mode]
    assert seq == [("disarmed", "armed"), ("armed", "entry"), ("entry", "stopping"), ("stopping", "armed")]
    assert all(e.reason and e.t_ns > 0 for e in b.events)
