"""The simulated world in its own process (real time only), as a car's sensors are outside its daemon.

In virtual time the mocks run on the daemon's (virtual) event loop, deterministically, and nothing here is used.
In real time the physics, the sensor models and the D435i's rendering would otherwise run in the daemon's process:
they would count in its CPU share and, through the GIL, delay the control loop's wake-ups. :class:`SimProcess` (the
daemon's side) starts ``python -m hal.sim.process``, a child that builds the same world and the same mock drivers
from a :class:`WorldSpec` (the config's world, devices, faults, seed and start time) and runs each mock's own stream
(its :class:`hal.mock.delivery.SampleScheduler`: the same deadlines, time stamps and delivery delays) in real time.
Every sample it delivers is sent to the daemon, where the mock driver of the same name yields it
(:meth:`hal.mock.device.MockDevice._stream`); the actuator's commands go the other way
(:meth:`hal.mock.actuator.MockActuator.apply` runs in the child), and the world's truth comes back at
``truth_rate_hz`` (:meth:`SimProcess.truth_at` carries the newest one forward on its arc to the time asked: the
summary's and the telemetry's truth at a tick).

Transport: one AF_UNIX SOCK_SEQPACKET socket pair, one pickled message per packet, in order. An RGB-D frame's
pixels go through a ring of :data:`FRAME_SLOTS` shared-memory slots (a memfd both processes map): only its slot and
time stamps cross the socket, the daemon's frame arrays are views of the slot, and the slot goes back to the child
once those arrays are freed (a frame that finds no free slot is dropped, and the child says so on stderr).

Safety: the child dies with the daemon (``PR_SET_PDEATHSIG``) and when the socket closes, and ignores SIGINT and
SIGTERM (a terminal's Ctrl-C or systemd's stop reach the whole group: the daemon ends the child itself, after its
last command). When the child dies, every stream ends with DeviceLostError and the actuator's sends raise it: the
daemon's failsafes take it from there (position lost, controlled stop, neutral).
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import math
import mmap
import os
import pickle
import resource
import signal
import socket
import subprocess
import sys
import weakref
from collections import deque
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import structlog

from hal.errors import DeviceLostError, DeviceOpenError, HalError
from hal.samples import RgbdFrame, TruthSample

log = structlog.get_logger("hal.sim.process")

FRAME_SLOTS = 16         # frames alive in the daemon at once (queued, in detection, in the taps) before a drop
TRUTH_RATE_HZ = 100.0    # the control rate: truth_at carries a sample ~10 ms forward at most (on its arc: < 0.2 mm)
STOP_TIMEOUT_S = 5.0     # the child's own end after "stop"; then it is killed
PACKET_MAX = 1 << 16     # every message is far smaller (a frame's pixels are in the ring)
READ_PER_TURN = 4        # messages the daemon's loop takes per turn: a backlog never holds it for long
PR_SET_PDEATHSIG = 1
STREAMS = {"pose": "poses", "rgbd": "frames", "imu": "samples", "actuator": "feedback"}


@dataclass(frozen=True, slots=True)
class WorldSpec:
    """What the child builds: the world (``hal.sim.world.WorldParams``), the devices as ``(role, driver, params)``
    (every one a mock of ``hal.registry``), the injected faults (``hal.sim.faults.FaultSpec``), the seed, the run's
    start ``t0_ns`` (CLOCK_MONOTONIC: the same in both processes) and the bytes of one frame slot (0: no camera)."""

    world: Any
    devices: tuple[tuple[str, str, Any], ...]
    faults: tuple[Any, ...] = ()
    seed: int = 0
    t0_ns: int = 0
    frame_slot_bytes: int = 0


def frame_slot_bytes(rgbd_params: Any) -> int:
    """The bytes of one frame (colour BGR uint8 + depth uint16) of a mock D435i's rig."""
    color, depth = rgbd_params.rig.color, rgbd_params.rig.depth
    return color.width_px * color.height_px * 3 + depth.width_px * depth.height_px * 2


# ---------------------------------------------------------------------------------------------------- the daemon's side


class SimProcess:
    """The daemon's end of the simulator's process; the daemon's world (``ctx.world``: :meth:`truth_at`,
    ``params``) and the mocks' link (``ctx.sim_process``). :meth:`start` in the daemon's running loop, :meth:`stop`
    at the end (idempotent); ``setup(pid)`` runs once the child exists (its CPU and policy)."""

    def __init__(self, spec: WorldSpec) -> None:
        self.spec = spec
        self.params = spec.world
        self.alive = False
        self.cpu_s: float | None = None  # the child's CPU seconds (user + system), once it ended
        self._proc: subprocess.Popen[bytes] | None = None
        self._sock: socket.socket | None = None
        self._mm: mmap.mmap | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._queues: dict[str, asyncio.Queue[tuple[Any, BaseException | None]]] = {}
        self._opening: dict[str, asyncio.Future[str | None]] = {}
        self._truth: TruthSample | None = None
        self._lost_reason = "the simulator's process is not running"

    def start(self, setup: Callable[[int], None] | None = None) -> None:
        self._loop = asyncio.get_running_loop()
        mine, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        shm_fd = -1
        if self.spec.frame_slot_bytes:
            shm_fd = os.memfd_create("driftd-frames")
            os.ftruncate(shm_fd, FRAME_SLOTS * self.spec.frame_slot_bytes)
            self._mm = mmap.mmap(shm_fd, FRAME_SLOTS * self.spec.frame_slot_bytes)
        fds = (theirs.fileno(), *(() if shm_fd < 0 else (shm_fd,)))
        cmd = [sys.executable, "-m", "hal.sim.process", str(theirs.fileno()), str(shm_fd), str(os.getpid())]
        try:
            self._proc = subprocess.Popen(cmd, pass_fds=fds, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
        finally:
            theirs.close()
            if shm_fd >= 0:
                os.close(shm_fd)
        self._sock = mine
        self.alive = True
        if setup is not None:
            setup(self._proc.pid)
        self._send(self.spec)
        self._loop.add_reader(mine.fileno(), self._on_readable)
        log.info("sim_process_started", pid=self._proc.pid)

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    def stop(self) -> None:
        """Ask the child to end, wait for it (killed after STOP_TIMEOUT_S), close the link; the streams end."""
        proc = self._proc
        if proc is None:
            return
        self._proc = None
        with contextlib.suppress(DeviceLostError):
            self._send(("stop",))
        self._lost("the simulator's process was stopped")
        ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        try:
            proc.wait(timeout=STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            log.warning("sim_process_killed", pid=proc.pid, after_s=STOP_TIMEOUT_S)
            proc.kill()
            proc.wait()
        ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        self.cpu_s = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        # The frame ring (self._mm) stays mapped while a frame's arrays live; it is unmapped with its last view.

    # -- the mocks' side -----------------------------------------------------------------------------------------

    async def open_device(self, name: str) -> None:
        """The child's mock ``name`` opened (its open hook, its scheduler started); DeviceOpenError as it said."""
        assert self._loop is not None, "SimProcess.start() first"
        self._queues[name] = asyncio.Queue()
        future = self._opening[name] = self._loop.create_future()
        try:
            self._send(("open", name))
        except DeviceLostError as exc:
            raise DeviceOpenError(f"{name}: {exc}") from exc
        error = await future
        if error is not None:
            raise DeviceOpenError(error)

    def close_device(self, name: str) -> None:
        """The child's mock ``name`` closed (its close hook: the actuator's neutral); its stream here ends."""
        with contextlib.suppress(DeviceLostError):
            self._send(("close", name))
        queue = self._queues.get(name)
        if queue is not None:
            queue.put_nowait((None, DeviceLostError(f"{name}: closed")))

    async def relay(self, name: str) -> AsyncIterator[Any]:
        """The samples the child's mock ``name`` delivers, in its order, as they arrive; DeviceLostError at its end
        (closed, or the child gone)."""
        queue = self._queues.get(name)
        if queue is None:
            raise DeviceLostError(f"{name}: not open in the simulator's process")
        self._send(("stream", name))
        while True:
            item, exc = await queue.get()
            if exc is not None:
                raise exc
            yield item
            item = None  # not kept while waiting for the next: a frame's slot goes back as soon as the daemon is done

    def command(self, name: str, now_ns: int, command: Any) -> None:
        """``command`` to the child's actuator ``name``, received at ``now_ns``; DeviceLostError when the child is
        gone or not reading."""
        self._send(("command", name, now_ns, command))

    def truth_at(self, t_ns: int) -> TruthSample | None:
        """The world's truth at ``t_ns``: the newest sample from the child carried along its arc (constant speed,
        sideslip and yaw rate) to ``t_ns``; None before the first."""
        truth = self._truth
        return None if truth is None else carry_truth(truth, t_ns)

    # -- transport -----------------------------------------------------------------------------------------------

    def _send(self, message: Any) -> None:
        sock = self._sock
        if not self.alive or sock is None:
            raise DeviceLostError(self._lost_reason)
        try:
            sock.send(pickle.dumps(message, pickle.HIGHEST_PROTOCOL), socket.MSG_DONTWAIT)
        except BlockingIOError as exc:  # the child stopped reading: a stalled simulator is a lost one
            raise DeviceLostError("the simulator's process is not reading its commands") from exc
        except OSError as exc:
            raise DeviceLostError(f"the simulator's process is gone: {exc}") from exc

    def _on_readable(self) -> None:
        """Up to READ_PER_TURN messages (the socket stays readable: the loop comes back for the rest after the
        others' turns)."""
        sock = self._sock
        if sock is None:
            return
        for _ in range(READ_PER_TURN):
            try:
                data = sock.recv(PACKET_MAX, socket.MSG_DONTWAIT)
            except BlockingIOError:
                return
            except OSError:
                data = b""
            if not data:
                self._lost("the simulator's process ended")
                return
            self._dispatch(pickle.loads(data))

    def _dispatch(self, message: tuple[Any, ...]) -> None:
        kind = message[0]
        if kind == "sample":
            self._queues[message[1]].put_nowait((message[2], None))
        elif kind == "frame":
            self._queues[message[1]].put_nowait((self._frame(*message[2:]), None))
        elif kind == "truth":
            self._truth = message[1]
        elif kind == "end":
            self._queues[message[1]].put_nowait((None, DeviceLostError(message[2])))
        elif kind == "opened":
            future = self._opening.pop(message[1], None)
            if future is not None and not future.done():
                future.set_result(message[2])

    def _frame(self, slot: int, t_ns: int, t_recv_ns: int, frame_number: int, depth_scale_m: float,
               color_shape: tuple[int, ...], depth_shape: tuple[int, ...]) -> RgbdFrame:
        """The frame in ``slot`` as views of the ring; the slot goes back to the child when the views are freed."""
        assert self._mm is not None
        size = self.spec.frame_slot_bytes
        raw = np.frombuffer(self._mm, np.uint8, count=size, offset=slot * size)
        n_color = math.prod(color_shape)
        color = raw[:n_color].reshape(color_shape)
        depth = raw[n_color:n_color + 2 * math.prod(depth_shape)].view(np.uint16).reshape(depth_shape)
        weakref.finalize(raw, self._release, slot)
        return RgbdFrame(t_ns=t_ns, t_recv_ns=t_recv_ns, frame_number=frame_number, color_bgr=color,
                         depth_z16=depth, depth_scale_m=depth_scale_m)

    def _release(self, slot: int) -> None:
        """A frame's arrays were freed (on whichever thread dropped them last): its slot is the child's again."""
        with contextlib.suppress(DeviceLostError):
            self._send(("release", slot))

    def _lost(self, reason: str) -> None:
        """The link is down: every stream ends with DeviceLostError(reason), every send raises it."""
        if not self.alive:
            return
        self.alive = False
        self._lost_reason = reason
        if self._loop is not None and self._sock is not None:
            with contextlib.suppress(Exception):
                self._loop.remove_reader(self._sock.fileno())
        for queue in self._queues.values():
            queue.put_nowait((None, DeviceLostError(reason)))
        for name, future in self._opening.items():
            if not future.done():
                future.set_result(f"{name}: {reason}")
        log.info("sim_process_link_down", reason=reason)


def carry_truth(truth: TruthSample, t_ns: int) -> TruthSample:
    """``truth`` carried to ``t_ns`` on its arc: the velocity turns at the yaw rate (steady sideslip), the speed,
    sideslip, steering and wheel speed held. ``t_ns`` at or before the sample's time returns it unchanged."""
    dt_s = (t_ns - truth.t_ns) / 1e9
    if dt_s <= 0.0:
        return truth
    r = truth.yaw_rate_rad_s
    turn = r * dt_s
    s, c1 = math.sin(turn), 1.0 - math.cos(turn)
    if abs(r) > 1e-9:
        ax, ay = s / r, c1 / r                 # the integral of the turning velocity's rotation
    else:
        ax, ay = dt_s, 0.0
    vx, vy = truth.vx_m_s, truth.vy_m_s
    c = 1.0 - c1
    return TruthSample(t_ns=t_ns, x_m=truth.x_m + ax * vx - ay * vy, y_m=truth.y_m + ay * vx + ax * vy,
                       psi_rad=truth.psi_rad + turn, vx_m_s=c * vx - s * vy, vy_m_s=s * vx + c * vy,
                       yaw_rate_rad_s=r, beta_rad=truth.beta_rad, steering_rad=truth.steering_rad,
                       wheel_speed_rad_s=truth.wheel_speed_rad_s)


# ---------------------------------------------------------------------------------------------------- the child's side


class _Child:
    """The simulator's process: the world, its mocks by name, and the link to the daemon (``sock``)."""

    def __init__(self, sock: socket.socket, mm: mmap.mmap | None, spec: WorldSpec) -> None:
        from hal import registry
        from hal.clock import MonotonicClock
        from hal.context import DriverContext
        from hal.sim.faults import FaultSchedule
        from hal.sim.world import SimWorld

        self.sock, self.mm, self.spec = sock, mm, spec
        clock = MonotonicClock()
        self.world = SimWorld(spec.world, clock, spec.seed)
        ctx = DriverContext(clock=clock, world=self.world, seed=spec.seed,
                            faults=FaultSchedule(spec.faults, t0_ns=spec.t0_ns))
        self.devices: dict[str, Any] = {}
        self.roles: dict[str, str] = {}
        for role, driver, params in spec.devices:
            cls = registry.resolve(role, driver)
            device = cls(params, ctx) if params is not None else cls(ctx)
            self.devices[device.name] = device
            self.roles[device.name] = role
        self.ctx = ctx
        self.free_slots: deque[int] = deque(range(FRAME_SLOTS if mm is not None else 0))
        self.frames_dropped = 0
        self.tasks: set[asyncio.Task[Any]] = set()
        self.pumps: dict[str, asyncio.Task[Any]] = {}
        self.done = asyncio.Event()

    async def serve(self) -> None:
        from hal.mock.truth import TruthRecorder, TruthRecorderParams

        loop = asyncio.get_running_loop()
        self.send(("truth", self.world.truth_at(self.ctx.clock.now_ns())))  # before any device opens
        loop.add_reader(self.sock.fileno(), self._on_readable)
        truth = TruthRecorder(TruthRecorderParams(rate_hz=TRUTH_RATE_HZ, max_samples=1), self.ctx,
                              sink=lambda sample: self.send(("truth", sample)))
        self._spawn(truth.run())
        await self.done.wait()
        for task in self.tasks:
            task.cancel()
        await asyncio.gather(*self.tasks, return_exceptions=True)

    def send(self, message: Any) -> None:
        try:
            self.sock.send(pickle.dumps(message, pickle.HIGHEST_PROTOCOL))
        except OSError:  # the daemon is gone
            self.done.set()

    def _spawn(self, coro: Any) -> asyncio.Task[Any]:
        task = asyncio.ensure_future(coro)
        self.tasks.add(task)
        task.add_done_callback(self.tasks.discard)
        return task

    def _on_readable(self) -> None:
        while not self.done.is_set():
            try:
                data = self.sock.recv(PACKET_MAX, socket.MSG_DONTWAIT)
            except BlockingIOError:
                return
            except OSError:
                data = b""
            if not data:  # the daemon closed the link (or died)
                self.done.set()
                return
            self._handle(pickle.loads(data))

    def _handle(self, message: tuple[Any, ...]) -> None:
        kind = message[0]
        if kind == "command":
            _, name, now_ns, command = message
            self.devices[name].apply(now_ns, command)
        elif kind == "release":
            self.free_slots.append(message[1])
        elif kind == "open":
            self._spawn(self._open(message[1]))
        elif kind == "stream":  # a stream asked for again replaces the last (one consumer per device)
            old = self.pumps.pop(message[1], None)
            if old is not None:
                old.cancel()
            self.pumps[message[1]] = self._spawn(self._pump(message[1]))
        elif kind == "close":
            device = self.devices.get(message[1])
            if device is not None:
                self._spawn(device.close())
        elif kind == "stop":
            self.done.set()

    async def _open(self, name: str) -> None:
        device = self.devices.get(name)
        if device is None:
            self.send(("opened", name, f"{name}: not a device of the simulator's process"))
            return
        try:
            await device.open()
        except (HalError, OSError) as exc:
            self.send(("opened", name, str(exc)))
            return
        self.send(("opened", name, None))

    async def _pump(self, name: str) -> None:
        device = self.devices[name]
        frames = self.roles[name] == "rgbd"
        try:
            async for sample in getattr(device, STREAMS[self.roles[name]])():
                message = self._frame_message(name, sample) if frames else ("sample", name, sample)
                if message is not None:
                    self.send(message)
        except DeviceLostError as exc:
            self.send(("end", name, str(exc)))

    def _frame_message(self, name: str, frame: RgbdFrame) -> tuple[Any, ...] | None:
        """The frame into a free slot of the ring; None (dropped, said on stderr) when none is free or it does not
        fit (the daemon sees a gap in ``frame_number``, as after a camera's drop)."""
        color, depth = frame.color_bgr, frame.depth_z16
        size = self.spec.frame_slot_bytes
        fits = color.dtype == np.uint8 and depth.dtype == np.uint16 and color.nbytes + depth.nbytes <= size
        if not self.free_slots or not fits or self.mm is None:
            self.frames_dropped += 1
            log.warning("sim_frame_dropped", frame_number=frame.frame_number, free_slots=len(self.free_slots),
                        fits=fits, dropped=self.frames_dropped)
            return None
        slot = self.free_slots.popleft()
        raw = np.frombuffer(self.mm, np.uint8, count=size, offset=slot * size)
        raw[:color.nbytes] = color.reshape(-1)
        raw[color.nbytes:color.nbytes + depth.nbytes] = depth.reshape(-1).view(np.uint8)
        return ("frame", name, slot, frame.t_ns, frame.t_recv_ns, frame.frame_number, frame.depth_scale_m,
                color.shape, depth.shape)


def _die_with_parent(parent_pid: int) -> None:
    """SIGKILL when the daemon dies (PR_SET_PDEATHSIG), and exit now if it already did; a stop signal to the group
    is the daemon's to handle."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if os.getppid() != parent_pid:
        os._exit(0)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


def main(argv: list[str]) -> None:
    """``python -m hal.sim.process SOCKET_FD SHM_FD PARENT_PID`` (started by :class:`SimProcess` only)."""
    sock_fd, shm_fd, parent_pid = (int(a) for a in argv)
    _die_with_parent(parent_pid)
    import logging

    structlog.configure(logger_factory=structlog.PrintLoggerFactory(sys.stderr),
                        wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))
    sock = socket.socket(fileno=sock_fd)
    mm = None
    if shm_fd >= 0:
        mm = mmap.mmap(shm_fd, 0)
        os.close(shm_fd)
    spec = pickle.loads(sock.recv(PACKET_MAX))
    asyncio.run(_serve(sock, mm, spec))


async def _serve(sock: socket.socket, mm: mmap.mmap | None, spec: WorldSpec) -> None:
    await _Child(sock, mm, spec).serve()


if __name__ == "__main__":
    main(sys.argv[1:])
