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
``latency_ms``). The first colour frame's ``get_frame_timestamp_domain()`` is logged once per open
(``timestamp_domain``); ``system_time`` (librealsense could not read the frame metadata, so the stamp is the USB
arrival time with its jitter: doc/rs400_support.md "you will receive a system-time instead of an optical
timestamp") is a warning naming the fix.

Vendor default not kept: the colour sensor's ``auto_exposure_priority`` (librealsense src/platform/uvc-option.cpp:
"Restrict Auto-Exposure to enforce constant FPS rate. Turn ON to remove the restrictions (may result in FPS drop)")
is on in the camera, so in dim light colour falls to ~30 fps. ``open()`` sets it to the ``auto_exposure_priority``
option (off by default) on every sensor that has it (pyrealsense2 or an injected ``device``; the shim has none).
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
    auto_exposure_priority: bool = param(False, doc="colour auto-exposure may lower the frame rate (on in the "
                                                    "camera: ~30 fps in dim light); off keeps fps")


SYSTEM_TIME_FIX = {
    "pyrealsense2": "librealsense reads no frame metadata: patch the uvcvideo module (librealsense "
                    "scripts/patch-realsense-ubuntu-L4T.sh on a Jetson, doc/installation_jetson.md) or use a "
                    "librealsense built with -DFORCE_RSUSB_BACKEND=ON",
    "shim": "the OpenCV shim stamps arrival times: install pyrealsense2 (with frame metadata) for camera stamps",
}


_TIMEOUT = object()


class RealsenseRgbdSource:
    """The RGB-D role (:class:`hal.roles.RgbdSource`) on a D435i. See the module docstring.

    ``frame_source``/``depth_scale_m``: read from this already-started object (anything with
    ``try_wait_for_frames(timeout_ms)`` and ``poll_for_frames()``, such as an ``rs.syncer``) instead of opening a
    pipeline; ``close()`` leaves it to its owner. ``device``: the device behind it (an ``rs.software_device``), whose
    sensors get ``auto_exposure_priority``.
    """

    Params = RealsenseParams
    name = "d435i"

    def __init__(self, params: RealsenseParams, ctx: DriverContext, *, frame_source: Any = None,
                 depth_scale_m: float | None = None, device: Any = None) -> None:
        self.params, self.ctx = params, ctx
        self._injected, self._injected_scale, self._injected_device = frame_source, depth_scale_m, device
        self._domain_logged = False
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
        device: Any = None
        if self._injected is not None:
            self._src, scale, self.backend, why = self._injected, self._injected_scale, "injected", ""
            device = self._injected_device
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
                device = profile.get_device()
                scale = float(device.first_depth_sensor().get_depth_scale())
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
        self._domain_logged = False
        self._state, self._detail = HealthState.OK, self.backend
        priority = self._set_auto_exposure_priority(device)
        self._log.info("device_opened", backend=self.backend, fallback_reason=why or None, width=p.width,
                       height=p.height, fps=p.fps, depth_scale_m=scale, auto_exposure_priority=priority)

    def _set_auto_exposure_priority(self, device: Any) -> str:
        """Write ``auto_exposure_priority`` to every sensor of ``device`` that has the option; what was done, in words
        for the open log. A sensor that refuses is a warning, not an open error (the stream still works)."""
        sensors = getattr(device, "query_sensors", None)
        if sensors is None:
            return "not applicable (no librealsense device)"
        import pyrealsense2 as rs  # a device with sensors comes from the real library

        option, value = rs.option.auto_exposure_priority, 1.0 if self.params.auto_exposure_priority else 0.0
        done = []
        for sensor in sensors():
            if not sensor.supports(option):
                continue
            name = sensor.get_info(rs.camera_info.name) if sensor.supports(rs.camera_info.name) else "sensor"
            try:
                sensor.set_option(option, value)
            except RuntimeError as exc:
                self._log.warning("realsense_option_failed", option="auto_exposure_priority", sensor=name,
                                  value=value, error=str(exc))
                continue
            done.append(f"{name}={value:g}")
        return ", ".join(done) or "no sensor has it"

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
            if not self._domain_logged and self._conv.timestamp_domain is not None:
                self._log_timestamp_domain(self._conv.timestamp_domain)
            if got is None:
                self._skipped_in_row += 1
                if self._skipped_in_row >= p.max_consecutive_skipped:
                    self._lost(f"{self._skipped_in_row} framesets in a row without a colour + depth pair "
                               f"(last: {self._conv.last_problem})")
                continue
            self._skipped_in_row = 0
            yield got

    @property
    def timestamp_domain(self) -> str | None:
        """The colour stream's timestamp domain (``hardware_clock``, ``global_time``, ``system_time``), once known."""
        return self._conv.timestamp_domain if self._conv else None

    def _log_timestamp_domain(self, domain: str) -> None:
        """Once per open: the domain, and a warning with the fix when the stamps are host arrival times."""
        self._domain_logged = True
        self._log.info("timestamp_domain", backend=self.backend, domain=domain)
        if domain == "system_time":
            fix = SYSTEM_TIME_FIX["shim" if self.backend.startswith("shim") else "pyrealsense2"]
            self._log.warning("realsense_system_time_stamps", backend=self.backend,
                              effect="frame stamps are USB arrival times: their jitter goes into t_ns", fix=fix)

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
