"""Samples that cross the HAL boundary.

Every sample is a frozen, slotted dataclass with ``t_ns`` first: the host-monotonic time (integer nanoseconds) at
which the sample was *true*, after the driver subtracted the device's known latency and mapped the device clock to
host time. ``t_recv_ns`` is when the host received it. Units are part of every field name; the frame of every
vector is in the docstring. Frames (the paper's conventions, docs/frames.md):

- ground: X east, Y north, Z up;
- body: X right, Y forward, Z up;
- heading ``psi``: direction of body Y in the ground XY plane, counter-clockwise from ground X, wrapped to (-pi, pi].

Every measurement type names its source once, in ``SOURCE``: the name the queue, the estimator's counters and fusers,
the run summary, the diagnostics, the injected faults (hal/sim/faults.py) and ``driftd watch`` all use for it
(:data:`SOURCES`); :data:`ROLE_SOURCES` gives the sources of each device role.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np


@dataclass(frozen=True, slots=True)
class PoseSample:
    """A visual-odometry pose of the ZED camera in the ZED's own world frame.

    The ZED world frame (RIGHT_HANDED_Z_UP) has its origin where the camera started, X to the camera's right and Y
    along its optical axis at start, Z up. ``yaw_rad`` is the camera heading in that frame, counter-clockwise, 0 at
    start. ``var_xy_m2`` is the reported position variance per axis; the field says it can stay tiny while the pose
    drifts, so the estimator does not trust it blindly. ``tracking_ok`` is False while the SDK's tracking state is not
    OK; such poses must not be fused.
    """

    SOURCE: ClassVar[str] = "zed"

    t_ns: int
    t_recv_ns: int
    x_m: float
    y_m: float
    z_m: float
    yaw_rad: float
    tracking_ok: bool
    var_xy_m2: float = 1e-4


@dataclass(frozen=True, slots=True)
class GyroSample:
    """Yaw rate about body Z (counter-clockwise positive), rad/s, as measured (bias included)."""

    SOURCE: ClassVar[str] = "gyro"

    t_ns: int
    t_recv_ns: int
    yaw_rate_rad_s: float


@dataclass(frozen=True, slots=True)
class HeadingSample:
    """Heading psi of the body in the ground frame from the AHRS, rad, wrapped to (-pi, pi]."""

    SOURCE: ClassVar[str] = "heading"

    t_ns: int
    t_recv_ns: int
    heading_rad: float


@dataclass(frozen=True, slots=True)
class AccelSample:
    """Specific force (acceleration minus gravity) in body axes, m/s^2: ``fwd`` along the car's nose, ``left`` to its
    left, as the IMU's accelerometer measures it (bias and noise included; the IMU at the centre of gravity).

    In a drift this is the tyres' total force over the mass: the one measurement that sees a change of grip at once
    (the positions see it only as the path bends, a few tenths of a second later)."""

    SOURCE: ClassVar[str] = "accel"

    t_ns: int
    t_recv_ns: int
    fwd_m_s2: float
    left_m_s2: float


ImuSample = GyroSample | HeadingSample | AccelSample


@dataclass(frozen=True, slots=True, eq=False)
class RgbdFrame:
    """One colour + depth pair from the D435i.

    ``color_bgr``: H x W x 3 uint8, BGR. ``depth_z16``: H' x W' uint16, depth along the depth camera's optical axis
    in units of ``depth_scale_m`` metres (0 = no data). The two images come from different imagers: a pixel in one
    is not the same ray in the other (the estimator uses a fixed correspondence, not a full alignment).
    ``frame_number`` increases by one per frame the camera produced; a gap means dropped frames.
    """

    t_ns: int
    t_recv_ns: int
    frame_number: int
    color_bgr: np.ndarray
    depth_z16: np.ndarray
    depth_scale_m: float = 0.001


@dataclass(frozen=True, slots=True)
class AnchorFix:
    """An anchor seen by the D435i, relative to the colour camera, projected on the ground plane.

    ``range_m`` is the horizontal distance from the camera to the anchor's axis; ``bearing_rad`` is the horizontal
    angle of the anchor from the camera's forward axis, **positive to the right** (the paper's convention).
    ``anchor_id`` is the index of the configured anchor it was associated with (-1 when not yet associated).
    Variances come from the detector (width-based and depth-based ranges fused by their variances).
    """

    SOURCE: ClassVar[str] = "d435i"

    t_ns: int
    t_recv_ns: int
    anchor_id: int
    range_m: float
    bearing_rad: float
    range_var_m2: float
    bearing_var_rad2: float
    box_u_px: float = float("nan")
    box_v_px: float = float("nan")
    box_w_px: float = float("nan")
    box_h_px: float = float("nan")


@dataclass(frozen=True, slots=True)
class ActuatorCommand:
    """What the controller asks of the steering servo and the ESC.

    ``t_ns``: when the command was made (the control tick's host time), not when it is sent: a driver refuses a
    driving command older than its ``command_max_age_ms`` (:meth:`too_old`), so a stall between the tick and the
    write (SIGSTOP, swapping) cannot deliver it late. ``steering_rad``: front-wheel angle, positive steers left
    (counter-clockwise). ``wheel_speed_rad_s``: wheel angular speed, positive drives forward. ``brake``: when True
    the ESC brakes (wheel speed ignored). ``neutral`` is the safe command: steering centred, wheels not driven, no
    brake.
    """

    t_ns: int
    steering_rad: float
    wheel_speed_rad_s: float
    brake: bool = False

    @staticmethod
    def neutral(t_ns: int) -> ActuatorCommand:
        return ActuatorCommand(t_ns=t_ns, steering_rad=0.0, wheel_speed_rad_s=0.0, brake=False)

    @staticmethod
    def braking(t_ns: int) -> ActuatorCommand:
        return ActuatorCommand(t_ns=t_ns, steering_rad=0.0, wheel_speed_rad_s=0.0, brake=True)

    @property
    def is_safe(self) -> bool:
        """True for neutral or brake: nothing drives the wheels."""
        return self.brake or self.wheel_speed_rad_s == 0.0

    def too_old(self, now_ns: int, max_age_ns: int) -> bool:
        """True for a driving command made more than ``max_age_ns`` before ``now_ns`` (a safe one is never too old:
        sending it late does no harm)."""
        return not self.is_safe and now_ns - self.t_ns > max_age_ns


@dataclass(frozen=True, slots=True)
class ActuatorFeedback:
    """What the ESC reports: measured wheel speed (rad/s, forward positive) and the last servo command (rad)."""

    SOURCE: ClassVar[str] = "wheel"

    t_ns: int
    t_recv_ns: int
    wheel_speed_rad_s: float
    steering_rad: float


@dataclass(frozen=True, slots=True)
class TruthSample:
    """Ground truth from the simulator (or a motion-capture system), ground frame, car's centre of gravity.

    ``vx_m_s``/``vy_m_s``: ground-frame velocity; ``beta_rad`` = wrap(atan2(vy, vx) - psi).
    """

    t_ns: int
    x_m: float
    y_m: float
    psi_rad: float
    vx_m_s: float
    vy_m_s: float
    yaw_rate_rad_s: float
    beta_rad: float
    steering_rad: float
    wheel_speed_rad_s: float


Measurement = PoseSample | GyroSample | HeadingSample | AccelSample | AnchorFix | ActuatorFeedback
"""What the estimator's measurement queue carries (frames become AnchorFixes before they are queued)."""

MEASUREMENT_TYPES: tuple[type, ...] = (PoseSample, AnchorFix, GyroSample, HeadingSample, AccelSample,
                                       ActuatorFeedback)
SOURCES: tuple[str, ...] = tuple(t.SOURCE for t in MEASUREMENT_TYPES)
"""Every measurement source name, one per measurement type (in the order of MEASUREMENT_TYPES)."""

ROLE_SOURCES: dict[str, tuple[str, ...]] = {
    "pose": (PoseSample.SOURCE,),
    "rgbd": (AnchorFix.SOURCE,),  # the D435i's frames become its anchor fixes
    "imu": (GyroSample.SOURCE, HeadingSample.SOURCE, AccelSample.SOURCE),
    "actuator": (ActuatorFeedback.SOURCE,),
}
"""Per device role (``hal.roles``), the sources of the measurements its stream yields."""
