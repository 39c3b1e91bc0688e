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
- :func:`ground_accel_jacobian` adds the 3 x 4 Jacobian on (vx, vy, psi, w), analytic (the tyre model's own).
- :class:`ActuatorInput` holds the last steering command and wheel speed and the servo's first-order lag
  (``servo_tau_s``): the feedback reports the *command*, the tyres see the lagged angle.
"""

from __future__ import annotations

import math

import numpy as np

from hal.vehicle.model import Constants, VehicleParams, accel_forward_left, accel_forward_left_jacobian, constants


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
    every call; the estimator makes one per prediction step, ~1000 steps a second. The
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
    :func:`model_constants` of ``vp``, looked up when None.

    Analytic: the tyre model's own Jacobian (``accel_forward_left_jacobian``, one call) through the body <-> ground
    rotation, instead of four more model calls for forward differences; the values are :func:`ground_accel`'s,
    bit for bit."""
    if k is None:
        k = constants(vp)
    c, s = math.cos(psi), math.sin(psi)
    v_fwd = vx * c + vy * s
    v_right = vx * s - vy * c
    (dvf, dvl, dr), (jf, jl, jr) = accel_forward_left_jacobian(k, v_fwd, -v_right, w, steer_rad, wheel_rad_s)
    dvr = -dvl
    a_fwd = dvf + w * v_right
    a_right = dvr - w * v_fwd
    g0 = (a_fwd * c + a_right * s, a_fwd * s - a_right * c, dr)
    # The model's inputs on the state: d(v_fwd, v_left, w) / d(vx, vy, psi, w) = (c, s, -v_right, 0),
    # (-s, c, -v_fwd, 0), (0, 0, 0, 1); then a_fwd = dvf + w v_right and a_right = -dvl - w v_fwd (v_right = -v_left).
    f0, f1, f2 = jf
    l0, l1, l2 = jl
    af_x = f0 * c - f1 * s + w * s
    af_y = f0 * s + f1 * c - w * c
    af_p = -f0 * v_right - f1 * v_fwd + w * v_fwd
    af_w = f2 + v_right
    ar_x = -(l0 * c - l1 * s) - w * c
    ar_y = -(l0 * s + l1 * c) - w * s
    ar_p = l0 * v_right + l1 * v_fwd + w * v_right
    ar_w = -l2 - v_fwd
    row_x = (af_x * c + ar_x * s, af_y * c + ar_y * s, af_p * c + ar_p * s - a_fwd * s + a_right * c,
             af_w * c + ar_w * s)
    row_y = (af_x * s - ar_x * c, af_y * s - ar_y * c, af_p * s - ar_p * c + a_fwd * c + a_right * s,
             af_w * s - ar_w * c)
    r0, r1, r2 = jr
    row_w = (r0 * c - r1 * s, r0 * s + r1 * c, -r0 * v_right - r1 * v_fwd, r2)
    return g0, (row_x, row_y, row_w)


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
