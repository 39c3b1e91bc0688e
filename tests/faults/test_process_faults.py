"""Fault matrix, group "process": SIGTERM and SIGKILL of a recording daemon.

``driftd run --record`` runs as a child process in **real time**: the simulated car (mock pose, D435i, IMU) with its
actuator the real serial VESC driver, talking to an emulated VESC served by *this* process on a pty. The emulator
therefore outlives the daemon and shows what the ESC itself saw last: neutral after SIGTERM, and after SIGKILL the
firmware's own command time-out releasing the motor. This emulator does not move the child's simulated car (that car
coasts from its initial drift, so the estimator's vehicle model, fed by the ESC's feedback, is off, and the failsafes
that a coasting car or a loaded machine trips - spin-out, geofence, deadline misses, position lost - are relaxed):
the signal lands after at least 0.8 s of driving and two recorder flushes, while the ESC is commanded to spin. Every
wait is on the emulator's state, the recording's size or the child's exit, with a time-out. Latencies are real time
on a shared machine: generous bounds.
"""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
from fault_matrix import Row

from driftd.recording import schema as rs
from driftd.recording.reader import read_recording
from drivers.vesc.emulator import ModelConfig, PtyVescEmulator, VescModel
from hal.clock import MonotonicClock
from hal.units import NS_PER_S

pytestmark = pytest.mark.hardware_emulator

ESC_TIMEOUT_MS = 300.0  # the emulated firmware's command time-out (the VESC's default is 1000 ms)
# A command the daemon wrote just before SIGKILL sits in the pty until the emulator (this process's event loop)
# reads it, which stamps it then: up to one loop turn after the kill (seen: 0.14 ms in CI).
PTY_READ_SLACK_MS = 20.0


async def until(cond: Callable[[], bool], timeout_s: float, what: str) -> None:
    """Return as soon as ``cond()`` holds (checked every 5 ms: the emulator's pty is served on this loop)."""
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    while not cond():
        if loop.time() > end:
            pytest.fail(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(0.005)


def car_config(tmp: Path, port: str) -> Path:
    path = tmp / "car.toml"
    path.write_text(f'''extends = "builtin:sim"
[telemetry]
enabled = false
[controller.supervisor]
max_consecutive_misses = 100
position_lost_s = 1.0
spin_beta_error_rad = 3.0
spin_yaw_rate_rad_s = 40.0
geofence_m = 100.0
[devices.actuator]
driver = "vesc-serial"
[devices.actuator.options]
port = "{port}"
link_timeout_ms = 400.0
[estimator]
vehicle_model = false
''', encoding="utf-8")
    return path


class Child:
    """A recording daemon on the emulator; ``drive()`` returns once the ESC has been driven for ``driven_s``.

    ``log_reader_gone``: the daemon's stdout and stderr are one pipe whose reader is closed at once (``driftd run
    2>&1 | tee`` with tee gone): every log line and the summary then fail with EPIPE."""

    def __init__(self, tmp: Path, timeout_ms: float = 1000.0, *, log_reader_gone: bool = False) -> None:
        self.emu = PtyVescEmulator(VescModel(ModelConfig(timeout_ms=timeout_ms)), link_path=str(tmp / "vesc"))
        self.rec = tmp / "run.mcap"
        self.log = tmp / "daemon.log"
        self.tmp = tmp
        self.log_reader_gone = log_reader_gone
        self.proc: subprocess.Popen | None = None
        self.clock = MonotonicClock()

    async def drive(self, driven_s: float = 1.0) -> None:
        """Start the emulator and the daemon; return while the ESC is driven, ``driven_s`` after its first SET_RPM
        and once the recorder has flushed a chunk written after it."""
        self.emu.start()
        argv = [sys.executable, "-m", "driftd.cli", "run", "--config", str(car_config(self.tmp, self.emu.path)),
                "--duration", "60", "--record", str(self.rec)]
        if self.log_reader_gone:
            self.log.write_text("(the log went to a pipe whose reader was closed)")
            self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
            assert self.proc.stdout is not None
            self.proc.stdout.close()
        else:
            with self.log.open("w") as err:
                self.proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=err)
        m = self.emu.model
        need_ns = int(driven_s * NS_PER_S)

        size_at_first: list[int] = []

        def driven() -> bool:
            first = m._stamps["SET_RPM"][0] if m.counts["SET_RPM"] else None
            if first is None or not self._alive():
                return False
            size = self.rec.stat().st_size
            if not size_at_first or size > size_at_first[-1]:
                size_at_first.append(size)
            flushed = len(size_at_first) >= 3  # grew twice: the first chunk is wholly on disk, whatever the kill cuts
            return flushed and m.mode == "rpm" and m.target > 0 and self.clock.now_ns() - first >= need_ns
        await until(driven, 30.0, f"{driven_s} s of drive commands at the emulated VESC")

    def _alive(self) -> bool:
        assert self.proc is not None
        if self.proc.poll() is not None:
            lines = [x for x in self.log.read_text().splitlines() if '"level": "info"' not in x]
            pytest.fail(f"daemon exited {self.proc.returncode}: " + "\n".join(lines)[-3000:])
        return True

    def close(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)
        self.emu.close()


def run_async(coro) -> None:
    asyncio.run(coro)


def test_sigterm_while_recording(tmp_path, fault_row):
    child = Child(tmp_path)

    async def scenario() -> dict:
        try:
            await child.drive(0.8)
            assert child.proc is not None
            t_term = child.clock.now_ns()
            child.proc.send_signal(signal.SIGTERM)
            await until(lambda: child.proc.poll() is not None, 30.0, "the daemon to exit after SIGTERM")
            return {"t_term": t_term, "t_exit": child.clock.now_ns(), "rc": child.proc.returncode}
        finally:
            child.close()

    out: dict = {}

    async def main() -> None:
        out.update(await scenario())

    run_async(main())
    assert out["rc"] == 0, child.log.read_text()[-2000:]
    m = child.emu.model
    assert m.mode == "current" and m.target == 0.0, "the ESC's last motor command was not neutral"
    t_neutral = m._stamps["SET_CURRENT"][-1]
    neutral_ms = (t_neutral - out["t_term"]) / 1e6
    assert 0 < neutral_ms <= 3000.0
    rec = read_recording(child.rec)
    assert rec.complete and rec.end is not None and rec.end["reason"] == "SIGTERM"
    assert rec.end["dropped"] == "0"
    ticks = rec.topic(rs.TICK)
    t_last = max(t["t_ns"] for t in ticks)
    assert 0 <= out["t_term"] - t_last <= 0.5 * NS_PER_S or t_last >= out["t_term"]  # recorded up to the stop
    seqs = [t["seq"] for t in ticks]
    assert seqs == sorted(seqs) and len(rec.topic(rs.COMMAND)) == len(ticks)  # every tick with its command
    fault_row(Row("process", "SIGTERM to a recording daemon while the car drives (real VESC driver, emulated ESC)",
                  "exit 0; neutral is the ESC's last command; the recording is complete (footer, end reason SIGTERM, "
                  f"0 dropped, {len(ticks)} ticks, readable to the end)",
                  f"{neutral_ms:.0f} ms from SIGTERM to neutral at the ESC, exit after "
                  f"{(out['t_exit'] - out['t_term']) / 1e6:.0f} ms (real)", True, True))


def test_sigkill_while_recording(tmp_path, fault_row):
    child = Child(tmp_path, timeout_ms=ESC_TIMEOUT_MS)
    out: dict = {}

    async def main() -> None:
        try:
            await child.drive(0.8)
            assert child.proc is not None
            m = child.emu.model
            m.advance(child.clock.now_ns())
            out["timeouts_before"] = m.timeouts  # a start-up hiccup may already have timed it out once
            out["t_kill"] = child.clock.now_ns()
            os.kill(child.proc.pid, signal.SIGKILL)
            await until(lambda: child.proc.poll() is not None, 10.0, "the killed daemon to go")
            out["rc"] = child.proc.returncode

            def released() -> bool:  # the firmware's own time-out, applied at its exact instant by advance()
                m.advance(child.clock.now_ns())
                return m.mode == "released"
            await until(released, 5.0, "the ESC's command time-out")
            out["last_reset_ns"] = m._last_reset_ns
        finally:
            child.close()

    run_async(main())
    assert out["rc"] == -signal.SIGKILL
    m = child.emu.model
    assert m.timeouts == out["timeouts_before"] + 1 and m.timed_out and m.mode == "released" and m.target == 0.0
    release_ns = out["last_reset_ns"] + int(ESC_TIMEOUT_MS * 1e6)
    release_ms = (release_ns - out["t_kill"]) / 1e6
    assert out["last_reset_ns"] <= out["t_kill"] + PTY_READ_SLACK_MS * 1e6
    assert release_ms <= ESC_TIMEOUT_MS + PTY_READ_SLACK_MS
    rec = read_recording(child.rec)
    assert rec.damage is not None and not rec.complete  # cut: no footer
    ticks = rec.topic(rs.TICK)
    lost_s = (out["t_kill"] - max(t["t_ns"] for t in ticks)) / NS_PER_S
    assert len(ticks) >= 30 and lost_s <= 1.5, f"lost {lost_s:.2f} s before the kill"
    fault_row(Row("process", "SIGKILL of a recording daemon while the car drives",
                  f"no final command (cannot be): the ESC's own command time-out ({ESC_TIMEOUT_MS:g} ms here, "
                  "VESC default 1000 ms) releases the motor; the cut recording reads to its last flushed chunk",
                  f"motor released {release_ms:.0f} ms after the kill (real); recording ends {lost_s:.2f} s "
                  "before the kill", False, True))


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_stop_signal_with_the_log_reader_gone(tmp_path, fault_row, sig):
    """Issue 19 item 1: every log line fails (EPIPE) once the pipe's reader is gone; the stop still stops."""
    child = Child(tmp_path, log_reader_gone=True)
    out = stop_and_wait(child, sig)  # asserts the ESC's last motor command was neutral
    assert out["rc"] == 0
    neutral_ms, exit_ms = out["neutral_ms"], out["exit_ms"]
    assert 0 < neutral_ms <= 1000.0 and exit_ms <= 1000.0, (neutral_ms, exit_ms)
    rec = read_recording(child.rec)
    assert rec.complete and rec.end is not None and rec.end["reason"] == sig.name
    lost = [d["diag"]["log_lines_lost"] for d in rec.topic(rs.DIAG)]
    assert lost and lost[-1] > 0, "the lost log lines were not counted in diag"
    fault_row(Row("process", f"{sig.name} to a driving daemon whose log reader is gone (`driftd run 2>&1 | tee`, "
                  "tee exited; real VESC driver, emulated ESC)",
                  "the stop is set before anything logs and a failed log write never raises: exit 0, neutral is the "
                  f"ESC's last command, the recording is complete; diag counted {lost[-1]} lost log lines",
                  f"{neutral_ms:.0f} ms from {sig.name} to neutral at the ESC, exit after {exit_ms:.0f} ms (real)",
                  True, True))


def stop_and_wait(child: Child, *sigs: signal.Signals) -> dict:
    """Drive, send ``sigs`` back to back (the later ones land in the shutdown the first began), wait for the exit."""
    out: dict = {}

    async def main() -> None:
        try:
            await child.drive(0.5)
            assert child.proc is not None
            out["t_sig"] = child.clock.now_ns()
            for sig in sigs:
                child.proc.send_signal(sig)
            await until(lambda: child.proc.poll() is not None, 10.0, f"the daemon to exit after {sigs[0].name}")
            out["t_exit"], out["rc"] = child.clock.now_ns(), child.proc.returncode
        finally:
            child.close()

    run_async(main())
    m = child.emu.model
    assert m.mode == "current" and m.target == 0.0, "the ESC's last motor command was not neutral"
    out["neutral_ms"] = (m._stamps["SET_CURRENT"][-1] - out["t_sig"]) / 1e6
    out["exit_ms"] = (out["t_exit"] - out["t_sig"]) / 1e6
    return out


@pytest.mark.parametrize("sig", [signal.SIGHUP, signal.SIGQUIT, signal.SIGUSR1, signal.SIGUSR2, signal.SIGALRM],
                         ids=lambda s: s.name)
def test_every_terminating_signal_ends_with_the_final_command(tmp_path, fault_row, sig):
    """Issue 19 item 2: HUP (an SSH terminal closed), QUIT, USR1/2, ALRM killed the daemon with the ESC at SET_RPM."""
    child = Child(tmp_path)
    out = stop_and_wait(child, sig)
    assert out["rc"] == 0, child.log.read_text()[-2000:]
    assert 0 < out["neutral_ms"] <= 1000.0
    rec = read_recording(child.rec)
    assert rec.complete and rec.end is not None and rec.end["reason"] == sig.name
    fault_row(Row("process", f"{sig.name} to a driving daemon (real VESC driver, emulated ESC)",
                  f"the same stop as SIGTERM (driftd/signals.py; {sig.name} means stop): exit 0, neutral is the ESC's "
                  f"last command, the recording is complete with end reason {sig.name}",
                  f"{out['neutral_ms']:.0f} ms from {sig.name} to neutral at the ESC, exit after "
                  f"{out['exit_ms']:.0f} ms (real)", True, True))


def test_a_second_signal_during_the_shutdown_is_ignored(tmp_path, fault_row):
    child = Child(tmp_path)
    out = stop_and_wait(child, signal.SIGINT, signal.SIGTERM, signal.SIGINT)
    log = child.log.read_text()
    assert out["rc"] == 0 and "Traceback" not in log, log[-2000:]
    assert 0 < out["neutral_ms"] <= 1000.0
    rec = read_recording(child.rec)
    # The first signal handled is the reason. Sent back to back to a process with threads, the kernel may hand
    # SIGTERM to a thread whose handler runs before the main thread's SIGINT (seen once under load).
    assert rec.complete and rec.end is not None and rec.end["reason"] in ("SIGINT", "SIGTERM")
    fault_row(Row("process", "SIGINT, SIGTERM, SIGINT back to back to a driving daemon (real VESC driver, "
                  "emulated ESC)",
                  "the first starts the stop, the others are ignored (the shutdown is never interrupted): exit 0, no "
                  "traceback, neutral is the ESC's last command, the recording complete with the first signal handled "
                  "as its end reason",
                  f"{out['neutral_ms']:.0f} ms to neutral at the ESC, exit after {out['exit_ms']:.0f} ms (real)",
                  True, True))


def catches(pid: int, sig: signal.Signals) -> bool:
    """The process has a handler for ``sig`` (its SigCgt mask in /proc)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("SigCgt:"):
            return bool(int(line.split()[1], 16) >> (sig - 1) & 1)
    return False


def test_signals_during_the_start_up_stop_it_cleanly(tmp_path, fault_row):
    """Signals in the first ~0.35 s (imports, config): recorded, and the run ends before anything is opened."""
    clock = MonotonicClock()
    t0 = clock.now_ns()
    proc = subprocess.Popen([sys.executable, "-m", "driftd.cli", "run", "--no-telemetry", "--duration", "60"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    out: dict = {}

    async def main() -> None:
        try:
            await until(lambda: proc.poll() is None and catches(proc.pid, signal.SIGHUP), 10.0, "the stop handlers")
            out["t_sig"] = clock.now_ns()
            proc.send_signal(signal.SIGINT)
            proc.send_signal(signal.SIGINT)
            await until(lambda: proc.poll() is not None, 10.0, "the daemon to exit")
            out["t_exit"] = clock.now_ns()
        finally:
            if proc.poll() is None:
                proc.kill()
            out["stdout"], out["stderr"] = (b.decode() for b in proc.communicate(timeout=10))

    run_async(main())
    sig_ms = (out["t_sig"] - t0) / 1e6
    assert proc.returncode == 0 and "Traceback" not in out["stderr"], out["stderr"][-2000:]
    assert "stopped by SIGINT during the start-up" in out["stderr"]
    assert sig_ms < 350.0, "the handlers came too late to test a start-up signal"
    fault_row(Row("process", "SIGINT twice during the start-up (imports and config, before any device opened)",
                  "recorded by driftd/signals.py's handlers (installed before the slow imports): one line on stderr, "
                  "exit 0, no traceback, nothing opened (before the handlers, ~0.1 s of interpreter start, a signal "
                  "has its default action: nothing is open then)",
                  f"signals {sig_ms:.0f} ms after the spawn, exit after {(out['t_exit'] - out['t_sig']) / 1e6:.0f} ms "
                  "(real)", True, True))
