"""Every way a run ends sends the actuator a safe command last: a task's bug, a lost actuator link."""

from __future__ import annotations

from pathlib import Path

import pytest

from driftd.config import load
from driftd.observers import Observer, TickHook
from driftd.runtime import Daemon
from hal import registry
from hal.clock import VirtualClock, run


@pytest.fixture
def boom(monkeypatch):
    monkeypatch.syspath_prepend(str(Path(__file__).parent))
    monkeypatch.setitem(registry.DRIVERS["pose"], "boom", "boom_driver:BoomPoseSource")


def test_a_task_that_raises_stops_the_daemon_with_neutral_last(boom):
    cfg = load(None, {"telemetry": {"enabled": False}, "devices": {"pose": {"driver": "boom"}}})
    daemon = Daemon(cfg, VirtualClock(), seed=1, duration_s=10.0)
    with pytest.raises(BaseException) as exc:  # an ExceptionGroup from the TaskGroup
        run(daemon.run(), daemon.clock)
    assert "injected bug" in repr(exc.value.exceptions if hasattr(exc.value, "exceptions") else exc.value)
    history = [cmd for _, cmd in daemon.devices["actuator"].history]
    assert any(c.wheel_speed_rad_s > 0 for c in history)  # it was driving when the bug hit
    assert history[-1].is_safe and history[-1].steering_rad == 0.0
    assert daemon.clock.now_ns() - daemon.t_start_ns < 3 * 10**9  # it stopped at the bug, not at the duration


class _BadObserver(Observer):
    """A tap with a bug in each end-of-run hook it sees: a tick in the drift and the stop."""

    def on_tick(self, step, missed):
        if step.mode == "drift":
            raise RuntimeError("observer bug at a tick")

    def on_stop(self, reason):
        raise RuntimeError("observer bug at the stop")


def test_an_observer_that_raises_ends_the_run_with_neutral_last():
    cfg = load(None, {"telemetry": {"enabled": False}})
    daemon = Daemon(cfg, VirtualClock(), seed=1, duration_s=10.0, observers=[_BadObserver()])
    with pytest.raises(BaseException) as exc:
        run(daemon.run(), daemon.clock)
    assert "observer bug at the stop" in repr(exc.value)  # raised from the exit path, after the final command
    history = [cmd for _, cmd in daemon.devices["actuator"].history]
    assert any(c.wheel_speed_rad_s > 0 for c in history)  # it was driving when the bug hit
    assert history[-1].is_safe and history[-1] == daemon.last_command  # the tick before it was driving


def test_actuator_link_loss_goes_to_neutral_and_the_run_ends_safe():
    faults = {"source": "wheel", "kind": "link_loss", "start_s": 3.0, "duration_s": 1.0}
    cfg = load(None, {"telemetry": {"enabled": False}, "faults": [faults]})
    daemon = Daemon(cfg, VirtualClock(), seed=1, duration_s=6.0)
    summary = run(daemon.run(), daemon.clock)
    assert "actuator_link_lost" in summary["faults"]
    assert summary["mode_final"] in ("fault", "estop")
    history = [(t, cmd) for t, cmd in daemon.devices["actuator"].history]
    after = [cmd for t, cmd in history if t > daemon.t_start_ns + 4 * 10**9]  # once the link is back
    assert after and all(c.is_safe for c in after)  # latched: never driven again without a reset
    assert history[-1][1].is_safe


def test_losing_every_position_source_stops_the_car_within_0_3_s():
    faults = [{"source": s, "kind": "dropout", "start_s": 4.0} for s in ("zed", "d435i")]
    cfg = load(None, {"telemetry": {"enabled": False}, "faults": faults})
    daemon = Daemon(cfg, VirtualClock(), seed=2, duration_s=8.0)
    events = []
    daemon.observers.append(TickHook(lambda step: events.extend(step.output.events)))
    summary = run(daemon.run(), daemon.clock)
    assert summary["faults"][:1] == ["position_lost"]
    stop = next(e for e in events if e.reason == "position_lost")
    assert str(stop.to_mode) == "stopping"
    # the last fix was true at ~4.0 s and reached the filter a fusion horizon later; the stop begins within 0.3 s
    assert (stop.t_ns - daemon.t_start_ns) / 1e9 - 4.0 <= 0.3 + cfg.component("queue").horizon_s
    history = [cmd for _, cmd in daemon.devices["actuator"].history]
    assert history[-1].is_safe


def test_the_final_command_brakes_only_while_a_brake_is_due():
    from driftd.control.modes import Mode
    from driftd.pipeline import Pipeline

    p = Pipeline(load(None, {"telemetry": {"enabled": False}}), t0_ns=0)
    sup = p.controller.supervisor
    sup.mode = Mode.DRIFT  # as if drifting when the brake failsafe trips
    sup.trip("nonfinite_command", 5 * 10**9, "test")
    assert sup.mode == Mode.FAULT and sup.fault_reaction == "brake"
    hold_ns = int(sup.params.brake_hold_s * 1e9)
    assert p.wants_brake(5 * 10**9 + hold_ns // 2)  # inside the brake hold
    assert not p.wants_brake(5 * 10**9 + 2 * hold_ns)  # after it: neutral, as the tick does
    p.command("estop", 10**10)
    assert p.wants_brake(10**12)  # e-stop brakes for good
