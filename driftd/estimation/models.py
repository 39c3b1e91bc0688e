"""The default EKF model for drifting: position, ground velocity, heading, yaw rate, gyro bias, ZED frame drift.

State (12): ``x, y`` (m, ground, car centre), ``vx, vy`` (m/s, ground), ``psi`` (rad, heading), ``w`` (rad/s, yaw
rate), ``bg`` (rad/s, gyro bias), ``dx, dy, dyaw`` (m, m, rad: the ZED frame's drift against its nominal
:class:`~driftd.estimation.zed_frame.ZedFrame`), ``br`` (rad/s, sideslip rate beta'), ``ba`` (m, the anchor fixes'
range bias: observable only against the ZED's rigid trajectory shape, so it stays 0 without the ZED or with
``anchor_range_bias_std_m = 0``).

Dynamics (a turn whose velocity rotates at theta' = w + br: the steady drift is br = 0)::

    v+ = R((w + br) dt) v,  p+ = p + v dt + 1/2 dt^2 (w + br) (-vy, vx),  psi+ = psi + w dt,
    w, bg, d, br, ba: random walks

Why the sideslip-rate state: with br fixed at 0 (the coordinated turn) every change of beta must come through the
cross-track acceleration noise, so the velocity direction - and beta - lags a transient by ~100 ms at the noise that
keeps beta quiet in steady drift; added to the 80 ms fusion horizon (held constant by the output predictor) that is
~190 ms, which the steering loop cannot stand (it tolerates ~50-100 ms). br lets the filter track a ramp of beta
without lag and lets the output predictor carry beta across the horizon.

Cartesian velocity keeps the model linear in v, so the filter can start at v = 0 with a large covariance, and
beta = wrap_angle(atan2(vy, vx) - psi) gets its variance from the Jacobian (-vy/v^2, vx/v^2, -1). Acceleration noise is
split along and across the velocity: the cross-track part is what lets beta move.

Measurements (each with its own time stamp): gyro ``w + bg``; AHRS heading ``psi``; ZED pose (x, y[, yaw]) in
the ZED frame through the lever arm and the drifting frame; anchor fix (range, bearing positive right) from the
D435i at its lever arm to a known anchor, fused directly (no conversion to a position, so the heading's
uncertainty enters through H, correlated as it really is).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from driftd.estimation.estimate import Estimate
from driftd.estimation.floor_map import FloorMap
from driftd.estimation.frames import body_to_ground, body_to_ground_dpsi
from driftd.estimation.params import EstimatorParams
from driftd.estimation.vehicle_input import (
    ActuatorInput,
    ground_accel_at,
    ground_accel_jacobian_rows,
    model_constants,
)
from driftd.estimation.zed_frame import ZedFrame
from hal.samples import AnchorFix, PoseSample
from hal.units import wrap_angle

X, Y, VX, VY, PSI, W, BG, DX, DY, DA, BR, BA, AF, AL = range(14)
_EYE6 = np.eye(W + 1)


@dataclass(slots=True)
class SensorMemory:
    """What the core remembers between measurements, shared with the model (mutable, owned by the core)."""

    heading_rad: float = math.nan
    heading_t_ns: int = 0
    gyro_rad_s: float = math.nan
    gyro_t_ns: int = 0
    zed_frame: ZedFrame | None = None


@dataclass(frozen=True, slots=True)
class InitFix:
    """What the initialiser found: car position (and covariance), heading, yaw rate and a velocity guess."""

    t_ns: int
    x_m: float
    y_m: float
    pos_cov_m2: tuple[float, float, float]  # (xx, xy, yy)
    psi_rad: float
    yaw_rate_rad_s: float
    vx_m_s: float
    vy_m_s: float
    vel_var_m2_s2: float


Meas = tuple[np.ndarray, np.ndarray, np.ndarray]
"""A measurement's (y, H, R): y the wrapped innovation, H its Jacobian, R its covariance."""


class EkfModel(Protocol):
    """What the estimator core needs of a model (:class:`DriftModel`, :class:`~driftd.estimation.paper_model.
    PaperModel`): ``transition``/``noise`` fill the EKF's F and Q; the measurement methods return (y, H, R) or None
    when the measurement cannot be formed; ``outputs`` gives the state in the controller's terms as an
    :class:`Estimate` at ``t_ns`` whose radius fields are unset (the core fills them).

    ``fuses_imu``: gyro and heading are EKF measurements (else the model only reads them from SensorMemory).
    ``takes_vehicle_input``: the prediction uses the actuator input ``u`` (set by the core; None = none).
    """

    name: str
    n: int
    fuses_imu: bool
    takes_vehicle_input: bool
    zed_lever: tuple[float, float]
    cam_lever: tuple[float, float]
    u: ActuatorInput | None

    def transition(self, x: np.ndarray, dt: float, F: np.ndarray, reuse_jacobian: bool = False) -> np.ndarray: ...

    def noise(self, x: np.ndarray, dt: float, Q: np.ndarray) -> None: ...

    def initial(self, f: InitFix) -> tuple[np.ndarray, np.ndarray]: ...

    def on_zed_frame(self, x: np.ndarray, P: np.ndarray) -> None: ...

    def gyro(self, x: np.ndarray, rate_rad_s: float) -> Meas | None: ...

    def heading(self, x: np.ndarray, heading_rad: float) -> Meas | None: ...

    def accel(self, x: np.ndarray, fwd_m_s2: float, left_m_s2: float) -> Meas | None: ...

    def zed(self, x: np.ndarray, pose: PoseSample, mem: SensorMemory) -> Meas | None: ...

    def anchor(self, x: np.ndarray, fix: AnchorFix, anchor_xy: tuple[float, float], mem: SensorMemory
               ) -> Meas | None: ...

    def outputs(self, x: np.ndarray, P: np.ndarray, mem: SensorMemory, t_ns: int) -> Estimate: ...


def anchor_range_bearing(
    x: float, y: float, psi: float, lever: tuple[float, float], ax: float, ay: float
) -> tuple[float, float, float, float, float, float]:
    """Predicted (range, bearing) from the camera at body ``lever`` to anchor (ax, ay), bearing positive right.

    Returns (range, bearing, dx, dy, sx, sy): (dx, dy) the ground vector camera -> anchor and (sx, sy) the
    derivative of the camera position with respect to psi, from which :meth:`DriftModel.anchor` builds H.
    """
    lx, ly = body_to_ground(lever[0], lever[1], psi)
    sx, sy = body_to_ground_dpsi(lever[0], lever[1], psi)
    dx, dy = ax - x - lx, ay - y - ly
    c, s = math.cos(psi), math.sin(psi)
    d_r = dx * s - dy * c  # anchor to the right of the camera
    d_f = dx * c + dy * s  # anchor ahead
    rho2 = d_r * d_r + d_f * d_f
    rng = math.sqrt(rho2)
    brg = math.atan2(d_r, d_f)
    return rng, brg, dx, dy, sx, sy


class DriftModel:
    """The default model (an :class:`EkfModel`)."""

    name = "drift"
    n: int  # 12; 14 with ``use_accel`` (the accelerometer's bias, forward and left): set per instance
    fuses_imu = True  # gyro and heading are EKF measurements
    takes_vehicle_input = True  # with ``vehicle_model``: the tyre forces at the actuator input

    def __init__(self, p: EstimatorParams) -> None:
        self.p = p
        self.n = AL + 1 if p.use_accel else BA + 1
        walks = (BG, DX, DY, DA, BR, BA, AF, AL) if p.use_accel else (BG, DX, DY, DA, BR, BA)
        n = self.n  # flat indices of the Q entries noise() writes: the (x, y, vx, vy) block, (psi, w), the walks
        self._q_idx = np.array([r * n + col for r in range(X, VY + 1) for col in range(X, VY + 1)]
                               + [r * n + col for r in (PSI, W) for col in (PSI, W)] + [i * (n + 1) for i in walks])
        self.zed_lever = (float(p.zed_lever_m[0]), float(p.zed_lever_m[1]))
        self.cam_lever = (float(p.d435_lever_m[0]), float(p.d435_lever_m[1]))
        self._H_gyro = np.zeros((1, self.n))
        self._H_gyro[0, W] = 1.0
        self._H_gyro[0, BG] = 1.0
        self._R_gyro = np.array([[p.gyro_std_rad_s**2]])
        self._H_heading = np.zeros((1, self.n))
        self._H_heading[0, PSI] = 1.0
        self._R_heading = np.array([[p.heading_std_rad**2]])
        self._H_accel = np.zeros((1, self.n))
        self._R_accel = np.array([[p.accel_std_m_s2**2]])
        m = 3 if p.zed_fuse_yaw else 2
        self._H_zed = np.zeros((m, self.n))
        self._R_zed = np.zeros((m, m))
        self._H_anchor = np.zeros((2, self.n))
        self._R_anchor = np.zeros((2, 2))
        # vehicle_model: the actuator input of the step being predicted (set by the core; None = kinematic turn)
        self.u: ActuatorInput | None = None
        self._vk = model_constants(p.vehicle) if p.vehicle_model else None
        # floor_map: the learnt turn-rate error at the car's place, an input of the vehicle branch (set by the core)
        self.floor: FloorMap | None = None
        self._last_jac: tuple[tuple[float, ...], ...] | None = None  # the tyre model's last Jacobian rows
        n = self.n  # flat indices of F's entries the vehicle branch writes: rows x..w by columns vx..w, then br
        self._f_vehicle_idx = np.array([r * n + col for r in range(X, W + 1) for col in range(VX, W + 1)]
                                       + [r * n + BR for r in range(X, VY + 1)])

    # -- process ---------------------------------------------------------------------------------------------
    def transition(self, x: np.ndarray, dt: float, F: np.ndarray, reuse_jacobian: bool = False) -> np.ndarray:
        """The predicted state after ``dt`` s; fills F (the Jacobian) for that step.

        ``reuse_jacobian``: in the vehicle branch, take the tyre model's Jacobian from the previous vehicle step
        instead of 4 more model calls (F's kinematic terms are still exact for this step). Only the output
        predictor uses it, for the covariance it reports: the predicted state is the same either way."""
        u = self.u
        xs = x.tolist()  # plain floats: numpy scalars cost ~3x as much per operation, with the same IEEE results
        if u is not None and u.ready and math.hypot(xs[VX], xs[VY]) > 0.3:
            return self._transition_vehicle(x, xs, dt, F, u, reuse_jacobian)
        vx, vy, w = xs[VX], xs[VY], xs[W] + xs[BR]  # w here: the velocity's turn rate theta'
        wdt = w * dt
        c, s = math.cos(wdt), math.sin(wdt)
        h = 0.5 * dt * dt
        out = x.copy()
        out[X] = xs[X] + vx * dt - h * w * vy
        out[Y] = xs[Y] + vy * dt + h * w * vx
        out[VX] = c * vx - s * vy
        out[VY] = s * vx + c * vy
        F[X : W + 1, X : W + 1] = _EYE6  # the vehicle branch writes more of this block
        F[X, VX] = dt
        F[X, VY] = -h * w
        F[X, W] = -h * vy
        F[Y, VX] = h * w
        F[Y, VY] = dt
        F[Y, W] = h * vx
        F[VX, VX] = c
        F[VX, VY] = -s
        F[VX, W] = dt * (-s * vx - c * vy)
        F[VY, VX] = s
        F[VY, VY] = c
        F[VY, W] = dt * (c * vx - s * vy)
        F[X, BR], F[Y, BR], F[VX, BR], F[VY, BR] = F[X, W], F[Y, W], F[VX, W], F[VY, W]
        out[PSI] = wrap_angle(xs[PSI] + xs[W] * dt)
        F[PSI, W] = dt
        return out

    def _transition_vehicle(
        self, x: np.ndarray, xs: list[float], dt: float, F: np.ndarray, u: ActuatorInput, reuse_jacobian: bool = False
    ) -> np.ndarray:
        """The tyre forces at the actuator input accelerate the car; br stays as the model's turn-rate error::

            v+ = R(br dt) v + a dt,  p+ = p + v dt + dt^2/2 (a + br (-vy, vx)),  w+ = w + w' dt,  psi+ = psi + w dt

        ``xs``: ``x`` as a list of floats. With the floor map, br is the rest of the turn-rate error: the velocity
        turns at br plus the map's value at the car's place (an input: F has no column for it)."""
        vx, vy, psi, w, br = xs[VX], xs[VY], xs[PSI], xs[W], xs[BR]
        if self.floor is not None:
            br += self.floor.at(xs[X], xs[Y])
        if reuse_jacobian and self._last_jac is not None:
            ax, ay, dw = ground_accel_at(vx, vy, psi, w, u.servo_rad, u.wheel_rad_s, self.p.vehicle, self._vk)
            J0, J1, J2 = self._last_jac
        else:
            (ax, ay, dw), jac = ground_accel_jacobian_rows(
                vx, vy, psi, w, u.servo_rad, u.wheel_rad_s, self.p.vehicle, self._vk
            )
            J0, J1, J2 = self._last_jac = jac
        bdt = br * dt
        c, s = math.cos(bdt), math.sin(bdt)
        h = 0.5 * dt * dt
        out = x.copy()
        out[X] = xs[X] + vx * dt + h * (ax - br * vy)
        out[Y] = xs[Y] + vy * dt + h * (ay + br * vx)
        out[VX] = c * vx - s * vy + ax * dt
        out[VY] = s * vx + c * vy + ay * dt
        out[PSI] = wrap_angle(psi + w * dt + h * dw)
        out[W] = w + dw * dt
        # F rows X..W: the identity on (x, y) (both branches leave it so), then the model's Jacobian on (vx, vy, psi,
        # w) scaled by h or dt plus the kinematic terms, and the br column: one put of 28 floats
        hbr = h * br
        F.put(self._f_vehicle_idx, (
            h * J0[0] + dt, h * J0[1] - hbr, h * J0[2], h * J0[3],
            h * J1[0] + hbr, h * J1[1] + dt, h * J1[2], h * J1[3],
            dt * J0[0] + c, dt * J0[1] - s, dt * J0[2], dt * J0[3],
            dt * J1[0] + s, dt * J1[1] + c, dt * J1[2], dt * J1[3],
            h * J2[0], h * J2[1], h * J2[2] + 1.0, h * J2[3] + dt,
            dt * J2[0], dt * J2[1], dt * J2[2], dt * J2[3] + 1.0,
            -h * vy, h * vx, dt * (-s * vx - c * vy), dt * (c * vx - s * vy),
        ))
        return out

    def noise(self, x: np.ndarray, dt: float, Q: np.ndarray) -> None:
        p = self.p
        vx, vy = float(x[VX]), float(x[VY])
        v = math.hypot(vx, vy)
        if v > 0.2:
            ux, uy = vx / v, vy / v
        else:  # no meaningful direction: isotropic at the larger density
            ux, uy = 1.0, 0.0
        qa, qc = p.q_accel_along_m2_s3, p.q_accel_cross_m2_s3
        qw = p.q_yaw_accel_rad2_s3
        u = self.u
        if u is not None and u.ready and v > 0.3:  # the same condition as transition's vehicle branch
            qa = qc = p.q_model_accel_m2_s3
            qw = p.q_model_yaw_accel_rad2_s3
        if v <= 0.2:
            qa = qc = max(qa, qc)
        # white acceleration a = qa-part along u + qc-part along n = (-uy, ux)
        qxx = qa * ux * ux + qc * uy * uy
        qyy = qa * uy * uy + qc * ux * ux
        qxy = (qa - qc) * ux * uy
        d1, d2, d3 = dt, 0.5 * dt * dt, dt * dt * dt / 3.0
        # one put of every entry instead of ~45 element writes (numpy's per-call cost dominates at this size)
        a, b, e = qxx * d2, qxy * d2, qyy * d2
        zq = p.q_zed_xy_m2_s * dt
        qb = p.q_accel_bias_m2_s5 * dt  # the last two walks, with use_accel only (_q_idx stops short without)
        Q.put(self._q_idx, (
            qxx * d3, qxy * d3, a, b,
            qxy * d3, qyy * d3, b, e,
            a, b, qxx * d1, qxy * d1,
            b, e, qxy * d1, qyy * d1,
            qw * d3, qw * d2, qw * d2, qw * d1,
            p.q_gyro_bias_rad2_s * dt, zq, zq, p.q_zed_yaw_rad2_s * dt, p.q_beta_rate_rad2_s3 * dt,
            p.q_anchor_range_bias_m2_s * dt, qb, qb,
        )[: len(self._q_idx)])

    # -- initialisation --------------------------------------------------------------------------------------
    def initial(self, f: InitFix) -> tuple[np.ndarray, np.ndarray]:
        x = np.zeros(self.n)
        x[X], x[Y], x[VX], x[VY], x[PSI], x[W] = f.x_m, f.y_m, f.vx_m_s, f.vy_m_s, f.psi_rad, f.yaw_rate_rad_s
        P = np.zeros((self.n, self.n))
        P[X, X], P[X, Y], P[Y, X], P[Y, Y] = f.pos_cov_m2[0], f.pos_cov_m2[1], f.pos_cov_m2[1], f.pos_cov_m2[2]
        P[VX, VX] = P[VY, VY] = f.vel_var_m2_s2
        P[PSI, PSI] = self.p.heading_std_rad**2
        P[W, W] = 0.3**2
        P[BG, BG] = 0.02**2
        P[DX, DX] = P[DY, DY] = 1.0  # unobserved until the ZED frame is set (on_zed_frame)
        P[DA, DA] = 0.1
        P[BR, BR] = 0.3**2
        # The range bias is observable only against the ZED's rigid trajectory shape: without the ZED it would
        # wander on the vehicle model's errors (measured: D435i-only radius error 1.17 -> 1.28 mm), so it stays 0.
        P[BA, BA] = self.p.anchor_range_bias_std_m**2 if self.p.use_zed else 0.0
        if self.p.use_accel:
            P[AF, AF] = P[AL, AL] = self.p.accel_bias_std_m_s2**2
        return x, P

    def on_zed_frame(self, x: np.ndarray, P: np.ndarray) -> None:
        """The nominal frame was just fixed from the current estimate: the offsets are 0 and their errors are the
        position and heading errors of that estimate (hence fully correlated with them)."""
        x[DX] = x[DY] = x[DA] = 0.0
        P[DX : DA + 1, :] = 0.0
        P[:, DX : DA + 1] = 0.0
        P[DX : DY + 1, :] = P[X : Y + 1, :]
        P[:, DX : DY + 1] = P[:, X : Y + 1]
        P[DA, :] = P[PSI, :]
        P[:, DA] = P[:, PSI]
        # a little independent slack so the block stays positive definite
        P[DX, DX] += 1e-6
        P[DY, DY] += 1e-6
        P[DA, DA] += 1e-6

    # -- measurements ----------------------------------------------------------------------------------------
    def gyro(self, x: np.ndarray, rate_rad_s: float) -> Meas:
        return np.array([rate_rad_s - float(x[W]) - float(x[BG])]), self._H_gyro, self._R_gyro

    def heading(self, x: np.ndarray, heading_rad: float) -> Meas:
        return np.array([wrap_angle(heading_rad - float(x[PSI]))]), self._H_heading, self._R_heading

    def accel(self, x: np.ndarray, fwd_m_s2: float, left_m_s2: float) -> Meas | None:
        """The specific force across the velocity, less the accelerometer's bias: the velocity's turn rate times
        the speed. With the vehicle model the tyres' predicted force is an input, so the accelerometer measures br
        (the model's turn-rate error): h = a_model . n + br v + b . n_body; without it, h = (w + br) v + b . n_body.
        Along the velocity it would say how the speed changes, which beta does not need: left out, so an
        along-track force error cannot pull the velocity. None below 0.3 m/s (no direction)."""
        xs = x.tolist()  # plain floats (numpy scalars cost ~3x per operation, same results)
        vx, vy, psi = xs[VX], xs[VY], xs[PSI]
        v = math.hypot(vx, vy)
        if v <= 0.3:
            return None
        nx, ny = -vy / v, vx / v  # ground unit vector across the velocity, to its left
        c, s = math.cos(psi), math.sin(psi)
        nf, nl = c * nx + s * ny, -s * nx + c * ny  # the same in body axes (forward, left)
        H = self._H_accel
        H[0, BR] = v
        H[0, AF], H[0, AL] = nf, nl
        u = self.u
        if u is not None and u.ready:
            ax, ay, _ = ground_accel_at(vx, vy, psi, xs[W], u.servo_rad, u.wheel_rad_s, self.p.vehicle, self._vk)
            br = xs[BR] if self.floor is None else xs[BR] + self.floor.at(xs[X], xs[Y])
            h = ax * nx + ay * ny + br * v
            H[0, W] = 0.0
        else:
            h = (xs[W] + xs[BR]) * v
            H[0, W] = v
        h += xs[AF] * nf + xs[AL] * nl
        return np.array([fwd_m_s2 * nf + left_m_s2 * nl - h]), H, self._R_accel

    def turn_rate_error(self, x: np.ndarray, innovation: float) -> float:
        """The tyre model's whole turn-rate error (rad/s) that an :meth:`accel` innovation (vehicle branch) shows:
        the cross-track force less the model's and the bias, over the speed, i.e. y / v + br + the floor map's."""
        xs = x.tolist()
        v = math.hypot(xs[VX], xs[VY])
        m = 0.0 if self.floor is None else self.floor.at(xs[X], xs[Y])
        return innovation / v + xs[BR] + m

    def zed(self, x: np.ndarray, pose: PoseSample, mem: SensorMemory) -> Meas | None:
        frame = mem.zed_frame
        if frame is None:
            return None
        xs = x.tolist()
        psi = xs[PSI]
        lr, lf = self.zed_lever
        lx, ly = body_to_ground(lr, lf, psi)
        sx, sy = body_to_ground_dpsi(lr, lf, psi)
        qx = xs[X] + lx - frame.ox_m - xs[DX]
        qy = xs[Y] + ly - frame.oy_m - xs[DY]
        a = frame.a_rad + xs[DA]
        c, s = math.cos(a), math.sin(a)
        zx = c * qx + s * qy
        zy = -s * qx + c * qy
        H = self._H_zed
        H[0, X], H[0, Y], H[1, X], H[1, Y] = c, s, -s, c
        H[0, DX], H[0, DY], H[1, DX], H[1, DY] = -c, -s, s, -c
        H[0, PSI] = c * sx + s * sy
        H[1, PSI] = -s * sx + c * sy
        H[0, DA] = -s * qx + c * qy
        H[1, DA] = -c * qx - s * qy
        var = max(self.p.zed_pos_std_m**2, pose.var_xy_m2 if math.isfinite(pose.var_xy_m2) else 0.0)
        R = self._R_zed
        R[0, 0] = R[1, 1] = var
        if H.shape[0] == 3:
            H[2, PSI] = 1.0
            H[2, DA] = -1.0
            R[2, 2] = self.p.zed_yaw_std_rad**2
            y = np.array([pose.x_m - zx, pose.y_m - zy, wrap_angle(pose.yaw_rad - (psi - frame.psi0_rad - xs[DA]))])
        else:
            y = np.array([pose.x_m - zx, pose.y_m - zy])
        return y, H, R

    def anchor(self, x: np.ndarray, fix: AnchorFix, anchor_xy: tuple[float, float], mem: SensorMemory
               ) -> Meas | None:
        xs = x.tolist()
        psi = xs[PSI]
        rng, brg, dx, dy, sx, sy = anchor_range_bearing(xs[X], xs[Y], psi, self.cam_lever, anchor_xy[0], anchor_xy[1])
        if rng < 1e-3:
            return None
        c, s = math.cos(psi), math.sin(psi)
        rho2 = rng * rng
        d_r = dx * s - dy * c
        d_f = dx * c + dy * s
        # d(range)/d(d) = d/|d|; d(bearing)/d(d) = (d_f (s, -c) - d_r (c, s)) / rho^2;
        # d(d)/d(p) = -I, d(d)/d(psi) = -(sx, sy)
        gr_x, gr_y = dx / rng, dy / rng
        gb_x = (d_f * s - d_r * c) / rho2
        gb_y = (-d_f * c - d_r * s) / rho2
        H = self._H_anchor
        H[0, X], H[0, Y] = -gr_x, -gr_y
        H[0, PSI] = -(gr_x * sx + gr_y * sy)
        H[1, X], H[1, Y] = -gb_x, -gb_y
        H[1, PSI] = 1.0 - (gb_x * sx + gb_y * sy)
        H[0, BA] = 1.0
        R = self._R_anchor
        R[0, 0] = max(fix.range_var_m2, self.p.anchor_range_std_min_m**2)
        R[1, 1] = max(fix.bearing_var_rad2, self.p.anchor_bearing_std_min_rad**2)
        return np.array([fix.range_m - rng - xs[BA], wrap_angle(fix.bearing_rad - brg)]), H, R

    # -- outputs ---------------------------------------------------------------------------------------------
    def outputs(self, x: np.ndarray, P: np.ndarray, mem: SensorMemory, t_ns: int) -> Estimate:
        xs = x.tolist()  # plain floats (numpy scalars cost ~3x per operation, same results)
        vx, vy, psi = xs[VX], xs[VY], xs[PSI]
        v2 = vx * vx + vy * vy
        theta = math.atan2(vy, vx)
        pe = P.item
        if v2 > 1e-6:
            jx, jy = -vy / v2, vx / v2
            # J = (jx, jy, -1) on (vx, vy, psi)
            beta_var = (
                jx * jx * pe(VX, VX)
                + 2 * jx * jy * pe(VX, VY)
                + jy * jy * pe(VY, VY)
                - 2 * (jx * pe(VX, PSI) + jy * pe(VY, PSI))
                + pe(PSI, PSI)
            )
        else:
            beta_var = math.pi**2
        return Estimate(
            t_ns,
            xs[X],
            xs[Y],
            vx,
            vy,
            math.sqrt(v2),
            theta,
            psi,
            xs[W],
            wrap_angle(theta - psi),
            beta_var,
            0.5 * (pe(X, X) + pe(Y, Y)),
        )
