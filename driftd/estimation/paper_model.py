"""The paper's 4-state model (sec. 2.3), kept as ``model = "paper"`` for comparison.

State: ``x, y`` (m), ``theta`` (rad, velocity direction), ``v`` (m/s). Dynamics: x' = v cos(theta),
y' = v sin(theta), theta' = v / r with r the *desired* radius (negative rate when clockwise), v' = 0, integrated
exactly over each step (an arc of radius r); random-walk process noise. The paper's measurements are car
positions: from the D435i (anchor fix converted with the heading) and from the ZED (pose through T0 and T). The
heading itself is not a state: the last AHRS heading is held (and carried forward with the last gyro rate;
optionally low-passed around the gyro, ``paper_heading_tau_s``, :class:`HeldHeading`) for the conversions and for
beta = theta - psi, whose variance is then P_theta + var(heading). The paper's third measurement,
theta_IMU = atan(ydot/xdot) + psi, is built from the filter's own velocity; fusing it would count the same
information twice, so it is left out. Gyro and heading samples are therefore held, not fused.
"""

from __future__ import annotations

import math

import numpy as np

from driftd.estimation.estimate import Estimate
from driftd.estimation.frames import body_to_ground, body_to_ground_dpsi
from driftd.estimation.models import InitFix, Meas, SensorMemory
from driftd.estimation.params import EstimatorParams
from driftd.estimation.vehicle_input import ActuatorInput
from hal.samples import AnchorFix, PoseSample
from hal.units import wrap_angle

X, Y, TH, V = range(4)


def _rate(mem: SensorMemory) -> float:
    return mem.gyro_rad_s if math.isfinite(mem.gyro_rad_s) else 0.0


def held_heading(mem: SensorMemory, t_ns: int) -> float:
    """The last AHRS heading carried to ``t_ns`` with the last gyro rate (the paper's psi_IMU)."""
    if not math.isfinite(mem.heading_rad):
        return math.nan
    rate = mem.gyro_rad_s if math.isfinite(mem.gyro_rad_s) else 0.0
    return wrap_angle(mem.heading_rad + rate * (t_ns - mem.heading_t_ns) * 1e-9)


class HeldHeading:
    """The paper's psi_IMU, optionally smoothed: the AHRS heading low-passed with time constant ``tau_s`` around
    the gyro's integral (a complementary filter), then carried to the query time with the last gyro rate.

    Why: the held heading enters beta = theta - psi and every position conversion (1 m x the heading error at the
    anchor's range) raw; the AHRS's white noise (0.005 rad in the sim) is then the largest part of both errors.
    ``tau_s = 0`` is the raw held heading (:func:`held_heading`). The low-pass advances to the newest heading
    sample at each fix (:meth:`update`, the fusion path only, so ``EstimatorCore.estimate`` changes nothing);
    a skipped sample only lengthens its step, and exp(-dt / tau) keeps the time constant whatever the step."""

    def __init__(self, tau_s: float) -> None:
        self.tau_s = tau_s
        self.reset()

    def reset(self) -> None:
        self.psi_rad = math.nan
        self.t_ns = 0

    def update(self, mem: SensorMemory) -> None:
        """Advance the low-pass to ``mem``'s newest heading sample."""
        if self.tau_s > 0.0 and math.isfinite(mem.heading_rad):
            self.psi_rad, self.t_ns = self._advanced(mem)

    def at(self, mem: SensorMemory, t_ns: int) -> float:
        """The heading at ``t_ns``: the low-pass taken to ``mem``'s newest sample (not stored), then carried on
        with the last gyro rate."""
        if self.tau_s <= 0.0 or not math.isfinite(mem.heading_rad):
            return held_heading(mem, t_ns)
        psi_rad, at_ns = self._advanced(mem)
        return wrap_angle(psi_rad + _rate(mem) * (t_ns - at_ns) * 1e-9)

    def _advanced(self, mem: SensorMemory) -> tuple[float, int]:
        if not math.isfinite(self.psi_rad) or mem.heading_t_ns < self.t_ns:
            return mem.heading_rad, mem.heading_t_ns  # (re)start at the raw heading
        if mem.heading_t_ns == self.t_ns:
            return self.psi_rad, self.t_ns
        dt_s = (mem.heading_t_ns - self.t_ns) * 1e-9
        predicted = self.psi_rad + _rate(mem) * dt_s
        gain = 1.0 - math.exp(-dt_s / self.tau_s)
        return wrap_angle(predicted + gain * wrap_angle(mem.heading_rad - predicted)), mem.heading_t_ns


class PaperModel:
    """The paper's model (an :class:`~driftd.estimation.models.EkfModel`)."""

    name = "paper"
    n = 4
    fuses_imu = False  # gyro and heading are held (SensorMemory), not EKF measurements
    takes_vehicle_input = False  # the turn at the desired radius: no tyre model
    u: ActuatorInput | None = None

    def __init__(self, p: EstimatorParams) -> None:
        self.p = p
        self.zed_lever = (float(p.zed_lever_m[0]), float(p.zed_lever_m[1]))
        self.cam_lever = (float(p.d435_lever_m[0]), float(p.d435_lever_m[1]))
        self.inv_r = (-1.0 if p.paper_clockwise else 1.0) / p.paper_radius_m
        self.heading = HeldHeading(p.paper_heading_tau_s)
        self._H_pos = np.zeros((2, self.n))
        self._H_pos[0, X] = 1.0
        self._H_pos[1, Y] = 1.0

    def transition(self, x: np.ndarray, dt: float, F: np.ndarray, reuse_jacobian: bool = False) -> np.ndarray:
        """The paper's constant turn, integrated exactly: the car moves along an arc of radius r = 1 / inv_r.

        Why not Euler (p+ = p + v (cos theta, sin theta) dt): it moves the car along the velocity at the step's
        start, half a step's turn (v / r) dt / 2 behind the arc; the filter then fits theta ahead of the truth by
        that much, i.e. beta biased by +0.0115 rad at the D435i's 60 Hz steps (1.38 rad/s, measured)."""
        th, v = x[TH], x[V]
        r = 1.0 / self.inv_r
        th1 = th + v * self.inv_r * dt
        c0, s0, c1, s1 = math.cos(th), math.sin(th), math.cos(th1), math.sin(th1)
        out = x.copy()
        out[X] = x[X] + r * (s1 - s0)
        out[Y] = x[Y] - r * (c1 - c0)
        out[TH] = wrap_angle(th1)
        F[X, TH] = r * (c1 - c0)
        F[X, V] = c1 * dt
        F[Y, TH] = r * (s1 - s0)
        F[Y, V] = s1 * dt
        F[TH, V] = self.inv_r * dt
        return out

    def noise(self, x: np.ndarray, dt: float, Q: np.ndarray) -> None:
        p = self.p
        Q[X, X] = Q[Y, Y] = p.q_paper_pos_m2_s * dt
        Q[TH, TH] = p.q_paper_theta_rad2_s * dt
        Q[V, V] = p.q_paper_speed_m2_s3 * dt

    def initial(self, f: InitFix) -> tuple[np.ndarray, np.ndarray]:
        self.heading.reset()  # a (re)start: the smoothed heading starts again at the raw one
        v = math.hypot(f.vx_m_s, f.vy_m_s)
        x = np.array([f.x_m, f.y_m, math.atan2(f.vy_m_s, f.vx_m_s), v])
        P = np.zeros((4, 4))
        P[X, X], P[X, Y], P[Y, X], P[Y, Y] = f.pos_cov_m2[0], f.pos_cov_m2[1], f.pos_cov_m2[1], f.pos_cov_m2[2]
        P[TH, TH] = min(math.pi**2, f.vel_var_m2_s2 / max(v * v, 1e-6))
        P[V, V] = f.vel_var_m2_s2
        return x, P

    def on_zed_frame(self, x: np.ndarray, P: np.ndarray) -> None:
        """The paper fixes T0 once; there is no drift state to initialise."""

    def gyro(self, x: np.ndarray, rate_rad_s: float) -> Meas | None:
        return None

    def heading(self, x: np.ndarray, heading_rad: float) -> Meas | None:
        return None

    def accel(self, x: np.ndarray, fwd_m_s2: float, left_m_s2: float) -> Meas | None:
        return None

    def _lever_cov(self, lever: tuple[float, float], psi: float) -> np.ndarray:
        sx, sy = body_to_ground_dpsi(lever[0], lever[1], psi)
        var = self.p.heading_std_rad**2
        return var * np.array([[sx * sx, sx * sy], [sx * sy, sy * sy]])

    def zed(self, x: np.ndarray, pose: PoseSample, mem: SensorMemory) -> Meas | None:
        frame = mem.zed_frame
        self.heading.update(mem)
        psi = self.heading.at(mem, pose.t_ns)
        if frame is None or not math.isfinite(psi):
            return None
        cx, cy = frame.car_position(pose, psi, self.zed_lever)
        var = max(self.p.zed_pos_std_m**2, pose.var_xy_m2 if math.isfinite(pose.var_xy_m2) else 0.0)
        R = self._lever_cov(self.zed_lever, psi)
        R[0, 0] += var
        R[1, 1] += var
        return np.array([cx - x[X], cy - x[Y]]), self._H_pos, R

    def anchor(self, x: np.ndarray, fix: AnchorFix, anchor_xy: tuple[float, float], mem: SensorMemory
               ) -> Meas | None:
        self.heading.update(mem)
        psi = self.heading.at(mem, fix.t_ns)
        if not math.isfinite(psi):
            return None
        (cx, cy), J = anchor_to_car(fix.range_m, fix.bearing_rad, psi, self.cam_lever, anchor_xy)
        var = np.diag(
            [
                max(fix.range_var_m2, self.p.anchor_range_std_min_m**2),
                max(fix.bearing_var_rad2, self.p.anchor_bearing_std_min_rad**2),
                self.p.heading_std_rad**2,
            ]
        )
        return np.array([cx - x[X], cy - x[Y]]), self._H_pos, J @ var @ J.T

    def outputs(self, x: np.ndarray, P: np.ndarray, mem: SensorMemory, t_ns: int) -> Estimate:
        th, v = float(x[TH]), float(x[V])
        psi = self.heading.at(mem, t_ns)
        return Estimate(
            t_ns,
            float(x[X]),
            float(x[Y]),
            v * math.cos(th),
            v * math.sin(th),
            abs(v),
            th,
            psi,
            v * self.inv_r,
            wrap_angle(th - psi),
            float(P[TH, TH]) + self.p.heading_std_rad**2,
            0.5 * float(P[X, X] + P[Y, Y]),
        )


def anchor_to_car(
    range_m: float, bearing_rad: float, psi_rad: float, lever: tuple[float, float], anchor_xy: tuple[float, float]
) -> tuple[tuple[float, float], np.ndarray]:
    """The car centre from an anchor fix (paper eqs. relative coordinate / global car coordinate) and the 2x3
    Jacobian of it with respect to (range, bearing, psi). Used for the paper model and for initialisation."""
    sa, ca = math.sin(bearing_rad), math.cos(bearing_rad)
    br, bf = lever[0] + range_m * sa, lever[1] + range_m * ca  # anchor relative to the car centre, body axes
    gx, gy = body_to_ground(br, bf, psi_rad)
    j_d = body_to_ground(sa, ca, psi_rad)
    j_a = body_to_ground(range_m * ca, -range_m * sa, psi_rad)
    j_p = body_to_ground_dpsi(br, bf, psi_rad)
    J = -np.array([[j_d[0], j_a[0], j_p[0]], [j_d[1], j_a[1], j_p[1]]])
    return (anchor_xy[0] - gx, anchor_xy[1] - gy), J
