"""A fake ``pyzed.sl`` with the part of the ZED SDK Python API the ZED driver uses, playing back a script.

Names, enum members, defaults and call shapes follow stereolabs/zed-python-api ``src/pyzed/sl.pyx`` (5.4, commit
0b750e3): ``Camera`` (``open``, ``enable_positional_tracking``, ``grab``, ``get_position``, ``get_timestamp``,
``disable_positional_tracking``, ``close``, static ``get_sdk_version``), ``InitParameters`` (defaults of its
``__cinit__``: ``camera_resolution=RESOLUTION.AUTO, camera_fps=0, depth_mode=DEPTH_MODE.NEURAL,
coordinate_units=UNIT.MILLIMETER, coordinate_system=COORDINATE_SYSTEM.IMAGE``), ``RuntimeParameters``,
``PositionalTrackingParameters`` (``_enable_memory=True``, ``_enable_imu_fusion=True``, ``_mode=GEN_3`` from SDK
5.2, ``GEN_1`` before), ``Pose`` (``get_translation().get()``, ``get_orientation().get()`` as [x, y, z, w],
``get_euler_angles(radian=True)``, ``timestamp.get_nanoseconds()``, ``pose_confidence``, ``pose_covariance``), the
enums ``RESOLUTION``, ``DEPTH_MODE``, ``COORDINATE_SYSTEM``, ``UNIT``, ``ERROR_CODE``, ``POSITIONAL_TRACKING_STATE``
(with ``UNAVAILABLE``), ``POSITIONAL_TRACKING_MODE``, ``REFERENCE_FRAME``, ``TIME_REFERENCE`` (IMAGE, CURRENT), and
``TIMESTAMP_CLOCK`` (SYSTEM_CLOCK, MONOTONIC_CLOCK, MONOTONIC_RAW_CLOCK; SDK 5.3+) with ``set_timestamp_clock`` /
``get_timestamp_clock``.

As the SDK documents for ``POSITIONAL_TRACKING_MODE``, GEN_1 "Requires depth computation" and GEN_3 "Can be used
even if depth_mode is set to DEPTH_MODE::NONE" (SDK 5.1+): ``enable_positional_tracking`` refuses
(``INVALID_FUNCTION_PARAMETERS``) depth ``NONE`` with GEN_1, or on a scripted SDK older than 5.1.

Test control (not part of the real API): :func:`set_script` installs a :class:`Script` (its ``sdk_version`` is what
``get_sdk_version`` reports, and sets the tracking mode default); each ``grab`` plays its next :class:`Frame` (pose
in the requested units and axes must be RIGHT_HANDED_Z_UP/METER, else ``open`` refuses, so a driver that forgets
them fails), paced at ``1 / camera_fps`` in real time as the camera is (grab blocks). Time stamps are the host
monotonic clock when ``set_timestamp_clock(MONOTONIC_CLOCK)`` was called before ``open``, else the wall clock (epoch
ns, the SDK's default), so both mapping paths of a driver can be tested. After the last frame ``grab`` returns
``script.after_end`` for ever. :data:`LAST_CAMERA` is the most recent camera, for asserts.
"""

from __future__ import annotations

import enum
import math
import threading
import time
from dataclasses import dataclass, field


class ERROR_CODE(enum.Enum):
    SUCCESS = 0
    FAILURE = 1
    NO_GPU_COMPATIBLE = 2
    CAMERA_NOT_DETECTED = 3
    CAMERA_DETECTION_ISSUE = 4
    INVALID_FUNCTION_PARAMETERS = 5
    CAMERA_NOT_INITIALIZED = 6
    END_OF_SVOFILE_REACHED = 7
    CORRUPTED_FRAME = 8


class RESOLUTION(enum.Enum):
    HD4K = 0
    QHDPLUS = 1
    HD2K = 2
    HD1080 = 3
    HD1200 = 4
    HD1536 = 5
    HD720 = 6
    SVGA = 7
    VGA = 8
    XVGA = 9
    TXGA = 10
    AUTO = 11
    LAST = 12


class DEPTH_MODE(enum.Enum):
    NONE = 0
    PERFORMANCE = 1
    QUALITY = 2
    ULTRA = 3
    NEURAL_LIGHT = 4
    NEURAL = 5
    NEURAL_PLUS = 6
    CUSTOM = 7
    LAST = 8


class COORDINATE_SYSTEM(enum.Enum):
    IMAGE = 0
    LEFT_HANDED_Y_UP = 1
    RIGHT_HANDED_Y_UP = 2
    RIGHT_HANDED_Z_UP = 3
    LEFT_HANDED_Z_UP = 4
    RIGHT_HANDED_Z_UP_X_FWD = 5


class UNIT(enum.Enum):
    MILLIMETER = 0
    CENTIMETER = 1
    METER = 2
    INCH = 3
    FOOT = 4


class POSITIONAL_TRACKING_STATE(enum.Enum):
    SEARCHING = 0
    OK = 1
    OFF = 2
    FPS_TOO_LOW = 3
    SEARCHING_FLOOR_PLANE = 4
    UNAVAILABLE = 5
    LAST = 6


class POSITIONAL_TRACKING_MODE(enum.Enum):
    GEN_1 = 0
    GEN_2 = 1
    GEN_3 = 2


class REFERENCE_FRAME(enum.Enum):
    WORLD = 0
    CAMERA = 1


class TIME_REFERENCE(enum.Enum):
    IMAGE = 0
    CURRENT = 1
    LAST = 2


class TIMESTAMP_CLOCK(enum.Enum):
    SYSTEM_CLOCK = 0
    MONOTONIC_CLOCK = 1
    MONOTONIC_RAW_CLOCK = 2
    LAST = 3


_clock = TIMESTAMP_CLOCK.SYSTEM_CLOCK


def set_timestamp_clock(clock: TIMESTAMP_CLOCK) -> None:
    global _clock
    if not isinstance(clock, TIMESTAMP_CLOCK):
        raise TypeError(f"Expected TIMESTAMP_CLOCK enum, got {type(clock)}")
    _clock = clock


def get_timestamp_clock() -> TIMESTAMP_CLOCK:
    return _clock


def _now_ns() -> int:
    return time.time_ns() if _clock is TIMESTAMP_CLOCK.SYSTEM_CLOCK else time.monotonic_ns()


# ---------------------------------------------------------------------------------------------------- script

@dataclass(frozen=True)
class Frame:
    """One grab: the pose (metres, radians, RIGHT_HANDED_Z_UP), the tracking state, or a grab error."""

    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    yaw: float = 0.0
    state: POSITIONAL_TRACKING_STATE = POSITIONAL_TRACKING_STATE.OK
    error: ERROR_CODE = ERROR_CODE.SUCCESS
    variance: float = 1e-4


@dataclass
class Script:
    frames: list[Frame] = field(default_factory=list)
    open_error: ERROR_CODE = ERROR_CODE.SUCCESS
    tracking_error: ERROR_CODE = ERROR_CODE.SUCCESS
    after_end: ERROR_CODE = ERROR_CODE.END_OF_SVOFILE_REACHED
    latency_ns: int = 0  # how old a pose's time stamp is when grab returns
    sdk_version: str = "5.4.0"


_script = Script()
LAST_CAMERA: Camera | None = None


def set_script(script: Script) -> None:
    global _script, _clock
    _script = script
    _clock = TIMESTAMP_CLOCK.SYSTEM_CLOCK


def circle(n: int, radius_m: float = 1.0, omega_rad_s: float = 2.0, fps: float = 100.0, **kw: object) -> list[Frame]:
    """n frames of the camera driving a circle anticlockwise from the origin, facing along its path."""
    out = []
    for k in range(n):
        a = omega_rad_s * k / fps
        out.append(Frame(x=radius_m * (math.cos(a) - 1.0), y=radius_m * math.sin(a), yaw=a, **kw))  # type: ignore
    return out


# ---------------------------------------------------------------------------------------------------- API

def _sdk_at_least(major: int, minor: int) -> bool:
    got = tuple(int(p) for p in _script.sdk_version.split(".")[:2])
    return got >= (major, minor)


def _default_tracking_mode() -> POSITIONAL_TRACKING_MODE:
    return POSITIONAL_TRACKING_MODE.GEN_3 if _sdk_at_least(5, 2) else POSITIONAL_TRACKING_MODE.GEN_1


@dataclass
class InitParameters:
    camera_resolution: RESOLUTION = RESOLUTION.AUTO
    camera_fps: int = 0
    depth_mode: DEPTH_MODE = DEPTH_MODE.NEURAL
    coordinate_system: COORDINATE_SYSTEM = COORDINATE_SYSTEM.IMAGE
    coordinate_units: UNIT = UNIT.MILLIMETER
    sdk_verbose: int = 1


@dataclass
class RuntimeParameters:
    enable_depth: bool = True


@dataclass
class PositionalTrackingParameters:
    enable_area_memory: bool = True
    enable_imu_fusion: bool = True
    enable_pose_smoothing: bool = False
    set_floor_as_origin: bool = False
    mode: POSITIONAL_TRACKING_MODE = field(default_factory=_default_tracking_mode)


class Timestamp:
    def __init__(self, ns: int = 0) -> None:
        self._ns = ns

    def get_nanoseconds(self) -> int:
        return self._ns

    def get_milliseconds(self) -> int:
        return self._ns // 1_000_000


class _Vec:
    def __init__(self, values: list[float]) -> None:
        self._v = values

    def get(self) -> list[float]:
        return list(self._v)


class Pose:
    def __init__(self) -> None:
        self.timestamp = Timestamp()
        self.pose_confidence = 0
        self.pose_covariance = [0.0] * 36
        self._t = [0.0, 0.0, 0.0]
        self._yaw = 0.0
        self.valid = False

    def get_translation(self) -> _Vec:
        return _Vec(self._t)

    def get_orientation(self) -> _Vec:
        h = self._yaw / 2.0
        return _Vec([0.0, 0.0, math.sin(h), math.cos(h)])  # [x, y, z, w]: a rotation about Z up

    def get_euler_angles(self, radian: bool = True) -> list[float]:
        return [0.0, 0.0, self._yaw if radian else math.degrees(self._yaw)]


class Camera:
    def __init__(self) -> None:
        global LAST_CAMERA
        LAST_CAMERA = self
        self.opened = False
        self.tracking = False
        self.closed_calls = 0
        self.grabs = 0
        self.init: InitParameters | None = None
        self.tracking_params: PositionalTrackingParameters | None = None
        self._k = 0
        self._next_ns = 0
        self._period_ns = 10_000_000
        self._frame: Frame | None = None
        self._stamp_ns = 0
        self.threads: set[int] = set()

    def open(self, init: InitParameters) -> ERROR_CODE:
        self.init = init
        if _script.open_error is not ERROR_CODE.SUCCESS:
            return _script.open_error
        if init.coordinate_system is not COORDINATE_SYSTEM.RIGHT_HANDED_Z_UP or init.coordinate_units is not UNIT.METER:
            return ERROR_CODE.INVALID_FUNCTION_PARAMETERS  # the fake only plays metres, Z up
        self._period_ns = round(1e9 / (init.camera_fps or 30))
        self._next_ns = time.monotonic_ns()
        self.opened = True
        return ERROR_CODE.SUCCESS

    def is_opened(self) -> bool:
        return self.opened

    def enable_positional_tracking(self, params: PositionalTrackingParameters | None = None) -> ERROR_CODE:
        if not self.opened:
            return ERROR_CODE.CAMERA_NOT_INITIALIZED
        if _script.tracking_error is not ERROR_CODE.SUCCESS:
            return _script.tracking_error
        params = params or PositionalTrackingParameters()
        self.tracking_params = params
        assert self.init is not None
        if self.init.depth_mode is DEPTH_MODE.NONE and (
                params.mode is not POSITIONAL_TRACKING_MODE.GEN_3 or not _sdk_at_least(5, 1)):
            return ERROR_CODE.INVALID_FUNCTION_PARAMETERS  # GEN_1 "Requires depth computation"
        self.tracking = True
        return ERROR_CODE.SUCCESS

    def disable_positional_tracking(self, area_file_path: str = "") -> None:
        self.tracking = False

    def grab(self, runtime: RuntimeParameters | None = None) -> ERROR_CODE:
        self.threads.add(threading.get_ident())
        if not self.opened:
            return ERROR_CODE.CAMERA_NOT_INITIALIZED
        # Blocks until the next frame is due, as the camera does.
        self._next_ns += self._period_ns
        delay = self._next_ns - time.monotonic_ns()
        if delay > 0:
            time.sleep(delay / 1e9)
        if self._k >= len(_script.frames):
            return _script.after_end
        frame = _script.frames[self._k]
        self._k += 1
        self.grabs += 1
        if frame.error is not ERROR_CODE.SUCCESS:
            return frame.error
        self._frame = frame
        self._stamp_ns = _now_ns() - _script.latency_ns
        return ERROR_CODE.SUCCESS

    def get_position(self, pose: Pose, reference_frame: REFERENCE_FRAME = REFERENCE_FRAME.WORLD) -> \
            POSITIONAL_TRACKING_STATE:
        f = self._frame
        if not self.tracking or f is None:
            return POSITIONAL_TRACKING_STATE.OFF
        pose.timestamp = Timestamp(self._stamp_ns)
        pose._t = [f.x, f.y, f.z]
        pose._yaw = f.yaw
        pose.pose_covariance = [f.variance if i in (0, 7, 14) else 0.0 for i in range(36)]
        pose.pose_confidence = 100 if f.state is POSITIONAL_TRACKING_STATE.OK else 0
        pose.valid = f.state is POSITIONAL_TRACKING_STATE.OK
        return f.state

    def get_timestamp(self, time_reference: TIME_REFERENCE) -> Timestamp:
        """IMAGE: the last grabbed image's stamp; CURRENT: now, on the selected clock."""
        return Timestamp(self._stamp_ns if time_reference is TIME_REFERENCE.IMAGE else _now_ns())

    @staticmethod
    def get_sdk_version() -> str:
        return _script.sdk_version

    def close(self) -> None:
        self.closed_calls += 1
        self.opened = False
        self.tracking = False
