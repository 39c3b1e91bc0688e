"""Pinhole camera model of the D435i and its pose on the car.

Frames:

- **camera optical frame** (OpenCV / librealsense): x right, y down, z along the optical axis. A pixel's centre is at
  integer coordinates: column ``u`` covers ``[u - 0.5, u + 0.5)``.
- **heading frame** of a camera: origin at the camera centre, axes (R, F, U) = horizontal right, horizontal forward
  (the optical axis projected on the floor), up. A camera pitched up by ``pitch`` has optical axis
  ``z = cos(pitch) F + sin(pitch) U`` and ``y = sin(pitch) F - cos(pitch) U`` (down in the image), ``x = R``.
- **body** (docs/frames.md): X right, Y forward, Z up; **ground**: X east, Y north, Z up, heading psi CCW.

The D435i has two imagers that matter here: the colour camera and the depth camera (the left IR imager, origin of
the z16 depth). They have different intrinsics and sit ~15 mm apart, so a colour pixel and the depth pixel with
the same index look along different rays; :func:`color_to_depth_affine` gives the fixed pixel correspondence the
estimator uses instead of a full (costly) alignment.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from hal.params import param


@dataclass(frozen=True, slots=True)
class PinholeIntrinsics:
    """Pinhole intrinsics, no distortion (the D435i's colour stream reports Brown-Conrady coefficients near zero)."""

    width_px: int = param(640, ge=16, le=4096, doc="image width")
    height_px: int = param(480, ge=16, le=4096, doc="image height")
    fx_px: float = param(615.0, gt=0.0, le=10000.0, doc="focal length along x (columns)")
    fy_px: float = param(615.0, gt=0.0, le=10000.0, doc="focal length along y (rows)")
    cx_px: float = param(320.0, ge=0.0, le=4096.0, doc="principal point column")
    cy_px: float = param(240.0, ge=0.0, le=4096.0, doc="principal point row")

    def project(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (u, v) of camera-frame points; ``z`` must be > 0 (not checked: callers clip)."""
        return self.cx_px + self.fx_px * x / z, self.cy_px + self.fy_px * y / z

    def ray(self, u: np.ndarray | float, v: np.ndarray | float) -> tuple[np.ndarray | float, np.ndarray | float]:
        """Normalised camera-frame direction (x/z, y/z) of pixel coordinates (u, v)."""
        return (u - self.cx_px) / self.fx_px, (v - self.cy_px) / self.fy_px

    def pixel_grid(self) -> tuple[np.ndarray, np.ndarray]:
        """(x/z, y/z) of every pixel centre, float32 arrays of shape (height, width)."""
        xs = ((np.arange(self.width_px, dtype=np.float64) - self.cx_px) / self.fx_px).astype(np.float32)
        ys = ((np.arange(self.height_px, dtype=np.float64) - self.cy_px) / self.fy_px).astype(np.float32)
        return np.broadcast_to(xs[None, :], (self.height_px, self.width_px)), \
            np.broadcast_to(ys[:, None], (self.height_px, self.width_px))


# The D435i at 640x480 (rs-enumerate-devices -c on D435i units reports colour fx ~ 604-617, depth fx ~ 382-390).
D435I_COLOR = PinholeIntrinsics(640, 480, 615.0, 615.0, 320.0, 240.0)
D435I_DEPTH = PinholeIntrinsics(640, 480, 385.0, 385.0, 319.5, 238.5)


@dataclass(frozen=True, slots=True)
class CameraMount:
    """Where the colour camera sits on the car and how it looks.

    ``right_m``/``fwd_m``: lever arm from the car's centre (the estimator's reference point) to the colour camera
    centre, body axes. ``height_m``: camera centre above the floor. ``pitch_rad``: optical axis above the horizontal
    (up positive). ``yaw_rad``: optical axis rotated from body forward, counter-clockwise (left) positive, like psi.

    The default pitch (25 deg) keeps a barrel hanging at 0.30-0.70 m (0.30 m across) entirely in the colour image
    from 0.8 to 1.2 m: its silhouette spans 8.4 deg (far bottom rim at 1.2 m) to 42.7 deg (near top rim at 0.8 m)
    of elevation, centred at 25.5 deg, within the +/-21.3 deg vertical half field of view (docs/camera-sim.md).
    """

    right_m: float = param(0.0, ge=-1.0, le=1.0, doc="lever arm, body X (right)")
    fwd_m: float = param(0.15, ge=-1.0, le=1.0, doc="lever arm, body Y (forward)")
    height_m: float = param(0.10, ge=0.0, le=2.0, doc="camera centre above the floor")
    pitch_rad: float = param(math.radians(25.0), ge=-1.2, le=1.2, doc="optical axis above horizontal, up positive")
    yaw_rad: float = param(0.0, ge=-math.pi, le=math.pi, doc="optical axis from body forward, CCW (left) positive")

    def camera_xy_heading(self, x_m: float, y_m: float, psi_rad: float) -> tuple[float, float, float]:
        """Ground position (x, y) of the camera centre and its heading (CCW from ground X) for a car pose."""
        c, s = math.cos(psi_rad), math.sin(psi_rad)
        # body vector (r, f) in ground: f (cos psi, sin psi) + r (sin psi, -cos psi)
        cam_x = x_m + self.fwd_m * c + self.right_m * s
        cam_y = y_m + self.fwd_m * s - self.right_m * c
        return cam_x, cam_y, psi_rad + self.yaw_rad

    def body_bearing_rad(self, camera_bearing_rad: float) -> float:
        """A bearing from the camera's forward axis (positive right) as a bearing from body forward (positive right)."""
        return camera_bearing_rad - self.yaw_rad


@dataclass(frozen=True, slots=True)
class D435iRig:
    """The two imagers: colour intrinsics, depth intrinsics and the depth camera's origin in the colour camera frame.

    librealsense reports depth-to-colour extrinsics of about t = (+14.7, 0, 0) mm with a near-identity rotation on a
    D435i: the depth origin sits ~15 mm to the colour camera's right (+x of the colour optical frame). The rotation
    is taken as identity here.
    """

    color: PinholeIntrinsics = field(default_factory=lambda: D435I_COLOR, metadata={"doc": "colour camera intrinsics"})
    depth: PinholeIntrinsics = field(default_factory=lambda: D435I_DEPTH, metadata={"doc": "depth camera intrinsics"})
    depth_offset_x_m: float = param(0.015, ge=-0.2, le=0.2, doc="depth origin in the colour frame, x (right)")
    depth_offset_y_m: float = param(0.0, ge=-0.2, le=0.2, doc="depth origin in the colour frame, y (down)")
    depth_offset_z_m: float = param(0.0, ge=-0.2, le=0.2, doc="depth origin in the colour frame, z (optical axis)")

    def depth_offset_heading(self, pitch_rad: float) -> tuple[float, float, float]:
        """The depth camera's origin relative to the colour camera, in the colour camera's heading frame (R, F, U)."""
        return camera_to_heading(self.depth_offset_x_m, self.depth_offset_y_m, self.depth_offset_z_m, pitch_rad)


def camera_to_heading(x: np.ndarray | float, y: np.ndarray | float, z: np.ndarray | float,
                      pitch_rad: float) -> tuple[np.ndarray | float, np.ndarray | float, np.ndarray | float]:
    """Camera optical-frame vectors (x right, y down, z forward) as heading-frame vectors (R, F, U)."""
    c, s = math.cos(pitch_rad), math.sin(pitch_rad)
    return x, y * s + z * c, -y * c + z * s


def heading_to_camera(r: np.ndarray | float, f: np.ndarray | float, up: np.ndarray | float,
                      pitch_rad: float) -> tuple[np.ndarray | float, np.ndarray | float, np.ndarray | float]:
    """Heading-frame vectors (R, F, U) as camera optical-frame vectors (x, y, z)."""
    c, s = math.cos(pitch_rad), math.sin(pitch_rad)
    return r, f * s - up * c, f * c + up * s


def ground_to_heading(dx: np.ndarray | float, dy: np.ndarray | float,
                      heading_rad: float) -> tuple[np.ndarray | float, np.ndarray | float]:
    """A horizontal ground vector (dx east, dy north) in a heading frame's (R, F) axes."""
    c, s = math.cos(heading_rad), math.sin(heading_rad)
    return dx * s - dy * c, dx * c + dy * s


def color_to_depth_affine(rig: D435iRig, depth_m: float = 1.0) -> tuple[float, float, float, float]:
    """Nominal fixed correspondence ``u_d = a_u u_c + b_u``, ``v_d = a_v v_c + b_v`` for points ``depth_m`` away.

    Exact for points at that depth along the optical axis (the baseline's parallax scales with 1/depth: at 1 m the
    15 mm offset is 5.8 depth pixels, at 2 m 2.9). ``driftd calibrate`` fits the same four numbers from data.
    """
    c, d = rig.color, rig.depth
    a_u = d.fx_px / c.fx_px
    a_v = d.fy_px / c.fy_px
    z = depth_m - rig.depth_offset_z_m
    b_u = d.cx_px - a_u * c.cx_px - d.fx_px * rig.depth_offset_x_m / z
    b_v = d.cy_px - a_v * c.cy_px - d.fy_px * rig.depth_offset_y_m / z
    return a_u, b_u, a_v, b_v
