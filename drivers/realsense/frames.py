"""From a librealsense frameset (real or shim) to a :class:`hal.samples.RgbdFrame`: the driver's synchronous core.

:meth:`FramesetConverter.convert` takes whatever ``wait_for_frames``/``poll_for_frames`` returned and its arrival
time, and returns a frame or None (skipped, with the reason counted):

- ``skipped_no_color`` / ``skipped_no_depth``: the frameset's colour or depth frame is falsy (librealsense's syncer
  hands out unmatched single frames, at start and whenever one stream misses a frame);
- ``skipped_bad_format``: an image that is not H x W x 3 uint8 / H x W uint16;
- ``skipped_backwards``: a colour timestamp at or before the previous one (duplicate, reordered);
- ``dropped``: numbers missing from the colour frame numbering (the camera numbered them, they never arrived; a
  skipped pair whose colour frame arrived is not a drop).

The colour frame is the reference: its timestamp and number stamp the pair (the detector works on colour; depth is
read in the box it finds). ``t_ns`` = colour timestamp mapped by :class:`drivers.realsense.timebase.DeviceClockMap`
minus ``latency_ns``, never after the arrival and strictly increasing. Images are copied: librealsense recycles a
frame's buffer once the Python object is gone.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.realsense.timebase import DeviceClockMap, ms_to_ns
from hal.camera import PinholeIntrinsics
from hal.samples import RgbdFrame

COUNTERS = ("frames", "skipped_no_color", "skipped_no_depth", "skipped_bad_format", "skipped_backwards",
            "dropped", "timeouts", "wait_errors", "clock_resets")


def domain_name(frame: Any) -> str:
    """``frame.get_frame_timestamp_domain()`` as its bare name (``system_time``); ``unknown`` when not reported."""
    getter = getattr(frame, "get_frame_timestamp_domain", None)
    if getter is None:
        return "unknown"
    domain = getter()
    return str(getattr(domain, "name", domain)).split(".")[-1]


@dataclass(frozen=True, slots=True)
class StreamIntrinsics:
    """A stream's intrinsics as librealsense reports them (pixels; ``model`` the distortion name)."""

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    model: str
    coeffs: tuple[float, ...]

    @staticmethod
    def of(frame: Any) -> StreamIntrinsics:
        i = frame.profile.as_video_stream_profile().get_intrinsics()
        model = getattr(i.model, "name", str(i.model)).split(".")[-1]
        return StreamIntrinsics(int(i.width), int(i.height), float(i.fx), float(i.fy), float(i.ppx), float(i.ppy),
                                model, tuple(float(c) for c in i.coeffs))

    def pinhole(self) -> PinholeIntrinsics:
        """The pinhole part as hal.camera uses it (distortion dropped: the D435i's colour coefficients are ~0)."""
        return PinholeIntrinsics(self.width_px, self.height_px, self.fx_px, self.fy_px, self.cx_px, self.cy_px)


class FramesetConverter:
    """Stateful (previous timestamp, number, clock map); one per open stream. Not thread-safe: one caller at a time."""

    def __init__(self, clock_map: DeviceClockMap, latency_ns: int, counters: dict[str, int],
                 depth_scale_m: float | None = None) -> None:
        self.clock_map, self.latency_ns, self.counters = clock_map, latency_ns, counters
        self.depth_scale_m = depth_scale_m
        for name in COUNTERS:
            counters.setdefault(name, 0)
        self.color_intrinsics: StreamIntrinsics | None = None
        self.depth_intrinsics: StreamIntrinsics | None = None
        self.last_t_ns: int | None = None
        self.last_number: int | None = None
        self.last_problem = ""
        self.timestamp_domain: str | None = None  # of the first colour frame: hardware_clock, global_time, system_time

    def _skip(self, reason: str, detail: str) -> None:
        self.counters[reason] += 1
        self.last_problem = detail

    def _count_gap(self, number: int) -> None:
        """Numbers skipped since the last colour frame seen (skipped pairs included: they arrived)."""
        if self.last_number is not None and number > self.last_number + 1:
            self.counters["dropped"] += number - self.last_number - 1
        if self.last_number is None or number > self.last_number:
            self.last_number = number

    def convert(self, fs: Any, arrival_ns: int) -> RgbdFrame | None:
        color, depth = fs.get_color_frame(), fs.get_depth_frame()
        if color:
            self._count_gap(int(color.get_frame_number()))
            if self.timestamp_domain is None:
                self.timestamp_domain = domain_name(color)
        if not color or not depth:
            if not color:
                self._skip("skipped_no_color", "frameset without a colour frame")
            if not depth:
                self._skip("skipped_no_depth", "frameset without a depth frame")
            return None
        c = np.asanyarray(color.get_data())
        d = np.asanyarray(depth.get_data())
        if c.ndim != 3 or c.shape[2] != 3 or c.dtype != np.uint8 or d.ndim != 2 or d.dtype != np.uint16:
            self._skip("skipped_bad_format", f"colour {c.dtype} {c.shape} / depth {d.dtype} {d.shape}: "
                                             "expected H x W x 3 uint8 (bgr8) and H x W uint16 (z16)")
            return None
        device_ns = ms_to_ns(color.get_timestamp())
        cm = self.clock_map
        if cm.is_backwards(device_ns):
            self._skip("skipped_backwards", f"colour timestamp {device_ns} ns not after {cm.last_device_ns} ns")
            return None
        resets = cm.resets
        t_ns = min(cm.update(device_ns, arrival_ns) - self.latency_ns, arrival_ns)
        self.counters["clock_resets"] += cm.resets - resets
        if self.last_t_ns is not None and t_ns <= self.last_t_ns:
            t_ns = self.last_t_ns + 1  # the offset estimate just dropped: keep the stream strictly increasing
        number = int(color.get_frame_number())
        if self.color_intrinsics is None:
            self.color_intrinsics = StreamIntrinsics.of(color)
            self.depth_intrinsics = StreamIntrinsics.of(depth)
        scale = self.depth_scale_m
        if scale is None:
            scale = float(depth.get_units()) if hasattr(depth, "get_units") else 0.001
        self.last_t_ns = t_ns
        self.counters["frames"] += 1
        return RgbdFrame(t_ns=t_ns, t_recv_ns=arrival_ns, frame_number=number, color_bgr=np.array(c, copy=True),
                         depth_z16=np.array(d, copy=True), depth_scale_m=scale)
