"""Where the shim's frames come from: the simulator's renderer, image files, video files or V4L2 nodes.

Every capture has the same small contract, used by :class:`drivers.realsense.shim.device.pipeline`:

- ``start(now_ns)``: open and check (size, depth format); raises RuntimeError naming what is wrong, as
  librealsense does when it cannot resolve a request;
- ``poll(now_ns)``: a ``composite_frame`` that is ready now, or None (never blocks for long: files and videos decode
  one frame, V4L2 hands over what its reader threads grabbed);
- ``next_due_ns()``: host ns when ``poll`` may next return something (None: unknown or never; a threaded capture
  then notifies ``cond``);
- ``stop()``.

Timestamps (``get_timestamp``, ms) are on the shim's clock (the driver's ``ctx.clock``): capture time for the
simulator, arrival time for files, videos and V4L2.
"""

from __future__ import annotations

import collections
import glob
import re
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from drivers.realsense.shim.types import (
    composite_frame,
    distortion,
    format,
    frame,
    intrinsics,
    stream,
    timestamp_domain,
    video_stream_profile,
)
from hal.camera import D435I_COLOR, D435I_DEPTH, PinholeIntrinsics
from hal.units import NS_PER_S

DEPTH_SCALE_M = 0.001


@dataclass(frozen=True, slots=True)
class StreamRequest:
    width: int = 640
    height: int = 480
    fps: int = 60


def to_intrinsics(p: PinholeIntrinsics, width: int, height: int) -> intrinsics:
    """``p`` scaled to ``width`` x ``height`` (nominal D435i values when the source carries none)."""
    sx, sy = width / p.width_px, height / p.height_px
    return intrinsics(width, height, p.fx_px * sx, p.fy_px * sy, p.cx_px * sx, p.cy_px * sy,
                      distortion.brown_conrady, (0.0,) * 5)


class Capture:
    """Base: holds the two profiles and the condition threaded captures notify."""

    domain = timestamp_domain.system_time

    def __init__(self, req: StreamRequest) -> None:
        self.req = req
        self.cond = threading.Condition()
        self.color_profile = video_stream_profile(stream.color, format.bgr8, req.fps,
                                                  to_intrinsics(D435I_COLOR, req.width, req.height))
        self.depth_profile = video_stream_profile(stream.depth, format.z16, req.fps,
                                                  to_intrinsics(D435I_DEPTH, req.width, req.height))

    @property
    def period_ns(self) -> int:
        return round(NS_PER_S / self.req.fps)

    def start(self, now_ns: int) -> None:
        raise NotImplementedError

    def poll(self, now_ns: int) -> composite_frame | None:
        raise NotImplementedError

    def next_due_ns(self) -> int | None:
        return None

    def stop(self) -> None:
        pass

    def _pair(self, color: np.ndarray | None, depth: np.ndarray | None, t_ns: int, number: int) -> composite_frame:
        ts_ms = t_ns / 1e6
        c = frame(color, ts_ms, number, self.color_profile, self.domain) if color is not None else frame()
        d = (frame(depth, ts_ms, number, self.depth_profile, self.domain, DEPTH_SCALE_M)
             if depth is not None else frame())
        return composite_frame((c, d))

    def _check_size(self, what: str, img: np.ndarray) -> None:
        h, w = img.shape[:2]
        if (w, h) != (self.req.width, self.req.height):
            raise RuntimeError(f"{what} is {w}x{h}, the config asks for {self.req.width}x{self.req.height}")


# ------------------------------------------------------------------------------------------------- simulator


class SimCapture(Capture):
    """The simulator's :class:`hal.sim.render.BarrelRenderer` at ``t0 + k * period`` (k >= 1, t0 = start).

    Each frame is rendered at its capture time from ``world.state_at`` (the world never goes back in time) and held
    until ``capture + latency_ns``. ``faults`` (source ``d435i``, kind ``dropout``) suppresses frames: the frame
    number still advances, as on a camera whose frames were lost on the way. A consumer that falls more than one
    frame behind loses the oldest frames (librealsense's frame queue of size 1 does the same).
    """

    domain = timestamp_domain.global_time

    def __init__(self, req: StreamRequest, world: Any, renderer: Any, latency_ns: int, faults: Any = None) -> None:
        super().__init__(req)
        self.world, self.renderer, self.latency_ns, self.faults = world, renderer, latency_ns, faults
        rig = renderer.rig
        self.color_profile = video_stream_profile(stream.color, format.bgr8, req.fps,
                                                  to_intrinsics(rig.color, rig.color.width_px, rig.color.height_px))
        self.depth_profile = video_stream_profile(stream.depth, format.z16, req.fps,
                                                  to_intrinsics(rig.depth, rig.depth.width_px, rig.depth.height_px))
        self._t0 = 0
        self._k = 1
        self._pending: collections.deque[tuple[int, composite_frame]] = collections.deque()

    def start(self, now_ns: int) -> None:
        c = self.renderer.rig.color
        if (c.width_px, c.height_px) != (self.req.width, self.req.height):
            raise RuntimeError(f"the simulated camera renders {c.width_px}x{c.height_px}, "
                               f"the config asks for {self.req.width}x{self.req.height}")
        if self.world is None or not hasattr(self.world, "state_at"):
            raise RuntimeError("the sim source needs the simulated world (DriverContext.world is None)")
        self._t0, self._k = now_ns, 1
        self._pending.clear()

    def _capture_ns(self) -> int:
        return self._t0 + self._k * self.period_ns

    def poll(self, now_ns: int) -> composite_frame | None:
        behind = now_ns - self.latency_ns - self.period_ns
        while self._capture_ns() <= now_ns:
            t = self._capture_ns()
            number = self._k
            self._k += 1
            if t < behind:
                continue  # nobody took it in time: lost, as in a full frame queue
            if self.faults is not None and self.faults.active("d435i", "dropout", t):
                continue
            s = self.world.state_at(t)
            color, depth = self.renderer.render_car(s.x_m, s.y_m, s.psi_rad, self.world.params.anchors)
            self._pending.append((t + self.latency_ns, self._pair(color, depth, t, number)))
        while len(self._pending) > 1 and self._pending[1][0] <= now_ns:
            self._pending.popleft()  # only the newest deliverable frame is kept
        if self._pending and self._pending[0][0] <= now_ns:
            return self._pending.popleft()[1]
        return None

    def next_due_ns(self) -> int | None:
        due = self._capture_ns()
        if self._pending:
            due = min(due, self._pending[0][0])
        return due


# ------------------------------------------------------------------------------------------------ image files

_DIGITS = re.compile(r"(\d+)(?!.*\d)")


def depth_path_for(color_path: str) -> Path:
    """The depth image paired with a colour image: ``color`` -> ``depth`` in the file name, extension ``.png``."""
    p = Path(color_path)
    name = p.stem.replace("color", "depth").replace("colour", "depth")
    return p.with_name(name + ".png")


class FilesCapture(Capture):
    """Colour PNG/JPG files matched by a glob, each with an optional 16-bit depth PNG (see :func:`depth_path_for`).

    Files are read in name order; the frame number is the last number in the colour file name (so a gap in the
    numbering shows as dropped frames), else the position in the list. ``realtime``: deliver one pair per frame
    period from start (a replayed camera); otherwise as fast as they are asked for. A colour file without its depth
    file (or with one that is not 16-bit single-channel) gives a frameset whose depth frame is falsy. After the
    last file nothing more arrives (waits time out, like an unplugged camera).
    """

    def __init__(self, req: StreamRequest, pattern: str, realtime: bool = True) -> None:
        super().__init__(req)
        self.pattern, self.realtime = pattern, realtime
        paths = sorted(p for p in glob.glob(pattern) if "depth" not in Path(p).name)
        self.items: list[tuple[int, str]] = []
        for i, p in enumerate(paths):
            m = _DIGITS.search(Path(p).stem)
            self.items.append((int(m.group(1)) if m else i + 1, p))
        self._i = 0
        self._t0 = 0

    def start(self, now_ns: int) -> None:
        if not self.items:
            raise RuntimeError(f"no colour images match {self.pattern!r}")
        first = cv2.imread(self.items[0][1], cv2.IMREAD_COLOR)
        if first is None:
            raise RuntimeError(f"cannot read {self.items[0][1]} as an image")
        self._check_size(self.items[0][1], first)
        self._i, self._t0 = 0, now_ns

    def _due(self) -> int:
        return self._t0 + (self._i + 1) * self.period_ns if self.realtime else self._t0

    def poll(self, now_ns: int) -> composite_frame | None:
        if self._i >= len(self.items) or now_ns < self._due():
            return None
        number, path = self.items[self._i]
        self._i += 1
        color = cv2.imread(path, cv2.IMREAD_COLOR)
        if color is not None and color.shape[:2] != (self.req.height, self.req.width):
            color = None
        depth = cv2.imread(str(depth_path_for(path)), cv2.IMREAD_UNCHANGED)
        if depth is not None and (depth.dtype != np.uint16 or depth.shape != (self.req.height, self.req.width)):
            depth = None
        return self._pair(color, depth, now_ns, number)

    def next_due_ns(self) -> int | None:
        return self._due() if self._i < len(self.items) else None


# ------------------------------------------------------------------------------------------------ video files


class VideoCapture(Capture):
    """A colour video (any codec OpenCV reads) and optionally a 16-bit depth video (FFV1 gray16le in MKV).

    The depth video is opened with ``CAP_PROP_CONVERT_RGB`` off so OpenCV hands over the 16-bit gray planes as
    they are. Without a depth video every depth frame is all zeros (no data). Frame numbers count from 1.
    ``realtime`` as for :class:`FilesCapture`.
    """

    def __init__(self, req: StreamRequest, color_path: str, depth_path: str | None, realtime: bool = True) -> None:
        super().__init__(req)
        self.color_path, self.depth_path, self.realtime = color_path, depth_path, realtime
        self._c: Any = None
        self._d: Any = None
        self._n = 0
        self._t0 = 0
        self._done = False

    def start(self, now_ns: int) -> None:
        if not Path(self.color_path).is_file():
            raise RuntimeError(f"no video file {self.color_path}")
        self._c = cv2.VideoCapture(self.color_path)
        if not self._c.isOpened():
            raise RuntimeError(f"OpenCV cannot open {self.color_path} as a video")
        if self.depth_path is not None:
            if not Path(self.depth_path).is_file():
                raise RuntimeError(f"no depth video file {self.depth_path}")
            self._d = cv2.VideoCapture(self.depth_path, cv2.CAP_FFMPEG, [cv2.CAP_PROP_CONVERT_RGB, 0])
            ok, d = self._d.read()
            if not ok or d.dtype != np.uint16 or d.ndim != 2:
                got = "nothing" if not ok else f"{d.dtype} {d.shape}"
                raise RuntimeError(f"{self.depth_path}: depth video must be 16-bit single-channel "
                                   f"(FFV1 gray16le), OpenCV decoded {got}")
            self._check_size(self.depth_path, d)
            self._d.set(cv2.CAP_PROP_POS_FRAMES, 0)
        w = int(self._c.get(cv2.CAP_PROP_FRAME_WIDTH))
        h = int(self._c.get(cv2.CAP_PROP_FRAME_HEIGHT))
        self._check_size(self.color_path, np.empty((h, w), np.uint8))
        self._n, self._t0, self._done = 0, now_ns, False

    def _due(self) -> int:
        return self._t0 + (self._n + 1) * self.period_ns if self.realtime else self._t0

    def poll(self, now_ns: int) -> composite_frame | None:
        if self._done or now_ns < self._due():
            return None
        ok, color = self._c.read()
        if not ok:
            self._done = True
            return None
        self._n += 1
        if self._d is not None:
            ok_d, depth = self._d.read()
            depth = depth if ok_d and depth.dtype == np.uint16 else None
        else:
            depth = np.zeros((self.req.height, self.req.width), np.uint16)
        return self._pair(color, depth, now_ns, self._n)

    def next_due_ns(self) -> int | None:
        return None if self._done else self._due()

    def stop(self) -> None:
        for cap in (self._c, self._d):
            if cap is not None:
                cap.release()


# ------------------------------------------------------------------------------------------------- V4L2 nodes


class V4l2Capture(Capture):
    """The D435i's UVC nodes through OpenCV's V4L2 backend: colour (YUYV, converted to BGR) and depth (Z16).

    One reader thread per node keeps the newest frame. ``poll`` pairs each new colour frame with the newest depth
    frame if it arrived within 1.5 frame periods of it (else the depth frame is falsy). The depth node is opened
    with RGB conversion off and fourcc ``Z16 ``; a raw buffer of 2 x W x H bytes is reinterpreted as uint16.
    Without a depth node the depth frame is falsy (every frame is skipped by the driver: configure both).
    """

    def __init__(self, req: StreamRequest, color_node: str, depth_node: str | None, clock: Any) -> None:
        super().__init__(req)
        self.color_node, self.depth_node, self.clock = color_node, depth_node, clock
        self._caps: list[Any] = []
        self._threads: list[threading.Thread] = []
        self._latest: dict[str, tuple[np.ndarray, int, int] | None] = {"color": None, "depth": None}
        self._taken = 0
        self._stop = threading.Event()

    def _open(self, node: str, depth: bool) -> Any:
        if not Path(node).exists():
            raise RuntimeError(f"no V4L2 node {node}")
        cap = cv2.VideoCapture(node, cv2.CAP_V4L2)
        if not cap.isOpened():
            raise RuntimeError(f"OpenCV cannot open {node} through V4L2 (busy, or not a capture node?)")
        if depth:
            cap.set(cv2.CAP_PROP_CONVERT_RGB, 0)
            cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*"Z16 "))
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.req.width)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.req.height)
        cap.set(cv2.CAP_PROP_FPS, self.req.fps)
        return cap

    def start(self, now_ns: int) -> None:
        nodes = [("color", self.color_node)] + ([("depth", self.depth_node)] if self.depth_node else [])
        try:
            for kind, node in nodes:
                cap = self._open(node, kind == "depth")
                self._caps.append(cap)
                t = threading.Thread(target=self._reader, args=(kind, cap), name=f"shim-v4l2-{kind}", daemon=True)
                self._threads.append(t)
        except BaseException:
            self.stop()
            raise
        for t in self._threads:
            t.start()

    def _as_depth(self, img: np.ndarray) -> np.ndarray | None:
        h, w = self.req.height, self.req.width
        if img.dtype == np.uint16 and img.shape == (h, w):
            return img
        raw = np.ascontiguousarray(img).view(np.uint8).ravel()
        if raw.size >= h * w * 2:
            return raw[: h * w * 2].view(np.uint16).reshape(h, w).copy()
        return None

    def _reader(self, kind: str, cap: Any) -> None:
        n = 0
        while not self._stop.is_set():
            ok, img = cap.read()
            if not ok:
                if self._stop.wait(0.005):  # a failed read (unplugged?) must not spin a core
                    break
                continue
            t = self.clock.now_ns()
            n += 1
            data = self._as_depth(img) if kind == "depth" else img
            with self.cond:
                self._latest[kind] = (data, t, n) if data is not None else None
                self.cond.notify_all()

    def poll(self, now_ns: int) -> composite_frame | None:
        with self.cond:
            c, d = self._latest["color"], self._latest["depth"]
            if c is None or c[2] == self._taken:
                return None
            self._taken = c[2]
        depth = d[0] if d is not None and abs(d[1] - c[1]) <= 1.5 * self.period_ns else None
        return self._pair(c[0], depth, c[1], c[2])

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=1.0)
        for cap in self._caps:
            cap.release()
        self._caps.clear()
        self._threads.clear()
