"""The after-the-fact velocity smoother (driftd/identify/velocity.py) on a synthetic drift with a throttle lift:
ZED positions with 1 cm noise, an accelerometer with noise, bias and scale error."""

from __future__ import annotations

import math

import numpy as np

from driftd.identify.data import ACCEL_SCALE_TOLERANCE
from driftd.identify.velocity import AccelTrack, body_velocity, zed_centre

LEVER_M = (0.0, -0.10)
BETA_RAD = -1.4
RADIUS_M = 1.0


def _drift_with_a_lift(seconds: float = 12.0, dt_s: float = 0.001):
    """Time (ns), ground position, velocity and acceleration and the heading of a car drifting anticlockwise on a
    1 m circle at beta -1.4, whose speed drops from 1.4 to 1.0 m/s and recovers within 0.6 s at 6 s."""
    t = np.arange(0.0, seconds, dt_s)
    speed = 1.4 - 0.2 * (1.0 - np.cos(2.0 * np.pi * np.clip((t - 6.0) / 0.6, 0.0, 1.0)))
    course = np.cumsum(speed / RADIUS_M) * dt_s
    vel = np.stack([speed * np.cos(course), speed * np.sin(course)], axis=1)
    pos = np.cumsum(vel, axis=0) * dt_s
    acc = np.gradient(vel, dt_s, axis=0)
    return (t * 1e9).round().astype(np.int64), pos, vel, acc, course - BETA_RAD


def _body(vec: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c, s = np.cos(h), np.sin(h)
    return vec[:, 0] * c + vec[:, 1] * s, -vec[:, 0] * s + vec[:, 1] * c


def _sensors(a_fwd_sign: float = 1.0, seed: int = 3):
    """The ZED track (1 cm noise), the accelerometer (noise 0.3, bias, scale x1.03, its forward axis times
    ``a_fwd_sign``), the ticks and the true body velocities at them."""
    rng = np.random.default_rng(seed)
    t_ns, pos, vel, acc, h = _drift_with_a_lift()
    every = slice(0, None, 10)  # 100 Hz sensors
    ts, hs = t_ns[every], h[every]
    c, s = np.cos(hs), np.sin(hs)
    cam = pos[every] + np.stack([LEVER_M[1] * c + LEVER_M[0] * s, LEVER_M[1] * s - LEVER_M[0] * c], axis=1)
    noisy = cam + rng.normal(0.0, 0.01, cam.shape)
    zed = zed_centre(ts, noisy[:, 0], noisy[:, 1], hs - 0.5 * math.pi, LEVER_M)
    a_fwd, a_left = _body(acc[every], hs)
    accel = AccelTrack(ts, a_fwd_sign * (1.03 * a_fwd + 0.15) + rng.normal(0.0, 0.3, len(ts)),
                       1.03 * a_left - 0.12 + rng.normal(0.0, 0.3, len(ts)))
    ticks = t_ns[2000:-1000:10] + 1
    return zed, accel, ticks, _body(vel[2000:-1000:10], h[2000:-1000:10])


def _rms_m_s(smoothed, true) -> float:
    err = np.hypot(smoothed.v_fwd_m_s - true[0], smoothed.v_left_m_s - true[1])
    return math.sqrt(float(np.mean(err ** 2)))


def test_the_smoothed_velocity_follows_a_lift_without_lag_through_accelerometer_bias_and_scale():
    zed, accel, ticks, (true_fwd, true_left) = _sensors()
    smoothed = body_velocity(zed, accel, ticks)
    lift = (ticks > 6e9) & (ticks < 6.6e9)
    assert smoothed.zed_refused == 0
    assert _rms_m_s(smoothed, (true_fwd, true_left)) < 0.015
    # no lag: the estimator's was 2 cm/s off through a lift; the ZED alone (below) 2.8 cm/s
    assert abs(float(np.mean(smoothed.v_left_m_s[lift] - true_left[lift]))) < 0.005
    assert abs(float(np.mean(smoothed.v_fwd_m_s[lift] - true_fwd[lift]))) < 0.005
    assert abs(smoothed.accel_scale - 1.0) < 0.1


def test_without_an_accelerometer_the_zed_alone_is_smoothed_and_a_flipped_one_shows_in_its_scale():
    zed, accel, ticks, true = _sensors(a_fwd_sign=-1.0)
    assert abs(body_velocity(zed, accel, ticks).accel_scale - 1.0) > ACCEL_SCALE_TOLERANCE  # data.py refuses it
    assert _rms_m_s(body_velocity(zed, None, ticks), true) < 0.03
