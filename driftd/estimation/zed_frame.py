"""The ZED's world frame in the ground frame (paper sec. 3.2, eqs. T0 and T), and its drift.

The ZED world frame (RIGHT_HANDED_Z_UP) has its origin where the camera was when tracking started, X along the
camera's right and Y along its optical axis at that moment, yaw 0 then. The camera looks forward along body Y, so
if the car's heading was psi0 at that moment, ZED Y points along psi0 in the ground frame and a ZED vector maps to
ground by the rotation ``a = psi0 - pi/2`` (the paper's T0, written for its own yaw zero), then the frame origin
``o`` (the camera's ground position at start) is added:

    p_cam_ground = o + R(a) p_zed,    yaw_cam_ground = yaw_zed + psi0
    p_car = p_cam_ground - body_to_ground(lever, psi)                         (the paper's p_X T term)

The ZED drifts: its frame slowly translates and rotates against the ground. The default EKF model carries that as
offset states (dx, dy, dyaw) added to (o, a) and observes them through the anchor fixes and the AHRS heading; this
module holds the nominal frame (fixed when the first ZED pose after initialisation arrives) and the measurement
function the filter linearises. Only poses with ``tracking_ok`` are ever used (the caller filters and counts).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from driftd.estimation.frames import body_to_ground
from hal.samples import PoseSample
from hal.units import wrap_angle


@dataclass(frozen=True, slots=True)
class ZedFrame:
    """The ZED world frame in ground: origin (ox_m, oy_m) and rotation a_rad (ZED axes -> ground axes)."""

    ox_m: float
    oy_m: float
    a_rad: float

    @property
    def psi0_rad(self) -> float:
        """Car heading when the ZED frame started (camera yaw 0)."""
        return wrap_angle(self.a_rad + 0.5 * math.pi)

    @staticmethod
    def from_pose(
        pose: PoseSample, car_x_m: float, car_y_m: float, psi_rad: float, lever_m: tuple[float, float]
    ) -> ZedFrame:
        """The frame that puts ``pose`` exactly at the car's known position and heading at ``pose.t_ns``."""
        psi0 = wrap_angle(psi_rad - pose.yaw_rad)
        a = psi0 - 0.5 * math.pi
        lx, ly = body_to_ground(lever_m[0], lever_m[1], psi_rad)
        cam_x, cam_y = car_x_m + lx, car_y_m + ly
        c, s = math.cos(a), math.sin(a)
        return ZedFrame(cam_x - (c * pose.x_m - s * pose.y_m), cam_y - (s * pose.x_m + c * pose.y_m), wrap_angle(a))

    def camera_ground(
        self, x_zed_m: float, y_zed_m: float, dx_m: float = 0.0, dy_m: float = 0.0, dyaw_rad: float = 0.0
    ) -> tuple[float, float]:
        """A ZED-frame camera position in ground axes, with the drift offsets added to the frame."""
        a = self.a_rad + dyaw_rad
        c, s = math.cos(a), math.sin(a)
        return self.ox_m + dx_m + c * x_zed_m - s * y_zed_m, self.oy_m + dy_m + s * x_zed_m + c * y_zed_m

    def car_position(
        self,
        pose: PoseSample,
        psi_rad: float,
        lever_m: tuple[float, float],
        dx_m: float = 0.0,
        dy_m: float = 0.0,
        dyaw_rad: float = 0.0,
    ) -> tuple[float, float]:
        """The car centre in ground from a ZED pose and the car heading ``psi_rad`` (the paper's T0/T equation)."""
        cx, cy = self.camera_ground(pose.x_m, pose.y_m, dx_m, dy_m, dyaw_rad)
        lx, ly = body_to_ground(lever_m[0], lever_m[1], psi_rad)
        return cx - lx, cy - ly

    def predict_pose(
        self,
        car_x_m: float,
        car_y_m: float,
        psi_rad: float,
        lever_m: tuple[float, float],
        dx_m: float = 0.0,
        dy_m: float = 0.0,
        dyaw_rad: float = 0.0,
    ) -> tuple[float, float, float]:
        """What the ZED should report (x, y, yaw in its own frame) for a car state: the EKF's measurement function."""
        lx, ly = body_to_ground(lever_m[0], lever_m[1], psi_rad)
        qx = car_x_m + lx - self.ox_m - dx_m
        qy = car_y_m + ly - self.oy_m - dy_m
        a = self.a_rad + dyaw_rad
        c, s = math.cos(a), math.sin(a)
        return c * qx + s * qy, -s * qx + c * qy, wrap_angle(psi_rad - self.psi0_rad - dyaw_rad)
