"""Fitting the car's tyres, trim and lags to a recorded drift: pure numpy on a :class:`DriftSeries`.

- **ESC** (:func:`fit_esc`): the measured wheel speed against a first-order lag of ``gain x`` the command; ``tau`` by
  a grid and a golden-section refinement, the gain by linear least squares at each ``tau``.
- **Tyres, trim and servo** (:func:`fit_chassis`): integral equation error. The servo angle is rebuilt from the
  commands (``clamp(command + trim)`` through a first-order lag ``servo_tau_s``); over windows of ``window_s`` the
  change of the estimator's body velocities and yaw rate must equal the integral of the model's accelerations
  (:func:`hal.vehicle.model.accel_forward_left` at the estimated velocities, the measured wheel speed and the rebuilt
  steering). Levenberg-Marquardt on (log B, log C, log D, trim, log servo tau), each residual component scaled by its
  spread at the nominal parameters. Integrating instead of differentiating keeps the estimate's noise out of the
  equations; the windows' ends carry it once.

The mass, inertia, geometry, tyre E and wheel radius are taken as measured (the recording's ``[vehicle]``).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from driftd.identify.data import DriftSeries, IdentifyError
from hal.vehicle.model import VehicleParams, accel_forward_left, constants

_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0
CHASSIS_KEYS = ("tyre_b", "tyre_c", "tyre_d", "steering_trim_rad", "servo_tau_s")


def first_order(u: np.ndarray, dt_s: np.ndarray, tau_s: float, y0: float) -> np.ndarray:
    """``y`` following ``u`` (held over each step ``dt_s[k]``) with time constant ``tau_s``, from ``y0``: the
    exact discretisation of ``dy/dt = (u - y) / tau``."""
    a = 1.0 - np.exp(-dt_s / tau_s)
    y = np.empty_like(u)
    y[0] = yk = y0
    for k in range(len(u) - 1):
        yk += a[k] * (u[k] - yk)
        y[k + 1] = yk
    return y


def _segments(s: DriftSeries, min_len: int) -> list[slice]:
    edges = np.flatnonzero(np.diff(s.segment)) + 1
    bounds = [0, *edges.tolist(), len(s)]
    return [slice(a, b) for a, b in itertools.pairwise(bounds) if b - a >= min_len]


# ---------------------------------------------------------------------------------------------------- the ESC


@dataclass(frozen=True, slots=True)
class EscFit:
    tau_s: float
    gain: float
    rms_rad_s: float


def _esc_cost(s: DriftSeries, parts: list[slice], tau_s: float, skip: int) -> tuple[float, float]:
    """(sum of squares, gain) of the wheel speed against ``gain x`` the lagged command at ``tau_s``."""
    model, meas = [], []
    for sl in parts:
        u, w, t = s.wheel_cmd_rad_s[sl], s.wheel_speed_rad_s[sl], s.t_s[sl]
        y = first_order(u, np.diff(t, append=t[-1]), tau_s, w[0] / max(1e-9, u[0]) * u[0] if u[0] else w[0])
        model.append(y[skip:])
        meas.append(w[skip:])
    m, w = np.concatenate(model), np.concatenate(meas)
    gain = float(m @ w / (m @ m))
    r = w - gain * m
    return float(r @ r), gain


def fit_esc(s: DriftSeries, tau_range_s: tuple[float, float] = (0.01, 0.5)) -> EscFit:
    """The ESC's lag and gain from the commanded and measured wheel speeds of the drift segments."""
    parts = _segments(s, 100)
    if not parts:
        raise IdentifyError("no drift segment of 1 s or more for the ESC fit")
    skip = 30  # the first 0.3 s of a segment: the lag's start state is a guess

    def cost(log_tau: float) -> float:
        return _esc_cost(s, parts, math.exp(log_tau), skip)[0]

    log_tau = _golden_min(cost, *_grid_min(cost, np.linspace(*np.log(tau_range_s), 40)))
    ss, gain = _esc_cost(s, parts, math.exp(log_tau), skip)
    n = sum(len(range(*p.indices(len(s)))) - skip for p in parts)
    return EscFit(tau_s=math.exp(log_tau), gain=gain, rms_rad_s=math.sqrt(ss / n))


def _grid_min(f: Callable[[float], float], xs: np.ndarray) -> tuple[float, float]:
    """The bracket around the best grid point of ``f``."""
    costs = [f(float(x)) for x in xs]
    i = int(np.argmin(costs))
    return float(xs[max(0, i - 1)]), float(xs[min(len(xs) - 1, i + 1)])


def _golden_min(f: Callable[[float], float], a: float, b: float, tol: float = 1e-4) -> float:
    c, d = b - _GOLDEN * (b - a), a + _GOLDEN * (b - a)
    fc, fd = f(c), f(d)
    while b - a > tol:
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - _GOLDEN * (b - a)
            fc = f(c)
        else:
            a, c, fc = c, d, fd
            d = a + _GOLDEN * (b - a)
            fd = f(d)
    return 0.5 * (a + b)


# ---------------------------------------------------------------------------------------------------- the chassis


@dataclass(frozen=True, slots=True)
class ChassisFit:
    """The fitted values (:data:`CHASSIS_KEYS`), their 1-sigma from the fit's curvature, the residual RMS per
    component (m/s, m/s, rad/s over one window, after the fit) and the number of windows."""

    values: dict[str, float]
    sigma: dict[str, float]
    rms: tuple[float, float, float]
    windows: int
    iterations: int


def _theta(values: dict[str, float]) -> np.ndarray:
    return np.array([math.log(values["tyre_b"]), math.log(values["tyre_c"]), math.log(values["tyre_d"]),
                     values["steering_trim_rad"], math.log(values["servo_tau_s"])])


def _values(theta: np.ndarray) -> dict[str, float]:
    return {"tyre_b": math.exp(theta[0]), "tyre_c": math.exp(theta[1]), "tyre_d": math.exp(theta[2]),
            "steering_trim_rad": float(theta[3]), "servo_tau_s": math.exp(theta[4])}


class _Windows:
    """The equation-error residuals of one series for a parameter vector (see the module docstring)."""

    def __init__(self, s: DriftSeries, nominal: VehicleParams, window_s: float) -> None:
        self.s, self.nominal = s, nominal
        period = float(np.median(np.diff(s.t_s)))
        self.n = max(2, round(window_s / period))
        self.parts = _segments(s, self.n + 1)
        if not self.parts:
            raise IdentifyError(f"no drift segment longer than the {window_s} s window")
        self.z = np.stack([s.v_fwd_m_s, s.v_left_m_s, s.yaw_rate_rad_s], axis=1)
        self.scale = np.ones(3)

    def accelerations(self, theta: np.ndarray) -> np.ndarray:
        v = _values(theta)
        p = dataclasses.replace(self.nominal, tyre_b=v["tyre_b"], tyre_c=v["tyre_c"], tyre_d=v["tyre_d"])
        k, lock, s = constants(p), p.steering_lock_rad, self.s
        out = np.empty((len(s), 3))
        for sl in self.parts:
            target = np.clip(s.steering_cmd_rad[sl] + v["steering_trim_rad"], -lock, lock)
            t = s.t_s[sl]
            delta = first_order(target, np.diff(t, append=t[-1]), v["servo_tau_s"], float(target[0]))
            idx = range(*sl.indices(len(s)))
            for j, i in enumerate(idx):
                out[i] = accel_forward_left(k, s.v_fwd_m_s[i], s.v_left_m_s[i], s.yaw_rate_rad_s[i], delta[j],
                                            s.wheel_speed_rad_s[i])
        return out

    def residuals(self, theta: np.ndarray) -> np.ndarray:
        acc, s, n = self.accelerations(theta), self.s, self.n
        res = []
        for sl in self.parts:
            a, z, t = acc[sl], self.z[sl], s.t_s[sl]
            seg_dt = np.diff(t)[:, None]
            # trapezoid integral of the accelerations between consecutive ticks, summed over each window
            area = np.concatenate([np.zeros((1, 3)), np.cumsum(0.5 * (a[1:] + a[:-1]) * seg_dt, axis=0)])
            starts = np.arange(0, len(t) - n, n)
            res.append((z[starts + n] - z[starts]) - (area[starts + n] - area[starts]))
        return (np.concatenate(res) / self.scale).ravel()


def fit_chassis(s: DriftSeries, nominal: VehicleParams, window_s: float = 1.0, iterations: int = 40) -> ChassisFit:
    """B, C, D, trim and servo lag from the drift segments of ``s`` (Levenberg-Marquardt from the nominal car)."""
    w = _Windows(s, nominal, window_s)
    theta = _theta({"tyre_b": nominal.tyre_b, "tyre_c": nominal.tyre_c, "tyre_d": nominal.tyre_d,
                    "steering_trim_rad": 0.0, "servo_tau_s": nominal.servo_tau_s})
    r0 = w.residuals(theta).reshape(-1, 3)
    w.scale = np.maximum(1e-9, 1.4826 * np.median(np.abs(r0 - np.median(r0, axis=0)), axis=0))
    theta, jac, it = _levenberg_marquardt(w.residuals, theta, iterations)
    r = w.residuals(theta)
    dof = max(1, len(r) - len(theta))
    cov = np.linalg.pinv(jac.T @ jac) * float(r @ r) / dof
    values = _values(theta)
    sd = np.sqrt(np.maximum(0.0, np.diag(cov)))
    sigma = {"tyre_b": values["tyre_b"] * sd[0], "tyre_c": values["tyre_c"] * sd[1],
             "tyre_d": values["tyre_d"] * sd[2], "steering_trim_rad": float(sd[3]),
             "servo_tau_s": values["servo_tau_s"] * sd[4]}
    rms = np.sqrt(np.mean((r.reshape(-1, 3) * w.scale) ** 2, axis=0))
    return ChassisFit(values=values, sigma=sigma, rms=(float(rms[0]), float(rms[1]), float(rms[2])),
                      windows=len(r) // 3, iterations=it)


_STEPS = np.array([1e-4, 1e-4, 1e-4, 1e-5, 1e-3])


def _jacobian(f: Callable[[np.ndarray], np.ndarray], theta: np.ndarray, f0: np.ndarray) -> np.ndarray:
    jac = np.empty((len(f0), len(theta)))
    for j in range(len(theta)):
        d = np.zeros_like(theta)
        d[j] = _STEPS[j]
        jac[:, j] = (f(theta + d) - f0) / _STEPS[j]
    return jac


def _levenberg_marquardt(f: Callable[[np.ndarray], np.ndarray], theta: np.ndarray, iterations: int
                         ) -> tuple[np.ndarray, np.ndarray, int]:
    """Minimise ``|f(theta)|^2``; returns theta, the Jacobian there and the iterations used."""
    r = f(theta)
    cost = float(r @ r)
    lam = 1e-3
    jac = _jacobian(f, theta, r)
    for it in range(1, iterations + 1):
        jtj, g = jac.T @ jac, jac.T @ r
        improved = False
        while lam < 1e8:
            step = np.linalg.solve(jtj + lam * np.diag(np.diag(jtj) + 1e-12), -g)
            cand = theta + step
            rc = f(cand)
            cc = float(rc @ rc)
            if cc < cost:
                converged = cost - cc < 1e-9 * cost
                theta, r, cost, lam, improved = cand, rc, cc, max(lam / 3.0, 1e-9), True
                break
            lam *= 4.0
        if not improved or converged:
            return theta, _jacobian(f, theta, r), it
        jac = _jacobian(f, theta, r)
    return theta, jac, iterations
