"""Fault matrix, group "bus": the Zenoh router a car publishes through goes away and comes back.

A real-time daemon (the simulated car, mock devices) runs in a thread with its telemetry session connected to a
``driftd router`` child process on loopback (tcp/127.0.0.1, multicast scouting off); a client session subscribes to
the car's state through the router. The router is killed (SIGKILL: gone, no goodbye) and restarted on the same port.
Every wait is on an event (a message arrived, a tick ran, the router printed that it started) with a time-out.
Latencies are real time on a shared machine: generous bounds.
"""

from __future__ import annotations

import itertools
import json
import signal
import socket
import subprocess
import sys
import threading
import time
from typing import Any

import pytest
import zenoh
from fault_matrix import Row

from driftd.bus.telemetry import RECONNECT_RETRY
from driftd.config import load
from driftd.observers import TickHook
from driftd.runtime import Daemon
from hal.clock import MonotonicClock, perf_ns, run
from hal.units import NS_PER_S

RELAXED = {"controller": {"supervisor": {"max_consecutive_misses": 100, "position_lost_s": 1.0}}}


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Router:
    """``driftd router --listen ENDPOINT`` as a child; ``start()`` returns once it logged router_started."""

    def __init__(self, endpoint: str) -> None:
        self.endpoint = endpoint
        self.proc: subprocess.Popen | None = None
        self.started_ns = 0

    def start(self, timeout_s: float = 20.0) -> None:
        started = threading.Event()
        self.proc = proc = subprocess.Popen([sys.executable, "-m", "driftd.cli", "router", "--listen", self.endpoint],
                                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)

        def drain() -> None:  # reads every line (a full pipe would block the router), flags the start
            assert proc.stderr is not None
            for line in proc.stderr:
                if "router_started" in line and not started.is_set():
                    self.started_ns = time.monotonic_ns()  # the daemon's MonotonicClock is this clock
                    started.set()
        threading.Thread(target=drain, daemon=True).start()
        if not started.wait(timeout_s):
            pytest.fail(f"router did not start on {self.endpoint} (exit {proc.poll()})")

    def kill(self) -> None:
        assert self.proc is not None
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(10)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(20)


class Car:
    """The daemon on a MonotonicClock in a thread; counts ticks and times every telemetry flush."""

    def __init__(self, endpoint: str) -> None:
        cfg = load(None, {**RELAXED, "telemetry": {"mode": "peer", "listen": [], "connect": [endpoint]}})
        self.clock = MonotonicClock(spin_ns=int(cfg.loop.spin_s * NS_PER_S))
        self.daemon = Daemon(cfg, self.clock, seed=1)
        self.ticks = 0
        self.modes: list[tuple[int, str]] = []
        self.reasons: list[str] = []
        self.tick_ns: list[int] = []
        self.flushes: list[tuple[int, int]] = []  # (start ns, duration ns) of each publisher flush
        self.tick = threading.Condition()
        self.error: BaseException | None = None
        self.loop: Any = None
        self.daemon.observers.append(TickHook(self._hook))
        self._thread = threading.Thread(target=self._main, name="car", daemon=True)

    def _hook(self, step: Any) -> None:
        tel = self.daemon.telemetry
        if self.ticks == 0 and tel is not None:
            flush = tel.flush

            def timed() -> None:
                t0 = perf_ns()
                flush()
                self.flushes.append((self.clock.now_ns(), perf_ns() - t0))
            tel.flush = timed  # the publisher task looks it up on every wake
        if not self.modes or self.modes[-1][1] != step.mode:
            self.modes.append((step.t_ns, step.mode))
            self.reasons.append(step.reason)
        self.tick_ns.append(step.t_ns)
        with self.tick:
            self.ticks += 1
            self.tick.notify_all()

    def _main(self) -> None:
        import asyncio

        async def main() -> Any:
            self.loop = asyncio.get_running_loop()
            return await self.daemon.run()
        try:
            run(main(), self.clock)
        except BaseException as exc:
            self.error = exc
            with self.tick:
                self.tick.notify_all()

    def start(self) -> None:
        self._thread.start()

    def wait_ticks(self, n: int, timeout_s: float = 30.0) -> None:
        with self.tick:
            target = self.ticks + n
            if not self.tick.wait_for(lambda: self.ticks >= target or self.error is not None, timeout_s):
                pytest.fail(f"the car ran fewer than {n} ticks in {timeout_s} s")
        assert self.error is None, repr(self.error)

    def wait_for(self, cond: Any, what: str, timeout_s: float = 30.0) -> None:
        with self.tick:
            if not self.tick.wait_for(lambda: cond() or self.error is not None, timeout_s):
                pytest.fail(f"the car never reached {what}: {self.modes} {self.reasons}")
        assert self.error is None, repr(self.error)

    def stop(self) -> None:
        if self.loop is not None and self._thread.is_alive():
            self.loop.call_soon_threadsafe(self.daemon.request_stop, "test")
        self._thread.join(30)
        assert not self._thread.is_alive(), "daemon thread did not stop"


class Watcher:
    """A client session subscribed to driftd/sim/state: ``arrived`` is set at each message."""

    def __init__(self, endpoint: str) -> None:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
        conf.insert_json5("listen/endpoints", "[]")
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("connect/retry", RECONNECT_RETRY)  # as a dashboard should: both ends retry
        self.session = zenoh.open(conf)
        self.times: list[int] = []
        self.cond = threading.Condition()
        self.clock = MonotonicClock()
        self.sub = self.session.declare_subscriber("driftd/sim/state", self._on)

    def _on(self, sample: Any) -> None:
        with self.cond:
            self.times.append(self.clock.now_ns())
            self.cond.notify_all()

    def wait_after(self, t_ns: int, n: int = 1, timeout_s: float = 20.0) -> int | None:
        """The arrival time of the first message after ``t_ns`` once ``n`` have arrived after it, or None."""
        with self.cond:
            ok = self.cond.wait_for(lambda: sum(1 for t in self.times if t > t_ns) >= n, timeout_s)
            return next(t for t in self.times if t > t_ns) if ok else None

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def test_router_gone_and_back(fault_row):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = Router(endpoint)
    router.start()
    car = Car(endpoint)
    watcher = None
    try:
        car.start()
        watcher = Watcher(endpoint)
        clock = car.clock
        assert watcher.wait_after(0, n=50) is not None, "no state through the router"
        car.wait_for(lambda: bool(car.modes) and car.modes[-1][1] == "drift", "drift")
        tel = car.daemon.telemetry
        assert tel is not None
        published0, ticks0 = tel.published, car.ticks
        t_kill = clock.now_ns()
        router.kill()
        car.wait_ticks(100)  # about a second of control with no router
        during = [d for t, d in car.flushes if t > t_kill]
        t_spawn = clock.now_ns()  # from here the router's own start-up competes for the same core
        router.start()
        t_restart = router.started_ns  # the router's Python start-up is not the bus's reconnect time
        t_back = watcher.wait_after(t_spawn, n=20)
        assert t_back is not None, "telemetry never came back through the restarted router"
        t_resume = watcher.wait_after(t_spawn)  # may precede the router's log line: it listens before it logs
        assert t_resume is not None
        car.wait_ticks(10)
        outage_ticks = car.ticks - ticks0
        published = tel.published - published0
        errors = tel.errors
    finally:
        if watcher is not None:
            watcher.close()
        car.stop()
        router.stop()
    resume_ms = max(0.0, (t_resume - t_restart) / 1e6)

    def max_gap_ms(a: int, b: int) -> float:
        ts = [t for t in car.tick_ns if a <= t <= b]
        return max((y - x for x, y in itertools.pairwise(ts)), default=0) / 1e6
    gap_before, gap_during = max_gap_ms(0, t_kill), max_gap_ms(t_kill, t_spawn)
    gaps = (f"longest tick gap {gap_before:.0f} ms before the kill, {gap_during:.0f} ms while the router was gone "
            "(a loaded shared core)")
    got_before_kill = [t for t in watcher.times if t <= t_kill]
    assert got_before_kill and not [t for t in watcher.times if t_kill + NS_PER_S // 10 < t <= t_spawn]  # it was gone
    # Control unaffected: it ticked on and kept publishing (puts went nowhere, never blocked), no failsafe fired.
    assert outage_ticks >= 100 and published >= outage_ticks
    # A put that blocked on the missing router would take its congestion time-out (~1 s); preemption on the
    # shared machine adds a few tens of ms at worst.
    assert during and max(during) < 250 * 1_000_000, f"a publisher flush took {max(during) / 1e6:.1f} ms"
    assert [m for t, m in car.modes if t <= t_kill][-1] == "drift"
    assert [m for t, m in car.modes if t > t_kill] == [], (car.modes, car.reasons, t_kill, t_restart)  # no failsafe
    assert resume_ms <= 2000.0  # retry at most every 1 s on both ends, + slack
    fault_row(Row("bus", "Zenoh router killed (SIGKILL) under a publishing car, restarted on the same port ~1 s later",
                  f"control unaffected: ticked on in drift, {published} messages put while the router was away or "
                  f"coming back (dropped by the DROP policy, {errors} put errors), longest publisher flush "
                  f"{max(during) / 1e6:.2f} ms, {gaps}; the car's peer session "
                  "and the watcher's client session (both with driftd.bus.telemetry.RECONNECT_RETRY) reconnect on "
                  "their own, state flows again",
                  f"state back {resume_ms:.0f} ms after the router logged its start "
                  f"({(t_resume - t_spawn) / 1e6:.0f} ms after its spawn, its own Python start-up included) (real)",
                  False, True))


def test_car_and_router_sessions_retry_a_lost_endpoint_within_a_second():
    """The fix the row above measures: zenoh's default (1 s doubling to 4 s) left 1.4-2.7 s of dark bus."""
    from driftd.bus.router import router_config
    from driftd.bus.telemetry import zenoh_config

    params = load(None, {"telemetry": {"connect": ["tcp/127.0.0.1:7448"]}}).telemetry
    for conf in (zenoh_config(params), router_config(["tcp/127.0.0.1:7448"], [])):
        retry = json.loads(conf.get_json("connect/retry"))
        assert retry["period_init_ms"] <= 250 and retry["period_max_ms"] <= 1000
