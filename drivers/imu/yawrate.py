"""Yaw rate from successive yaw readings, for a heading sensor that sends no angular rate (BNO08x in UART-RVC mode).

``rate = wrap(yaw_k - yaw_{k-1}) / dt`` with ``dt`` from the frames' own index counter (``index_gap x period``), not
from host arrival times, so USB/pty batching does not turn into rate noise. The wrap makes the +/-180 degree seam
harmless; the differencing assumes less than half a turn between frames (18000 degree/s at 100 Hz). A first-order
low-pass (``tau_s``, 0 = off) smooths the 0.01 degree quantisation (1.7 mrad per 10 ms = 0.017 rad/s steps).

Timing: a difference is the mean rate over the interval, true at its midpoint, and the low-pass delays it by about
``tau_s``; :meth:`YawRateDifferencer.update` therefore reports the rate with ``lag_ns = dt/2 + tau_s`` for the
caller to subtract from the frame's time stamp. A gap of more than ``max_gap_frames`` (or a repeated index) restarts
the differencer: no rate is reported across it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from hal.units import NS_PER_S, wrap_angle


@dataclass(frozen=True, slots=True)
class YawRate:
    rate_rad_s: float
    lag_ns: int


class YawRateDifferencer:
    """Feed ``(index, yaw_rad)`` per frame; get a :class:`YawRate` from the second frame on. Pure, no clock."""

    def __init__(self, period_s: float, tau_s: float = 0.02, max_gap_frames: int = 10, index_modulo: int = 256) -> None:
        if period_s <= 0 or tau_s < 0 or max_gap_frames < 1:
            raise ValueError(f"bad differencer settings: period_s={period_s}, tau_s={tau_s}, "
                             f"max_gap_frames={max_gap_frames}")
        self.period_s = period_s
        self.tau_s = tau_s
        self.max_gap_frames = max_gap_frames
        self.modulo = index_modulo
        self.restarts = 0
        self.missed_frames = 0
        self._last: tuple[int, float] | None = None
        self._filtered: float | None = None

    def reset(self) -> None:
        self._last = None
        self._filtered = None

    def update(self, index: int, yaw_rad: float) -> YawRate | None:
        last = self._last
        self._last = (index, yaw_rad)
        if not math.isfinite(yaw_rad):
            self._last = None
            return None
        if last is None:
            return None
        gap = (index - last[0]) % self.modulo
        if gap == 0 or gap > self.max_gap_frames:
            self.restarts += 1
            self._filtered = None
            return None
        self.missed_frames += gap - 1
        dt = gap * self.period_s
        raw = wrap_angle(yaw_rad - last[1]) / dt
        if self._filtered is None or self.tau_s == 0.0:
            self._filtered = raw
        else:
            alpha = dt / (self.tau_s + dt)
            self._filtered += alpha * (raw - self._filtered)
        return YawRate(self._filtered, round((dt / 2.0 + self.tau_s) * NS_PER_S))
