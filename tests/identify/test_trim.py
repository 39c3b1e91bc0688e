"""``[vehicle] steering_trim_rad``: the daemon takes the servo's trim out of every steering command it sends (and
puts it back into the feedback), so a car whose servo centres t off the command, configured with t, drives as the
untrimmed car does."""

from __future__ import annotations

import math
from typing import Any

from driftd.config import load
from driftd.observers import TickHook
from driftd.runtime import Daemon
from hal.clock import VirtualClock, run

TRIM_RAD = 0.02


def _path(true_trim_rad: float, configured_trim_rad: float) -> tuple[list[Any], list[Any], Any]:
    """The truth and the commands of 4 s of the shipped simulated drift, and the actuator's last command."""
    cfg = load(None, {"telemetry": {"enabled": False}, "vehicle": {"steering_trim_rad": configured_trim_rad},
                      "sim": {"vehicle": {"steering_trim_rad": true_trim_rad}}})
    daemon = Daemon(cfg, VirtualClock(), seed=1, duration_s=4.0)
    truth, commands = [], []

    def hook(step: Any) -> None:
        truth.append(daemon.world.truth_at(step.t_ns))
        commands.append(step.command)

    daemon.observers.append(TickHook(hook))
    run(daemon.run(), daemon.clock)
    return truth, commands, daemon.devices["actuator"].history


def _max_gap_m(a: list[Any], b: list[Any]) -> float:
    return max(math.hypot(p.x_m - q.x_m, p.y_m - q.y_m) for p, q in zip(a, b, strict=True))


def test_a_trimmed_servo_with_its_trim_configured_drives_as_the_untrimmed_car():
    plain, plain_cmds, _ = _path(0.0, 0.0)
    trimmed, trimmed_cmds, sent = _path(TRIM_RAD, TRIM_RAD)
    uncorrected, _, _ = _path(TRIM_RAD, 0.0)
    assert _max_gap_m(plain, trimmed) < 1e-6
    assert max(abs(p.steering_rad - q.steering_rad) for p, q in zip(plain_cmds, trimmed_cmds, strict=True)) < 1e-9
    assert _max_gap_m(plain, uncorrected) > 1e-3  # without the key the trim shows
    driving = [c for _, c in sent if not c.is_safe]
    assert driving[-1].steering_rad == trimmed_cmds[-1].steering_rad - TRIM_RAD  # what the servo was sent
