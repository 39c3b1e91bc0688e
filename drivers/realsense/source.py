"""The D435i RGB-D source (registry name ``realsense``): pyrealsense2 when it is there, else a compatible shim.

Backends (``backend``):

- ``pyrealsense2``: librealsense's pipeline on a USB camera (``pip install pyrealsense2``; imported in ``open()``);
- ``shim``: :mod:`drivers.realsense.shim` on ``shim_source``: ``v4l2:/dev/videoN[,/dev/videoM]`` (the camera's UVC
  colour and depth nodes through OpenCV), ``files:GLOB``, ``video:PATH[,DEPTH_PATH]`` or ``sim`` (the simulator's
  renderer on ``ctx.world``);
- ``auto``: pyrealsense2 if it imports and sees a camera, else the shim if ``shim_source`` is set (``sim`` goes
  straight to the shim), else :class:`hal.errors.DeviceOpenError` saying what is missing.

The same code reads both: ``try_wait_for_frames`` on a pipeline (or on any injected frame source with that method,
e.g. an ``rs.syncer`` fed by an ``rs.software_device``, since ``rs.pipeline`` cannot drive a software device), then
:class:`drivers.realsense.frames.FramesetConverter`. In real time the blocking wait runs in a one-thread executor,
so the event loop never blocks; the arrival time is read in that thread as soon as the wait returns. With a
virtual clock (or the ``sim`` source) nothing blocks: the driver polls and sleeps on ``ctx.clock`` until the
shim's ``next_frame_ns()`` (or a quarter frame period for sources without it), so a run is deterministic.

Time-outs: a wait that returns nothing within ``wait_timeout_ms`` (``first_frame_timeout_ms`` before the first
pair: the camera's auto-exposure settles first) counts ``timeouts``; ``max_consecutive_timeouts`` in a row, or
``max_consecutive_skipped`` framesets in a row without a usable pair, raise :class:`hal.errors.DeviceLostError`.
Timestamps: see :mod:`drivers.realsense.timebase` (``t_ns`` = camera time mapped onto the host clock, minus
``latency_ms``).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
from collections.abc import AsyncIterator
from dataclasses import dataclass
from typing import Any

from drivers.realsense.frames import FramesetConverter, StreamIntrinsics
from drivers.realsense.shim.device import parse_source
from drivers.realsense.timebase import DeviceClockMap
from hal.context import DriverContext
from hal.errors import DeviceLostError, DeviceOpenError
from hal.params import param
from hal.roles import Health, HealthState
from hal.samples import RgbdFrame
from hal.units import NS_PER_MS, NS_PER_S

BACKENDS = ("auto", "pyrealsense2", "shim")


@dataclass(frozen=True, slots=True)
class RealsenseParams:
    width: int = param(640, ge=16, le=1920, doc="colour and depth width, px (D435i: 640 or 848 at 60 fps)")
    height: int = param(480, ge=16, le=1080, doc="colour and depth height, px")
    fps: int = param(60, choices=(6, 15, 30, 60, 90), doc="frame rate of both streams (colour: 60 max at 640x480)")
    backend: str = param("auto", choices=BACKENDS, doc="pyrealsense2, the OpenCV/simulator shim, or auto")
    shim_source: str = param("", doc="shim frames: v4l2:/dev/videoN[,/dev/videoM] | files:GLOB | "
                                     "video:PATH[,DEPTH] | sim; empty: no fallback")
    serial: str = param("", doc="pyrealsense2: use the camera with this serial number (empty: the first)")
    latency_ms: float = param(30.0, ge=0.0, le=1000.0,
                              doc="smallest delay from exposure to arrival, subtracted from t_ns (sim: delivery delay)")
    wait_timeout_ms: int = param(200, ge=1, le=60_000, doc="one wait for a frameset")
    first_frame_timeout_ms: int = param(5000, ge=1, le=120_000, doc="wait for the first frameset after open")
    max_consecutive_timeouts: int = param(5, ge=1, le=10_000, doc="time-outs in a row that mean the camera is lost")
    max_consecutive_skipped: int = param(120, ge=1, le=1_000_000,
                                         doc="framesets in a row without colour+depth that mean the camera is lost")
    clock_window_s: float = param(2.0, gt=0.0, le=600.0, doc="window of the camera-to-host offset minimum")
    clock_reset_ms: float = param(500.0, gt=0.0, le=60_000.0, doc="a camera time step this big is a clock reset")
    replay_realtime: bool = param(True, doc="files/video sources: one frame per period (False: as fast as read)")
    sim_noise: bool = param(True, doc="sim source: image noise, depth noise and holes like hal.mock.rgbd's")


_TIMEOUT = object()


class RealsenseRgbdSource:
    """The RGB-D role (:class:`hal.roles.RgbdSource`) on a D435i. See the module docstring.

    ``frame_source``/``depth_scale_m``: read from this already-started object (anything with
    ``try_wait_for_frames(timeout_ms)`` and ``poll_for_frames()``, such as an ``rs.syncer``) instead of opening a
    pipeline; ``close()`` leaves it to its owner.
    """

    Params = RealsenseParams
    name = "d435i"

    def __init__(self, params: RealsenseParams, ctx: DriverContext, *, frame_source: Any = None,
                 depth_scale_m: float | None = None) -> None:
        self.params, self.ctx = params, ctx
        self._injected, self._injected_scale = frame_source, depth_scale_m
        self.counters: dict[str, int] = {}
        self.backend = ""
        self._src: Any = None
        self._pipe: Any = None
        self._conv: FramesetConverter | None = None
        self._executor: concurrent.futures.ThreadPoolExecutor | None = None
        self._cooperative = False
        self._timeouts_in_row = 0
        self._skipped_in_row = 0
        self._closing = False
        self._state = HealthState.CLOSED
        self._detail = ""
        self._log = ctx.logger("d435i")

    # ------------------------------------------------------------------------------------------------ lifecycle

    @property
    def color_intrinsics(self) -> StreamIntrinsics | None:
        """The colour stream's intrinsics as the camera reports them (known after the first frame)."""
        return self._conv.color_intrinsics if self._conv else None

    @property
    def depth_intrinsics(self) -> StreamIntrinsics | None:
        return self._conv.depth_intrinsics if self._conv else None

    @property
    def depth_scale_m(self) -> float | None:
        return self._conv.depth_scale_m if self._conv else None

    async def open(self) -> None:
        if self._state is not HealthState.CLOSED:
            return
        p, clock = self.params, self.ctx.clock
        scale: float | None
        if self._injected is not None:
            self._src, scale, self.backend, why = self._injected, self._injected_scale, "injected", ""
        else:
            rs, rs_ctx, self.backend, why = self._choose_backend()
            cfg = rs.config()
            if p.serial and self.backend == "pyrealsense2":
                cfg.enable_device(p.serial)
            cfg.enable_stream(rs.stream.color, p.width, p.height, rs.format.bgr8, p.fps)
            cfg.enable_stream(rs.stream.depth, p.width, p.height, rs.format.z16, p.fps)
            pipe = rs.pipeline(rs_ctx)
            try:
                if clock.virtual or self.backend == "shim:sim":
                    profile = pipe.start(cfg)
                else:  # librealsense takes ~1 s to start the streams
                    profile = await asyncio.to_thread(pipe.start, cfg)
                scale = float(profile.get_device().first_depth_sensor().get_depth_scale())
            except RuntimeError as exc:
                raise DeviceOpenError(f"{self.name} ({self.backend}): cannot stream {p.width}x{p.height} bgr8 + z16 "
                                      f"at {p.fps} fps: {exc}") from exc
            self._src = self._pipe = pipe
        self._cooperative = clock.virtual or self.backend == "shim:sim"
        if not self._cooperative:
            self._executor = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="d435i-wait")
        self.counters = {}
        self._conv = FramesetConverter(
            DeviceClockMap(round(p.clock_window_s * NS_PER_S), round(p.clock_reset_ms * NS_PER_MS)),
            round(p.latency_ms * NS_PER_MS), self.counters, scale)
        self._timeouts_in_row = self._skipped_in_row = 0
        self._closing = False
        self._state, self._detail = HealthState.OK, self.backend
        self._log.info("device_opened", backend=self.backend, fallback_reason=why or None, width=p.width,
                       height=p.height, fps=p.fps, depth_scale_m=scale)

    def _choose_backend(self) -> tuple[Any, Any, str, str]:
        """(rs module, rs.context, backend name, why the real library was not used) or DeviceOpenError."""
        p = self.params
        source = p.shim_source.strip()
        kind = ""
        if source:
            try:
                kind, _ = parse_source(source)
            except ValueError as exc:
                raise DeviceOpenError(f"{self.name}: shim_source: {exc}") from exc
        if p.backend == "shim" or (p.backend == "auto" and source == "sim"):
            if not source:
                raise DeviceOpenError(f"{self.name}: backend 'shim' needs shim_source (v4l2:/dev/videoN[,...], "
                                      "files:GLOB, video:PATH or sim)")
            return (*self._shim(source, kind), "")
        rs, why = self._real_library()
        if rs is not None:
            return rs, rs.context(), "pyrealsense2", ""
        if p.backend == "pyrealsense2":
            raise DeviceOpenError(f"{self.name}: {why}")
        if not source:
            raise DeviceOpenError(f"{self.name}: {why}, and no shim_source is set for the OpenCV fallback "
                                  "(e.g. shim_source = \"v4l2:/dev/video4,/dev/video2\")")
        self._log.warning("realsense_fallback_to_shim", reason=why, shim_source=source)
        return (*self._shim(source, kind), why)

    def _real_library(self) -> tuple[Any, str]:
        try:
            import pyrealsense2 as rs
        except ImportError as exc:
            return None, (f"pyrealsense2 cannot be imported ({exc}; pip install pyrealsense2, which needs "
                          "libusb-1.0-0)")
        try:
            n = rs.context().query_devices().size()
        except RuntimeError as exc:
            return None, f"pyrealsense2 cannot list cameras ({exc})"
        if n == 0:
            return None, "pyrealsense2 sees no RealSense camera (USB cable, udev rules, another process?)"
        return rs, ""

    def _shim(self, source: str, kind: str) -> tuple[Any, Any, str]:
        from drivers.realsense import shim

        renderer = None
        if kind == "sim":
            world = self.ctx.world
            if world is None or not hasattr(world, "state_at") or not hasattr(getattr(world, "params", None),
                                                                                "anchors"):
                raise DeviceOpenError(f"{self.name}: shim_source 'sim' needs the simulated world "
                                      "(DriverContext.world with params.anchors)")
            from hal.camera import CameraMount, D435iRig
            from hal.sim.render import BarrelRenderer, RenderParams

            noise = RenderParams(image_noise_sigma=3.0, depth_subpixel_px=0.08, depth_hole_prob=0.01) \
                if self.params.sim_noise else RenderParams()
            renderer = BarrelRenderer(CameraMount(), D435iRig(), noise, self.ctx.rng("d435i"))
        ctx = shim.context(source, clock=self.ctx.clock, world=self.ctx.world, renderer=renderer,
                           faults=self.ctx.faults, sim_latency_ns=round(self.params.latency_ms * NS_PER_MS),
                           realtime=self.params.replay_realtime)
        return shim, ctx, f"shim:{kind}"

    async def close(self) -> None:
        if self._state is HealthState.CLOSED:
            return
        self._closing = True
        pipe, self._pipe = self._pipe, None
        if pipe is not None:
            with contextlib.suppress(RuntimeError):
                if self._cooperative:
                    pipe.stop()
                else:
                    await asyncio.to_thread(pipe.stop)
        executor, self._executor = self._executor, None
        if executor is not None:  # an in-flight wait returns within wait_timeout_ms (at once on the shim)
            await asyncio.to_thread(executor.shutdown, True)
        self._src = None
        self._state = HealthState.CLOSED
        self._log.info("device_closed", backend=self.backend, **self.counters)

    def health(self) -> Health:
        state = self._state
        if state is HealthState.OK and (self._timeouts_in_row or self._skipped_in_row):
            state = HealthState.DEGRADED
        detail = self._detail
        if self._conv is not None and self._conv.last_problem and state is not HealthState.OK:
            detail = f"{detail}: {self._conv.last_problem}"
        return Health(state=state, detail=detail, counters=dict(self.counters))

    # --------------------------------------------------------------------------------------------------- stream

    def frames(self) -> AsyncIterator[RgbdFrame]:
        """Frame pairs until close() (then the iterator ends) or loss (DeviceLostError)."""
        if self._state is HealthState.CLOSED or self._src is None:
            raise DeviceLostError(f"{self.name}: not open (call open() first)")
        return self._frames()

    async def _frames(self) -> AsyncIterator[RgbdFrame]:
        p = self.params
        loop = asyncio.get_running_loop()
        while not self._closing:
            assert self._conv is not None
            timeout_ms = p.first_frame_timeout_ms if self._conv.last_t_ns is None else p.wait_timeout_ms
            if self._cooperative:
                got = await self._next_cooperative(timeout_ms)
            else:
                got = await loop.run_in_executor(self._executor, self._next_blocking, timeout_ms)
            if self._closing:
                return
            if got is _TIMEOUT:
                self._lost_check_timeout(timeout_ms)
                continue
            self._timeouts_in_row = 0
            if got is None:
                self._skipped_in_row += 1
                if self._skipped_in_row >= p.max_consecutive_skipped:
                    self._lost(f"{self._skipped_in_row} framesets in a row without a colour + depth pair "
                               f"(last: {self._conv.last_problem})")
                continue
            self._skipped_in_row = 0
            yield got

    def _lost_check_timeout(self, timeout_ms: int) -> None:
        self.counters["timeouts"] += 1
        self._timeouts_in_row += 1
        if self._timeouts_in_row >= self.params.max_consecutive_timeouts:
            self._lost(f"no frames: {self._timeouts_in_row} waits of {timeout_ms} ms timed out in a row")

    def _lost(self, why: str) -> None:
        self._state, self._detail = HealthState.LOST, f"{self.backend}: {why}"
        self._log.error("device_lost", backend=self.backend, reason=why, **self.counters)
        raise DeviceLostError(f"{self.name} ({self.backend}): {why}")

    def _next_blocking(self, timeout_ms: int) -> Any:
        """In the executor thread: one wait, the arrival stamp, the conversion (copies stay off the loop)."""
        src, conv = self._src, self._conv
        if src is None or conv is None:
            return _TIMEOUT
        try:
            ok, fs = src.try_wait_for_frames(timeout_ms)
        except RuntimeError as exc:  # a stopped or unplugged pipeline raises instead of returning False
            self.counters["wait_errors"] += 1
            conv.last_problem = f"wait failed: {exc}"
            return _TIMEOUT
        arrival_ns = self.ctx.clock.now_ns()
        if not ok or not fs:
            return _TIMEOUT
        return conv.convert(fs, arrival_ns)

    async def _next_cooperative(self, timeout_ms: int) -> Any:
        clock, src, conv = self.ctx.clock, self._src, self._conv
        assert conv is not None
        deadline = clock.now_ns() + timeout_ms * NS_PER_MS
        poll_ns = max(NS_PER_S // (4 * self.params.fps), 1)
        next_frame = getattr(src, "next_frame_ns", None)
        while not self._closing:
            fs = src.poll_for_frames()
            now = clock.now_ns()
            if fs:
                return conv.convert(fs, now)
            if now >= deadline:
                return _TIMEOUT
            due = next_frame() if next_frame is not None else None
            if due is None or due <= now:
                due = now + poll_ns
            await clock.sleep_until(min(due, deadline))
        return _TIMEOUT
