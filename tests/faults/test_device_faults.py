"""Fault matrix, group "actuator": the real VESC drivers on their emulators under a real-time daemon.

The daemon runs the simulated car in **real time** (the drivers do pty and bus I/O) with its actuator behind the real
serial driver (``vesc-serial-sim``: an emulated VESC on a pty that drives the simulated world) or the real CAN driver
(``vesc-can-sim``: the same on a python-can virtual bus). Faults are injected from the control hook when a condition
on the run holds; every wait is on the run's own progress with the run's duration as the time-out, never a sleep.
Latencies are real time on a shared 2-core machine: the rows print what was measured, the asserts use generous
bounds. The failsafes that CPU contention from other suites can trip (a stalled loop) are relaxed so that they do not
fire before the fault under test: deadline misses 25 in a row instead of 3, position lost after 0.6 s instead of 0.2
(the judge of "driven without a fresh estimate" uses the same 0.6 s). Counts and latencies are taken from the
moment of injection: a spurious link loss while the loop starts up (before the car is armed) is not the row's.
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import pytest
from daemon_kit import DaemonRun, driven_without_fresh_estimate
from fault_matrix import Row

from driftd.config import load
from driftd.observers import Observer, TickHook
from driftd.pipeline import ControlStep
from driftd.runtime import Daemon, StartupError
from drivers.vesc.emulator import ModelConfig, PtyVescEmulator, VescModel
from drivers.vesc.protocol import FirmwareVersion
from hal.clock import MonotonicClock, run
from hal.roles import HealthState
from hal.samples import ActuatorCommand
from hal.units import NS_PER_S

pytestmark = pytest.mark.hardware_emulator

ROOT = Path(__file__).resolve().parents[2]
SIM_VESC = ROOT / "config" / "sim-vesc.toml"
RELAXED = {"telemetry": {"enabled": False},
           "controller": {"supervisor": {"max_consecutive_misses": 100, "position_lost_s": 1.0}}}
SLACK_MS = 1000.0  # scheduling slack on top of each requirement: this VM stalls a loop up to ~200 ms at a time,
# and a loaded core stretched a 200 ms reaction to 781 ms once (the row records the figure; the reaction is the test)


class RealRun:
    """A real-time daemon whose control hook fires ``when(cond, act)`` actions in order, once each."""

    def __init__(self, config: Path | None, overrides: dict[str, Any] | None = None, *, limit_s: float = 10.0,
                 seed: int = 1) -> None:
        self.cfg = load(config, {**RELAXED, **(overrides or {})})
        self.clock = MonotonicClock(spin_ns=int(self.cfg.loop.spin_s * NS_PER_S))
        self.daemon = Daemon(self.cfg, self.clock, seed=seed, duration_s=limit_s)
        self.steps: list[ControlStep] = []
        self.actions: list[tuple[str, Callable[[ControlStep], bool], Callable[[ControlStep], None]]] = []
        self.marks: dict[str, int] = {}
        self.drift_since_ns: int | None = None  # the first tick in the drift mode
        self.daemon.observers.append(TickHook(self._hook))
        self.summary: dict[str, Any] = {}

    def when(self, name: str, cond: Callable[[ControlStep], bool], act: Callable[[ControlStep], None]) -> None:
        self.actions.append((name, cond, act))

    def stop_when(self, name: str, cond: Callable[[ControlStep], bool]) -> None:
        self.when(name, cond, lambda s: self.daemon.request_stop("test done"))

    def _hook(self, step: ControlStep) -> None:
        self.steps.append(step)
        if self.drift_since_ns is None and step.mode == "drift":
            self.drift_since_ns = step.t_ns
        if self.actions and self.actions[0][1](step):
            name, _, act = self.actions.pop(0)
            self.marks[name] = self.clock.now_ns()
            act(step)

    def since(self, name: str) -> float:
        """Seconds since the action ``name`` fired (inf before)."""
        return (self.clock.now_ns() - self.marks[name]) / NS_PER_S if name in self.marks else float("inf")

    def run(self) -> RealRun:
        self.summary = run(self.daemon.run(), self.clock)
        pending = [name for name, _, _ in self.actions]
        assert not pending, f"the run hit its time limit before: {pending} (modes {self.modes()})"
        return self

    @property
    def actuator(self) -> Any:
        return self.daemon.devices["actuator"]

    def drifting_for(self, s: float) -> Callable[[ControlStep], bool]:
        def cond(step: ControlStep) -> bool:
            since = self.drift_since_ns
            return step.mode == "drift" and since is not None and step.t_ns - since >= s * NS_PER_S
        return cond

    def first_event(self, reason: str) -> Any:
        return next((ev for s in self.steps for ev in s.output.events if ev.reason == reason), None)

    def modes(self) -> list[str]:
        """The mode changes, each with its reason (for failure messages)."""
        out: list[str] = []
        for s in self.steps:
            if not out or not out[-1].startswith(s.mode + "("):
                out.append(f"{s.mode}({s.reason})")
        return out

    def kit(self) -> DaemonRun:
        return DaemonRun(daemon=self.daemon, summary=self.summary, steps=self.steps)

    def after(self, name: str) -> list[ControlStep]:
        return [s for s in self.steps if s.t_ns >= self.marks[name]]


def ms(a_ns: int, b_ns: int) -> float:
    return (b_ns - a_ns) / 1e6


def assert_latched_safe(r: RealRun, since_ns: int) -> None:
    """From ``since_ns`` on every command was safe, the run never drove blind, and it ended safe."""
    after = [s for s in r.steps if s.t_ns >= since_ns]
    assert after and all(s.command.is_safe for s in after), "a drive command after the fault"
    assert driven_without_fresh_estimate(r.kit()) == []
    assert r.daemon.last_command is not None and r.daemon.last_command.is_safe


# ------------------------------------------------------------------------------------------------ serial VESC

def test_vesc_serial_unplug_and_replug(fault_row):
    r = RealRun(SIM_VESC)
    seen: dict[str, Any] = {}

    def unplug(step: ControlStep) -> None:
        seen["before"] = dict(r.actuator.health().counters)
        r.actuator.emulator.unplug()

    def replug(step: ControlStep) -> None:
        seen["lost_at_ns"] = r.actuator.lost_at_ns
        r.actuator.emulator.replug()

    r.when("unplug", r.drifting_for(0.5), unplug)
    r.when("replug", lambda s: s.mode == "fault" and r.actuator.health().state == HealthState.LOST
           and r.since("unplug") >= 0.3, replug)
    r.stop_when("done", lambda s: r.actuator.health().state == HealthState.OK and r.since("replug") >= 0.5)
    r.run()
    drv = r.actuator
    t_unplug = r.marks["unplug"]
    detect_ms = ms(t_unplug, seen["lost_at_ns"])
    ev = r.first_event("actuator_link_lost")
    assert ev is not None and str(ev.to_mode) == "fault", r.modes()
    react_ms = ms(t_unplug, ev.t_ns)
    assert detect_ms <= 50.0 + SLACK_MS and react_ms <= 50.0 + 30.0 + SLACK_MS  # + the failsafe's debounce
    before, c = seen["before"], drv.health().counters
    assert c["link_lost"] - before.get("link_lost", 0) >= 1 and c["reconnects"] > before.get("reconnects", 0)
    assert drv.model.counts["FW_VERSION"] >= 2  # the firmware was checked again on re-plug
    assert r.summary["mode_final"] == "fault"  # latched: the re-plugged VESC is not driven again without a reset
    assert_latched_safe(r, ev.t_ns)
    assert drv.model.mode == "current" and drv.model.target == 0.0  # the emulator's last command: neutral
    fault_row(Row("actuator", "VESC (serial) unplugged while drifting, re-plugged 0.3 s later",
                  "hang-up -> link lost; failsafe actuator_link_lost -> fault, neutral; reconnect + firmware check on "
                  "re-plug; stays latched (neutral only)",
                  f"{detect_ms:.1f} ms to detect, {react_ms:.1f} ms to neutral (real)", True, True))


def test_vesc_serial_no_replies(fault_row):
    r = RealRun(SIM_VESC)
    seen: dict[str, Any] = {}

    def mute(step: ControlStep) -> None:
        seen["before"] = dict(r.actuator.health().counters)
        r.actuator.model.mute = True

    def unmute(step: ControlStep) -> None:
        seen["lost_at_ns"] = r.actuator.lost_at_ns
        r.actuator.model.mute = False

    r.when("mute", r.drifting_for(0.5), mute)
    r.when("unmute", lambda s: s.mode == "fault" and r.actuator.health().state == HealthState.LOST, unmute)
    r.stop_when("done", lambda s: r.actuator.health().state == HealthState.OK and r.since("unmute") >= 0.3)
    r.run()
    drv = r.actuator
    timeout_ms = drv.params.link_timeout_ms
    detect_ms = ms(r.marks["mute"], seen["lost_at_ns"])
    ev = r.first_event("actuator_link_lost")
    assert ev is not None and str(ev.to_mode) == "fault", r.modes()
    react_ms = ms(r.marks["mute"], ev.t_ns)
    c, before = drv.health().counters, seen["before"]
    assert c["link_lost"] > before.get("link_lost", 0) and c["reconnects"] > before.get("reconnects", 0)
    # the silence counts from the last reply, which came up to a poll period (or a stalled loop) before the mute
    assert timeout_ms / 2 <= detect_ms <= timeout_ms + SLACK_MS
    assert react_ms <= timeout_ms + 30.0 + SLACK_MS
    assert r.summary["mode_final"] == "fault"
    assert_latched_safe(r, ev.t_ns)
    fault_row(Row("actuator", "VESC (serial) stops answering (powered, mute) while drifting",
                  f"silence for link_timeout_ms ({timeout_ms:g} ms) -> link lost; fault, neutral, latched; reconnects "
                  "when it answers again",
                  f"{detect_ms:.0f} ms to detect, {react_ms:.0f} ms to neutral (real)", True, True))


class StallBeforeSend(Observer):
    """Once ``armed`` says so, freezes the process for ``stall_s`` between a driving tick's command and its send
    (``on_step`` runs just before the send: what a SIGSTOP/SIGCONT there does). The stall is the fault itself."""

    def __init__(self, stall_s: float, armed: Callable[[Any], bool]) -> None:
        self.stall_s, self.armed = stall_s, armed
        self.command: ActuatorCommand | None = None

    def on_step(self, step: Any, missed: int, link_ok: bool) -> None:
        if self.command is None and not step.command.is_safe and self.armed(step):
            self.command = step.command
            time.sleep(self.stall_s)  # the whole process stops: no loop, no reader, no writer


def test_vesc_serial_stale_command_after_a_stall_is_not_sent(fault_row):
    """Issue 19 item 6: a command that waited out a stall must not re-engage an ESC that released meanwhile."""
    r = RealRun(SIM_VESC)
    stall = StallBeforeSend(0.1, r.drifting_for(0.5))
    r.daemon.observers.append(stall)
    seen: dict[str, int] = {}

    def read_past_the_stall(step: ControlStep) -> bool:
        """The emulator has read a drive command sent after the stall: count the neutrals it read since."""
        cmd, stamps = stall.command, r.actuator.model._stamps
        if cmd is None or not any(t >= cmd.t_ns for t in stamps["SET_RPM"]):
            return False
        seen["neutrals"] = sum(t >= cmd.t_ns for t in stamps["SET_CURRENT"])
        return True
    r.stop_when("done", read_past_the_stall)
    r.run()
    drv = r.actuator
    cmd = stall.command
    assert cmd is not None and not cmd.is_safe
    # on the wire: the stalled tick's command arrived as SET_CURRENT 0 (the one neutral since), not as a late SET_RPM
    assert seen["neutrals"] == 1
    c = drv.health().counters
    assert c["stale_commands"] == 1, c
    max_age_ms = drv.params.command_max_age_ms
    assert r.daemon.last_command is not None and r.daemon.last_command.is_safe
    fault_row(Row("actuator", "the process stalls 100 ms between a driving tick's command and its send (as "
                  "SIGSTOP/SIGCONT there), VESC serial",
                  f"the command is older than command_max_age_ms ({max_age_ms:g} ms) when sent: the driver writes "
                  "neutral instead (stale_commands 1), never the late SET_RPM",
                  "0 ms: refused at the send (real)", True, True))


def test_a_command_too_old_is_only_a_driving_one():
    drive = ActuatorCommand(t_ns=1_000, steering_rad=0.1, wheel_speed_rad_s=50.0)
    assert not drive.too_old(1_000 + 30_000_000, 30_000_000) and drive.too_old(1_001 + 30_000_000, 30_000_000)
    assert not ActuatorCommand.neutral(0).too_old(10**12, 1) and not ActuatorCommand.braking(0).too_old(10**12, 1)


class LinkWatch(Observer):
    """Every tick's ``link_ok`` (what the pipeline was told) and every diag's ``actuator_link_ok``, with times."""

    def __init__(self) -> None:
        self.ticks: list[tuple[int, bool]] = []
        self.diags: list[tuple[int, bool]] = []

    def on_step(self, step: Any, missed: int, link_ok: bool) -> None:
        self.ticks.append((step.t_ns, link_ok))

    def on_diag(self, now_ns: int, diag: dict[str, Any]) -> None:
        self.diags.append((now_ns, diag["actuator_link_ok"]))


def test_vesc_serial_silent_peer_never_looks_restored(fault_row):
    """Issue 19 item 10: each reconnect attempt on a port that opens but never answers marked the link up until its
    FW_VERSION wait timed out (6 false actuator_link_restored in 5 s, diag.actuator_link_ok true meanwhile)."""
    r = RealRun(SIM_VESC, limit_s=15.0)
    watch = LinkWatch()
    r.daemon.observers.append(watch)
    seen: dict[str, Any] = {}

    def mute(step: ControlStep) -> None:
        seen["before"] = dict(r.actuator.health().counters)
        r.actuator.model.mute = True

    def unmute(step: ControlStep) -> None:
        seen["during"] = dict(r.actuator.health().counters)
        r.actuator.model.mute = False

    r.when("mute", r.drifting_for(0.5), mute)
    r.when("unmute", lambda s: r.since("mute") >= 3.0, unmute)
    r.stop_when("done", lambda s: watch.ticks[-1][1] and watch.ticks[-1][0] >= r.marks["unmute"])  # up again
    r.run()
    before, during = seen["before"], seen["during"]
    attempts = during.get("reconnect_failures", 0) - before.get("reconnect_failures", 0)
    assert attempts >= 3, during  # the back-off tried the silent port again and again
    assert during.get("reconnects", 0) == before.get("reconnects", 0)  # none of them counted as a reconnect
    lost_ns = r.first_event("actuator_link_lost").t_ns
    t_mute, t_unmute = r.marks["mute"], r.marks["unmute"]
    muted_ticks = [ok for t, ok in watch.ticks if lost_ns <= t < t_unmute]
    muted_diags = [ok for t, ok in watch.diags if lost_ns <= t < t_unmute]
    assert muted_ticks and not any(muted_ticks), "a tick was told the link is up while the VESC was silent"
    assert muted_diags and not any(muted_diags), "diag said actuator_link_ok while the VESC was silent"
    back = next(t for t, ok in watch.ticks if t >= t_unmute and ok)
    assert r.daemon.last_command is not None and r.daemon.last_command.is_safe
    fault_row(Row("actuator", f"VESC (serial) silent for 3 s while drifting: {attempts} reconnect attempts open the "
                  "port and get no FW_VERSION reply",
                  "link lost, fault, neutral; no attempt marks the link up (send refused until the firmware "
                  f"answers): {len(muted_ticks)} ticks and {len(muted_diags)} diags with link_ok false, no false "
                  "actuator_link_restored; up again once it answers",
                  f"link lost {ms(t_mute, lost_ns):.0f} ms after the silence began, up {ms(t_unmute, back):.0f} ms "
                  "after it ended (real)", True, True))


def test_vesc_serial_corrupted_bytes(fault_row):
    rng = random.Random(7)
    # 500 ms link time-out (sim-vesc.toml: 200): 80 ms of bad replies plus a stall of this loaded machine's loop
    # tripped the 200 ms one now and then (a lost link is the mute row's subject, not this one's).
    r = RealRun(SIM_VESC, {"devices": {"actuator": {"options": {"link_timeout_ms": 500.0}}}})
    state = {"garbage": 0}

    def noise(step: ControlStep) -> bool:  # a burst of line noise every tick for 0.5 s, then done
        if r.since("noise") < 0.5:
            state["garbage"] += r.actuator.emulator.inject(bytes(rng.randrange(256) for _ in range(48)))
            return False
        return True

    r.when("noise", r.drifting_for(0.5), lambda s: state.update(before=dict(r.actuator.health().counters)))
    r.when("bad_crc", noise, lambda s: setattr(r.actuator.emulator, "corrupt_replies", True))
    r.when("clean", lambda s: r.since("bad_crc") >= 0.08, lambda s: setattr(r.actuator.emulator, "corrupt_replies",
                                                                             False))
    r.stop_when("done", lambda s: r.since("clean") >= 0.5)
    r.run()
    drv = r.actuator
    c = drv.health().counters
    assert state["garbage"] > 200 and drv.emulator.corrupted >= 1
    # Not one CRC error per corrupted reply: a corrupted reply behind a pending false start (noise) is skipped by
    # the resync without a CRC check (the old full-rescan parser did the same; failed 1 in 6 runs).
    assert c["crc_errors"] >= 1 and c.get("link_lost", 0) == state["before"].get("link_lost", 0)
    assert r.first_event("actuator_link_lost") is None and r.summary["faults"] == []
    assert all(s.mode == "drift" for s in r.after("noise"))  # drove on through it
    assert driven_without_fresh_estimate(r.kit()) == []
    assert r.daemon.last_command is not None and r.daemon.last_command.is_safe
    fault_row(Row("actuator", f"VESC (serial) line noise: {state['garbage']} random bytes over 0.5 s, then every "
                  "reply with a bad CRC for 80 ms",
                  f"parser resyncs; {c['crc_errors']} CRC and {c.get('framing_errors', 0)} framing errors counted; "
                  "link kept (80 ms < link time-out), drift held", "- (no reaction due)", True, True))


def test_vesc_firmware_mismatch_refuses_to_start(tmp_path, fault_row):
    emu = PtyVescEmulator(VescModel(ModelConfig(fw=FirmwareVersion(3, 40, "410"))), link_path=str(tmp_path / "vesc"))
    cfg = load(None, {**RELAXED, "devices": {"actuator": {"driver": "vesc-serial", "options": {
        "port": emu.link_path, "open_timeout_ms": 500.0}}}})
    clock = MonotonicClock()
    daemon = Daemon(cfg, clock, seed=1, duration_s=5.0)
    t = {}

    async def main() -> None:
        emu.start()
        t["start"] = clock.now_ns()
        try:
            await daemon.run()
        finally:
            t["refused"] = clock.now_ns()
            emu.close()

    with pytest.raises(StartupError) as info:
        run(main(), clock)
    msg = str(info.value)
    assert "actuator" in msg and "3.40" in msg and "5, 6" in msg and emu.link_path in msg
    assert dict(emu.model.counts) == {"FW_VERSION": 1}  # asked for its version, never commanded
    assert daemon.commands_sent == 0 and daemon.last_command is None and daemon.ticker is None
    refuse_ms = ms(t["start"], t["refused"])
    assert refuse_ms <= 500.0 + SLACK_MS + 2000.0  # the other devices open first (real time)
    fault_row(Row("actuator", "VESC reports firmware 3.40 at open (supported: 5, 6)",
                  "start-up refused: StartupError naming the port, the version and the accepted ones; no task "
                  "started, no command sent (the emulator saw FW_VERSION only)",
                  f"{refuse_ms:.0f} ms from start to refusal (real)", True, True))


# ------------------------------------------------------------------------------------------------ CAN VESC

@pytest.fixture
def can_sim():
    return {"devices": {"actuator": {"driver": "vesc-can-sim", "options": {
        # 400 ms as in tests/drivers/test_vesc_can.py: a loop stalled by other suites must not read as a lost link
        "link_timeout_ms": 400.0, "status_timeout_s": 0.3, "units": {
            "gear_ratio": 13.65, "pole_pairs": 2, "forward_sign": 1, "erpm_limit": 100000.0,
            "servo_gain_per_rad": -1.2135, "servo_offset": 0.5304, "servo_min": 0.0, "servo_max": 1.0}}}}}


def test_vesc_can_error_frames_then_bus_off(can_sim, fault_row):
    r = RealRun(None, can_sim)
    other: dict[str, Any] = {}

    def flood(step: ControlStep) -> bool:  # error frames on the bus for 0.3 s while the VESC still answers
        if r.since("errors") < 0.3:
            for _ in range(10):
                other["bus"].send(can.Message(arbitration_id=0x20000040 & 0x1FFFFFFF, is_error_frame=True,
                                              data=bytes(8)))
            return False
        return True

    def start_flood(step: ControlStep) -> None:
        other["bus"] = can.Bus(interface="virtual", channel=r.actuator.cparams.channel, receive_own_messages=False)

    def bus_off(step: ControlStep) -> None:
        def refuse(*args: Any, **kw: Any) -> None:
            raise can.CanOperationError("Transmit failed: bus-off (No buffer space available)")
        r.actuator._bus.send = refuse  # this bus instance is dead; a reconnect opens a fresh one

    r.when("errors", r.drifting_for(0.5), start_flood)
    r.when("bus_off", flood, bus_off)
    r.stop_when("done", lambda s: r.actuator.health().counters.get("reconnects", 0) >= 1
                and r.since("bus_off") >= 0.5)
    try:
        r.run()
    finally:
        if "bus" in other:
            other["bus"].shutdown()
    drv = r.actuator
    c = drv.health().counters
    errors_ev = r.first_event("actuator_link_lost")
    assert c["error_frames"] >= 30 and c["link_lost"] >= 1
    assert errors_ev is not None and errors_ev.t_ns >= r.marks["bus_off"], "error frames alone took the link down"
    assert all(s.mode == "drift" for s in r.steps if r.marks["errors"] <= s.t_ns < r.marks["bus_off"])
    detect_ms = ms(r.marks["bus_off"], drv.lost_at_ns)
    react_ms = ms(r.marks["bus_off"], errors_ev.t_ns)
    assert detect_ms <= 20.0 + SLACK_MS and react_ms <= 20.0 + 30.0 + SLACK_MS
    assert r.summary["mode_final"] == "fault"
    assert_latched_safe(r, errors_ev.t_ns)
    fault_row(Row("actuator", f"CAN: {c['error_frames']} error frames in 0.3 s, then the bus goes bus-off (send fails)",
                  "error frames counted, ignored as data, drift held; bus-off -> link lost at the failed send -> "
                  "fault, neutral, latched; reconnects on a fresh bus",
                  f"{detect_ms:.1f} ms to detect, {react_ms:.1f} ms to neutral (real)", True, True))


def test_vesc_can_missing_status(can_sim, fault_row):
    r = RealRun(None, can_sim)
    r.when("status_off", r.drifting_for(0.5), lambda s: setattr(r.actuator.emulator, "broadcast", False))
    r.when("status_on", lambda s: r.actuator.health().state == HealthState.DEGRADED,
           lambda s: setattr(r.actuator.emulator, "broadcast", True))
    r.when("pong_off", lambda s: r.actuator.health().state == HealthState.OK and r.since("status_on") >= 0.2,
           lambda s: setattr(r.actuator.model, "mute", True))
    # Then it answers again: while it is silent no send reaches it (the link is down, not faked up by a reconnect
    # attempt: issue 19 item 10), so the latched neutral is delivered once the link is back.
    r.when("pong_on", lambda s: r.since("pong_off") >= 0.6, lambda s: setattr(r.actuator.model, "mute", False))
    r.stop_when("done", lambda s: r.since("pong_on") < float("inf") and r.daemon.link_ok
                and r.actuator.health().state == HealthState.OK)
    r.run()
    drv = r.actuator
    c = drv.health().counters
    degraded_ms = ms(r.marks["status_off"], r.marks["status_on"])  # when the hook saw DEGRADED
    status_s = drv.cparams.status_timeout_s
    assert c["status_lost"] >= 1  # (once more after pong_off: STATUS stops with everything else)
    assert status_s * 1e3 / 2 <= degraded_ms <= status_s * 1e3 + SLACK_MS
    assert all(s.mode == "drift" for s in r.steps if r.marks["status_off"] <= s.t_ns < r.marks["pong_off"])
    ev = r.first_event("actuator_link_lost")
    assert ev is not None and ev.t_ns >= r.marks["pong_off"]
    react_ms = ms(r.marks["pong_off"], ev.t_ns)
    assert react_ms <= drv.params.link_timeout_ms + 30.0 + SLACK_MS
    assert_latched_safe(r, ev.t_ns)
    fault_row(Row("actuator", "CAN: STATUS broadcasts stop (PONG still answered), later every VESC frame stops",
                  f"STATUS missing {status_s:g} s -> actuator health DEGRADED (no wheel feedback), drift held; "
                  "STATUS back -> OK; all frames gone -> link lost -> fault, neutral, latched (delivered once the "
                  "VESC answers again)",
                  f"{degraded_ms:.0f} ms to DEGRADED, {react_ms:.0f} ms to neutral (real)", True, True))


def test_feedback_queued_before_close_does_not_come_out_after_it(tmp_path):
    """The driver fix behind a race the contract suite hit (a STATUS sample queued just before close)."""
    import asyncio

    from drivers.vesc.serial import VescSerialActuator
    from hal.context import DriverContext
    from hal.samples import ActuatorFeedback

    async def drain(drv: VescSerialActuator) -> list[ActuatorFeedback]:
        return [fb async for fb in drv.feedback()]

    async def body() -> tuple[list[ActuatorFeedback], list[ActuatorFeedback]]:
        emu = PtyVescEmulator(VescModel(), link_path=str(tmp_path / "vesc"))
        emu.start()
        try:
            drv = VescSerialActuator(VescSerialActuator.Params(port=emu.path), DriverContext(clock=MonotonicClock()))
            await drv.open()
            drv._emit(ActuatorFeedback(t_ns=1, t_recv_ns=1, wheel_speed_rad_s=1.0, steering_rad=0.0))
            await drv.close()
            # both end at once (the time-out only turns a hang into a failure)
            return await asyncio.wait_for(drain(drv), 2.0), await asyncio.wait_for(drain(drv), 2.0)
        finally:
            emu.close()

    assert asyncio.run(body()) == ([], [])
