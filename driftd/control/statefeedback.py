"""State feedback for the drift: an LQR designed on the nominal model per reference, damping the PID loops.

The two PID loops of :mod:`driftd.control.controller` see one error each (sideslip -> steering, radius -> wheel
speed). In the drift the car's sideslip answers the wheel speed as strongly as the steering, and the nominal
drift's own oscillation (eigenvalues -0.23 +/- 1.40j at r 1 m, beta -1.4: docs/vehicle-model.md) is barely damped, so
a floor whose grip changes under the car every half metre (``sim.floor_patch_*``) rocks the sideslip at 0.5-1 Hz by
+/-0.2 rad on the PID loops alone (docs/control.md, "State feedback"). With ``controller.law = "state_feedback"``
both commands also act on every measured state::

    x  = (v_fwd, v_left, yaw rate, steering, wheel speed)          anticlockwise frame; the last two are the
                                                                    commands through the nominal servo/ESC lags
    du = -s * K_x (x - mean(x))                                      mean: first-order, time constant washout_s

added to the PID loops' feed-forward (steering, wheel speed). ``K = [K_x K_z]`` is the discrete LQR gain of the
nominal model linearised at the reference's steady drift, augmented with the integrals of the sideslip and radius
errors (:func:`design`; the weights are Bryson scales); ``s`` the per-command ``*_gain_scale`` (below 1: the estimate
is not the noise-free state the design assumes). The feedback acts on the state's *deviation from its own recent
mean* (a washout), not from the nominal equilibrium: on a car that is not the model the steady state is elsewhere
(grip x1.3: 14 % faster), and feeding that offset back would fight the PID loops' integrals, which find the car's
own steady commands. So the steady state is the PID loops' and the state feedback only damps the motion about it.

:func:`design` uses numpy (on the command path, with the feed-forward's solve); :class:`StateFeedback` is floats
only (the tick).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from hal.params import param


@dataclass(frozen=True, slots=True)
class StateFeedbackParams:
    """The LQR's weights as Bryson scales (the size of each error that costs as much as each command's scale), the
    washout and the gain scales. Used when ``controller.law = "state_feedback"``."""

    beta_scale_rad: float = param(0.003, gt=0.0, le=1.0, doc="sideslip error weighed like one steering_scale_rad")
    radius_scale_m: float = param(0.02, gt=0.0, le=10.0, doc="radius error (from speed / yaw rate) of the same cost")
    beta_integral_scale_rad_s: float = param(0.01, gt=0.0, le=10.0, doc="integral of the sideslip error of the "
                                             "same cost (smaller: a faster integral)")
    radius_integral_scale_m_s: float = param(0.03, gt=0.0, le=10.0, doc="integral of the radius error of the "
                                             "same cost")
    steering_scale_rad: float = param(0.05, gt=0.0, le=1.0, doc="steering command scale")
    wheel_scale_rad_s: float = param(30.0, gt=0.0, le=1000.0, doc="wheel-speed command scale")
    washout_s: float = param(1.0, gt=0.0, le=60.0, doc="time constant of the state's running mean that the state "
                             "feedback acts against (it damps the motion, the integrals find the steady commands)")
    steering_gain_scale: float = param(0.25, ge=0.0, le=10.0, doc="factor on the designed steering gains (the "
                                       "design assumes a noise-free state: 0.6 limit-cycled a rest-start car, 0.4 "
                                       "cost the nominal car 0.002 rad; docs/control.md)")
    wheel_gain_scale: float = param(0.25, ge=0.0, le=10.0, doc="factor on the designed wheel-speed gains")


@dataclass(frozen=True, slots=True)
class Gains:
    """``k[i][j]``: command i (steering, wheel speed) per state j (v_fwd, v_left, yaw rate, steering, wheel speed,
    beta integral, radius integral), anticlockwise frame; ``steer_per_wheel``: the steady drift's steering change per
    wheel-speed change at the same sideslip (rad per rad/s, from the model's equilibria at two radii);
    ``servo_tau_s`` / ``esc_tau_s``: the lags the state model of the commands uses."""

    k: tuple[tuple[float, ...], tuple[float, ...]]
    steer_per_wheel: float
    servo_tau_s: float
    esc_tau_s: float
    radius_m: float
    beta_ref_rad: float


GainsFn = Callable[[float, float], Gains]
"""``(radius_m, beta_ref_rad) -> Gains``; raises ValueError when the model has no steady drift there."""


def design(vehicle: Any, eq: Any, params: StateFeedbackParams, dt_s: float, steer_per_wheel: float = 0.0) -> Gains:
    """The discrete LQR gain of ``vehicle`` (hal.vehicle.model.VehicleParams) linearised at the steady drift ``eq``
    (hal.vehicle.equilibrium.Equilibrium, anticlockwise), sampled at ``dt_s``, with the two error integrals."""
    import numpy as np

    from hal.vehicle.model import accel_forward_left, constants

    k = constants(vehicle)
    b0, v0, r0 = eq.beta_rad, eq.speed_m_s, eq.yaw_rate_rad_s
    x0 = np.array([v0 * math.cos(b0), v0 * math.sin(b0), r0, eq.delta_ff_rad, eq.omega_ff_rad_s])
    u0 = x0[3:].copy()
    taus = (vehicle.servo_tau_s, vehicle.esc_tau_s)

    def f(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        ax, ay, ar = accel_forward_left(k, x[0], x[1], x[2], x[3], x[4])
        return np.array([ax, ay, ar, (u[0] - x[3]) / taus[0], (u[1] - x[4]) / taus[1]])

    a = _jacobian(lambda x: f(x, u0), x0, (1e-5, 1e-5, 1e-5, 1e-6, 1e-3))
    b = _jacobian(lambda u: f(x0, u), u0, (1e-6, 1e-3))
    ad, bd = _discretise(a, b, dt_s)
    c_beta = np.array([-x0[1] / v0 ** 2, x0[0] / v0 ** 2, 0.0, 0.0, 0.0])
    c_speed = np.array([x0[0] / v0, x0[1] / v0, 0.0, 0.0, 0.0])
    c_radius = c_speed / r0 - np.array([0.0, 0.0, v0 / r0 ** 2, 0.0, 0.0])
    aa = np.zeros((7, 7))
    aa[:5, :5] = ad
    aa[5, :5], aa[6, :5] = c_beta * dt_s, c_radius * dt_s
    aa[5, 5] = aa[6, 6] = 1.0
    ba = np.vstack([bd, np.zeros((2, 2))])
    p = params
    q = np.zeros((7, 7))
    q[:5, :5] = np.outer(c_beta, c_beta) / p.beta_scale_rad ** 2 + np.outer(c_radius, c_radius) / p.radius_scale_m ** 2
    q[5, 5], q[6, 6] = 1.0 / p.beta_integral_scale_rad_s ** 2, 1.0 / p.radius_integral_scale_m_s ** 2
    r = np.diag([1.0 / p.steering_scale_rad ** 2, 1.0 / p.wheel_scale_rad_s ** 2])
    gain = _lqr(aa, ba, q, r)
    if not np.all(np.isfinite(gain)) or max(abs(np.linalg.eigvals(aa - ba @ gain))) >= 1.0:
        raise ValueError(f"no stabilising state feedback at radius {eq.radius_m} m, beta {b0} rad")
    rows = tuple(tuple(float(v) for v in row) for row in gain)
    return Gains(k=(rows[0], rows[1]), steer_per_wheel=steer_per_wheel, servo_tau_s=taus[0], esc_tau_s=taus[1],
                 radius_m=eq.radius_m, beta_ref_rad=b0)


def model_gains(vehicle: Any, params: StateFeedbackParams, dt_s: float, steady: Any = None) -> GainsFn:
    """The gains of ``vehicle`` (the nominal model) per reference: its steady drift from ``steady``
    (hal.vehicle.equilibrium.steady_drift of ``vehicle``, shared with the feed-forward so a reference is solved once;
    one of its own when None), the LQR designed there."""
    from hal.vehicle.equilibrium import steady_drift, track_equilibrium

    steady = steady or steady_drift(vehicle)

    def gains(radius_m: float, beta_ref_rad: float) -> Gains:
        eq = steady(radius_m, beta_ref_rad)
        wider = track_equilibrium(vehicle, eq, radius_m * 1.05, beta_ref_rad)
        slope = (wider.delta_ff_rad - eq.delta_ff_rad) / (wider.omega_ff_rad_s - eq.omega_ff_rad_s)
        return design(vehicle, eq, params, dt_s, slope)

    return gains


def _jacobian(fn: Callable[[Any], Any], x: Any, steps: tuple[float, ...]) -> Any:
    import numpy as np

    cols = []
    for i, h in enumerate(steps):
        dx = np.zeros(len(x))
        dx[i] = h
        cols.append((fn(x + dx) - fn(x - dx)) / (2.0 * h))
    return np.array(cols).T


def _discretise(a: Any, b: Any, dt_s: float, substeps: int = 64) -> tuple[Any, Any]:
    """Zero-order-hold (A, B) by a third-order series on ``substeps`` sub-steps (the lags are 20/s: h*|A| < 0.01)."""
    import numpy as np

    h = dt_s / substeps
    eye = np.eye(len(a))
    m = eye + a * h + a @ a * (h * h / 2.0) + a @ a @ a * (h ** 3 / 6.0)
    n = (eye * h + a * (h * h / 2.0) + a @ a * (h ** 3 / 6.0)) @ b
    ad, bd = eye, np.zeros_like(b)
    for _ in range(substeps):
        ad, bd = m @ ad, m @ bd + n
    return ad, bd


def _lqr(a: Any, b: Any, q: Any, r: Any, iterations: int = 60) -> Any:
    """The discrete LQR gain by the structure-preserving doubling algorithm (quadratic convergence: ~20 steps)."""
    import numpy as np

    g = b @ np.linalg.solve(r, b.T)
    ak, gk, hk = a.copy(), g, q.copy()
    eye = np.eye(len(a))
    for _ in range(iterations):
        w = eye + gk @ hk
        a_next = ak @ np.linalg.solve(w, ak)
        g_next = gk + ak @ np.linalg.solve(w, gk @ ak.T)
        h_next = hk + ak.T @ hk @ np.linalg.solve(w, ak)
        done = np.max(np.abs(h_next - hk)) <= 1e-12 * max(1.0, np.max(np.abs(h_next)))
        ak, gk, hk = a_next, g_next, h_next
        if done:
            break
    return np.linalg.solve(r + b.T @ hk @ b, b.T @ hk @ a)


class StateFeedback:
    """The damping's state: the model of the commands and the washout mean. ``reset`` at the drift's start (with
    the commands in force); ``damping`` then ``applied`` every drift tick."""

    def __init__(self, params: StateFeedbackParams, gains: Gains) -> None:
        self.params = params
        self.gains = gains
        self.reset(0.0, 0.0, (0.0, 0.0, 0.0))

    def reset(self, steering_rad: float, wheel_rad_s: float, velocity: tuple[float, float, float]) -> None:
        """Start from the commands in force (anticlockwise frame) and the measured (v_fwd, v_left, yaw rate)."""
        self._cmd = [steering_rad, wheel_rad_s]
        self._mean = [velocity[0], velocity[1], velocity[2], steering_rad, wheel_rad_s]
        self._x = list(self._mean)

    def damping(self, velocity: tuple[float, float, float], dt_s: float) -> tuple[float, float]:
        """``-K_x (x - mean)`` (steering rad, wheel speed rad/s; anticlockwise frame) after ``dt_s`` with the
        measured (v_fwd, v_left, yaw rate)."""
        g, p = self.gains, self.params
        x = self._x
        x[0], x[1], x[2] = velocity
        x[3], x[4] = self._cmd
        blend = min(dt_s / p.washout_s, 1.0)
        mean = self._mean
        for i in range(5):
            mean[i] += (x[i] - mean[i]) * blend
        scales = (p.steering_gain_scale, p.wheel_gain_scale)
        out = [-scales[i] * sum(g.k[i][j] * (x[j] - mean[j]) for j in range(5)) for i in range(2)]
        return out[0], out[1]

    def applied(self, steering_rad: float, wheel_rad_s: float, dt_s: float) -> None:
        """The commands actually sent (after the limits): they drive the model of the servo and ESC states."""
        g = self.gains
        self._cmd[0] += (steering_rad - self._cmd[0]) * min(dt_s / g.servo_tau_s, 1.0)
        self._cmd[1] += (wheel_rad_s - self._cmd[1]) * min(dt_s / g.esc_tau_s, 1.0)


def _clamp(v: float, limit: float) -> float:
    return min(max(v, -limit), limit)
