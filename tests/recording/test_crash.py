"""kill -9 of a real-time recording daemon: the file stays readable up to about a second before the kill."""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import time

from driftd.recording import schema as rs
from driftd.recording.reader import read_recording
from driftd.recording.replay import Replayer
from hal.units import NS_PER_S


def _wait(proc: subprocess.Popen, done, limit_s: float) -> list[str]:
    """Read the child's stderr until ``done(lines)``; select's time-out is the poll tick (also drains the pipe)."""
    lines: list[str] = []
    buf = b""
    deadline = time.monotonic() + limit_s
    fd = proc.stderr.fileno()
    while not done(lines):
        assert time.monotonic() < deadline, f"gave up waiting; stderr so far: {lines[-5:]}"
        assert proc.poll() is None, f"daemon exited {proc.returncode}: {lines[-5:]}"
        ready, _, _ = select.select([fd], [], [], 0.05)
        if ready:
            chunk = os.read(fd, 65536)
            buf += chunk
            *complete, buf = buf.split(b"\n")
            lines += [c.decode(errors="replace") for c in complete]
    return lines


def _is_ready(lines: list[str]) -> bool:
    for line in lines:
        try:
            if json.loads(line).get("event") == "ready":
                return True
        except ValueError:
            continue
    return False


def test_kill_9_mid_run_leaves_a_readable_replayable_file(tmp_path):
    path = tmp_path / "cut.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "driftd.cli", "run", "--duration", "60", "--no-telemetry",
                             "--record", str(path)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        _wait(proc, _is_ready, 30.0)
        size0 = path.stat().st_size
        grown: list[int] = []

        def grew_twice(_: list[str]) -> bool:  # two per-second flushes after "ready": about 2 s of driving
            size = path.stat().st_size
            if size > (grown[-1] if grown else size0):
                grown.append(size)
            return len(grown) >= 2

        _wait(proc, grew_twice, 15.0)
        t_kill_ns = time.monotonic_ns()  # the daemon's clock is this host monotonic clock
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    rec = read_recording(path)
    assert rec.damage is not None and not rec.complete  # no footer: it was cut
    ticks = rec.topic(rs.TICK)
    # Two 1 s flushes survived: >= 1 s of ticks even when a loaded machine runs the loop well below 100 Hz
    # (146 ticks seen on a core shared with six test runs).
    assert len(ticks) >= 90
    last_ns = max(m["t_ns"] for m in ticks)
    # The chunk closes when a hand-off lands >= 1 s after the previous flush; the writer runs every few ticks.
    assert t_kill_ns - last_ns <= 1.2 * NS_PER_S, f"lost {(t_kill_ns - last_ns) / NS_PER_S:.2f} s before the kill"
    # What survived replays exactly (real time: the pipeline saw these inputs in this order).
    assert Replayer(rec).run() is None
