"""pyrealsense2-compatible ``context``, ``config``, ``pipeline`` and profile/device objects over a shim capture.

Only the calls :mod:`drivers.realsense.source` makes exist; they behave like pyrealsense2's: ``wait_for_frames``
raises ``RuntimeError("Frame didn't arrive within N")`` on time-out, ``try_wait_for_frames`` returns
``(False, <empty frameset>)`` instead, ``poll_for_frames`` never blocks and returns a falsy frameset when nothing is
new, ``start`` raises RuntimeError when the request cannot be met.

The shim differs from librealsense in one place: where the frames come from is given to ``context(source, ...)``
(librealsense enumerates USB), and with a virtual clock nothing may block, so ``wait_for_frames`` then only polls;
a cooperative caller reads ``pipeline.next_frame_ns()`` (shim only) and sleeps on its clock until then.
"""

from __future__ import annotations

import threading
from typing import Any

from drivers.realsense.shim.captures import (
    DEPTH_SCALE_M,
    Capture,
    FilesCapture,
    SimCapture,
    StreamRequest,
    V4l2Capture,
    VideoCapture,
)
from drivers.realsense.shim.types import composite_frame, format, stream, video_stream_profile

SOURCE_KINDS = ("v4l2", "files", "video", "sim")


def parse_source(source: str) -> tuple[str, str]:
    """``"kind:rest"`` -> (kind, rest); ValueError naming the accepted forms."""
    kind, sep, rest = source.partition(":")
    if not (kind == "sim" and not rest) and (not sep or kind not in SOURCE_KINDS or not rest):
        raise ValueError(f"shim source {source!r} is not one of v4l2:/dev/videoN[,/dev/videoM], files:GLOB, "
                         "video:PATH[,DEPTH_PATH], sim")
    return kind, rest


class depth_sensor:
    def __init__(self, scale_m: float) -> None:
        self._scale = scale_m

    def get_depth_scale(self) -> float:
        return self._scale


class device:
    def __init__(self, name: str) -> None:
        self._name = name

    def first_depth_sensor(self) -> depth_sensor:
        return depth_sensor(DEPTH_SCALE_M)

    def get_info(self, _what: Any = None) -> str:
        return self._name


class device_list:
    def __init__(self, devices: list[device]) -> None:
        self._devices = devices

    def size(self) -> int:
        return len(self._devices)

    def __len__(self) -> int:
        return len(self._devices)

    def __getitem__(self, i: int) -> device:
        return self._devices[i]


class context:
    """Where the frames come from. ``clock``: the driver's clock (stamps and, for ``sim``, capture times);
    ``world``/``renderer``/``faults``/``sim_latency_ns``: the ``sim`` source's; ``realtime``: files/videos at fps."""

    def __init__(self, source: str = "", *, clock: Any = None, world: Any = None, renderer: Any = None,
                 faults: Any = None, sim_latency_ns: int = 0, realtime: bool = True) -> None:
        self.source = source
        self.kind, self.rest = parse_source(source) if source else ("", "")
        self.clock, self.world, self.renderer, self.faults = clock, world, renderer, faults
        self.sim_latency_ns, self.realtime = sim_latency_ns, realtime

    def query_devices(self) -> device_list:
        return device_list([device(f"shim {self.source}")] if self.kind else [])

    def make_capture(self, req: StreamRequest) -> Capture:
        parts = [p for p in self.rest.split(",") if p]
        if self.kind == "sim":
            return SimCapture(req, self.world, self.renderer, self.sim_latency_ns, self.faults)
        if self.kind == "files":
            return FilesCapture(req, self.rest, self.realtime)
        if self.kind == "video":
            return VideoCapture(req, parts[0], parts[1] if len(parts) > 1 else None, self.realtime)
        if self.kind == "v4l2":
            return V4l2Capture(req, parts[0], parts[1] if len(parts) > 1 else None, self.clock)
        raise RuntimeError("No device connected")


class config:
    def __init__(self) -> None:
        self.streams: dict[stream, tuple[int, int, format, int]] = {}

    def enable_stream(self, kind: stream, width: int, height: int, fmt: format, fps: int) -> None:
        self.streams[kind] = (int(width), int(height), fmt, int(fps))

    def enable_device(self, _serial: str) -> None:
        pass  # one shim device per context


class pipeline_profile:
    def __init__(self, dev: device, cap: Capture) -> None:
        self._dev, self._cap = dev, cap

    def get_device(self) -> device:
        return self._dev

    def get_stream(self, kind: stream) -> video_stream_profile:
        return self._cap.color_profile if kind is stream.color else self._cap.depth_profile


class pipeline:
    """Streams colour (bgr8) + depth (z16) framesets from the context's source."""

    def __init__(self, ctx: context | None = None) -> None:
        self._ctx = ctx or context()
        self._cap: Capture | None = None
        self._stopped = threading.Event()

    def start(self, cfg: config | None = None) -> pipeline_profile:
        ctx = self._ctx
        if not ctx.kind:
            raise RuntimeError("No device connected")
        if self._cap is not None:
            raise RuntimeError("start() cannot be called before stop()")
        streams = dict(cfg.streams) if cfg is not None else {}
        c = streams.get(stream.color, (640, 480, format.bgr8, 30))
        d = streams.get(stream.depth, (c[0], c[1], format.z16, c[3]))
        if c[2] is not format.bgr8 or d[2] is not format.z16:
            raise RuntimeError(f"the shim streams colour bgr8 and depth z16, not {c[2].name}/{d[2].name}")
        if (c[0], c[1], c[3]) != (d[0], d[1], d[3]):
            raise RuntimeError("the shim needs colour and depth at the same size and rate")
        cap = ctx.make_capture(StreamRequest(c[0], c[1], c[3]))
        cap.start(ctx.clock.now_ns())
        self._cap = cap
        self._stopped.clear()
        return pipeline_profile(device(f"shim {ctx.source}"), cap)

    def stop(self) -> None:
        if self._cap is None:
            raise RuntimeError("stop() cannot be called before start()")
        cap, self._cap = self._cap, None
        self._stopped.set()
        with cap.cond:
            cap.cond.notify_all()  # wakes a wait_for_frames in another thread
        cap.stop()

    def _running(self) -> Capture:
        if self._cap is None:
            raise RuntimeError("wait_for_frames cannot be called before start()")
        return self._cap

    def poll_for_frames(self) -> composite_frame:
        fs = self._running().poll(self._ctx.clock.now_ns())
        return fs if fs is not None else composite_frame()

    def next_frame_ns(self) -> int | None:
        """Shim only: host ns when ``poll_for_frames`` may next have a frameset (None: unknown or never)."""
        return self._running().next_due_ns()

    def try_wait_for_frames(self, timeout_ms: int = 5000) -> tuple[bool, composite_frame]:
        cap = self._running()
        clock = self._ctx.clock
        deadline = clock.now_ns() + int(timeout_ms) * 1_000_000
        while True:
            fs = cap.poll(clock.now_ns())
            if fs is not None:
                return True, fs
            if getattr(clock, "virtual", False) or self._stopped.is_set():
                return False, composite_frame()
            now = clock.now_ns()
            if now >= deadline:
                return False, composite_frame()
            due = cap.next_due_ns()
            wake = deadline if due is None else min(deadline, max(due, now))
            with cap.cond:
                cap.cond.wait((wake - now) / 1e9)

    def wait_for_frames(self, timeout_ms: int = 5000) -> composite_frame:
        ok, fs = self.try_wait_for_frames(timeout_ms)
        if not ok:
            raise RuntimeError(f"Frame didn't arrive within {int(timeout_ms)}")
        return fs
