"""The car's body velocity over a recording, after the fact: the ZED's positions and the accelerometer, smoothed
forward and backward (a Rauch-Tung-Striebel smoother), for the fit.

Why not the estimator's velocity: the estimator is causal and predicts with the nominal car's tyres, so through a
throttle lift (a change of force the nominal model does not predict) its velocity lags the car's by 2-5 cm/s, in one
sense, for the 0.3 s in which the tyres pass their peak: on bench/identify.py's car03 that alone moved the fitted D
by +13 % (on the true velocities: +0.7 %). After the fact nothing needs to be causal: a velocity smoothed from both
sides has no lag, and the accelerometer (the tyres' force at 100 Hz) carries it through the lift between the ZED's
noisy positions. Measured on bench/identify.py's cars: ~1.2 cm/s RMS against the truth, no bias at the lifts.

The model, in the ZED's own world frame (no ground frame needed: its slow drift moves a body velocity by ~1 mm/s):
the state is the centre's position ``p`` and velocity ``v`` and the accelerometer's scale ``k`` and bias ``b``
(body forward, left), and

    p' = v,    v' = R(h) (k a - b) + w,    k' = 0,    b' = w_b

with ``h`` the car's heading in that frame (the ZED's yaw + pi/2: the camera looks along body forward) and ``a`` the
measured specific force (body forward, left), held from one sample to the next: linear in the state, so the forward
pass is an exact Kalman filter. The measurements are the ZED's camera positions moved to the centre through the
lever arm. The accelerometer is taken to sit at the centre of gravity with the body's axes (docs/identify.md).

Without an accelerometer the same smoother runs on ``a = 0`` with a larger white acceleration
(``SmootherNoise.unmeasured_accel_m_s2``): ``b`` then is the drift's own force, steady in body axes, and the lifts
are white noise on it; on bench/identify.py's cars that gave ~1.5 cm/s RMS and D within 1 % too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from hal.units import NS_PER_S

_N = 7  # px, py, vx, vy, k, b_fwd, b_left


@dataclass(frozen=True, slots=True)
class SmootherNoise:
    """The smoother's noise model: the ZED's position noise (m per axis); the accelerometer's white noise (m/s^2
    per sample at ``accel_rate_hz``; ``unmeasured_accel_m_s2`` without an accelerometer); the bias's walk (m/s^2
    per sqrt(s), which also takes a slow scale change); the priors on the scale (about 1) and the bias (about 0);
    the gate on a ZED position's innovation (sigmas)."""

    zed_m: float = 0.01
    accel_m_s2: float = 0.4
    unmeasured_accel_m_s2: float = 1.0
    accel_rate_hz: float = 100.0
    bias_walk_m_s2: float = 0.02
    scale_prior: float = 0.05
    bias_prior_m_s2: float = 0.3
    gate_sigma: float = 6.0


@dataclass(frozen=True, slots=True)
class CentreTrack:
    """The car's centre and heading in the ZED frame (:func:`zed_centre`), in time order."""

    t_ns: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    heading_rad: np.ndarray


@dataclass(frozen=True, slots=True)
class AccelTrack:
    """The accelerometer's specific force in body axes, in time order."""

    t_ns: np.ndarray
    fwd_m_s2: np.ndarray
    left_m_s2: np.ndarray


def zed_centre(t_ns: np.ndarray, x_m: np.ndarray, y_m: np.ndarray, yaw_rad: np.ndarray,
               lever_m: tuple[float, float]) -> CentreTrack:
    """The car's centre and heading in the ZED frame from its camera poses and the camera's lever arm (body right,
    forward): ``h = yaw + pi/2`` (unwrapped), the centre the camera's position minus the lever in that frame."""
    h = np.unwrap(yaw_rad) + 0.5 * math.pi
    c, s = np.cos(h), np.sin(h)
    right, fwd = lever_m
    return CentreTrack(t_ns, x_m - (fwd * c + right * s), y_m - (fwd * s - right * c), h)


@dataclass(frozen=True, slots=True)
class SmoothedVelocity:
    """:func:`body_velocity`'s result: the centre's velocity in body axes at the query times, the accelerometer's
    scale and bias at the end (a scale far from 1 says its axes or sign are wrong: docs/bringup.md step 5) and the
    number of ZED positions the gate refused (many: the ZED's frame jumped, e.g. a relocalisation)."""

    v_fwd_m_s: np.ndarray
    v_left_m_s: np.ndarray
    accel_scale: float
    accel_bias_m_s2: tuple[float, float]
    zed_refused: int


def body_velocity(zed: CentreTrack, accel: AccelTrack | None, query_t_ns: np.ndarray,
                  noise: SmootherNoise = SmootherNoise()) -> SmoothedVelocity:
    """The smoothed centre velocity at each of ``query_t_ns`` (which must lie inside the ZED's span and the
    accelerometer's; ``accel`` None: there is none, module docstring)."""
    if accel is None:
        zero = np.zeros(len(zed.t_ns))
        accel, noise = AccelTrack(zed.t_ns, zero, zero), replace(noise, accel_m_s2=noise.unmeasured_accel_m_s2)
    events = np.union1d(np.union1d(zed.t_ns, accel.t_ns), query_t_ns)
    events = events[(events >= max(zed.t_ns[0], accel.t_ns[0])) & (events <= zed.t_ns[-1])]
    passes, refused = _forward(events, zed, accel, noise)
    x = _backward(*passes)
    vx, vy = np.interp(query_t_ns, events, x[:, 2]), np.interp(query_t_ns, events, x[:, 3])
    h = np.interp(query_t_ns, zed.t_ns, zed.heading_rad)
    c, s = np.cos(h), np.sin(h)
    return SmoothedVelocity(vx * c + vy * s, -vx * s + vy * c, float(x[-1, 4]), (float(x[-1, 5]), float(x[-1, 6])),
                            refused)


def _prior(zed: CentreTrack, at: int, noise: SmootherNoise) -> tuple[np.ndarray, np.ndarray]:
    """The state at the ZED's position ``at`` (velocity unknown, scale 1, no bias) and its covariance."""
    x = np.zeros(_N)
    x[0], x[1], x[4] = zed.x_m[at], zed.y_m[at], 1.0
    p = np.diag([noise.zed_m ** 2, noise.zed_m ** 2, 4.0, 4.0, noise.scale_prior ** 2, noise.bias_prior_m_s2 ** 2,
                 noise.bias_prior_m_s2 ** 2])
    return x, p


def _forward(events: np.ndarray, zed: CentreTrack, accel: AccelTrack, noise: SmootherNoise
             ) -> tuple[tuple[np.ndarray, ...], int]:
    """The Kalman filter over ``events``: (filtered states, their covariances, predicted states, their
    covariances, transitions) and the number of ZED positions refused by the gate."""
    n = len(events)
    x, p = _prior(zed, int(np.searchsorted(zed.t_ns, events[0])), noise)
    xs, ps, xp, pp = np.empty((n, _N)), np.empty((n, _N, _N)), np.empty((n, _N)), np.empty((n, _N, _N))
    fs = np.empty((n, _N, _N))
    fs[0] = np.eye(_N)
    zed_at = {int(t): k for k, t in enumerate(zed.t_ns)}
    heading = np.interp(events, zed.t_ns, zed.heading_rad)
    held = np.searchsorted(accel.t_ns, events, side="right") - 1
    r = noise.zed_m ** 2 * np.eye(2)
    refused = 0
    for j in range(n):
        if j > 0:
            i, dt_s = held[j - 1], (events[j] - events[j - 1]) / NS_PER_S
            f, q = _transition(dt_s, heading[j - 1], accel.fwd_m_s2[i], accel.left_m_s2[i], noise)
            x, p, fs[j] = f @ x, f @ p @ f.T + q, f
        xp[j], pp[j] = x, p
        k = zed_at.get(int(events[j]))
        if k is not None:
            y = np.array([zed.x_m[k] - x[0], zed.y_m[k] - x[1]])
            s = p[:2, :2] + r
            if float(y @ np.linalg.solve(s, y)) < noise.gate_sigma ** 2:
                gain = p[:, :2] @ np.linalg.inv(s)
                x, p = x + gain @ y, p - gain @ p[:2, :]
            else:
                refused += 1
        xs[j], ps[j] = x, p
    return (xs, ps, xp, pp, fs), refused


def _transition(dt_s: float, h_rad: float, a_fwd: float, a_left: float, noise: SmootherNoise
                ) -> tuple[np.ndarray, np.ndarray]:
    """The state transition over ``dt_s`` at heading ``h_rad`` with the specific force (a_fwd, a_left) held, and
    its process noise. The ground acceleration is ``R(h) (k a - b)``: ``R a`` on k, ``-R`` on b."""
    c, s = math.cos(h_rad), math.sin(h_rad)
    on_k = (a_fwd * c - a_left * s, a_fwd * s + a_left * c)
    on_b = ((-c, s), (-s, -c))
    f = np.eye(_N)
    f[0, 2] = f[1, 3] = dt_s
    q = np.zeros((_N, _N))
    qa = noise.accel_m_s2 ** 2 * dt_s / noise.accel_rate_hz  # the per-sample noise as a density
    for axis in range(2):
        for row, g in ((axis, 0.5 * dt_s * dt_s), (2 + axis, dt_s)):
            f[row, 4] = g * on_k[axis]
            f[row, 5:7] = (g * on_b[axis][0], g * on_b[axis][1])
        q[axis, axis] = qa * dt_s * dt_s / 4.0
        q[axis, 2 + axis] = q[2 + axis, axis] = qa * dt_s / 2.0
        q[2 + axis, 2 + axis] = qa
    q[5, 5] = q[6, 6] = noise.bias_walk_m_s2 ** 2 * dt_s
    return f, q


def _backward(xs: np.ndarray, ps: np.ndarray, xp: np.ndarray, pp: np.ndarray, fs: np.ndarray) -> np.ndarray:
    """The Rauch-Tung-Striebel pass: the smoothed states."""
    out = xs.copy()
    for j in range(len(xs) - 2, -1, -1):
        c = ps[j] @ fs[j + 1].T @ np.linalg.inv(pp[j + 1])
        out[j] = xs[j] + c @ (out[j + 1] - xp[j + 1])
    return out
