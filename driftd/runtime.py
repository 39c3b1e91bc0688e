"""The supervisor: opens the devices, runs every task in one TaskGroup, and always ends with the car safe.

Shape::

    devices (AsyncExitStack, opened in order pose, rgbd, imu, actuator; closed in reverse)
    TaskGroup:
      ingest_pose / ingest_rgbd (frames -> anchor fixes) / ingest_imu / ingest_feedback  -> MeasurementQueue
      estimator   (drains the queue at the fusion horizon into the EKF core)
      control     (100 Hz absolute deadlines: estimate -> supervisor/controller -> actuator)
      truth       (simulation only: truth at 120 Hz for the summary and the recorder)
      status      (periodic status line / log summary / sd_notify)
      stopper     (duration limit)

Every end goes through the same path: the stop event is set (SIGTERM/SIGINT, ``--duration``, a fatal task error),
all tasks are cancelled, the actuator is sent neutral (brake when the controller had latched a fault), then the
devices close in reverse order. A task that raises takes the others down with it, and the exit path still sends
neutral; the error is then re-raised for a non-zero exit.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import ctypes
import math
import os
import resource
import sys
from collections.abc import AsyncIterator, Callable
from typing import Any

from driftd import logs
from driftd.commands import CommandServer
from driftd.config import DaemonConfig
from driftd.pipeline import Pipeline
from driftd.queue import MeasurementQueue
from driftd.sdnotify import WatchdogGate
from driftd.summary import SummaryCollector, empty
from driftd.telemetry import TelemetryBus, anchor_message, event_message, state_message
from driftd.timing import Histogram, Ticker
from hal import registry
from hal.clock import Clock, perf_ns
from hal.context import DriverContext
from hal.errors import DeviceLostError, DeviceOpenError, HalError
from hal.samples import ActuatorCommand
from hal.sim.faults import FaultSchedule

if sys.version_info >= (3, 11):
    from asyncio import TaskGroup
else:  # pragma: no cover
    from taskgroup import TaskGroup

NS = 1_000_000_000
MCL_CURRENT, MCL_FUTURE = 1, 2  # <sys/mman.h>


class StartupError(RuntimeError):
    """The daemon could not start: the message is one line naming what failed."""


class Daemon:
    """One run of driftd. ``run()`` returns the summary dict; ``request_stop(reason)`` ends it safely."""

    def __init__(self, cfg: DaemonConfig, clock: Clock, *, seed: int = 0, duration_s: float | None = None,
                 status: Callable[[str], None] | None = None, notifier: Any = None,
                 record: str | None = None) -> None:
        self.cfg = cfg
        self.record_path = record  # MCAP flight recording (driftd/recorder.py); None: off, nothing on the tick
        self.clock = clock
        self.seed = seed
        self.duration_s = duration_s
        self.log = logs.get("runtime")
        self.status_sink = status
        self.notifier = notifier
        self.stop_event = asyncio.Event()
        self.stop_reason = ""
        self.queue = MeasurementQueue(cfg.component("queue"))
        self._pushed = asyncio.Event()
        self.devices: dict[str, Any] = {}
        self.world: Any = None
        self.pipeline: Pipeline | None = None
        self.collector = SummaryCollector()
        self.tick_compute = Histogram()
        # t_recv_ns of the newest (by t_ns) measurement fused so far, and per command its age when the send returned
        # (the queue's fusion horizon is most of it: a sample is fused once older than now - horizon_s).
        self.sensor_to_command = Histogram(bin_ns=10_000, max_ns=NS)
        self._newest_fused_recv_ns = 0
        self._detect_executor: concurrent.futures.ThreadPoolExecutor | None = None
        self.ticker: Ticker | None = None
        self.last_command: ActuatorCommand | None = None
        self.commands_sent = 0
        self.link_ok = True
        self.t_start_ns = 0
        self.drift_since_ns: int | None = None
        self.hooks: list[Callable[[Any], None]] = []  # called with each ControlStep (telemetry, recorder)
        self.telemetry: TelemetryBus | None = None
        self.commands: CommandServer | None = None  # the cmd queryable, on the telemetry session
        self.recorder: Any = None
        self._last_good_tick_ns: int | None = None
        self._ready = False
        self._watchdog: WatchdogGate | None = None
        if notifier is not None and notifier.watchdog_interval_ns:
            self._watchdog = WatchdogGate(notifier.watchdog_interval_ns, max_stall_ns=int(5 * cfg.loop.period_s * NS))

    # ------------------------------------------------------------------------------------------------ lifecycle

    def request_stop(self, reason: str) -> None:
        if not self.stop_event.is_set():
            self.stop_reason = reason
            self.log.info("stop_requested", reason=reason)
            self.stop_event.set()

    async def run(self) -> dict[str, Any]:
        wall0 = perf_ns()
        ru0 = resource.getrusage(resource.RUSAGE_SELF)
        self.t_start_ns = self.clock.now_ns()
        async with contextlib.AsyncExitStack() as stack:
            self.pipeline = Pipeline(self.cfg, self.t_start_ns)
            self.collector.set_reference(*self.pipeline.reference())
            if self.record_path is not None:
                self._open_recorder(stack)
            if self.cfg.telemetry.enabled:
                self.telemetry = TelemetryBus(self.cfg.telemetry, self.cfg.car.id)
                try:
                    self.telemetry.open()
                except OSError as exc:
                    raise StartupError(str(exc)) from exc
                stack.callback(self.telemetry.close)
                try:
                    self.commands = CommandServer.for_daemon(self)
                except OSError as exc:  # KeyFileError: missing or too open key file
                    raise StartupError(str(exc)) from exc
                stack.callback(self.commands.close)
            await self._open_devices(stack)
            self._realtime_setup(stack)
            self.log.info("started", car=self.cfg.car.id, simulated=self.cfg.simulated, seed=self.seed,
                          virtual_time=self.clock.virtual)
            tasks: list[asyncio.Task[Any]] = []
            try:
                async with TaskGroup() as tg:
                    spawn = tasks.append
                    spawn(tg.create_task(self._ingest("zed", self.devices["pose"].poses()), name="ingest_pose"))
                    spawn(tg.create_task(self._ingest_rgbd(), name="ingest_rgbd"))
                    spawn(tg.create_task(self._ingest("imu", self.devices["imu"].samples()), name="ingest_imu"))
                    spawn(tg.create_task(self._ingest("wheel", self.devices["actuator"].feedback()),
                                         name="ingest_feedback"))
                    spawn(tg.create_task(self._estimator(), name="estimator"))
                    spawn(tg.create_task(self._control(), name="control"))
                    spawn(tg.create_task(self._status(), name="status"))
                    if self.telemetry is not None:
                        spawn(tg.create_task(self.telemetry.run(), name="telemetry"))
                    if self.recorder is not None:
                        spawn(tg.create_task(self.recorder.run(), name="recorder"))
                    if self.duration_s is not None:
                        spawn(tg.create_task(self._stopper(self.duration_s), name="stopper"))
                    await self.stop_event.wait()
                    for t in tasks:
                        t.cancel()
            finally:
                if self.notifier is not None:
                    self.notifier.stopping()
                await self._final_command()
        summary = self.summary()
        wall_ns = perf_ns() - wall0
        summary["wall_s"] = round(wall_ns / 1e9, 3)
        summary["process"] = process_block(ru0, resource.getrusage(resource.RUSAGE_SELF), wall_ns)
        self.log.info("stopped", reason=self.stop_reason, mode=summary["mode_final"],
                      commands_sent=self.commands_sent)
        return summary

    def _open_recorder(self, stack: contextlib.AsyncExitStack) -> None:
        from driftd.recorder import Recorder

        assert self.pipeline is not None
        rec = Recorder(self.record_path)
        truth = None
        if self.cfg.simulated:  # the world is built with the devices, later: look it up at each tick
            def truth(t_ns: int) -> Any:
                return self.world.truth_at(t_ns) if self.world is not None else None
        try:
            rec.open(self.cfg, seed=self.seed, t0_ns=self.t_start_ns, virtual_time=self.clock.virtual, truth=truth)
        except OSError as exc:
            raise StartupError(f"recording {self.record_path!r} not opened: {exc}") from exc
        stack.callback(lambda: rec.close(self.stop_reason))
        # Operator commands reach the pipeline through this attribute (CommandServer.for_daemon reads it next).
        self.pipeline.command = rec.wrap_command(self.pipeline.command)  # type: ignore[method-assign]
        self.recorder = rec

    def _realtime_setup(self, stack: contextlib.AsyncExitStack) -> None:
        """Real time only, once the devices are open: ``loop.mlockall``, ``loop.cpu``, ``loop.realtime_priority``.

        Affinity and SCHED_FIFO are per thread on Linux: they are set on the event loop's thread *after* the devices
        and Zenoh started theirs, so those keep the default policy and every core. The frame-detection worker is
        started here on its own executor, back at SCHED_OTHER and off ``loop.cpu``: OpenCV at the loop's priority
        on the loop's core would delay its wake-ups by a frame's detection (~1 ms). A refusal (no CAP_SYS_NICE,
        CAP_IPC_LOCK, a CPU not in the cpuset) is logged and the daemon runs on without it.
        (bench/bench_realtime.py and docs/realtime.md measure each choice.)
        """
        if self.clock.virtual:
            return
        loop_cfg = self.cfg.loop
        mlock, cpu = loop_cfg.mlockall, loop_cfg.cpu
        prio = int(loop_cfg.realtime_priority)
        if mlock:
            libc = ctypes.CDLL(None, use_errno=True)
            if libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
                self.log.info("memory_locked")
            else:
                self.log.warning("memory_lock_refused", error=os.strerror(ctypes.get_errno()))
        if cpu >= 0:
            try:
                os.sched_setaffinity(0, {cpu})
                self.log.info("loop_cpu_set", cpu=cpu)
            except (OSError, AttributeError) as exc:
                self.log.warning("loop_cpu_refused", cpu=cpu, error=str(exc))
                cpu = -1
        if prio > 0:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
                self.log.info("realtime_priority_set", policy="fifo", priority=prio)
            except (OSError, AttributeError) as exc:  # no CAP_SYS_NICE / RLIMIT_RTPRIO: run on, say so
                self.log.warning("realtime_priority_refused", priority=prio, error=str(exc))
        others = set(range(os.cpu_count() or 1)) - {cpu} if cpu >= 0 else set()
        self._detect_executor = concurrent.futures.ThreadPoolExecutor(
            1, thread_name_prefix="driftd-detect", initializer=_worker_thread_setup, initargs=(others,))
        stack.callback(self._detect_executor.shutdown, wait=False, cancel_futures=True)

    async def _open_devices(self, stack: contextlib.AsyncExitStack) -> None:
        faults = FaultSchedule(self.cfg.faults, t0_ns=self.t_start_ns)
        if self.cfg.simulated:
            from hal.sim.world import SimWorld

            self.world = SimWorld(self.cfg.component("sim"), self.clock, self.seed)
        ctx = DriverContext(clock=self.clock, world=self.world, seed=self.seed, faults=faults)
        for role in ("pose", "rgbd", "imu", "actuator"):
            dc = self.cfg.devices[role]
            cls = registry.resolve(role, dc.driver)
            device = cls(dc.params, ctx) if dc.params is not None else cls(ctx)
            try:
                await device.open()
            except (HalError, OSError) as exc:
                raise StartupError(f"{role} device {dc.driver!r} did not open: {exc}") from exc
            stack.push_async_callback(self._close_device, role, device)
            self.devices[role] = device

    async def _close_device(self, role: str, device: Any) -> None:
        try:
            await device.close()
        except Exception as exc:  # closing must never hide the original error or skip the next device
            self.log.warning("device_close_failed", role=role, error=str(exc))

    async def _final_command(self) -> None:
        """Neutral (or brake after a latched fault) to the actuator: the last thing every run sends."""
        actuator = self.devices.get("actuator")
        if actuator is None:
            return
        now = self.clock.now_ns()
        brake = self.pipeline is not None and self.pipeline.wants_brake(now)
        cmd = ActuatorCommand.braking(now) if brake else ActuatorCommand.neutral(now)
        try:
            await actuator.send(cmd)
            self.last_command = cmd
            self.log.info("final_command", steering_rad=cmd.steering_rad, wheel_speed_rad_s=cmd.wheel_speed_rad_s,
                          brake=cmd.brake)
        except (HalError, OSError) as exc:
            self.log.error("final_command_failed", error=str(exc), note="the ESC's own time-out releases the motor")

    # ------------------------------------------------------------------------------------------------ tasks

    async def _stopper(self, duration_s: float) -> None:
        await self.clock.sleep_until(self.t_start_ns + int(duration_s * NS))
        self.request_stop("duration")

    def _push(self, sample: Any) -> None:
        now = self.clock.now_ns()
        self.queue.push(sample, now)
        if self.recorder is not None:
            self.recorder.push(sample, now)
        self._pushed.set()

    async def _ingest(self, source: str, stream: AsyncIterator[Any]) -> None:
        try:
            async for sample in stream:
                self._push(sample)
        except DeviceLostError as exc:
            self._source_lost(source, exc)

    async def _ingest_rgbd(self) -> None:
        assert self.pipeline is not None
        detect = self.pipeline.detect_fixes
        try:
            async for frame in self.devices["rgbd"].frames():
                if self.clock.virtual:
                    fixes = detect(frame)
                else:  # keep the 100 Hz loop free while OpenCV works (it releases the GIL)
                    fixes = await asyncio.get_running_loop().run_in_executor(self._detect_executor, detect, frame)
                for fix in fixes:
                    self._push(fix)
                if self.telemetry is not None:
                    self.telemetry.tap("anchor", frame.t_ns, anchor_message(frame, fixes))
        except DeviceLostError as exc:
            self._source_lost("d435i", exc)

    def _source_lost(self, source: str, exc: Exception) -> None:
        if self.stop_event.is_set():  # the stream ended because we are closing it
            return
        self.log.error("source_lost", source=source, error=str(exc))
        # The position-lost failsafe and the stale-estimate check take it from here.

    async def _estimator(self) -> None:
        assert self.pipeline is not None
        fuse = self.pipeline.fuse
        loop = asyncio.get_running_loop()
        while True:
            now = self.clock.now_ns()
            ready = self.queue.pop_due(now)
            if ready and self.recorder is not None:
                self.recorder.fuse(now, len(ready))
            for m in ready:
                fuse(m)
            if ready:  # released in t_ns order: the last is the newest observation of the car in the estimate
                self._newest_fused_recv_ns = ready[-1].t_recv_ns
            self._pushed.clear()
            due = self.queue.next_due_ns()
            # Wake on a new sample or when the oldest one comes due. A timer that sets the event, not
            # asyncio.wait_for: on 3.11 wait_for can swallow a cancellation that races its time-out, which left
            # this task waiting forever at shutdown (and the daemon hung after SIGTERM).
            timer = None if due is None else loop.call_at(due / NS, self._pushed.set)
            try:
                await self._pushed.wait()
            finally:
                if timer is not None:
                    timer.cancel()

    async def _control(self) -> None:
        assert self.pipeline is not None
        period_ns = int(self.cfg.loop.period_s * NS)
        self.ticker = ticker = Ticker(self.clock, period_ns)
        actuator = self.devices["actuator"]
        settle_ns = int(self.cfg.run.settle_s * NS)
        while True:
            tick = await ticker.next()
            c0 = perf_ns()
            link_ok = self.link_ok
            newest_recv_ns = self._newest_fused_recv_ns  # the estimate below is built from these measurements
            step = self.pipeline.control(tick.woke_ns, missed=tick.missed_before, link_ok=link_ok)
            self.tick_compute.add(perf_ns() - c0)
            if self.recorder is not None:
                self.recorder.tick(step, tick.missed_before, link_ok)
            try:
                await actuator.send(step.command)
                if newest_recv_ns:
                    self.sensor_to_command.add(self.clock.now_ns() - newest_recv_ns)
                self.commands_sent += 1
                self.last_command = step.command
                if not self.link_ok:
                    self.log.info("actuator_link_restored")
                self.link_ok = True
            except DeviceLostError as exc:
                if self.link_ok:
                    self.log.error("actuator_link_lost", error=str(exc))
                self.link_ok = False
            if self.world is not None:
                if step.mode == "drift" and self.drift_since_ns is None:
                    self.drift_since_ns = tick.woke_ns
                if self.drift_since_ns is not None and tick.woke_ns >= self.drift_since_ns + settle_ns:
                    self.collector.add(tick.woke_ns, self.world.truth_at(tick.woke_ns), step.estimate)
            if not self._ready and step.estimate is not None and step.estimate.valid:
                # systemd's READY: devices open and the first estimate exists (the car can be driven from here).
                self._ready = True
                self.log.info("ready", t_s=round((tick.woke_ns - self.t_start_ns) / NS, 3))
                if self.notifier is not None:
                    self.notifier.ready()
            if tick.missed_before == 0:
                self._last_good_tick_ns = tick.woke_ns
            watchdog = self._watchdog
            if self._ready and watchdog is not None and watchdog.update(tick.woke_ns, self._last_good_tick_ns,
                                                                        tick.missed_before):
                self.notifier.watchdog()
            if self.telemetry is not None:
                self.telemetry.tap("state", tick.woke_ns, state_message(step))
                for ev in step.output.events:
                    self.telemetry.tap("event", ev.t_ns, event_message(ev))
            for hook in self.hooks:
                hook(step)

    async def _status(self) -> None:
        interval_ns = int(self.cfg.run.status_interval_s * NS)
        k = 1
        while True:
            await self.clock.sleep_until(self.t_start_ns + k * interval_ns)
            k += 1
            line = self.status_line()
            if (k - 1) * interval_ns % NS < interval_ns and (self.telemetry is not None or self.recorder is not None):
                diag = self.diag()
                if self.telemetry is not None:
                    self.telemetry.tap("diag", self.clock.now_ns(), diag)
                if self.recorder is not None:
                    self.recorder.diag(self.clock.now_ns(), diag)
            if self.status_sink is not None:
                self.status_sink(line)
            if self.notifier is not None:
                self.notifier.status(line)

    # ------------------------------------------------------------------------------------------------ reports

    def status_line(self) -> str:
        assert self.pipeline is not None
        p = self.pipeline
        t = (self.clock.now_ns() - self.t_start_ns) / NS
        est = p.last_estimate
        beta = f"{est.beta_rad:+.3f}" if est is not None and est.valid else "  -   "
        r = f"{est.radius_m:.3f}" if est is not None and math.isfinite(est.radius_m) else "  -  "
        faults = ",".join(p.faults()) or "-"
        return (f"t={t:7.1f}s mode={p.mode():<9} circles={self.collector.circles() or 0:5.1f} beta={beta} "
                f"r={r} misses={self.ticker.missed if self.ticker else 0} faults={faults}")

    def diag(self) -> dict[str, Any]:
        """``driftd/<car>/diag`` (1 Hz): per-source counters, loop timing, queue depth, CPU seconds."""
        assert self.pipeline is not None
        # getrusage, not os.times(): the latter took 0.05-5 ms a call here (bench_scaling), on the loop, once a second.
        ru = resource.getrusage(resource.RUSAGE_SELF)
        lat = self.ticker.lateness.summary_ms() if self.ticker else {}
        return {
            "queue": self.queue.counters(), "queue_depth": len(self.queue), "queue_max_depth": self.queue.max_depth,
            "estimator": self.pipeline.estimator.summary(), "mode": self.pipeline.mode(),
            "loop_period_error_p99_ms": lat.get("p99_ms"), "loop_period_error_max_ms": lat.get("max_ms"),
            "deadline_misses": self.ticker.missed if self.ticker else 0,
            "tick_compute_p99_ms": self.tick_compute.summary_ms()["p99_ms"],
            "cpu_user_s": ru.ru_utime, "cpu_system_s": ru.ru_stime, "actuator_link_ok": self.link_ok,
            "devices": {role: dev.health().state.value for role, dev in self.devices.items()},
            "telemetry_dropped": self.telemetry.dropped if self.telemetry else 0,
            "commands": self.commands.counters() if self.commands else None,
            "recorder": self.recorder.counters() if self.recorder is not None else None,
        }

    def summary(self) -> dict[str, Any]:
        s = empty()
        now = self.clock.now_ns()
        s["sim_duration_s"] = round((now - self.t_start_ns) / NS, 3)
        s["seed"] = self.seed
        p = self.pipeline
        if p is not None:
            ref = p.reference()
            self.collector.set_reference(*ref)
            s["mode_final"] = p.mode()
            s["faults"] = p.faults()
            s["estimator"] = p.estimator_block(now - self.t_start_ns, self.queue)
        if self.world is not None:
            s["circles"] = self.collector.circles()
            s["truth"] = self.collector.truth_block()
            s["estimate"] = self.collector.estimate_block()
        if self.ticker is not None and self.ticker.ticks:
            rate = self.ticker.rate_hz()
            compute = self.tick_compute.summary_ms()
            latency = self.sensor_to_command.summary_ms()
            s["control"] = {
                "rate_hz": None if rate is None else round(rate, 3),
                "period_error_p99_ms": self.ticker.lateness.summary_ms()["p99_ms"],
                "deadline_misses": self.ticker.missed,
                "tick_compute_p50_ms": compute["p50_ms"],
                "tick_compute_p99_ms": compute["p99_ms"],
                "sensor_to_command_p50_ms": latency["p50_ms"],
                "sensor_to_command_p99_ms": latency["p99_ms"],
            }
        return s


def _worker_thread_setup(cpus: set[int]) -> None:
    """A worker thread of a real-time daemon: the default policy (it inherits the loop thread's SCHED_FIFO), and
    ``cpus`` (every core but the loop's) when the loop is pinned."""
    try:
        if os.sched_getscheduler(0) in (os.SCHED_FIFO, os.SCHED_RR):
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        if cpus:
            os.sched_setaffinity(0, cpus)
    except (OSError, AttributeError):  # not permitted or not Linux: the worker runs as it was started
        pass


def process_block(ru0: resource.struct_rusage, ru1: resource.struct_rusage, wall_ns: int) -> dict[str, float | None]:
    """The summary's ``process`` block: CPU seconds of every thread between two getrusage readings, their share of
    the wall time (1.0 = one core busy), and the peak resident set (ru_maxrss, KiB on Linux)."""
    user = ru1.ru_utime - ru0.ru_utime
    system = ru1.ru_stime - ru0.ru_stime
    return {"cpu_user_s": round(user, 3), "cpu_system_s": round(system, 3),
            "cpu_share": round((user + system) / (wall_ns / NS), 4) if wall_ns > 0 else None,
            "rss_peak_mb": round(ru1.ru_maxrss / 1024.0, 1)}


__all__ = ["Daemon", "DeviceOpenError", "StartupError", "process_block"]
