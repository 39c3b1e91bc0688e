"""ZED 2 positional tracking through the ZED SDK's Python API (``pyzed.sl``): the ``zed`` pose source.

Contract (:class:`hal.roles.PoseSource`):

- Construction does no I/O and does not import the SDK. ``await open()`` imports ``pyzed.sl`` (a missing SDK is a
  :class:`hal.errors.DeviceOpenError` saying how to install it), asks for host-monotonic time stamps
  (``sl.set_timestamp_clock(MONOTONIC_CLOCK)``, where the SDK has it), opens the camera at VGA / ``fps`` in
  RIGHT_HANDED_Z_UP (X right, Y forward, Z up) and METER with ``depth_mode`` (:func:`resolve_depth_mode`), enables
  positional tracking with spatial memory as ``area_memory`` says (off by default), starts the reader thread and
  waits up to ``open_timeout_s`` for the first grabbed frame. The blocking SDK calls run in the loop's executor.
- Vendor defaults not kept (stereolabs/zed-python-api src/pyzed/sl.pyx, 5.4): ``InitParameters`` defaults to
  ``depth_mode=DEPTH_MODE.NEURAL`` (an AI model that may not keep 100 Hz on a Jetson) and
  ``PositionalTrackingParameters`` to ``_enable_memory=True`` (spatial memory: the SDK may relocalise and make the
  pose jump a lap later). Tracking needs no depth with ``POSITIONAL_TRACKING_MODE.GEN_3`` ("Can be used even if
  depth_mode is set to DEPTH_MODE::NONE", SDK 5.1+; the default mode from 5.2, GEN_1 "Requires depth computation"
  before).
- A reader thread calls the blocking ``grab()`` and ``get_position(pose, WORLD)`` and hands each pose to the event
  loop with ``loop.call_soon_threadsafe``; the loop side maps the time stamp and puts a :class:`hal.samples.PoseSample`
  into a bounded queue (the oldest is dropped and counted when the consumer falls behind). Fields: ``x_m, y_m, z_m``
  from ``get_translation()``, ``yaw_rad`` from the orientation quaternion (rotation about Z up, counter-clockwise,
  0 at start), ``tracking_ok`` = state is OK (poses while SEARCHING etc. are still delivered, flagged),
  ``var_xy_m2`` from the SDK's covariance (which can stay tiny while the pose drifts: the estimator gates it).
- Time: ``pose.timestamp`` is the image's capture time. With the monotonic time-stamp clock it already is host
  ``t_ns``; otherwise (older SDK, or the default wall clock) :class:`DeviceClockMapper` maps it by the smallest
  observed arrival delay. ``latency_ms`` is subtracted on top (0 by default: the SDK stamps capture). ``t_ns`` is
  kept strictly increasing and never after ``t_recv_ns``.
- ``max_grab_failures`` failed grabs in a row end the stream with :class:`hal.errors.DeviceLostError` (health
  LOST). ``close()`` stops the thread, disables tracking, closes the camera and ends the stream; idempotent.

Real time only: the reader thread paces itself on the camera, so a virtual clock gains nothing and its jumps would
time out ``open()``.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import importlib
import math
import threading
from collections.abc import AsyncIterator
from dataclasses import dataclass
from typing import Any

from hal.context import DriverContext
from hal.errors import DeviceLostError, DeviceOpenError
from hal.feed import LatestFeed
from hal.params import param
from hal.roles import Health, HealthState
from hal.samples import PoseSample
from hal.units import NS_PER_S

DEPTH_MODES = ("none", "performance", "quality", "ultra", "neural_light", "neural", "neural_plus")
"""The ZED SDK's DEPTH_MODE members a config may name (lower case; CUSTOM needs depth ingestion, not offered)."""

SDK_HINT = ("install the ZED SDK (it needs CUDA; on a Jetson the JetPack build), then its Python API with "
            "`python3 /usr/local/zed/get_python_api.py` into this interpreter; the PyPI package named pyzed is "
            "unrelated")


@dataclass(frozen=True, slots=True)
class ZedParams:
    fps: int = param(100, choices=(15, 30, 60, 100), doc="VGA (672x376) frame rate")
    latency_ms: float = param(0.0, ge=0.0, le=500.0, doc="subtracted from the SDK's capture time stamp")
    clock_mapping: str = param("auto", choices=("auto", "monotonic", "offset"),
                               doc="monotonic: SDK stamps are host time; offset: map by the smallest arrival delay; "
                                   "auto: monotonic when the first stamp is within 0.5 s of the host clock")
    max_grab_failures: int = param(10, ge=1, le=100000, doc="failed grabs in a row that mean the camera is lost")
    open_timeout_s: float = param(10.0, gt=0.0, le=120.0, doc="wait for the first frame after opening")
    close_timeout_s: float = param(2.0, gt=0.0, le=60.0, doc="wait for the reader thread to stop")
    queue_len: int = param(64, ge=1, le=10000, doc="poses kept for a slow consumer (the oldest go first)")
    min_var_xy_m2: float = param(1e-6, gt=0.0, le=1.0, doc="floor under the SDK's reported position variance")
    depth_mode: str = param("auto", choices=("auto", *DEPTH_MODES),
                            doc="SDK depth mode (the SDK's default is neural); auto: none where tracking runs "
                                "without depth (GEN_3, ZED SDK 5.1+), else performance, the cheapest")
    area_memory: bool = param(False, doc="SDK spatial memory (enable_area_memory, on in the SDK): it can "
                                         "relocalise and make the pose jump; leave off on a track")


def _sdk_version(text: str) -> tuple[int, int]:
    """``"5.1.2"`` -> ``(5, 1)``; ``(0, 0)`` when it does not parse (treated as old)."""
    try:
        major, minor = text.split(".")[:2]
        return int(major), int(minor)
    except ValueError:
        return 0, 0


def resolve_depth_mode(requested: str, sdk_version: str, has_gen3: bool) -> tuple[str, bool]:
    """``(DEPTH_MODE member name, set tracking mode GEN_3)`` for the configured ``depth_mode`` on this SDK.

    Tracking without depth needs GEN_3 on SDK 5.1+: ``auto`` picks NONE there (and asks for GEN_3, which 5.1 does
    not default to), PERFORMANCE elsewhere. An explicit ``none`` where GEN_3 cannot run raises DeviceOpenError saying
    what to set instead; any other explicit mode is passed through with the SDK's tracking mode.
    """
    depth_free = has_gen3 and _sdk_version(sdk_version) >= (5, 1)
    if requested == "auto":
        return ("NONE", True) if depth_free else ("PERFORMANCE", False)
    if requested == "none" and not depth_free:
        raise DeviceOpenError(f"ZED: depth_mode = none needs positional tracking GEN_3 (ZED SDK 5.1+), this SDK is "
                              f"{sdk_version or 'unknown'}: set depth_mode = \"performance\" or update the SDK")
    return requested.upper(), requested == "none"


class DeviceClockMapper:
    """Device time stamps (ns) -> host ``t_ns``. Pure: fed ``(device_ns, recv_ns)`` pairs.

    ``monotonic``: identity. ``offset``: ``t = device + offset`` where ``offset`` is the smallest ``recv - device``
    seen, allowed to rise by ``slew_ppm`` of elapsed device time so that a device clock running slow is followed
    (the minimum arrival delay is the best estimate of a pure transport offset). ``auto`` decides on the first pair:
    identity when it is within ``tolerance_ns`` of the host, else offset; identity that later puts a stamp more than
    ``tolerance_ns`` in the future switches to offset (``switches`` counts it).
    """

    def __init__(self, mode: str = "auto", tolerance_ns: int = 500_000_000, slew_ppm: float = 200.0) -> None:
        if mode not in ("auto", "monotonic", "offset"):
            raise ValueError(f"clock mapping must be auto, monotonic or offset, got {mode!r}")
        self.mode = mode
        self.tolerance_ns = tolerance_ns
        self.slew = slew_ppm * 1e-6
        self.switches = 0
        self._offset: int | None = None  # integers: epoch-ns stamps (~1.7e18) lose 256 ns as floats
        self._last_dev: int | None = None

    def map(self, device_ns: int, recv_ns: int) -> int:
        if self.mode == "auto":
            self.mode = "monotonic" if abs(recv_ns - device_ns) <= self.tolerance_ns else "offset"
        if self.mode == "monotonic":
            if device_ns - recv_ns <= self.tolerance_ns:
                return device_ns
            self.mode = "offset"
            self.switches += 1
        seen = recv_ns - device_ns
        if self._offset is None or self._last_dev is None:
            self._offset = seen
        else:
            grown = self._offset + round(self.slew * max(0, device_ns - self._last_dev))
            self._offset = min(grown, seen)
        self._last_dev = device_ns
        return device_ns + self._offset


def yaw_from_quaternion(qx: float, qy: float, qz: float, qw: float) -> float:
    """Rotation about Z (up) of a [x, y, z, w] quaternion, counter-clockwise, rad in (-pi, pi]."""
    return math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


class ZedPoseSource:
    """The ``zed`` PoseSource. See the module docstring."""

    Params = ZedParams
    name = "zed"

    def __init__(self, params: ZedParams, ctx: DriverContext) -> None:
        self.params, self.ctx, self.clock = params, ctx, ctx.clock
        self._log = ctx.logger(self.name)
        self._state, self._detail = HealthState.CLOSED, "not open"
        self.counters: collections.Counter[str] = collections.Counter()
        self._cam: Any = None
        self._sl: Any = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._feed: LatestFeed[PoseSample] = LatestFeed(params.queue_len)
        self._first: asyncio.Future[None] | None = None
        self._mapper = DeviceClockMapper(params.clock_mapping)
        self._last_t_ns = 0
        self._last_frame_ns = 0
        self._tracking = "unknown"
        self._fails_in_row = 0

    # ---- PoseSource ----
    async def open(self) -> None:
        if self._state is not HealthState.CLOSED:
            return
        try:
            sl = importlib.import_module("pyzed.sl")
        except ImportError as exc:
            raise DeviceOpenError(f"ZED: the ZED SDK's Python API (pyzed.sl) is not installed ({exc}); {SDK_HINT}") \
                from exc
        self._sl = sl
        loop = self._loop = asyncio.get_running_loop()
        monotonic = self._request_monotonic_stamps(sl)
        p = self.params
        init = sl.InitParameters()
        init.camera_resolution = sl.RESOLUTION.VGA
        init.camera_fps = p.fps
        init.coordinate_system = sl.COORDINATE_SYSTEM.RIGHT_HANDED_Z_UP
        init.coordinate_units = sl.UNIT.METER  # the defaults are MILLIMETER and IMAGE: always set both
        sdk = str(sl.Camera.get_sdk_version()) if hasattr(sl.Camera, "get_sdk_version") else ""
        gen3 = getattr(getattr(sl, "POSITIONAL_TRACKING_MODE", None), "GEN_3", None)
        depth, want_gen3 = resolve_depth_mode(p.depth_mode, sdk, gen3 is not None)
        init.depth_mode = getattr(sl.DEPTH_MODE, depth)
        tracking = sl.PositionalTrackingParameters()
        tracking.enable_area_memory = p.area_memory
        if want_gen3:
            tracking.mode = gen3
        cam = sl.Camera()
        err = await loop.run_in_executor(None, cam.open, init)
        if err != sl.ERROR_CODE.SUCCESS:
            raise DeviceOpenError(f"ZED: camera open failed: {err} (is it on a USB 3 port, powered, and not in use "
                                  "by another program?)")
        err = await loop.run_in_executor(None, cam.enable_positional_tracking, tracking)
        if err != sl.ERROR_CODE.SUCCESS:
            await loop.run_in_executor(None, cam.close)
            raise DeviceOpenError(f"ZED: enable_positional_tracking failed: {err} (depth_mode {depth}, tracking mode "
                                  f"{getattr(tracking, 'mode', '?')}, SDK {sdk or 'unknown'})")
        self._cam = cam
        self._mapper = DeviceClockMapper(p.clock_mapping)
        self._feed.reset()
        self._first = loop.create_future()
        self._last_t_ns = self._last_frame_ns = self._fails_in_row = 0
        self._state, self._detail = HealthState.OK, "waiting for the first frame"
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._reader, args=(cam, sl, loop, self._stop), name="zed-grab",
                                        daemon=True)
        self._thread.start()
        try:
            await asyncio.wait_for(asyncio.shield(self._first), p.open_timeout_s)
        except (asyncio.TimeoutError, DeviceLostError) as exc:
            why = str(exc) or f"no frame within {p.open_timeout_s:g} s"
            await self._shutdown()
            self._state, self._detail = HealthState.CLOSED, "open failed"
            raise DeviceOpenError(f"ZED: {why}") from None
        self._log.info("zed_open", fps=p.fps, sdk=sdk, depth_mode=depth,
                       tracking_mode=str(getattr(tracking, "mode", "")), area_memory=p.area_memory,
                       monotonic_stamps_requested=monotonic, clock_mapping=self._mapper.mode)

    async def close(self) -> None:
        if self._state is HealthState.CLOSED:
            return
        await self._shutdown()
        self._state, self._detail = HealthState.CLOSED, "closed"
        self._feed.end()
        self._log.info("zed_closed", **dict(self.counters))

    def health(self) -> Health:
        state, detail = self._state, self._detail
        if state is HealthState.OK:
            silent_ns = self.clock.now_ns() - self._last_frame_ns
            if self._tracking != "OK":
                state, detail = HealthState.DEGRADED, f"tracking {self._tracking}"
            elif self._fails_in_row:
                state, detail = HealthState.DEGRADED, f"{self._fails_in_row} failed grabs in a row"
            elif silent_ns > 5 * NS_PER_S // self.params.fps:
                state, detail = HealthState.DEGRADED, f"no frame for {silent_ns / 1e6:.0f} ms"
        counters = dict(self.counters)
        counters["clock_mapping_switches"] = self._mapper.switches
        counters["dropped"] = self._feed.dropped
        return Health(state, detail, counters)

    @property
    def tracking_state(self) -> str:
        """The SDK's last positional-tracking state (``OK``, ``SEARCHING`` ...; ``unknown`` before the first pose)."""
        return self._tracking

    @property
    def clock_mapping(self) -> str:
        """How the pose stamps become host time: ``monotonic`` (the SDK stamps it) or ``offset`` (mapped)."""
        return self._mapper.mode

    def poses(self) -> AsyncIterator[PoseSample]:
        if self._state is HealthState.CLOSED:
            raise DeviceLostError("ZED: not open (call open() first)")
        return self._feed.stream()

    # ---- set-up and tear-down ----
    def _request_monotonic_stamps(self, sl: Any) -> bool:
        setter, kinds = getattr(sl, "set_timestamp_clock", None), getattr(sl, "TIMESTAMP_CLOCK", None)
        if setter is None or kinds is None or not hasattr(kinds, "MONOTONIC_CLOCK"):
            return False  # this SDK has no clock choice: DeviceClockMapper maps its stamps
        try:
            setter(kinds.MONOTONIC_CLOCK)
        except Exception as exc:  # a vendor call: whatever it raises, the mapper still copes
            self._log.warning("zed_timestamp_clock_failed", error=str(exc))
            return False
        return True

    async def _shutdown(self) -> None:
        assert self._loop is not None
        self._stop.set()
        thread, cam = self._thread, self._cam
        self._thread = self._cam = None
        if thread is not None:
            await self._loop.run_in_executor(None, thread.join, self.params.close_timeout_s)
            if thread.is_alive():
                self._log.warning("zed_reader_stuck", note="grab() did not return; closing the camera anyway")
        if cam is not None:
            await self._loop.run_in_executor(None, _close_camera, cam)

    # ---- reader thread ----
    def _reader(self, cam: Any, sl: Any, loop: asyncio.AbstractEventLoop, stop: threading.Event) -> None:
        """Runs in its own thread: only SDK calls and call_soon_threadsafe; all state lives on the loop."""
        runtime = sl.RuntimeParameters()
        pose = sl.Pose()
        ok_grab, ok_state = sl.ERROR_CODE.SUCCESS, sl.POSITIONAL_TRACKING_STATE.OK
        fails = 0
        period_s = 1.0 / self.params.fps
        try:
            while not stop.is_set():
                err = cam.grab(runtime)
                if stop.is_set():
                    return
                if err != ok_grab:
                    fails += 1
                    loop.call_soon_threadsafe(self._on_grab_error, str(err), fails)
                    if fails >= self.params.max_grab_failures:
                        return
                    stop.wait(period_s)  # a failing grab returns at once: do not spin on it
                    continue
                fails = 0
                state = cam.get_position(pose, sl.REFERENCE_FRAME.WORLD)
                recv_ns = self.clock.now_ns()
                x, y, z = pose.get_translation().get()[:3]
                qx, qy, qz, qw = pose.get_orientation().get()[:4]
                cov = getattr(pose, "pose_covariance", None)
                var = (float(cov[0]) + float(cov[7])) / 2.0 if cov is not None and len(cov) > 7 else math.nan
                loop.call_soon_threadsafe(self._on_frame, int(pose.timestamp.get_nanoseconds()), recv_ns,
                                          float(x), float(y), float(z), yaw_from_quaternion(qx, qy, qz, qw),
                                          state == ok_state, getattr(state, "name", str(state)), var)
        except RuntimeError:
            return  # the loop was closed under us: nobody is listening any more
        except Exception as exc:  # the SDK raised: report it as a lost camera rather than dying silently
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self._on_lost, f"reader thread failed: {exc!r}")

    # ---- loop side ----

    def _on_grab_error(self, err: str, fails: int) -> None:
        if self._state is not HealthState.OK:
            return
        self.counters["grab_errors"] += 1
        self._fails_in_row = fails
        if fails == 1:
            self._log.warning("zed_grab_failed", error=err)
        if fails >= self.params.max_grab_failures:
            self._on_lost(f"{fails} failed grabs in a row (last: {err})")

    def _on_lost(self, reason: str) -> None:
        if self._state is not HealthState.OK:
            return
        if self._first is not None and not self._first.done():
            self._first.set_exception(DeviceLostError(reason))
            return
        self._state, self._detail = HealthState.LOST, reason
        self.counters["lost"] += 1
        self._log.error("zed_lost", reason=reason)
        self._feed.fail(DeviceLostError(f"ZED: {reason}"))

    def _on_frame(self, device_ns: int, recv_ns: int, x: float, y: float, z: float, yaw: float, tracking_ok: bool,
                  state: str, var: float) -> None:
        if self._state is not HealthState.OK:
            return
        self._fails_in_row = 0
        self._last_frame_ns = recv_ns
        if state != self._tracking:
            if self._tracking != "unknown" or state != "OK":
                self._log.info("zed_tracking_state", state=state, was=self._tracking)
            self._tracking = state
        self.counters["frames"] += 1
        if not tracking_ok:
            self.counters["tracking_not_ok"] += 1
        t_ns = min(self._mapper.map(device_ns, recv_ns) - round(self.params.latency_ms * 1e6), recv_ns)
        if t_ns <= self._last_t_ns:
            self.counters["non_increasing_stamps"] += 1
            return
        self._last_t_ns = t_ns
        var_xy = max(self.params.min_var_xy_m2, var) if math.isfinite(var) else 1e-4
        self._feed.put(PoseSample(t_ns=t_ns, t_recv_ns=recv_ns, x_m=x, y_m=y, z_m=z, yaw_rad=yaw,
                             tracking_ok=tracking_ok, var_xy_m2=var_xy))
        if self._first is not None and not self._first.done():
            self._detail = "frames arriving"
            self._first.set_result(None)


def _close_camera(cam: Any) -> None:
    try:
        cam.disable_positional_tracking()
    finally:
        cam.close()
