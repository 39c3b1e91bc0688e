"""The daemon end to end on the simulated car: determinism, signals, start-up failures, the final command."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from driftd.config import load
from driftd.runtime import Daemon, StartupError
from hal.clock import VirtualClock, run

NO_TELEMETRY = {"telemetry": {"enabled": False}}


def run_virtual(seed: int, duration_s: float, overrides: dict | None = None) -> tuple[dict, Daemon]:
    cfg = load(None, {**NO_TELEMETRY, **(overrides or {})})
    daemon = Daemon(cfg, VirtualClock(), seed=seed, duration_s=duration_s)
    return run(daemon.run(), daemon.clock), daemon


def test_two_virtual_runs_with_one_seed_give_identical_summaries():
    a, da = run_virtual(3, 4.0)
    b, _ = run_virtual(3, 4.0)
    c, _ = run_virtual(4, 4.0)
    for s in (a, b, c):  # the wall-clock measurements; everything else is virtual time and the seed
        s.pop("wall_s")
        s.pop("process")
        s["control"].pop("tick_compute_p50_ms")
        s["control"].pop("tick_compute_p99_ms")
    assert a == b
    assert a != c  # the seed does reach the noise
    assert a["control"]["deadline_misses"] == 0
    assert 99.5 <= a["control"]["rate_hz"] <= 100.5
    assert da.last_command is not None and da.last_command.is_safe


def test_duration_end_sends_neutral_last():
    summary, daemon = run_virtual(1, 2.0)
    sent = [cmd for _, cmd in daemon.devices["actuator"].history]
    assert sent[-1].wheel_speed_rad_s == 0.0 and sent[-1].steering_rad == 0.0
    assert any(c.wheel_speed_rad_s > 0 for c in sent)  # it did drive before
    assert summary["sim_duration_s"] == pytest.approx(2.0, abs=0.02)


def _spawn(args: list[str], env: dict | None = None) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "driftd.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, **(env or {})})


def _events(stderr: str) -> list[dict]:
    out = []
    for line in stderr.splitlines():
        try:
            out.append(json.loads(line))
        except ValueError:
            continue
    return out


def test_sigterm_exits_0_and_the_last_command_is_neutral(tmp_path):
    proc = _spawn(["run", "--no-telemetry", "--summary", str(tmp_path / "s.json")])
    assert proc.stderr is not None
    lines = []
    for line in proc.stderr:  # wait for the daemon's own "started" event, not a guessed delay
        lines.append(line)
        if '"started"' in line:
            break
    else:
        proc.wait(timeout=30)
        pytest.fail("daemon never started:\n" + "".join(lines))
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    events = _events("".join(lines) + err)
    stop = [e for e in events if e.get("event") == "stop_requested"]
    assert stop and stop[-1]["reason"] == "SIGTERM"
    final = [e for e in events if e.get("event") == "final_command"]
    assert final and final[-1]["wheel_speed_rad_s"] == 0.0 and final[-1]["steering_rad"] == 0.0
    assert json.loads((tmp_path / "s.json").read_text())["schema"] == 1


def test_startup_failure_exits_nonzero_with_a_one_line_reason(tmp_path):
    cfg = tmp_path / "car.toml"
    cfg.write_text('[telemetry]\nenabled = false\n[commands]\nallow_unauthenticated = true\n'
                   '[devices.actuator]\ndriver = "vesc-serial"\n'
                   '[devices.actuator.options]\nport = "/dev/does-not-exist-driftd"\n')
    proc = _spawn(["run", "--config", str(cfg), "--duration", "1"])
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 1
    reason = [line for line in err.splitlines() if line.startswith("driftd: start-up failed")]
    assert len(reason) == 1 and "actuator" in reason[0] and "does-not-exist-driftd" in reason[0]


def test_startup_failure_in_process_raises_startup_error(tmp_path):
    cfg = load(None, {**NO_TELEMETRY, "devices": {"actuator": {"driver": "vesc-serial",
                                                               "options": {"port": "/dev/does-not-exist-driftd"}}}})
    daemon = Daemon(cfg, VirtualClock(), duration_s=1.0)
    with pytest.raises(StartupError, match="actuator"):
        run(daemon.run(), daemon.clock)
    assert Path("/dev/does-not-exist-driftd").exists() is False


def test_sensor_to_command_latency_is_the_fusion_horizon_in_virtual_time():
    # Mock samples reach the host at their t_ns here, and each is fused once older than now - horizon: every
    # command's newest fused measurement is then exactly one horizon old when the send returns.
    summary, _ = run_virtual(1, 1.5, {"queue": {"horizon_s": 0.05}})
    ctl = summary["control"]
    assert ctl["sensor_to_command_p50_ms"] == pytest.approx(50.0, abs=0.02)
    assert ctl["sensor_to_command_p50_ms"] <= ctl["sensor_to_command_p99_ms"] <= 50.0 + 10.0
    assert 0.0 < ctl["tick_compute_p50_ms"] <= ctl["tick_compute_p99_ms"]
    proc = summary["process"]
    assert proc["cpu_user_s"] > 0.0 and proc["cpu_share"] > 0.0 and proc["rss_peak_mb"] > 10.0
