"""Fault-matrix rows, group "control loop": the event loop stalls, a sensor's clock jumps.

Both in virtual time. A stall is the control task holding the loop: a hook advances the virtual clock by the stall
while nothing else can run (exactly what a blocked event loop looks like to every task: their deadlines pass
unserved). A clock jump is a sensor whose time stamps leap +1 s or -1 s for a while (a device clock re-synced
badly), injected at the HAL boundary (the samples the ingest tasks push).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from typing import Any

import pytest
from daemon_kit import DaemonRun, driven_without_fresh_estimate
from fault_matrix import Row

from driftd.config import load
from driftd.observers import TickHook
from driftd.runtime import Daemon
from hal.clock import MonotonicClock, VirtualClock, run
from hal.samples import PoseSample
from hal.units import NS_PER_S

MS = 1_000_000
SHORT_STALL_AT_S, SHORT_STALL_MS = 4.0, 20   # 1 deadline lost: under the car's max_consecutive_misses (3)
LONG_STALL_AT_S, LONG_STALL_MS = 5.5, 50     # 4 deadlines lost in a row: the deadline_misses failsafe
JUMP_FWD = (3.5, 4.0)                        # ZED stamps +1 s in this window (s since start)
JUMP_BACK = (4.5, 5.0)                       # ZED stamps -1 s


def run_with(duration_s: float, setup: Callable[[Daemon, DaemonRun], None], seed: int = 1,
             overrides: dict[str, Any] | None = None) -> DaemonRun:
    """The shipped sim config (telemetry off) + ``overrides``, ``setup(daemon, run)`` before it starts; every step
    and the truth at its time."""
    cfg = load(None, {"telemetry": {"enabled": False}, **(overrides or {})})
    daemon = Daemon(cfg, VirtualClock(), seed=seed, duration_s=duration_s)
    out = DaemonRun(daemon=daemon, summary={})
    out.truth = []  # type: ignore[attr-defined]

    def record(step: Any) -> None:
        out.steps.append(step)
        out.truth.append(daemon.world.truth_at(step.t_ns))  # type: ignore[attr-defined]

    daemon.observers.append(TickHook(record))
    setup(daemon, out)
    out.summary = run(daemon.run(), daemon.clock)
    return out


# ---------------------------------------------------------------------------------------------------- stalls


def _stalls(daemon: Daemon, out: DaemonRun) -> None:
    """At the first tick at/after each stall time, hold the loop for the stall (the clock moves, nothing runs)."""
    pending = [(SHORT_STALL_AT_S, SHORT_STALL_MS), (LONG_STALL_AT_S, LONG_STALL_MS)]
    out.stalls = []  # type: ignore[attr-defined]

    def stall(step: Any) -> None:
        if pending and out.t_s(step.t_ns) >= pending[0][0]:
            _, ms = pending.pop(0)
            daemon.clock.advance(ms * MS)  # type: ignore[attr-defined]
            out.stalls.append((step.t_ns, daemon.clock.now_ns()))  # type: ignore[attr-defined]

    daemon.observers.append(TickHook(stall))


# The car's threshold (car.toml keeps the default 3 = 30 ms); the shipped sim config tolerates 20 on a shared VM.
CAR_MISSES = {"controller": {"supervisor": {"max_consecutive_misses": 3}}}


@pytest.fixture(scope="module")
def stalled() -> DaemonRun:
    # 4 s after the long stall: the controlled stop from the drift takes 1.4-2.0 s (how fast the car is then), and
    # the run must see it end in the fault mode
    return run_with(9.5, _stalls, overrides=CAR_MISSES)


def _first_after(r: DaemonRun, t_ns: int) -> Any:
    return next(s for s in r.steps if s.t_ns > t_ns)


def test_a_20ms_loop_stall_is_counted_and_the_drift_goes_on(stalled, fault_row):
    r = stalled
    begin, resumed = r.stalls[0]
    assert r.t_s(begin) >= SHORT_STALL_AT_S and (resumed - begin) == SHORT_STALL_MS * MS
    assert "drift" in {s.mode for s in r.steps if r.t_s(s.t_ns) < SHORT_STALL_AT_S}  # it stalled a drifting car
    after = _first_after(r, begin)
    # The tick after the stall: the lost deadline counted, served on the grid (no catch-up burst), late by the rest.
    assert after.t_ns == resumed
    missed_short = (SHORT_STALL_MS * MS - 10 * MS) // (10 * MS)
    gap_ticks = [s for s in r.steps if begin < s.t_ns <= begin + 40 * MS]
    assert len(gap_ticks) == 4 - missed_short  # 40 ms after the stall began: 4 slots, 1 of them lost
    # No failsafe between the two stalls, the car drove on, never on a stale estimate.
    assert {s.mode for s in r.steps if SHORT_STALL_AT_S <= r.t_s(s.t_ns) < LONG_STALL_AT_S} == {"drift"}
    assert driven_without_fresh_estimate(r) == []
    assert r.summary["control"]["deadline_misses"] >= missed_short
    # The stall is shorter than the fusion horizon (80 ms): at most a slow D435i fix comes in late (dropped, counted).
    late = r.summary["estimator"]["late"]
    assert sum(late.values()) <= 2 and set(late) <= {"d435i"}, late
    fault_row(Row(group="control loop",
                  fault=f"event loop blocked {SHORT_STALL_MS} ms at steady drift (virtual clock advanced by a hook)",
                  reaction=f"ticker skips and counts {missed_short} deadline, resumes on the grid (no burst); "
                           "under the car's max_consecutive_misses (3): drift held, no tick drove on a stale "
                           f"estimate; late samples in the run (dropped, counted): {sum(late.values())}",
                  latency="counted on the first tick after the stall (0 ms after the loop resumed)",
                  nothing_lost=True, ends_safe=r.ends_safe()))


def test_a_50ms_loop_stall_trips_deadline_misses_into_a_controlled_stop(stalled, fault_row):
    r = stalled
    begin, resumed = r.stalls[1]
    assert (resumed - begin) == LONG_STALL_MS * MS
    missed_long = (LONG_STALL_MS * MS - 10 * MS) // (10 * MS)
    assert missed_long >= 3
    ev = next(ev for ev in r.events() if ev.t_ns >= begin and str(ev.to_mode) == "stopping")
    assert "deadline" in ev.reason or "missing deadlines" in ev.reason, ev.reason
    latency_ms = (ev.t_ns - resumed) / MS
    assert 0.0 <= latency_ms <= 10.0  # the first tick after the loop resumed (at most one period later)
    assert "deadline_misses" in r.summary["faults"] or any("deadline" in f for f in r.summary["faults"])
    # Controlled stop, then no more driving; never drove on a stale estimate, ended neutral.
    assert not any(s.mode in ("entry", "drift") for s in r.steps if s.t_ns > resumed)
    assert driven_without_fresh_estimate(r) == []
    assert r.summary["control"]["deadline_misses"] >= missed_long + 1
    assert r.ends_safe() and r.summary["mode_final"] == "fault"
    late = r.summary["estimator"]["late"]
    assert sum(late.values()) <= 2 and set(late) <= {"d435i"}, late
    stop_done = next((s.t_ns for s in r.steps if s.t_ns > ev.t_ns and s.mode != "stopping"), None)
    stop_s = (stop_done - ev.t_ns) / NS_PER_S if stop_done else math.nan
    fault_row(Row(group="control loop",
                  fault=f"event loop blocked {LONG_STALL_MS} ms at steady drift",
                  reaction=f"{missed_long} deadlines missed in a row >= max_consecutive_misses (3): deadline_misses "
                           f"failsafe, controlled stop ({stop_s:.2f} s) then fault; never drove on a stale estimate; "
                           f"late samples in the run (dropped, counted): {sum(late.values())}",
                  latency=f"{latency_ms:.1f} ms after the loop resumed (first tick)",
                  nothing_lost=True, ends_safe=r.ends_safe()))


# ---------------------------------------------------------------------------------------------------- clock jumps


def _jumps(daemon: Daemon, out: DaemonRun) -> None:
    """ZED samples stamped +1 s, then -1 s, in their windows (t_recv_ns untouched: the host got them on time)."""
    push = daemon._push
    out.jumped = {"fwd": 0, "back": 0}  # type: ignore[attr-defined]

    def jumped(sample: Any) -> None:
        if isinstance(sample, PoseSample):
            t = out.t_s(daemon.clock.now_ns())
            if JUMP_FWD[0] <= t < JUMP_FWD[1]:
                sample = dataclasses.replace(sample, t_ns=sample.t_ns + NS_PER_S)
                out.jumped["fwd"] += 1  # type: ignore[attr-defined]
            elif JUMP_BACK[0] <= t < JUMP_BACK[1]:
                sample = dataclasses.replace(sample, t_ns=sample.t_ns - NS_PER_S)
                out.jumped["back"] += 1  # type: ignore[attr-defined]
        push(sample)

    daemon._push = jumped  # type: ignore[method-assign]


def test_a_sensor_clock_jumping_1s_either_way_is_refused_and_counted(fault_row):
    r = run_with(6.5, _jumps)
    q = r.daemon.pipeline.queue.counters()
    n_fwd, n_back = r.jumped["fwd"], r.jumped["back"]
    assert n_fwd >= 40 and n_back >= 40  # ZED at 100 Hz over 0.5 s windows
    # Every jumped sample refused and counted by kind; nothing else of the ZED's refused.
    assert q["future"].get("zed", 0) == n_fwd
    assert q["backwards"].get("zed", 0) + q["late"].get("zed", 0) == n_back
    assert q["duplicate"].get("zed", 0) == 0
    # The estimate stays sane: position error against truth during and after the windows like before them.
    def errs(a: float, b: float) -> list[float]:
        return [math.hypot(s.estimate.x_m - tr.x_m, s.estimate.y_m - tr.y_m)
                for s, tr in zip(r.steps, r.truth, strict=True)
                if a <= r.t_s(s.t_ns) < b and s.estimate is not None and s.estimate.valid]
    before = max(errs(2.5, JUMP_FWD[0]))
    during = max(errs(JUMP_FWD[0], JUMP_BACK[1] + 0.5))
    assert during <= max(0.15, 2.0 * before), (before, during)
    assert {s.mode for s in r.steps if JUMP_FWD[0] <= r.t_s(s.t_ns) < JUMP_BACK[1] + 0.5} == {"drift"}
    assert r.summary["faults"] == []
    assert driven_without_fresh_estimate(r) == []
    assert r.ends_safe()
    # The daemon's own clock cannot jump: CLOCK_MONOTONIC, not adjustable by NTP or settimeofday.
    info = time.get_clock_info("monotonic")
    assert not info.adjustable and "CLOCK_MONOTONIC" in info.implementation
    assert MonotonicClock.now_ns.__code__.co_names == ("time", "monotonic_ns")  # the car's clock reads it
    fault_row(Row(group="control loop",
                  fault="ZED time stamps jump +1 s for 0.5 s, then -1 s for 0.5 s, at steady drift",
                  reaction=f"queue refuses and counts them: {n_fwd} future, {n_back} backwards; the estimate "
                           f"holds (max position error {during:.3f} m vs {before:.3f} m before), drift held. The "
                           "daemon's own clock is CLOCK_MONOTONIC (not adjustable: it cannot jump)",
                  latency="0 ms (refused at push)", nothing_lost=True, ends_safe=r.ends_safe()))
