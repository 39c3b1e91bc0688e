"""Run the simulated daemon in virtual time with injected faults, and judge how it ended.

``run_daemon`` returns every control step and every command the actuator got; ``driven_without_fresh_estimate``
lists the ticks that commanded the car to *drive* (mode entry/drift, wheel speed > 0) while the estimate was
missing, invalid, or its newest position fix was older than the supervisor's ``position_lost_s`` (plus its
debounce and one tick). A controlled stop (mode ``stopping``) ramps the wheels down by design and is not driving.

Every run also keeps a per-sample ``trace`` (what the queue and the estimator did with each sample, at what time)
and the truth at each tick, so a row can time its reaction (``first_outcome``) and check that nothing was lost
(``unaccounted``: each delivered sample is fused, rejected, ignored with a reason, refused by the queue, or still
queued when the run ended, and the device, queue, estimator and summary counters all agree).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

from driftd.config import load
from driftd.observers import Observer, TickHook
from driftd.pipeline import ControlStep
from driftd.queue import REJECT_KINDS, source_of
from driftd.runtime import Daemon
from hal.clock import VirtualClock, run
from hal.samples import ROLE_SOURCES, SOURCES
from hal.units import NS_PER_S

DRIVING = ("entry", "drift")


@dataclass(frozen=True, slots=True)
class Outcome:
    """What happened to one sample: ``queue.<kind>`` (refused by the queue), ``fused``, ``rejected`` (NIS gate)
    or ``ignored.<reason>`` (the estimator's), at host time ``t_ns`` (when it happened, not when it was true)."""

    t_ns: int
    source: str
    outcome: str


@dataclass
class DaemonRun:
    daemon: Daemon
    summary: dict[str, Any]
    steps: list[ControlStep] = field(default_factory=list)
    truth: list[Any] = field(default_factory=list)     # the world's TruthSample at each step's time (sim only)
    trace: list[Outcome] = field(default_factory=list)

    @property
    def t0_ns(self) -> int:
        return self.daemon.t_start_ns

    def t_s(self, t_ns: int) -> float:
        """Seconds since the run started (the clock fault windows use)."""
        return (t_ns - self.t0_ns) / NS_PER_S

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

    def first_outcome(self, source: str, outcomes: str | Iterable[str], after_s: float = 0.0) -> float | None:
        """Seconds since the start of the first sample of ``source`` whose outcome is (or starts with, for a name
        ending in ".") one of ``outcomes``, at or after ``after_s``; None if there was none."""
        wanted = (outcomes,) if isinstance(outcomes, str) else tuple(outcomes)
        after_ns = self.t0_ns + round(after_s * NS_PER_S)
        for o in self.trace:
            if o.t_ns >= after_ns and o.source == source and any(
                    o.outcome == w or (w.endswith(".") and o.outcome.startswith(w)) for w in wanted):
                return self.t_s(o.t_ns)
        return None

    def outcomes(self, source: str, start_s: float = 0.0, end_s: float = math.inf) -> Counter[str]:
        """Outcome counts of ``source``'s samples that happened in ``[start_s, end_s)``."""
        lo = self.t0_ns + round(start_s * NS_PER_S)
        hi = self.t0_ns + (round(end_s * NS_PER_S) if math.isfinite(end_s) else 1 << 62)
        return Counter(o.outcome for o in self.trace if o.source == source and lo <= o.t_ns < hi)

    def position_errors_m(self, start_s: float = 0.0, end_s: float = math.inf) -> list[float]:
        """|estimate - truth| of the position at each tick in ``[start_s, end_s)`` with a valid estimate."""
        out = []
        for s, tr in zip(self.steps, self.truth, strict=True):
            t = self.t_s(s.t_ns)
            if start_s <= t < end_s and s.estimate is not None and s.estimate.valid:
                out.append(math.hypot(s.estimate.x_m - tr.x_m, s.estimate.y_m - tr.y_m))
        return out

    def modes_between(self, start_s: float, end_s: float = math.inf) -> set[str]:
        return {s.mode for s in self.steps if start_s <= self.t_s(s.t_ns) < end_s}


class _Instrument(Observer):
    """Records every queue push and estimator outcome in ``out.trace`` (wrappers on the instances, no behaviour
    change), installed when the pipeline exists and nothing was pushed or fused yet."""

    def __init__(self, out: DaemonRun) -> None:
        self.out = out

    def on_start(self, daemon: Daemon) -> None:
        clock, trace = daemon.clock, self.out.trace
        queue, est = daemon.pipeline.queue, daemon.pipeline.estimator
        push, fuse, ignore = queue.push, est.fuse, est.ignore
        state = {"reason": ""}

        def traced_ignore(source: str, reason: str) -> str:
            state["reason"] = reason
            return ignore(source, reason)

        def traced_fuse(m: Any) -> str:
            res = fuse(m)
            trace.append(Outcome(clock.now_ns(), source_of(m), f"ignored.{state['reason']}" if res == "ignored"
                                 else res))
            return res

        def traced_push(m: Any, now_ns: int) -> str | None:
            res = push(m, now_ns)
            trace.append(Outcome(now_ns, source_of(m), "queued" if res is None else f"queue.{res}"))
            return res

        est.ignore, est.fuse = traced_ignore, traced_fuse
        queue.push = traced_push  # type: ignore[method-assign]


def run_daemon(duration_s: float, faults: Sequence[dict[str, Any]] = (), *, seed: int = 1,
               overrides: dict[str, Any] | None = None) -> DaemonRun:
    """The shipped sim config (telemetry off) + ``overrides`` + ``faults``, ``duration_s`` of virtual time."""
    over: dict[str, Any] = {"telemetry": {"enabled": False}, **(overrides or {})}
    if faults:
        over["faults"] = list(faults)
    cfg = load(None, over)
    daemon = Daemon(cfg, VirtualClock(), seed=seed, duration_s=duration_s)
    out = DaemonRun(daemon=daemon, summary={})

    def hook(step: ControlStep) -> None:
        out.steps.append(step)
        if daemon.world is not None:
            out.truth.append(daemon.world.truth_at(step.t_ns))

    daemon.observers += [TickHook(hook), _Instrument(out)]
    out.summary = run(daemon.run(), daemon.clock)
    return out


def driven_without_fresh_estimate(r: DaemonRun) -> list[ControlStep]:
    sup = r.daemon.cfg.component("controller").supervisor
    max_age_ns = (int((sup.position_lost_s + sup.position_lost_debounce_s) * NS_PER_S)
                  + int(r.daemon.cfg.loop.period_s * NS_PER_S))
    bad = []
    for s in r.steps:
        if s.mode not in DRIVING or s.command.wheel_speed_rad_s <= 0.0:
            continue
        e = s.estimate
        if e is None or not e.valid or s.t_ns - e.last_fix_ns > max_age_ns:
            bad.append(s)
    return bad


def nonfinite_commands(r: DaemonRun) -> list[ControlStep]:
    """Ticks whose command carried a NaN or infinity (none may: the supervisor catches them before the actuator)."""
    return [s for s in r.steps
            if not (math.isfinite(s.command.steering_rad) and math.isfinite(s.command.wheel_speed_rad_s))]


def unaccounted(r: DaemonRun) -> list[str]:
    """Every way the run's counters disagree about a sample ("" problems = nothing lost). For each source:

    - the device's delivered count equals what reached the queue (the D435i: frames reached the detector, and
      every fix the detector found reached the queue);
    - pushed = accepted + refused by the queue (late, duplicate, backwards, nonfinite, future), counted per kind;
    - accepted = fused + rejected + ignored (the estimator's counters, each ignore with its reason) + overflowed
      + still queued at the end (the remainders add up to the queue's depth);
    - the summary's estimator block says the same fused and late counts.
    """
    d, problems = r.daemon, []
    pushed = Counter(o.source for o in r.trace if o.outcome == "queued" or o.outcome.startswith("queue."))
    fused_in_trace = Counter(o.source for o in r.trace if not o.outcome.startswith("queue") and o.outcome != "queued")
    dev = {role: dev.counters for role, dev in d.devices.items() if hasattr(dev, "counters")}
    expect = {"zed": dev.get("pose", {}).get("samples"), "wheel": dev.get("actuator", {}).get("samples")}
    if "imu" in dev:
        expect["+".join(ROLE_SOURCES["imu"])] = dev["imu"].get("samples")
    for name, n in expect.items():
        got = sum(pushed[s] for s in name.split("+"))
        if n is not None and n != got:
            problems.append(f"{name}: device delivered {n}, queue got {got}")
    p = d.pipeline
    if "rgbd" in dev and dev["rgbd"].get("samples") != p.frames:
        problems.append(f"d435i: device delivered {dev['rgbd'].get('samples')} frames, detector saw {p.frames}")
    if p.detections != pushed["d435i"]:
        problems.append(f"d435i: detector found {p.detections} fixes, queue got {pushed['d435i']}")
    q = d.pipeline.queue.counters()
    est = p.estimator.counters
    queued_total = 0
    for src in SOURCES:
        refused = sum(q[k].get(src, 0) for k in REJECT_KINDS if k != "overflow")
        accepted = q["accepted"].get(src, 0)
        if pushed[src] != accepted + refused:
            problems.append(f"{src}: {pushed[src]} pushed != {accepted} accepted + {refused} refused")
        c = est[src]
        handled = c["fused"] + c["rejected"] + c["ignored"]
        if handled != fused_in_trace[src]:
            problems.append(f"{src}: estimator counted {handled} outcomes, the trace {fused_in_trace[src]}")
        queued = accepted - handled - q["overflow"].get(src, 0)
        if queued < 0:
            problems.append(f"{src}: the estimator handled {handled} of only {accepted} accepted")
        queued_total += queued
        if r.summary and r.summary["estimator"]["fused"].get(src, 0) != c["fused"]:
            problems.append(f"{src}: summary fused {r.summary['estimator']['fused'].get(src, 0)} != {c['fused']}")
        if r.summary and r.summary["estimator"]["late"].get(src, 0) != q["late"].get(src, 0):
            problems.append(f"{src}: summary late != queue late")
    if queued_total != len(d.pipeline.queue):
        problems.append(f"{queued_total} samples unaccounted for, {len(d.pipeline.queue)} left in the queue")
    return problems
