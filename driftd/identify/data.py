"""What the fit reads from a recording: the onboard signals on the control ticks, never the simulator's truth.

:func:`drift_series` turns a :class:`~driftd.recording.reader.Recording` into a :class:`DriftSeries`: per control
tick of the ``drift`` mode, the body velocities (smoothed after the fact from the ZED's positions and the
accelerometer, :mod:`driftd.identify.velocity`; the estimator's when the recording has neither), the gyro's yaw
rate, the measured wheel speed (the actuator feedback, interpolated to the tick) and the commands sent. Pure: arrays
in, arrays out.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from driftd.identify.velocity import AccelTrack, SmoothedVelocity, body_velocity, zed_centre
from hal.units import NS_PER_S


class IdentifyError(ValueError):
    """The recording cannot be identified from (the message says why and what to record instead)."""


@dataclass(frozen=True)
class DriftSeries:
    """Control ticks in time order. ``t_s`` from the first tick; ``segment`` numbers the runs of consecutive drift
    ticks (a gap, a mode change or an invalid estimate starts a new one). Velocities in body axes, x forward / y
    left (the tyre formulas' convention), from ``velocity_source`` (``"zed+accel"`` or ``"zed"``: ``smoother``'s,
    ``"estimate"``: the estimator's); yaw rate from the gyro (else the estimate), wheel speed measured, commands as
    sent. ``notes``: what the user should know about the data (printed by ``driftd identify``)."""

    t_s: np.ndarray
    segment: np.ndarray
    v_fwd_m_s: np.ndarray
    v_left_m_s: np.ndarray
    yaw_rate_rad_s: np.ndarray
    wheel_speed_rad_s: np.ndarray
    steering_cmd_rad: np.ndarray
    wheel_cmd_rad_s: np.ndarray
    velocity_source: str = "estimate"
    smoother: SmoothedVelocity | None = None
    notes: tuple[str, ...] = ()

    def __len__(self) -> int:
        return len(self.t_s)


def _by_tick(messages: list[dict[str, Any]]) -> dict[int, dict[str, Any]]:
    return {m["tick_ns"]: m for m in messages if isinstance(m.get("tick_ns"), int)}


def _feedback_wheel(messages: list[dict[str, Any]]) -> tuple[np.ndarray, np.ndarray]:
    rows = sorted((m["t_ns"], m["wheel_speed_rad_s"]) for m in messages
                  if isinstance(m.get("t_ns"), int) and m.get("wheel_speed_rad_s") is not None
                  and math.isfinite(m["wheel_speed_rad_s"]))
    if len(rows) < 2:
        raise IdentifyError("the recording has no wheel-speed feedback (/actuator/feedback): identify needs the "
                            "ESC's measured wheel speed")
    t, w = np.array(rows, dtype=float).T
    return t, w


def _gyro(messages: list[dict[str, Any]]) -> tuple[np.ndarray, np.ndarray] | None:
    """The gyro's samples in time order, smoothed over 5 samples (its white noise dominates a tick's rate)."""
    rows = sorted((m["t_ns"], m["yaw_rate_rad_s"]) for m in messages
                  if isinstance(m.get("t_ns"), int) and m.get("yaw_rate_rad_s") is not None
                  and math.isfinite(m["yaw_rate_rad_s"]))
    if len(rows) < 10:
        return None
    t, r = np.array(rows, dtype=float).T
    return t, np.convolve(r, np.ones(5) / 5.0, mode="same")


def _gyro_bias(tick_ns: np.ndarray, psi_rad: np.ndarray, gyro_rad_s: np.ndarray, segment: np.ndarray) -> float:
    """The gyro's bias against the estimated heading's rate over each drift segment (the heading is fused from the
    ZED and the anchors, so its long-run rate has no gyro bias)."""
    num = den = 0.0
    for seg in np.unique(segment):
        i = np.flatnonzero(segment == seg)
        if len(i) < 50:
            continue
        dpsi = float(np.sum(np.diff(np.unwrap(psi_rad[i]))))
        span_s = (tick_ns[i[-1]] - tick_ns[i[0]]) / NS_PER_S
        g, t = gyro_rad_s[i], tick_ns[i] / NS_PER_S
        num += float(np.sum(0.5 * (g[1:] + g[:-1]) * np.diff(t))) - dpsi
        den += span_s
    return num / den if den > 0.0 else 0.0


def drift_series(estimates: list[dict[str, Any]], commands: list[dict[str, Any]],
                 diagnostics: list[dict[str, Any]], feedback: list[dict[str, Any]],
                 period_s: float, gyro: Sequence[dict[str, Any]] = (), zed: Sequence[dict[str, Any]] = (),
                 accel: Sequence[dict[str, Any]] = (), zed_lever_m: tuple[float, float] = (0.0, -0.10)) -> DriftSeries:
    """The drift ticks of one recording's ``/estimate``, ``/command``, ``/control/diagnostics`` and
    ``/actuator/feedback`` messages (with ``/imu/gyro``, ``/zed/pose`` and ``/imu/accel`` when there are: module
    docstring). A tick counts when its mode is ``drift``, the estimate is valid and the wheel speed is not released
    (brake or 0). IdentifyError when fewer than 5 s of drift remain."""
    cmd, diag = _by_tick(commands), _by_tick(diagnostics)
    fb_t, fb_w = _feedback_wheel(feedback)
    rows = []
    for e in estimates:
        tick = e.get("tick_ns")
        c, d = cmd.get(tick), diag.get(tick)
        if c is None or d is None or d.get("mode") != "drift" or not e.get("valid") or c.get("brake"):
            continue
        if not c["wheel_speed_rad_s"] or not (fb_t[0] <= tick <= fb_t[-1]):
            continue
        cp, sp = math.cos(e["psi_rad"]), math.sin(e["psi_rad"])
        vx, vy = e["vx_m_s"], e["vy_m_s"]
        rows.append((tick, vx * cp + vy * sp, -vx * sp + vy * cp, e["yaw_rate_rad_s"], c["steering_rad"],
                     c["wheel_speed_rad_s"], e["psi_rad"]))
    if len(rows) * period_s < 5.0:
        raise IdentifyError(f"only {len(rows) * period_s:.1f} s of drift in the recording (need >= 5 s; record a "
                            "drift with [identify] excite = true: docs/identify.md)")
    a = np.array(rows, dtype=float)
    tick_ns = a[:, 0]
    gap = np.diff(tick_ns) > 1.5 * period_s * NS_PER_S
    segment = np.concatenate([[0], np.cumsum(gap)])
    t_s = (tick_ns - tick_ns[0]) / NS_PER_S
    wheel = np.interp(tick_ns, fb_t, fb_w)
    yaw_rate = a[:, 3]
    g = _gyro(list(gyro))
    if g is not None:  # the gyro, de-biased, is a better yaw rate than the estimate's (which the model predicts)
        rate = np.interp(tick_ns, *g)
        yaw_rate = rate - _gyro_bias(tick_ns, a[:, 6], rate, segment)
    smoothed = _smoothed_velocity(tick_ns, list(zed), list(accel), zed_lever_m)
    if smoothed is None:
        v_fwd, v_left, source, smoother = _smooth(a[:, 1], segment), _smooth(a[:, 2], segment), "estimate", None
        notes: tuple[str, ...] = ("no ZED positions over the drift: the estimator's velocities were used (they lag "
                                  "through the lifts: D may be off by 10 % or more)",)
    else:
        smoother, source, notes = smoothed
        v_fwd, v_left = smoother.v_fwd_m_s, smoother.v_left_m_s
    return DriftSeries(t_s=t_s, segment=segment, v_fwd_m_s=v_fwd, v_left_m_s=v_left, yaw_rate_rad_s=yaw_rate,
                       wheel_speed_rad_s=wheel, steering_cmd_rad=a[:, 4], wheel_cmd_rad_s=a[:, 5],
                       velocity_source=source, smoother=smoother, notes=notes)


def _rows(messages: list[dict[str, Any]], keys: tuple[str, ...], t0_ns: float, t1_ns: float) -> np.ndarray:
    """(t_ns, *keys) of the messages inside [t0_ns, t1_ns] with finite values, in time order."""
    rows = sorted((m["t_ns"], *(m[k] for k in keys)) for m in messages
                  if isinstance(m.get("t_ns"), int) and t0_ns <= m["t_ns"] <= t1_ns
                  and all(isinstance(m.get(k), int | float) and math.isfinite(m[k]) for k in keys)
                  and m.get("tracking_ok", True))
    return np.array(rows, dtype=float).reshape(-1, 1 + len(keys))


ACCEL_SCALE_TOLERANCE = 0.25
"""An accelerometer whose scale the smoother finds further than this from 1 is refused (an axis swapped or a sign
flipped gave 0.1-0.6 on synthetic data, tests/identify/test_velocity.py; a real scale error is a few %): the ZED
alone is used then."""


def _smoothed_velocity(tick_ns: np.ndarray, zed: list[dict[str, Any]], accel: list[dict[str, Any]],
                       lever_m: tuple[float, float]) -> tuple[SmoothedVelocity, str, tuple[str, ...]] | None:
    """The smoother's body velocities at the ticks, their source (``"zed+accel"``, or ``"zed"`` when the recording
    has no usable accelerometer around the drift) and notes; None without ZED positions over the drift (the
    estimator's are used then). Only the drift's span, plus a second on each side so that the smoother has settled
    at its first tick."""
    t0, t1 = tick_ns[0] - NS_PER_S, tick_ns[-1] + NS_PER_S
    z = _rows(zed, ("x_m", "y_m", "yaw_rad"), t0, t1)
    if len(z) < 10 or not (z[0, 0] <= tick_ns[0] and tick_ns[-1] <= z[-1, 0]):
        return None
    centre = zed_centre(z[:, 0], z[:, 1], z[:, 2], z[:, 3], (float(lever_m[0]), float(lever_m[1])))
    acc = _rows(accel, ("fwd_m_s2", "left_m_s2"), t0, t1)
    if len(acc) < 10 or acc[0, 0] > tick_ns[0]:
        return body_velocity(centre, None, tick_ns), "zed", ()
    smoothed = body_velocity(centre, AccelTrack(acc[:, 0], acc[:, 1], acc[:, 2]), tick_ns)
    if abs(smoothed.accel_scale - 1.0) <= ACCEL_SCALE_TOLERANCE:
        return smoothed, "zed+accel", ()
    note = (f"accelerometer refused: its scale came out {smoothed.accel_scale:.2f}, not about 1 (an axis swapped "
            "or a sign flipped? docs/bringup.md step 5); the ZED's positions alone were used")
    return body_velocity(centre, None, tick_ns), "zed", (note,)


SMOOTH_TICKS = 21


def _smooth(x: np.ndarray, segment: np.ndarray, n: int = SMOOTH_TICKS) -> np.ndarray:
    """A centred moving average over ``n`` ticks inside each segment (shorter at its ends): the estimate's
    velocity wanders by ~2 cm/s tick to tick, which the tyre forces would turn into a biased fit."""
    out = np.empty_like(x)
    half = n // 2
    for seg in np.unique(segment):
        i = np.flatnonzero(segment == seg)
        c = np.concatenate([[0.0], np.cumsum(x[i])])
        lo = np.clip(np.arange(len(i)) - half, 0, len(i))
        hi = np.clip(np.arange(len(i)) + half + 1, 0, len(i))
        out[i] = (c[hi] - c[lo]) / (hi - lo)
    return out


def recording_series(rec: Any) -> DriftSeries:
    """:func:`drift_series` of a :class:`~driftd.recording.reader.Recording` (its configured control period)."""
    table = rec.config_table()
    period_s = float(table.get("loop", {}).get("period_s", 0.01))
    lever_m = tuple(table.get("vehicle", {}).get("zed_lever_m", (0.0, -0.10)))
    return drift_series(rec.topic("/estimate"), rec.topic("/command"), rec.topic("/control/diagnostics"),
                        rec.topic("/actuator/feedback"), period_s, rec.topic("/imu/gyro"), rec.topic("/zed/pose"),
                        rec.topic("/imu/accel"), lever_m)
