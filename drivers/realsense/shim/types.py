"""pyrealsense2-compatible enums, intrinsics, stream profiles and frames (the part :mod:`drivers.realsense` uses).

Names and behaviour follow pyrealsense2 2.59: a missing frame is a *falsy* frame object (like librealsense's NULL
frame), never None; ``get_data()`` returns an object with the buffer protocol (``np.asanyarray`` gives H x W x 3
uint8 colour or H x W uint16 depth); ``get_timestamp()`` is milliseconds as a float; ``profile`` is a property and
``get_profile()`` a method, as in the real wrapper.
"""

from __future__ import annotations

import enum
from collections.abc import Iterator

import numpy as np


class stream(enum.IntEnum):
    any = 0
    depth = 1
    color = 2


class format(enum.IntEnum):
    any = 0
    z16 = 1
    rgb8 = 5
    bgr8 = 6


class timestamp_domain(enum.IntEnum):
    hardware_clock = 0
    system_time = 1
    global_time = 2


class distortion(enum.IntEnum):
    none = 0
    modified_brown_conrady = 1
    inverse_brown_conrady = 2
    brown_conrady = 4


class intrinsics:
    """Pinhole intrinsics in pixels, like ``rs.intrinsics`` (coeffs: five distortion coefficients)."""

    def __init__(self, width: int = 0, height: int = 0, fx: float = 0.0, fy: float = 0.0, ppx: float = 0.0,
                 ppy: float = 0.0, model: distortion = distortion.none, coeffs: tuple[float, ...] = (0.0,) * 5):
        self.width, self.height, self.fx, self.fy, self.ppx, self.ppy = width, height, fx, fy, ppx, ppy
        self.model = model
        self.coeffs = list(coeffs)

    def __repr__(self) -> str:
        return (f"[ {self.width}x{self.height}  p[{self.ppx:g} {self.ppy:g}]  f[{self.fx:g} {self.fy:g}]  "
                f"{self.model.name} {self.coeffs} ]")


class video_stream_profile:
    """One stream's type, format, rate, size and intrinsics."""

    def __init__(self, kind: stream, fmt: format, fps: int, intr: intrinsics) -> None:
        self._kind, self._fmt, self._fps, self._intr = kind, fmt, fps, intr

    def stream_type(self) -> stream:
        return self._kind

    def format(self) -> format:
        return self._fmt

    def fps(self) -> int:
        return self._fps

    def width(self) -> int:
        return self._intr.width

    def height(self) -> int:
        return self._intr.height

    def get_intrinsics(self) -> intrinsics:
        return self._intr

    def as_video_stream_profile(self) -> video_stream_profile:
        return self

    def is_video_stream_profile(self) -> bool:
        return True


class frame:
    """A colour or depth frame; ``frame()`` (no data) is the falsy NULL frame."""

    def __init__(self, data: np.ndarray | None = None, timestamp_ms: float = 0.0, number: int = 0,
                 profile: video_stream_profile | None = None,
                 domain: timestamp_domain = timestamp_domain.system_time, units_m: float = 0.001) -> None:
        if data is not None:
            data = np.ascontiguousarray(data)
            data.flags.writeable = False  # like librealsense's buffer: the consumer copies what it keeps
        self._data, self._ts, self._number, self._profile = data, float(timestamp_ms), int(number), profile
        self._domain, self._units = domain, units_m

    def __bool__(self) -> bool:
        return self._data is not None

    def __repr__(self) -> str:
        if self._data is None:
            return "<shim frame NULL>"
        assert self._profile is not None
        return f"<shim {self._profile.stream_type().name} frame #{self._number} @ {self._ts:.3f} ms>"

    def _need(self) -> np.ndarray:
        if self._data is None:
            raise RuntimeError("null pointer passed for argument \"frame\"")  # what librealsense says
        return self._data

    def get_data(self) -> memoryview:
        return memoryview(self._need())

    def get_timestamp(self) -> float:
        self._need()
        return self._ts

    def get_frame_number(self) -> int:
        self._need()
        return self._number

    def get_frame_timestamp_domain(self) -> timestamp_domain:
        return self._domain

    def get_profile(self) -> video_stream_profile:
        self._need()
        assert self._profile is not None
        return self._profile

    @property
    def profile(self) -> video_stream_profile:
        return self.get_profile()

    def get_width(self) -> int:
        return int(self._need().shape[1])

    def get_height(self) -> int:
        return int(self._need().shape[0])

    # depth_frame's methods live here too: the shim's composite returns this class for both kinds.
    def get_units(self) -> float:
        return self._units

    def get_distance(self, x: int, y: int) -> float:
        """Metres at column ``x``, row ``y`` of a depth frame (0.0 = no data)."""
        data = self._need()
        if data.ndim != 2:
            raise RuntimeError("get_distance() needs a depth frame")
        return float(data[int(y), int(x)]) * self._units

    def as_depth_frame(self) -> frame:
        return self

    def as_video_frame(self) -> frame:
        return self


video_frame = frame
depth_frame = frame


class composite_frame:
    """A frameset: up to one colour and one depth frame. Falsy when it holds nothing (poll_for_frames, no frame)."""

    def __init__(self, frames: tuple[frame, ...] = ()) -> None:
        self._frames = tuple(f for f in frames if f)

    def __bool__(self) -> bool:
        return bool(self._frames)

    def __len__(self) -> int:
        return len(self._frames)

    def __iter__(self) -> Iterator[frame]:
        return iter(self._frames)

    def size(self) -> int:
        return len(self._frames)

    def _first(self, kind: stream) -> frame:
        for f in self._frames:
            if f.get_profile().stream_type() is kind:
                return f
        return frame()

    def get_color_frame(self) -> frame:
        return self._first(stream.color)

    def get_depth_frame(self) -> frame:
        return self._first(stream.depth)

    def first_or_default(self, kind: stream) -> frame:
        return self._first(kind)

    def is_frameset(self) -> bool:
        return True

    def get_timestamp(self) -> float:
        return self._frames[0].get_timestamp() if self._frames else 0.0

    def get_frame_number(self) -> int:
        return self._frames[0].get_frame_number() if self._frames else 0


frameset = composite_frame


