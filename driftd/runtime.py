"""The supervisor: opens the devices, runs every task in one TaskGroup, and always ends with the car safe.

Shape::

    recorder, telemetry + cmd queryable, devices (AsyncExitStack, devices opened in order pose, rgbd, imu,
    actuator; everything closed in reverse; in real time, when every one is a mock, the simulated world in its own
    process, hal/sim/process.py), then the real-time setup (driftd/realtime.py, real time only: the loop's policy,
    its helper threads', the garbage collector's)
    TaskGroup:
      ingest_pose / ingest_rgbd (frames -> anchor fixes) / ingest_imu / ingest_feedback  -> Pipeline.push
      estimator   (Pipeline.fuse_due at the fusion horizon: the pipeline's queue into the EKF core; in real time in
                   batches bounded in time, ``loop.fuse_budget_s``)
      control     (100 Hz absolute deadlines: estimate -> supervisor/controller -> actuator)
      status      (periodic status line, 1 Hz diag)
      stopper     (duration limit)
      one task per observer with a ``run`` (telemetry publisher, recorder writer)

The taps are observers (driftd/observers.py): telemetry, recorder, the simulation's summary, systemd and the tests'
hooks are told of every push, fusion, frame, tick, operator command, diag, status line and the stop through
per-hook lists; operator commands reach the pipeline through :meth:`Daemon.command` only.

Every end goes through the same path: the stop event is set (a stop signal: SIGTERM, SIGINT, SIGHUP ... see
driftd/signals.py; ``--duration``; a fatal task error),
all tasks are cancelled, the actuator is sent neutral (brake when the controller had latched a fault), then the
devices close in reverse order. A task that raises takes the others down with it, and the exit path still sends
neutral; the error is then re-raised for a non-zero exit.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import resource
import sys
from collections.abc import AsyncIterator, Callable, Sequence
from typing import Any

from driftd import logs, realtime
from driftd.actuation import ActuatorPath
from driftd.bus.commands import CommandServer
from driftd.bus.telemetry import TelemetryBus, TelemetryTap
from driftd.config import ROLES, DaemonConfig, DeviceConfig  # ROLES: the order devices open (close: reverse)
from driftd.control.modes import CommandResult
from driftd.observers import Observer, Taps, bind
from driftd.pipeline import Pipeline
from driftd.script import CommandScript, ScriptedCommand
from driftd.sdnotify import Notifier, SystemdTap
from driftd.summary import SummaryCollector, SummaryTap, empty
from driftd.timing import Histogram, Ticker
from hal import registry
from hal.clock import Clock, perf_ns
from hal.context import DriverContext
from hal.errors import DeviceLostError, DeviceOpenError, HalError
from hal.samples import ROLE_SOURCES, ActuatorCommand
from hal.sim.faults import FaultSchedule
from hal.units import NS_PER_S

if sys.version_info >= (3, 11):
    from asyncio import TaskGroup
else:  # pragma: no cover
    from taskgroup import TaskGroup

_PREPARE_LEAD_NS = 20_000
"""How far inside the tick's guard the estimator's timer wakes it to prepare (a timer may fire a little early)."""
_PREPARE_MARGIN_NS = 50_000
"""How long before the ticker's wake-up (``loop.spin_s`` before the deadline) the last preparing callback must end:
the loop's turn back to the ticker (a callback still running then makes the tick late)."""
_PREPARE_SAMPLES = 2
"""Horizon samples the output predictor takes per loop callback ahead of a tick (``Daemon._prepare_tick``): two
steps and two updates, ~0.1 ms; more would make that callback the loop's longest."""


class StartupError(RuntimeError):
    """The daemon could not start: the message is one line naming what failed."""


class Daemon:
    """One run of driftd. ``run()`` returns the summary dict; ``request_stop(reason)`` ends it safely.

    The taps (telemetry, recorder, the simulation's summary, systemd, the CLI's status line) are observers
    (driftd/observers.py) that ``run()`` adds to ``observers``; tests append their own before ``run()``.
    """

    def __init__(self, cfg: DaemonConfig, clock: Clock, *, seed: int = 0, duration_s: float | None = None,
                 status: Callable[[str], None] | None = None, notifier: Notifier | None = None,
                 record: str | None = None, observers: Sequence[Observer] = ()) -> None:
        self.cfg = cfg
        self.record_path = record  # MCAP flight recording (driftd/recording/recorder.py); None: off
        self.clock = clock
        self.seed = seed
        self.duration_s = duration_s
        self.log = logs.get("runtime")
        self.notifier = notifier if notifier is not None else Notifier(None)
        self.observers: list[Observer] = list(observers)
        if status is not None:
            self.observers.append(_StatusSink(status))
        self.stop_event = asyncio.Event()
        self.stop_reason = ""
        self._pushed = asyncio.Event()
        self.devices: dict[str, Any] = {}
        self.world: Any = None
        self.pipeline: Pipeline | None = None
        self.collector = SummaryCollector()
        self.tick_compute = Histogram()
        # t_recv_ns of the newest (by t_ns) measurement fused so far, and per command its age when the send returned
        # (the queue's fusion horizon is most of it: a sample is fused once older than now - horizon_s).
        self.sensor_to_command = Histogram(bin_ns=10_000, max_ns=NS_PER_S)
        self._newest_fused_recv_ns = 0
        self._sim_process: Any = None  # real time, every device a mock: hal.sim.process.SimProcess
        self._detect_executor: Any = None  # real time only: frame detection off the loop (driftd/realtime.py)
        self._gc_policy: realtime.GcPolicy | None = None  # real time only: collections between ticks
        self._tick_ran = asyncio.Event()  # real time: set after each tick (the fusion steps wait for it near one)
        self._tick_guard_ns = int(cfg.loop.tick_guard_s * NS_PER_S)
        self._spin_ns = int(cfg.loop.spin_s * NS_PER_S)
        self._fuse_budget_ns = int(cfg.loop.fuse_budget_s * NS_PER_S)
        self._period_ns = int(cfg.loop.period_s * NS_PER_S)
        self.ticker: Ticker | None = None
        self.actuation: ActuatorPath | None = None  # once the actuator is open: the one way commands reach it
        self.t_start_ns = 0
        # The taps run() builds, kept for reading their figures (the calls go through _taps only).
        self.telemetry: TelemetryBus | None = None
        self.commands: CommandServer | None = None  # the cmd queryable, on the telemetry session
        self.recorder: Any = None
        self._taps: Taps = bind(())

    @property
    def link_ok(self) -> bool:
        """Whether the last send reached the actuator (True before the first)."""
        return self.actuation is None or self.actuation.link_ok

    @property
    def commands_sent(self) -> int:
        return 0 if self.actuation is None else self.actuation.commands_sent

    @property
    def last_command(self) -> ActuatorCommand | None:
        return None if self.actuation is None else self.actuation.last_command

    # ------------------------------------------------------------------------------------------------ lifecycle

    def request_stop(self, reason: str) -> None:
        """End the run safely (a signal handler, the duration, a fatal error). The event is set before anything is
        logged: nothing the log does may keep the car from stopping (logs never raise either, driftd/logs.py)."""
        if self.stop_event.is_set():
            return
        self.stop_reason = reason
        self.stop_event.set()
        self.log.info("stop_requested", reason=reason)

    def command(self, verb: str, now_ns: int, args: dict[str, Any] | None = None) -> CommandResult:
        """An operator command into the pipeline (the one way in: CommandServer calls this on the loop); the
        observers see it with its result."""
        assert self.pipeline is not None
        args = dict(args or {})
        result = self.pipeline.command(verb, now_ns, args)
        for on_command in self._taps.on_command:
            on_command(verb, args, result, now_ns)
        return result

    async def run(self) -> dict[str, Any]:
        wall0 = perf_ns()
        ru0 = resource.getrusage(resource.RUSAGE_SELF)
        self.t_start_ns = self.clock.now_ns()
        async with contextlib.AsyncExitStack() as stack:
            self.pipeline = Pipeline(self.cfg, self.t_start_ns)
            self.collector.set_reference(*self.pipeline.reference())
            taps: list[Observer] = []  # telemetry first: its publisher task starts (and is woken) before the writer's
            if self.record_path is not None:
                taps.append(self._open_recorder(stack, self.record_path))
            if self.cfg.telemetry.enabled:
                taps.insert(0, self._open_telemetry(stack))
            await self._open_devices(stack)
            if self.world is not None:
                taps.append(SummaryTap(self.collector, self.world.truth_at, int(self.cfg.run.settle_s * NS_PER_S)))
            taps.append(SystemdTap(self.notifier, t_start_ns=self.t_start_ns, log=self.log,
                                   max_stall_ns=int(5 * self.cfg.loop.period_s * NS_PER_S)))
            self._taps = bind([*taps, *self.observers])
            if not self.clock.virtual:
                await self._real_time_setup(stack)
            for on_start in self._taps.on_start:
                on_start(self)
            self.log.info("started", car=self.cfg.car.id, simulated=self.cfg.simulated, seed=self.seed,
                          virtual_time=self.clock.virtual)
            try:
                await self._run_tasks()
            finally:
                try:
                    for on_stop in self._taps.on_stop:  # systemd's STOPPING=1 first
                        on_stop(self.stop_reason)
                finally:  # an observer that raises must not cost the car its last command
                    await self._final_command()
        summary = self.summary()
        wall_ns = perf_ns() - wall0
        summary["wall_s"] = round(wall_ns / 1e9, 3)
        summary["process"] = process_block(ru0, resource.getrusage(resource.RUSAGE_SELF), wall_ns)
        if self._sim_process is not None and self._sim_process.cpu_s is not None:  # not in the daemon's share
            summary["process"]["sim_cpu_share"] = round(self._sim_process.cpu_s / (wall_ns / NS_PER_S), 4)
        self.log.info("stopped", reason=self.stop_reason, mode=summary["mode_final"],
                      commands_sent=self.commands_sent)
        return summary

    async def _real_time_setup(self, stack: contextlib.AsyncExitStack) -> None:
        """Real time, once the devices are open: the loop thread's policy and the detection worker
        (driftd/realtime.py), the worker started before the first tick (its thread, its policy), then the garbage
        collector's policy: what start-up built is frozen, and collections run between ticks only."""
        self._detect_executor = realtime.setup(self.cfg.loop, self.log)
        stack.callback(self._detect_executor.shutdown, wait=False, cancel_futures=True)
        await asyncio.get_running_loop().run_in_executor(self._detect_executor, int)
        self._gc_policy = realtime.GcPolicy()
        self._gc_policy.start()
        stack.callback(self._gc_policy.stop)

    async def _run_tasks(self) -> None:
        """Every task in one TaskGroup until the stop event; then all are cancelled (a task's error ends it too)."""
        tasks: list[asyncio.Task[Any]] = []
        assert self.actuation is not None  # the devices are open
        async with TaskGroup() as tg:
            spawn = tasks.append
            spawn(tg.create_task(self._ingest("pose", self.devices["pose"].poses()), name="ingest_pose"))
            spawn(tg.create_task(self._ingest_rgbd(), name="ingest_rgbd"))
            spawn(tg.create_task(self._ingest("imu", self.devices["imu"].samples()), name="ingest_imu"))
            spawn(tg.create_task(self._ingest("actuator", self.actuation.feedback()), name="ingest_feedback"))
            spawn(tg.create_task(self._estimator(), name="estimator"))
            spawn(tg.create_task(self._control(), name="control"))
            spawn(tg.create_task(self._status(), name="status"))
            for run in self._taps.run:
                spawn(tg.create_task(run(), name=getattr(run, "__qualname__", "tap")))
            if self.duration_s is not None:
                spawn(tg.create_task(self._stopper(self.duration_s), name="stopper"))
            await self.stop_event.wait()
            for t in tasks:
                t.cancel()

    def _open_recorder(self, stack: contextlib.AsyncExitStack, path: str) -> Observer:
        from driftd.recording.recorder import Recorder

        rec = Recorder(path)
        truth = None
        if self.cfg.simulated:  # the world is built with the devices, later: look it up at each tick
            def truth(t_ns: int) -> Any:
                return self.world.truth_at(t_ns) if self.world is not None else None
        try:
            rec.open(self.cfg, seed=self.seed, t0_ns=self.t_start_ns, virtual_time=self.clock.virtual, truth=truth)
        except OSError as exc:
            raise StartupError(f"recording {path!r} not opened: {exc}") from exc
        stack.callback(lambda: rec.close(self.stop_reason))
        self.recorder = rec
        return rec

    def _open_telemetry(self, stack: contextlib.AsyncExitStack) -> Observer:
        """The Zenoh session, its publishers and the cmd queryable (closed in reverse at the end)."""
        self.telemetry = bus = TelemetryBus(self.cfg.telemetry, self.cfg.car.id)
        try:
            bus.open()
        except OSError as exc:
            raise StartupError(str(exc)) from exc
        stack.callback(bus.close)
        try:
            self.commands = CommandServer.for_daemon(self, bus.session)
        except OSError as exc:  # KeyFileError: missing or too open key file
            raise StartupError(str(exc)) from exc
        stack.callback(self.commands.close)
        return TelemetryTap(bus, self.commands)

    async def _open_devices(self, stack: contextlib.AsyncExitStack) -> None:
        real_time_fifo = not self.clock.virtual and self.cfg.loop.realtime_priority > 0
        if self.cfg.simulated and real_time_fifo and simulated_apart(self.cfg):
            ctx = self._start_sim_process(stack)
        else:
            ctx = driver_context(self.cfg, self.clock, self.seed, self.t_start_ns)
        self.world = ctx.world
        for role in ROLES:
            dc = self.cfg.devices[role]
            device = make_device(dc, ctx)
            try:
                await device.open()
            except (HalError, OSError) as exc:
                raise StartupError(f"{role} device {dc.driver!r} did not open: {exc}") from exc
            stack.push_async_callback(self._close_device, role, device)
            self.devices[role] = device
        self.actuation = ActuatorPath(self.devices["actuator"], self.clock, self.log,
                                      self.cfg.vehicle.steering_trim_rad)

    def _start_sim_process(self, stack: contextlib.AsyncExitStack) -> DriverContext:
        """Real time with ``loop.realtime_priority``, every device a mock: the simulated world in its own process
        (hal/sim/process.py; the mocks here are its ends), at SCHED_FIFO just below the loop on every core but
        ``loop.cpu`` (no GIL shared, and nothing of it on the loop's core: ``realtime.sim_process_setup``), stopped
        after the devices close. Without a priority the mocks stay on the loop: at the default policy on a busy
        machine the daemon, the simulator and the hops between them (child -> loop -> detection -> loop) share the
        CPU the scheduler gives them, and the daemon lost its fixes (3 runs of 3, docs/realtime.md section 0)."""
        from functools import partial

        from hal.sim.process import SimProcess

        loop = self.cfg.loop
        priority = realtime.helper_priority(int(loop.realtime_priority), realtime.SIM_BELOW)
        sim = SimProcess(world_spec(self.cfg, self.seed, self.t_start_ns))
        sim.start(setup=partial(realtime.sim_process_setup, int(loop.cpu), priority))
        stack.callback(sim.stop)
        self._sim_process = sim
        return DriverContext(clock=self.clock, world=sim, seed=self.seed,
                             faults=FaultSchedule(self.cfg.faults, t0_ns=self.t_start_ns), sim_process=sim)

    async def _close_device(self, role: str, device: Any) -> None:
        try:
            await device.close()
        except Exception as exc:  # closing must never hide the original error or skip the next device
            self.log.warning("device_close_failed", role=role, error=str(exc))

    async def _final_command(self) -> None:
        """Neutral (or brake after a latched fault) to the actuator: the last thing every run sends."""
        if self.actuation is None:
            return
        await self.actuation.final(self.pipeline is not None and self.pipeline.wants_brake(self.clock.now_ns()))

    # ------------------------------------------------------------------------------------------------ tasks

    async def _stopper(self, duration_s: float) -> None:
        await self.clock.sleep_until(self.t_start_ns + int(duration_s * NS_PER_S))
        self.request_stop("duration")

    def _push(self, sample: Any) -> None:
        assert self.pipeline is not None
        now = self.clock.now_ns()
        self.pipeline.push(sample, now)
        for on_push in self._taps.on_push:
            on_push(sample, now)
        self._pushed.set()

    async def _ingest(self, role: str, stream: AsyncIterator[Any]) -> None:
        try:
            async for sample in stream:
                self._push(sample)
        except DeviceLostError as exc:
            self._source_lost(role, exc)

    async def _ingest_rgbd(self) -> None:
        assert self.pipeline is not None
        detect = self.pipeline.detect_fixes
        on_frame = self._taps.on_frame
        try:
            async for frame in self.devices["rgbd"].frames():
                if self.clock.virtual:
                    fixes = detect(frame)
                else:  # keep the 100 Hz loop free while OpenCV works (it releases the GIL)
                    fixes = await asyncio.get_running_loop().run_in_executor(self._detect_executor, detect, frame)
                for fix in fixes:
                    self._push(fix)
                for tap in on_frame:
                    tap(frame, fixes)
        except DeviceLostError as exc:
            self._source_lost("rgbd", exc)

    def _source_lost(self, role: str, exc: Exception) -> None:
        if self.stop_event.is_set():  # the stream ended because we are closing it
            return
        self.log.error("source_lost", role=role, sources=list(ROLE_SOURCES[role]), error=str(exc))
        # The position-lost failsafe and the stale-estimate check take it from here.

    async def _estimator(self) -> None:
        assert self.pipeline is not None
        pipeline = self.pipeline
        on_fuse = self._taps.on_fuse
        loop = asyncio.get_running_loop()
        virtual = self.clock.virtual
        while True:
            now = self.clock.now_ns()
            if not virtual and self._tick_due_within(self._tick_guard_ns):
                await self._prepare_tick()
                if self._tick_due_within(self._tick_guard_ns):  # (the tick may have run meanwhile)
                    await self._tick_ran.wait()  # a batch (a fuse: up to ~1 ms here) would hold the loop past the tick
                now = self.clock.now_ns()
            fused = pipeline.fuse_due(now, self._fuse_budget(now))
            if fused:  # released in t_ns order: the last is the newest observation of the car in the estimate
                self._newest_fused_recv_ns = fused[-1].t_recv_ns
                for tap in on_fuse:
                    tap(now, fused)
            self._pushed.clear()
            if not virtual and pipeline.taps_pending():
                await asyncio.sleep(0)  # the radius fit the batch crossed: its own callback, after the batch's
                if self._tick_due_within(self._tick_guard_ns):
                    continue  # inside the tick's guard: the preparation for the tick runs it, within its budget
                pipeline.run_taps()
            due = pipeline.next_due_ns()
            if due is not None and due <= now:  # the budget ended the batch: the rest after the loop's next turn
                await asyncio.sleep(0)
                continue
            # Wake on a new sample or when the oldest one comes due. A timer that sets the event, not
            # asyncio.wait_for: on 3.11 wait_for can swallow a cancellation that races its time-out, which left
            # this task waiting forever at shutdown (and the daemon hung after SIGTERM).
            wake = self._wake_ns(due)
            timer = None if wake is None else loop.call_at(wake / NS_PER_S, self._pushed.set)
            try:
                await self._pushed.wait()
            finally:
                if timer is not None:
                    timer.cancel()

    def _wake_ns(self, due_ns: int | None) -> int | None:
        """When the estimator wakes without a new sample: when the oldest queued one comes due, and in real time
        also just inside the next tick's guard (``_PREPARE_LEAD_NS`` into it), where it prepares that tick's estimate
        (``_prepare_tick``) whether a sample woke it there or not."""
        ticker = self.ticker
        if self.clock.virtual or ticker is None or self._tick_guard_ns <= 0:
            return due_ns
        prepare_ns = ticker.next_deadline_ns() - self._tick_guard_ns + _PREPARE_LEAD_NS
        if prepare_ns <= self.clock.now_ns():
            return due_ns
        return prepare_ns if due_ns is None else min(due_ns, prepare_ns)

    async def _prepare_tick(self) -> None:
        """Real time, the fusion for the coming tick done: the output predictor's way across the horizon's queued
        accelerometer samples (~40 us each), ``_PREPARE_SAMPLES`` a loop callback, so that the tick's estimate has
        only the last step to now left (the same estimate: ``Pipeline.prepare_estimate``); the radius taps still
        pending first, as a callback of their own (the estimate would run them). A callback starts only
        when, at the longest one's cost so far (the first: ``loop.fuse_budget_s``), it would end
        ``_PREPARE_MARGIN_NS`` before the ticker wakes to spin (``loop.spin_s`` before the deadline): the tick takes
        what is left. Ends when nothing is, or the tick ran."""
        assert self.pipeline is not None and self.ticker is not None
        clock, ticker = self.clock, self.ticker
        deadline_ns = ticker.next_deadline_ns()
        stop_ns = deadline_ns - self._spin_ns - _PREPARE_MARGIN_NS
        longest_ns = 0
        pipeline = self.pipeline
        while (now_ns := clock.now_ns()) + (longest_ns or self._fuse_budget_ns) <= stop_ns:
            if pipeline.taps_pending():  # the estimate runs them first: a piece of its preparation like the others
                pipeline.run_taps()
                done = False
            else:
                done = pipeline.prepare_estimate(now_ns, _PREPARE_SAMPLES)
            longest_ns = max(longest_ns, clock.now_ns() - now_ns)
            if done:
                return
            await asyncio.sleep(0)
            if ticker.next_deadline_ns() != deadline_ns:
                return

    def _fuse_budget(self, now_ns: int) -> Callable[[int], bool] | None:
        """Real time: ``Pipeline.fuse_due``'s ``more``, so that no fusion batch holds the loop for long: the batch
        goes on while one more fuse, at the batch's mean cost so far, would end within ``loop.fuse_budget_s`` of
        its start, and the tick is not due within ``loop.tick_guard_s``. None (all that is due, at once) in virtual
        time (its runs stay those of every past one), with no budget, or when the oldest due sample came due over a
        control period ago: the estimator fell behind (a loaded machine, other threads taking the GIL at each loop
        turn), and the estimate's freshness comes first."""
        assert self.pipeline is not None
        budget_ns, guard_ns = self._fuse_budget_ns, self._tick_guard_ns
        due_ns = self.pipeline.next_due_ns()
        if self.clock.virtual or budget_ns <= 0 or due_ns is None or now_ns - due_ns > self._period_ns:
            return None
        t0 = perf_ns()

        def more(n_fused: int) -> bool:
            return (perf_ns() - t0) * (n_fused + 1) <= budget_ns * n_fused and not self._tick_due_within(guard_ns)

        return more

    def _tick_due_within(self, guard_ns: int) -> bool:
        """Real time: the control tick comes due within ``guard_ns`` (``loop.tick_guard_s``): a fusion batch started
        now could still run at its deadline, so the estimator waits for the tick, then fuses what is due then (each
        batch recorded with its size: a recording replays exactly). Virtual time never waits: the interleaving, hence
        the summary, stays that of every past run."""
        ticker = self.ticker
        return ticker is not None and guard_ns > 0 and ticker.next_deadline_ns() - self.clock.now_ns() < guard_ns

    async def _control(self) -> None:
        assert self.pipeline is not None
        control = self.pipeline.control
        on_step, on_tick = self._taps.on_step, self._taps.on_tick
        self.ticker = ticker = Ticker(self.clock, int(self.cfg.loop.period_s * NS_PER_S))
        assert self.actuation is not None
        actuation = self.actuation
        script = CommandScript(self.cfg.run.commands, self.t_start_ns)
        gc_policy = self._gc_policy
        while True:
            tick = await ticker.next()
            for scripted in script.due(tick.woke_ns):  # before the tick: it sees the command, as a Zenoh one's next
                self._scripted(scripted, tick.woke_ns)
            c0 = perf_ns()
            link_ok, missed = self.link_ok, tick.missed_before
            newest_recv_ns = self._newest_fused_recv_ns  # the estimate below is built from these measurements
            step = control(tick.woke_ns, missed=missed, link_ok=link_ok)
            self.tick_compute.add(perf_ns() - c0)
            for tap in on_step:  # before the send's await: the recorder keeps the pipeline's input order
                tap(step, missed, link_ok)
            await self._send(actuation, step.command, newest_recv_ns)
            if gc_policy is not None:  # real time only: the command is out; what follows is not on its path
                self._tick_ran.set()
                self._tick_ran.clear()
                await asyncio.sleep(0)  # its own callback: the tick's holds the loop no longer than it must
            for tap in on_tick:
                tap(step, missed)
            if gc_policy is not None:
                gc_policy.after_tick()

    def _scripted(self, scripted: ScriptedCommand, now_ns: int) -> None:
        """A ``[[run.commands]]`` entry in through :meth:`command`, logged with its result (a refusal is not fatal)."""
        result = self.command(scripted.verb, now_ns, scripted.args())
        log = self.log.info if result.ok else self.log.warning
        log("scripted_command", verb=scripted.verb, at_s=scripted.at_s, args=scripted.args(), ok=result.ok,
            mode=str(result.mode), reason=result.reason)

    async def _send(self, actuation: ActuatorPath, command: ActuatorCommand, newest_recv_ns: int) -> None:
        """One tick's command to the actuator; a lost link is logged once and reported to the next tick."""
        if await actuation.send(command) and newest_recv_ns:
            self.sensor_to_command.add(self.clock.now_ns() - newest_recv_ns)

    async def _status(self) -> None:
        interval_ns = int(self.cfg.run.status_interval_s * NS_PER_S)
        on_diag, on_status = self._taps.on_diag, self._taps.on_status
        k = 1
        while True:
            await self.clock.sleep_until(self.t_start_ns + k * interval_ns)
            k += 1
            line = self.status_line()
            if (k - 1) * interval_ns % NS_PER_S < interval_ns and on_diag:  # once a second, when someone listens
                diag = self.diag()
                now = self.clock.now_ns()
                for tap in on_diag:
                    tap(now, diag)
            for tap in on_status:
                tap(line)

    # ------------------------------------------------------------------------------------------------ reports

    def status_line(self) -> str:
        assert self.pipeline is not None
        p = self.pipeline
        t = (self.clock.now_ns() - self.t_start_ns) / NS_PER_S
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
        queue = self.pipeline.queue
        d = {
            "queue": queue.counters(), "queue_depth": len(queue), "queue_max_depth": queue.max_depth,
            "estimator": self.pipeline.estimator.summary(), "mode": self.pipeline.mode(),
            "loop_period_error_p99_ms": lat.get("p99_ms"), "loop_period_error_max_ms": lat.get("max_ms"),
            "deadline_misses": self.ticker.missed if self.ticker else 0,
            "tick_compute_p99_ms": self.tick_compute.summary_ms()["p99_ms"],
            "cpu_user_s": ru.ru_utime, "cpu_system_s": ru.ru_stime, "actuator_link_ok": self.link_ok,
            "devices": {role: dev.health().state.value for role, dev in self.devices.items()},
            "telemetry_dropped": 0, "commands": None, "recorder": None, "log_lines_lost": logs.lines_lost(),
        }
        for fields in self._taps.diag_fields:
            d.update(fields())
        return d

    def summary(self) -> dict[str, Any]:
        s = empty()
        now = self.clock.now_ns()
        s["sim_duration_s"] = round((now - self.t_start_ns) / NS_PER_S, 3)
        s["seed"] = self.seed
        p = self.pipeline
        if p is not None:
            ref = p.reference()
            self.collector.set_reference(*ref)
            s["mode_final"] = p.mode()
            s["faults"] = p.faults()
            s["estimator"] = p.estimator_block(now - self.t_start_ns, p.queue)
        if self.recorder is not None:
            s["recording"] = self.recorder.summary_block()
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


def driver_context(cfg: DaemonConfig, clock: Clock, seed: int, t0_ns: int) -> DriverContext:
    """What every driver of a run is built with: the clock, the seed, the injected faults and, when a device is
    simulated, the simulated world (``ctx.world``; None on the car). ``driftd doctor`` and ``driftd jog`` use it too."""
    world = None
    if cfg.simulated:
        from hal.sim.world import SimWorld

        world = SimWorld(cfg.component("sim"), clock, seed)
    return DriverContext(clock=clock, world=world, seed=seed, faults=FaultSchedule(cfg.faults, t0_ns=t0_ns))


def simulated_apart(cfg: DaemonConfig) -> bool:
    """Whether every device is a mock (hal/mock), so the simulated world can run in its own process: a simulated
    device of another kind (the VESC emulator's serial driver) shares the world in this one."""
    from hal.mock.device import MockDevice

    return all(issubclass(registry.resolve(role, cfg.devices[role].driver), MockDevice) for role in ROLES)


def world_spec(cfg: DaemonConfig, seed: int, t0_ns: int) -> Any:
    """What the simulator's process builds (:class:`hal.sim.process.WorldSpec`): the config's world, devices and
    faults, the seed and the run's start."""
    from hal.sim.process import WorldSpec, frame_slot_bytes

    rgbd = cfg.devices["rgbd"].params
    return WorldSpec(world=cfg.component("sim"), seed=seed, t0_ns=t0_ns, faults=tuple(cfg.faults),
                     devices=tuple((role, cfg.devices[role].driver, cfg.devices[role].params) for role in ROLES),
                     frame_slot_bytes=frame_slot_bytes(rgbd) if hasattr(rgbd, "rig") else 0)


def make_device(dc: DeviceConfig, ctx: DriverContext) -> Any:
    """The configured driver of one role, constructed (no I/O yet: ``await device.open()`` next). Raises
    :class:`hal.errors.RegistryError` when its module cannot be imported."""
    cls = registry.resolve(dc.role, dc.driver)
    return cls(dc.params, ctx) if dc.params is not None else cls(ctx)


def process_block(ru0: resource.struct_rusage, ru1: resource.struct_rusage, wall_ns: int) -> dict[str, float | None]:
    """The summary's ``process`` block: CPU seconds of every thread between two getrusage readings, their share of
    the wall time (1.0 = one core busy), and the peak resident set (ru_maxrss, KiB on Linux). ``sim_cpu_share``
    (real time, the simulated world in its own process: the child's share, not counted in ``cpu_share``) is filled
    in by the daemon."""
    user = ru1.ru_utime - ru0.ru_utime
    system = ru1.ru_stime - ru0.ru_stime
    return {"cpu_user_s": round(user, 3), "cpu_system_s": round(system, 3),
            "cpu_share": round((user + system) / (wall_ns / NS_PER_S), 4) if wall_ns > 0 else None,
            "rss_peak_mb": round(ru1.ru_maxrss / 1024.0, 1), "sim_cpu_share": None}


class _StatusSink(Observer):
    """The CLI's live status line (``driftd run``'s ``status`` callable) as an observer."""

    def __init__(self, sink: Callable[[str], None]) -> None:
        self.sink = sink

    def on_status(self, line: str) -> None:
        self.sink(line)


__all__ = ["Daemon", "DeviceOpenError", "StartupError", "driver_context", "make_device", "process_block",
           "simulated_apart", "world_spec"]
