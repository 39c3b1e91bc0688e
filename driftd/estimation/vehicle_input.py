"""The vehicle model as the EKF's prediction input: steering and wheel speed -> ground acceleration and yaw accel.

Why: a velocity direction differentiated from 5-10 mm position fixes has ~0.015 rad of noise over the ~0.1 s the
steering loop can wait, and smoothing it more adds lag the loop cannot take. The tyre forces, given the actuator's
steering and wheel speed (``hal.samples.ActuatorFeedback``, 50 Hz), say how the velocity turns *before* the fixes
show it, so the cross-track process noise can be small without lag.

Contract:
- :func:`ground_accel` returns (ax, ay) m/s^2 (ground, inertial acceleration of the CG) and the yaw acceleration
  rad/s^2 for ground velocity (vx, vy) m/s, heading psi rad, yaw rate w rad/s, actual steering rad (positive left)
  and wheel speed rad/s, through ``hal.sim.vehicle.body_accelerations`` (the simulator's model; on the car the same
  model with calibrated :class:`~hal.sim.vehicle.VehicleParams`).
- :func:`ground_accel_jacobian` adds the 3 x 4 Jacobian on (vx, vy, psi, w) by forward differences.
- :class:`ActuatorInput` holds the last steering command and wheel speed and the servo's first-order lag
  (``servo_tau_s``): the feedback reports the *command*, the tyres see the lagged angle.
"""

from __future__ import annotations

import math

import numpy as np

from hal.sim.vehicle import VehicleParams, body_accelerations

_EPS = (1e-4, 1e-4, 1e-5, 1e-5)  # forward-difference steps on vx, vy (m/s), psi (rad), w (rad/s)


def ground_accel(
    vx: float, vy: float, psi: float, w: float, steer_rad: float, wheel_rad_s: float, vp: VehicleParams
) -> tuple[float, float, float]:
    """(ax, ay, yaw accel): the CG's inertial acceleration in ground axes and d(yaw rate)/dt."""
    c, s = math.cos(psi), math.sin(psi)
    v_fwd = vx * c + vy * s
    v_right = vx * s - vy * c
    dvr, dvf, dr = body_accelerations(v_right, v_fwd, w, steer_rad, wheel_rad_s, vp)
    # body components rotate with the car: the inertial acceleration adds w x v
    a_fwd = dvf + w * v_right
    a_right = dvr - w * v_fwd
    return a_fwd * c + a_right * s, a_fwd * s - a_right * c, dr


def ground_accel_jacobian(
    vx: float, vy: float, psi: float, w: float, steer_rad: float, wheel_rad_s: float, vp: VehicleParams
) -> tuple[tuple[float, float, float], np.ndarray]:
    """:func:`ground_accel` and its Jacobian (3 x 4, rows ax, ay, dr; columns vx, vy, psi, w)."""
    g0 = ground_accel(vx, vy, psi, w, steer_rad, wheel_rad_s, vp)
    J = np.empty((3, 4))
    args = [vx, vy, psi, w]
    for j, eps in enumerate(_EPS):
        a = list(args)
        a[j] += eps
        g = ground_accel(a[0], a[1], a[2], a[3], steer_rad, wheel_rad_s, vp)
        J[0, j] = (g[0] - g0[0]) / eps
        J[1, j] = (g[1] - g0[1]) / eps
        J[2, j] = (g[2] - g0[2]) / eps
    return g0, J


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
