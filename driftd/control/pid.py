"""A PID loop for a sampled controller whose ticks may be skipped.

    u = clamp_slew( ff + kp e + I + D )
    D:  first-order filtered derivative of the error, time constant ``derivative_tau_s`` (backward Euler:
        D_k = tau/(tau+dt) D_{k-1} + kd/(tau+dt) (e_k - e_{k-1}), exact for any dt, no blow-up as dt -> 0)
    I:  I += ki e dt, with anti-windup:
        - ``"clamp"`` (conditional integration): the integral does not grow while the output is held by a limit
          (output or slew) and the error would push it further into that limit;
        - ``"backcalc"`` (back-calculation): I += dt (ki e + (u_applied - u_unlimited) / tracking_time_s).
        The integral is also bounded to ``integral_min/max`` (in output units), and with an ``integral_band`` it
        only moves while ``|e| < integral_band``: an integral slow enough for a noisy measurement learns a steady
        offset (the car's difference from the feed-forward's model), and a transient's large error is not that one.

Every update takes the elapsed time ``dt_s`` since the previous one: a skipped tick gives a longer step, not a
wrong one. Steps longer than ``max_dt_s`` are treated as a restart of the derivative (the old error is too old to
difference) and integrate at most ``max_dt_s``. ``dt_s == 0`` (a repeated tick) returns the previous output.
Output limits apply to the whole output, feed-forward included, because they stand for the actuator's limits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from hal.params import param

ANTIWINDUP = ("clamp", "backcalc")


@dataclass(frozen=True, slots=True)
class PidParams:
    kp: float = param(0.0, doc="proportional gain, output units per error unit")
    ki: float = param(0.0, doc="integral gain, output units per error unit second")
    kd: float = param(0.0, doc="derivative gain, output units per error unit per second")
    derivative_tau_s: float = param(0.03, ge=0.0, le=10.0, doc="time constant of the derivative's low-pass filter")
    out_min: float = param(-math.inf, doc="lower output limit (feed-forward included)")
    out_max: float = param(math.inf, doc="upper output limit (feed-forward included)")
    slew_per_s: float = param(math.inf, gt=0.0, doc="largest output change per second")
    integral_min: float = param(-math.inf, doc="lower bound of the integral term, output units")
    integral_max: float = param(math.inf, doc="upper bound of the integral term, output units")
    integral_band: float = param(0.0, ge=0.0, le=1e6, doc="when > 0, the integral only moves while the error's "
                                 "magnitude is below this (error units): it learns the steady offset, not a "
                                 "transient; 0: always")
    antiwindup: str = param("clamp", choices=ANTIWINDUP, doc="clamp: conditional integration; backcalc: tracking")
    tracking_time_s: float = param(0.5, gt=0.0, le=100.0, doc="back-calculation tracking time constant")
    max_dt_s: float = param(0.1, gt=0.0, le=10.0, doc="longer steps restart the derivative and integrate this much")

    def problems(self) -> list[str]:
        """Cross-field checks (bounds of single fields are in the ``param`` metadata)."""
        out = []
        for name in ("kp", "ki", "kd"):
            if not math.isfinite(getattr(self, name)):
                out.append(f"{name} must be finite, got {getattr(self, name)!r}")
        if not self.out_min < self.out_max:
            out.append(f"out_min {self.out_min} must be < out_max {self.out_max}")
        if not self.integral_min <= self.integral_max:
            out.append(f"integral_min {self.integral_min} must be <= integral_max {self.integral_max}")
        return out


@dataclass(frozen=True, slots=True)
class PidTerms:
    """The last update's terms, for telemetry (output units)."""

    p: float
    i: float
    d: float
    output: float
    saturated: bool


class Pid:
    """One PID loop. ``update`` is pure arithmetic on floats (no numpy): a few microseconds."""

    __slots__ = ("_d", "_e_prev", "_i", "_terms", "_u", "params")

    def __init__(self, params: PidParams) -> None:
        problems = params.problems()
        if problems:
            raise ValueError("pid params: " + "; ".join(problems))
        self.params = params
        self.reset()

    def reset(self, integral: float = 0.0, last_output: float | None = None, derivative: float = 0.0,
              last_error: float | None = None) -> None:
        """Forget the history; optionally preset the integral term (output units), the last output (the slew
        limit's starting point), the derivative term (output units) with the error it was differenced from.
        Presetting them from another controller's terms makes a hand-over from it bumpless: its derivative then
        decays with this loop's filter instead of staying in the integral as an offset."""
        p = self.params
        self._e_prev = last_error if last_error is not None and math.isfinite(last_error) else None
        self._d = derivative if self._e_prev is not None and math.isfinite(derivative) else 0.0
        self._i = min(max(integral, p.integral_min), p.integral_max)
        self._u: float | None = None
        if last_output is not None:
            self._u = min(max(last_output, p.out_min), p.out_max)
        self._terms = PidTerms(0.0, self._i, self._d, self._u if self._u is not None else 0.0, False)

    @property
    def integral(self) -> float:
        return self._i

    @property
    def last_error(self) -> float | None:
        """The error of the last update (None before the first, or after a reset without ``last_error``)."""
        return self._e_prev

    @property
    def terms(self) -> PidTerms:
        return self._terms

    @property
    def output(self) -> float | None:
        """The last output, None before the first update."""
        return self._u

    def update(self, error: float, dt_s: float, feedforward: float = 0.0) -> float:
        """The output after ``dt_s`` seconds with ``error`` (setpoint convention is the caller's: the sign of the
        gains decides the direction). Raises ValueError for a non-finite error or feed-forward or a negative dt."""
        if not (math.isfinite(error) and math.isfinite(feedforward)):
            raise ValueError(f"pid update: error {error!r} and feedforward {feedforward!r} must be finite")
        if not (dt_s >= 0.0 and math.isfinite(dt_s)):
            raise ValueError(f"pid update: dt_s must be a finite number >= 0, got {dt_s!r}")
        p = self.params
        if dt_s == 0.0 and self._u is not None:
            return self._u
        restart = self._e_prev is None or dt_s > p.max_dt_s
        dt = min(dt_s, p.max_dt_s)
        # Derivative: filtered, restarted after a long gap or at the first update.
        e_prev = self._e_prev
        if restart or dt == 0.0 or e_prev is None:
            self._d = 0.0
        else:
            tau = p.derivative_tau_s
            self._d = (tau * self._d + p.kd * (error - e_prev)) / (tau + dt)
        self._e_prev = error
        prop = p.kp * error
        inside = p.integral_band == 0.0 or abs(error) < p.integral_band
        i_new = self._i + p.ki * error * dt if inside else self._i
        i_new = min(max(i_new, p.integral_min), p.integral_max)
        u_raw = feedforward + prop + i_new + self._d
        u = self._limit(u_raw, dt)
        saturated = u != u_raw
        if p.antiwindup == "clamp":
            # Keep the old integral when the limit holds the output and integrating would push further into it.
            if saturated and (u_raw - u) * (p.ki * error) > 0.0:
                i_new = self._i
                u = self._limit(feedforward + prop + i_new + self._d, dt)
        else:
            i_new += dt * (u - u_raw) / p.tracking_time_s
            i_new = min(max(i_new, p.integral_min), p.integral_max)
        self._i = i_new
        self._u = u
        self._terms = PidTerms(prop, i_new, self._d, u, saturated)
        return u

    def _limit(self, u: float, dt: float) -> float:
        p = self.params
        u = min(max(u, p.out_min), p.out_max)
        if self._u is not None and math.isfinite(p.slew_per_s):
            step = p.slew_per_s * dt
            u = min(max(u, self._u - step), self._u + step)
        return u
