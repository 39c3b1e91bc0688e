"""Run the simulated daemon in virtual time with injected faults, and judge how it ended.

``run_daemon`` returns every control step and every command the actuator got; ``driven_without_fresh_estimate``
lists the ticks that commanded the car to *drive* (mode entry/drift, wheel speed > 0) while the estimate was
missing, invalid, or its newest position fix was older than the supervisor's ``position_lost_s`` (plus its
debounce and one tick). A controlled stop (mode ``stopping``) ramps the wheels down by design and is not driving.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from driftd.config import load
from driftd.pipeline import ControlStep
from driftd.runtime import Daemon
from hal.clock import VirtualClock, run

NS = 1_000_000_000
DRIVING = ("entry", "drift")


@dataclass
class DaemonRun:
    daemon: Daemon
    summary: dict[str, Any]
    steps: list[ControlStep] = field(default_factory=list)

    @property
    def t0_ns(self) -> int:
        return self.daemon.t_start_ns

    def t_s(self, t_ns: int) -> float:
        """Seconds since the run started (the clock fault windows use)."""
        return (t_ns - self.t0_ns) / NS

    @property
    def commands(self) -> list[tuple[int, Any]]:
        """(t_ns, ActuatorCommand) as the mock actuator received them, in order."""
        return list(self.daemon.devices["actuator"].history)

    def events(self) -> list[Any]:
        return [ev for s in self.steps for ev in s.output.events]

    def first_event(self, reason: str) -> Any | None:
        return next((ev for ev in self.events() if ev.reason == reason), None)

    def ends_safe(self) -> bool:
        cmds = self.commands
        return bool(cmds) and cmds[-1][1].is_safe


def run_daemon(duration_s: float, faults: Sequence[dict[str, Any]] = (), *, seed: int = 1,
               overrides: dict[str, Any] | None = None) -> DaemonRun:
    """The shipped sim config (telemetry off) + ``overrides`` + ``faults``, ``duration_s`` of virtual time."""
    over: dict[str, Any] = {"telemetry": {"enabled": False}, **(overrides or {})}
    if faults:
        over["faults"] = list(faults)
    cfg = load(None, over)
    daemon = Daemon(cfg, VirtualClock(), seed=seed, duration_s=duration_s)
    out = DaemonRun(daemon=daemon, summary={})
    daemon.hooks.append(out.steps.append)
    out.summary = run(daemon.run(), daemon.clock)
    return out


def driven_without_fresh_estimate(r: DaemonRun) -> list[ControlStep]:
    sup = r.daemon.cfg.component("controller").supervisor
    max_age_ns = int((sup.position_lost_s + sup.position_lost_debounce_s) * NS) + int(r.daemon.cfg.loop.period_s * NS)
    bad = []
    for s in r.steps:
        if s.mode not in DRIVING or s.command.wheel_speed_rad_s <= 0.0:
            continue
        e = s.estimate
        if e is None or not e.valid or s.t_ns - e.last_fix_ns > max_age_ns:
            bad.append(s)
    return bad
