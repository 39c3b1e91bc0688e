"""The vehicle model as the EKF's prediction input: steering and wheel speed -> ground acceleration and yaw accel.

Why: a velocity direction differentiated from 5-10 mm position fixes has ~0.015 rad of noise over the ~0.1 s the
steering loop can wait, and smoothing it more adds lag the loop cannot take. The tyre forces, given the actuator's
steering and wheel speed (``hal.samples.ActuatorFeedback``, 50 Hz), say how the velocity turns *before* the fixes
show it, so the cross-track process noise can be small without lag.

Contract:
- :func:`ground_accel` returns (ax, ay) m/s^2 (ground, inertial acceleration of the CG) and the yaw acceleration
  rad/s^2 for ground velocity (vx, vy) m/s, heading psi rad, yaw rate w rad/s, actual steering rad (positive left)
  and wheel speed rad/s, through the car's one model (``hal.vehicle.model``: ``accel_forward_left``, the function
  behind ``body_accelerations``, called directly for speed) with the nominal :class:`~hal.vehicle.model.VehicleParams`
  (the config's ``[vehicle]``; the simulator integrates the same model with ``[sim.vehicle]``).
- :func:`ground_accel_jacobian` adds the 3 x 4 Jacobian on (vx, vy, psi, w) by forward differences.
- :class:`ActuatorInput` holds the last steering command and wheel speed and the servo's first-order lag
  (``servo_tau_s``): the feedback reports the *command*, the tyres see the lagged angle.
"""

from __future__ import annotations

import math

import numpy as np

from hal.vehicle.model import Constants, VehicleParams, accel_forward_left, constants

_EPS = (1e-4, 1e-4, 1e-5, 1e-5)  # forward-difference steps on vx, vy (m/s), psi (rad), w (rad/s)


def ground_accel(
    vx: float, vy: float, psi: float, w: float, steer_rad: float, wheel_rad_s: float, vp: VehicleParams
) -> tuple[float, float, float]:
    """(ax, ay, yaw accel): the CG's inertial acceleration in ground axes and d(yaw rate)/dt."""
    return _ground_accel(constants(vp), vx, vy, psi, w, steer_rad, wheel_rad_s)


def _ground_accel(
    k: Constants, vx: float, vy: float, psi: float, w: float, steer_rad: float, wheel_rad_s: float
) -> tuple[float, float, float]:
    """:func:`ground_accel` on the model's constants ``k`` (``hal.vehicle.model.constants``).

    Why not ``body_accelerations``: it only swaps axes around ``accel_forward_left`` and looks the constants up on
    every call; the estimator makes 5 of these calls per prediction step (the Jacobian), ~1000 steps a second. The
    arithmetic is the same operations in the same order, so the result is bit-identical."""
    c, s = math.cos(psi), math.sin(psi)
    v_fwd = vx * c + vy * s
    v_right = vx * s - vy * c
    # accel_forward_left is x-forward / y-left: (dv_fwd, -dv_right, dr)
    dvf, dvl, dr = accel_forward_left(k, v_fwd, -v_right, w, steer_rad, wheel_rad_s)
    dvr = -dvl
    # body components rotate with the car: the inertial acceleration adds w x v
    a_fwd = dvf + w * v_right
    a_right = dvr - w * v_fwd
    return a_fwd * c + a_right * s, a_fwd * s - a_right * c, dr


def ground_accel_jacobian(
    vx: float, vy: float, psi: float, w: float, steer_rad: float, wheel_rad_s: float, vp: VehicleParams
) -> tuple[tuple[float, float, float], np.ndarray]:
    """:func:`ground_accel` and its Jacobian (3 x 4, rows ax, ay, dr; columns vx, vy, psi, w)."""
    g0, rows = ground_accel_jacobian_rows(vx, vy, psi, w, steer_rad, wheel_rad_s, vp)
    return g0, np.array(rows)


def model_constants(vp: VehicleParams) -> Constants:
    """The model's derived constants of ``vp``, for :func:`ground_accel_jacobian_rows` (the filter keeps them:
    ``hal.vehicle.model`` caches only a few parameter sets, and the world's alternate with the estimator's)."""
    return constants(vp)


def ground_accel_at(
    vx: float, vy: float, psi: float, w: float, steer_rad: float, wheel_rad_s: float, vp: VehicleParams,
    k: Constants | None = None,
) -> tuple[float, float, float]:
    """:func:`ground_accel` with the constants ``k`` of :func:`model_constants` (looked up when None)."""
    return _ground_accel(constants(vp) if k is None else k, vx, vy, psi, w, steer_rad, wheel_rad_s)


def ground_accel_jacobian_rows(
    vx: float, vy: float, psi: float, w: float, steer_rad: float, wheel_rad_s: float, vp: VehicleParams,
    k: Constants | None = None,
) -> tuple[tuple[float, float, float], tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]]:
    """:func:`ground_accel_jacobian` with the Jacobian as three row tuples of floats (no numpy: the prediction step
    writes them straight into F, and a 3 x 4 array costs more to build and index than the arithmetic). ``k``:
    :func:`model_constants` of ``vp``, looked up when None."""
    if k is None:
        k = constants(vp)
    g0 = _ground_accel(k, vx, vy, psi, w, steer_rad, wheel_rad_s)
    e0, e1, e2, e3 = _EPS
    a0, a1, a2 = g0
    g = _ground_accel(k, vx + e0, vy, psi, w, steer_rad, wheel_rad_s)
    j00, j10, j20 = (g[0] - a0) / e0, (g[1] - a1) / e0, (g[2] - a2) / e0
    g = _ground_accel(k, vx, vy + e1, psi, w, steer_rad, wheel_rad_s)
    j01, j11, j21 = (g[0] - a0) / e1, (g[1] - a1) / e1, (g[2] - a2) / e1
    g = _ground_accel(k, vx, vy, psi + e2, w, steer_rad, wheel_rad_s)
    j02, j12, j22 = (g[0] - a0) / e2, (g[1] - a1) / e2, (g[2] - a2) / e2
    g = _ground_accel(k, vx, vy, psi, w + e3, steer_rad, wheel_rad_s)
    j03, j13, j23 = (g[0] - a0) / e3, (g[1] - a1) / e3, (g[2] - a2) / e3
    return g0, ((j00, j01, j02, j03), (j10, j11, j12, j13), (j20, j21, j22, j23))


class ActuatorInput:
    """The last actuator feedback and the modelled servo angle. Mutable; one per filter (copied for predictions)."""

    __slots__ = ("cmd_rad", "servo_rad", "tau_s", "wheel_rad_s")

    def __init__(self, servo_tau_s: float) -> None:
        self.tau_s = float(servo_tau_s)
        self.cmd_rad = math.nan
        self.servo_rad = math.nan
        self.wheel_rad_s = math.nan

    @property
    def ready(self) -> bool:
        return math.isfinite(self.servo_rad) and math.isfinite(self.wheel_rad_s)

    def reset(self) -> None:
        self.cmd_rad = self.servo_rad = self.wheel_rad_s = math.nan

    def set(self, steering_cmd_rad: float, wheel_rad_s: float) -> None:
        """A new feedback sample: the servo starts at the command the first time, then lags it."""
        if not math.isfinite(self.servo_rad):
            self.servo_rad = steering_cmd_rad
        self.cmd_rad = steering_cmd_rad
        self.wheel_rad_s = wheel_rad_s

    def advance(self, dt_s: float) -> None:
        """The servo's first-order lag over ``dt_s`` seconds (exact for a command held over the step)."""
        if self.ready and dt_s > 0.0:
            self.servo_rad += (self.cmd_rad - self.servo_rad) * (1.0 - math.exp(-dt_s / self.tau_s))

    def copy(self) -> ActuatorInput:
        out = ActuatorInput(self.tau_s)
        out.cmd_rad, out.servo_rad, out.wheel_rad_s = self.cmd_rad, self.servo_rad, self.wheel_rad_s
        return out
