"""``driftd doctor``: open every configured device, sample them for a few seconds and say, per role, what is wrong.

Usage: ``driftd doctor [--config FILE] [--seconds S] [--json]``. Exit 0 when every role is healthy, 1 otherwise (one
line names every failing role and why), 2 for an invalid configuration.

The devices are built and opened exactly as ``driftd run`` builds and opens them (``driftd.runtime.driver_context``
and ``make_device``), one after the other: a device that does not open is reported with its error and the others
are still opened and sampled. Nothing is commanded: the actuator's feedback is read, and its ``close()`` sends
neutral as at the end of every run. Per role the report has: opened or why not; per source the measured rate against
the configured one; the stamps (``t_recv_ns - t_ns``: the delay each driver claims, and how many stamps were *after*
their arrival, which means a wrong clock or timestamp domain); the facts the driver knows (``firmware``,
``timestamp_domain``, ``clock_mapping``, ``tracking_state``); poses flagged ``tracking_ok = false``; the health.

The core (:func:`role_report`) is pure: it turns what was seen into the report, so its rules are tested on data.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import json
import statistics
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hal.clock import Clock
from hal.samples import ROLE_SOURCES
from hal.units import NS_PER_S

RATE_MIN_SHARE = 0.9
"""A source is healthy at this share of its configured rate or above (a USB hub or a busy Jetson drops frames)."""

CONFIGURED_RATE_FIELDS: dict[str, dict[str, str]] = {
    "mock": {"zed": "rate_hz", "d435i": "rate_hz", "gyro": "gyro_rate_hz", "heading": "heading_rate_hz",
             "accel": "accel_rate_hz", "wheel": "feedback_rate_hz"},
    "zed": {"zed": "fps"},
    "realsense": {"d435i": "fps"},
    "bno08x-rvc": {"gyro": "frame_rate_hz", "heading": "frame_rate_hz", "accel": "frame_rate_hz"},
    "vesc-serial": {"wheel": "poll_rate_hz"},  # one GET_VALUES reply per poll
    "vesc-serial-sim": {"wheel": "poll_rate_hz"},
    "vesc-can": {},  # feedback is the VESC's STATUS broadcast: its rate is set in VESC Tool, not here
    "vesc-can-sim": {},
}
"""Per driver, the parameter that sets each source's rate (a source absent here is only required to deliver)."""

FACTS = ("firmware", "timestamp_domain", "clock_mapping", "tracking_state")
"""Attributes a driver may have that the report shows as they are (str), when present and not None."""


@dataclass
class Seen:
    """What one device delivered while it was sampled. ``delays_ns``: ``t_recv_ns - t_ns`` per sample."""

    counts: collections.Counter[str] = field(default_factory=collections.Counter)
    delays_ns: list[int] = field(default_factory=list)
    backwards: int = 0  # t_ns not after the previous sample's of the same source
    tracking_lost: int = 0  # poses with tracking_ok false
    lost: str = ""  # the stream ended with DeviceLostError: its message
    first_t_ns: dict[str, int] = field(default_factory=dict)
    last_t_ns: dict[str, int] = field(default_factory=dict)

    def rate_hz(self, source: str) -> float | None:
        """Samples per second of the source's own stamps (first to last): what the estimator gets, whatever the
        delivery latency; None below two samples."""
        n, span_ns = self.counts[source], self.last_t_ns.get(source, 0) - self.first_t_ns.get(source, 0)
        return round((n - 1) * NS_PER_S / span_ns, 2) if n >= 2 and span_ns > 0 else None

    def add(self, source: str, sample: Any) -> None:
        self.counts[source] += 1
        self.delays_ns.append(sample.t_recv_ns - sample.t_ns)
        if sample.t_ns <= self.last_t_ns.get(source, -1):
            self.backwards += 1
        self.first_t_ns.setdefault(source, sample.t_ns)
        self.last_t_ns[source] = sample.t_ns
        if getattr(sample, "tracking_ok", True) is False:
            self.tracking_lost += 1


def configured_rates_hz(role: str, driver: str, params: Any) -> dict[str, float | None]:
    """Per source of ``role``, the configured rate (None: the driver does not set one, or it emits none)."""
    fields = CONFIGURED_RATE_FIELDS.get(driver, {})
    out: dict[str, float | None] = {}
    for source in ROLE_SOURCES[role]:
        name = fields.get(source)
        out[source] = None if name is None or params is None else float(getattr(params, name))
    if role == "imu" and getattr(params, "emit_gyro", True) is False:
        out.pop("gyro")  # the RVC driver told not to difference a yaw rate yields none
    if role == "imu" and (getattr(params, "emit_accel", True) is False or getattr(params, "accel_rate_hz", 1.0) == 0.0):
        out.pop("accel")  # an IMU told not to yield its acceleration (or a mock without one)
    return out


def role_report(role: str, driver: str, *, error: str = "", seen: Seen | None = None,
                rates_hz: dict[str, float | None] | None = None, facts: dict[str, str] | None = None,
                health: Any = None) -> dict[str, Any]:
    """The report of one role (the ``--json`` entry); ``problems`` lists why it is not ``ok``. ``error``: why the
    device did not open (then nothing else is known)."""
    if error:
        return {"driver": driver, "opened": False, "error": error, "rate_hz": None, "problems": [error], "ok": False}
    seen = seen or Seen()
    rates_hz = rates_hz or {}
    sources = {src: {"samples": seen.counts[src], "rate_hz": seen.rate_hz(src), "configured_hz": want}
               for src, want in rates_hz.items()}
    problems = _rate_problems(sources) + _stamp_problems(seen)
    if seen.lost:
        problems.append(f"stream lost: {seen.lost}")
    if seen.tracking_lost:
        problems.append(f"tracking not OK in {seen.tracking_lost} of {seen.counts['zed']} poses")
    state = getattr(getattr(health, "state", None), "value", "unknown")
    if state != "ok":
        problems.append(f"health {state}" + (f": {health.detail}" if getattr(health, "detail", "") else ""))
    first = next(iter(sources.values()), {"rate_hz": None})
    delays_ms = [d / 1e6 for d in seen.delays_ns]
    return {
        "driver": driver, "opened": True, "error": None, "rate_hz": first["rate_hz"], "sources": sources,
        "stamp_delay_ms": {"p50": round(statistics.median(delays_ms), 3), "max": round(max(delays_ms), 3)}
        if delays_ms else None,
        "stamps_after_arrival": sum(1 for d in seen.delays_ns if d < 0), "stamps_backwards": seen.backwards,
        **(facts or {}),
        "health": {"state": state, "detail": getattr(health, "detail", ""),
                   "counters": dict(getattr(health, "counters", {}) or {})},
        "problems": problems, "ok": not problems,
    }


def _rate_problems(sources: dict[str, dict[str, Any]]) -> list[str]:
    out = []
    for src, s in sources.items():
        want, got = s["configured_hz"], s["rate_hz"] or 0.0
        if s["rate_hz"] is None:
            out.append(f"{src}: {s['samples']} samples (no rate: too few)")
        elif want is not None and got < RATE_MIN_SHARE * want:
            out.append(f"{src}: {got:g} Hz, below {RATE_MIN_SHARE:.0%} of the configured {want:g} Hz")
    return out


def _stamp_problems(seen: Seen) -> list[str]:
    out = []
    after = sum(1 for d in seen.delays_ns if d < 0)
    if after:
        out.append(f"{after} stamps after their arrival (t_ns > t_recv_ns): the device clock or its timestamp "
                   "domain is not mapped to host time")
    if seen.backwards:
        out.append(f"{seen.backwards} stamps not after the previous one")
    return out


def facts_of(device: Any) -> dict[str, str]:
    """The :data:`FACTS` ``device`` has (as text)."""
    out = {}
    for name in FACTS:
        value = getattr(device, name, None)
        if value is not None:
            out[name] = str(value)
    return out


# ------------------------------------------------------------------------------------------------------- the run


async def examine(cfg: Any, clock: Clock, seconds: float, seed: int = 0) -> dict[str, Any]:
    """Open every configured device (as ``driftd run`` does), sample them all for ``seconds`` of ``clock``, close
    them (reverse order) and return ``{"devices": {role: role_report(...)}, "ok": bool, "seconds": seconds}``."""
    from driftd.runtime import driver_context, make_device

    ctx = driver_context(cfg, clock, seed, clock.now_ns())
    opened: dict[str, Any] = {}
    reports: dict[str, dict[str, Any]] = {}
    try:
        for role, dc in cfg.devices.items():
            try:
                device = make_device(dc, ctx)
                await device.open()
            except Exception as exc:  # every failure is reported, and the next device is still tried
                reports[role] = role_report(role, dc.driver, error=f"not opened: {_one_line(exc)}")
                continue
            opened[role] = device
        seen = await _sample(opened, clock, seconds)
        for role, device in opened.items():
            dc = cfg.devices[role]
            reports[role] = role_report(role, dc.driver, seen=seen[role],
                                        rates_hz=configured_rates_hz(role, dc.driver, dc.params),
                                        facts=facts_of(device), health=device.health())
    finally:
        for device in reversed(list(opened.values())):
            with contextlib.suppress(Exception):  # closing must not hide the report of the others
                await device.close()
    ordered = {role: reports[role] for role in cfg.devices}
    return {"devices": ordered, "ok": all(r["ok"] for r in ordered.values()), "seconds": seconds}


async def _sample(devices: dict[str, Any], clock: Clock, seconds: float) -> dict[str, Seen]:
    seen = {role: Seen() for role in devices}
    tasks = [asyncio.ensure_future(_read(role, device, seen[role])) for role, device in devices.items()]
    try:
        await clock.sleep_until(clock.now_ns() + int(seconds * NS_PER_S))
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
    return seen


STREAMS = {"pose": "poses", "rgbd": "frames", "imu": "samples", "actuator": "feedback"}
"""Each role's stream method (hal.roles)."""


async def _read(role: str, device: Any, seen: Seen) -> None:
    from hal.errors import DeviceLostError

    try:
        async for sample in getattr(device, STREAMS[role])():
            seen.add(getattr(sample, "SOURCE", ROLE_SOURCES[role][0]), sample)
    except DeviceLostError as exc:
        seen.lost = _one_line(exc)


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text or type(exc).__name__


# ------------------------------------------------------------------------------------------------------- the command


def format_text(result: dict[str, Any]) -> str:
    """The report for a terminal: one block per role, then the verdict."""
    lines = []
    for role, r in result["devices"].items():
        lines.append(f"{role:<9} {r['driver']:<16} {'ok' if r['ok'] else 'FAIL'}")
        if not r["opened"]:
            lines.append(f"          {r['error']}")
            continue
        for src, s in r["sources"].items():
            want = "" if s["configured_hz"] is None else f" (configured {s['configured_hz']:g})"
            lines.append(f"          {src:<8} {s['rate_hz']} Hz{want}, {s['samples']} samples")
        delay = r["stamp_delay_ms"]
        if delay is not None:
            lines.append(f"          stamps   delay p50 {delay['p50']} ms, max {delay['max']} ms; "
                         f"{r['stamps_after_arrival']} after arrival, {r['stamps_backwards']} backwards")
        for name in FACTS:
            if name in r:
                lines.append(f"          {name:<8} {r[name]}")
        h = r["health"]
        lines.append(f"          health   {h['state']}" + (f" ({h['detail']})" if h["detail"] else ""))
        lines.extend(f"          problem: {p}" for p in r["problems"])
    return "\n".join(lines)


def verdict(result: dict[str, Any]) -> str:
    """One line: every failing role and its first problem, or that all are healthy."""
    failing = [f"{role} ({r['problems'][0]})" for role, r in result["devices"].items() if not r["ok"]]
    if not failing:
        return f"driftd doctor: all {len(result['devices'])} devices healthy"
    return f"driftd doctor: {len(failing)} failing: " + "; ".join(failing)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="driftd doctor", description="Open every configured device, sample it and "
                                "report per role: opened, rate, stamps, firmware, tracking, health. Exit 0 all "
                                "healthy, 1 otherwise, 2 invalid configuration.")
    p.add_argument("--config", type=Path, help="TOML config file (default: the packaged sim.toml)")
    p.add_argument("--seconds", type=float, default=3.0, metavar="S", help="how long to sample (default 3)")
    p.add_argument("--json", action="store_true", help='print {"devices": {role: {..., "rate_hz", "ok"}}, "ok"}')
    p.add_argument("--virtual-time", action="store_true", help="simulated time (simulated devices only: tests)")
    args = p.parse_args(argv)
    if not 0.1 <= args.seconds <= 3600:
        p.error(f"--seconds {args.seconds:g}: give 0.1 to 3600")
    from driftd import logs
    from driftd.config import ConfigError, load
    from hal.clock import MonotonicClock, VirtualClock
    from hal.clock import run as run_on

    logs.configure("warning")  # the drivers' open/close lines would bury the report
    try:
        cfg = load(args.config)
    except ConfigError as exc:
        print(f"driftd doctor: {len(exc.problems)} problem(s) in the configuration:", file=sys.stderr)
        for problem in exc.problems:
            print(f"  {problem}", file=sys.stderr)
        return 2
    clock = VirtualClock() if args.virtual_time else MonotonicClock(spin_ns=0)
    result = run_on(examine(cfg, clock, args.seconds), clock)
    print(json.dumps(result, indent=2) if args.json else format_text(result))
    print(verdict(result), file=sys.stderr)
    return 0 if result["ok"] else 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
