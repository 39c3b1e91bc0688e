"""Repetitive (lap-indexed) learning of the steering: the floor's grip patches are fixed and the car passes them at
the same phase of every lap, so the sideslip error they cause repeats lap after lap; a correction learned per phase
bin of the circle cancels it ahead of time, which no feedback with the servo's and the estimate's lags can."""

from __future__ import annotations

import math
from dataclasses import dataclass

from hal.params import param


@dataclass(frozen=True, slots=True)
class LapLearningParams:
    enabled: bool = param(False, doc="learn a steering correction per phase of the circle (grip patches)")
    bins: int = param(72, ge=8, le=1000, doc="phase bins per lap")
    gain: float = param(0.02, ge=0.0, le=1.0, doc="steering rad per rad of sideslip error, per tick in a bin")
    lead_s: float = param(0.3, ge=0.0, le=5.0, doc="a correction acts this much later than it is applied")
    leak_per_s: float = param(0.02, ge=0.0, le=10.0, doc="forgetting, per second")
    limit_rad: float = param(0.08, gt=0.0, le=0.5, doc="bound of each bin's correction")
    smooth: float = param(0.25, ge=0.0, le=0.5, doc="share each update gives to the neighbouring bins")


class LapLearner:
    def __init__(self, p: LapLearningParams) -> None:
        self.p = p
        self.u = [0.0] * p.bins

    def reset(self) -> None:
        self.u = [0.0] * self.p.bins

    def _bin(self, phase_rad: float) -> int:
        n = self.p.bins
        return int(((phase_rad % (2 * math.pi)) / (2 * math.pi)) * n) % n

    def step(self, phase_rad: float, rate_rad_s: float, e_beta_rad: float, dt_s: float) -> float:
        """The correction for now; learns from ``e_beta_rad`` into the bin that acts now (applied lead_s ago)."""
        p = self.p
        n = p.bins
        u = self.u
        now = self._bin(phase_rad)
        past = self._bin(phase_rad - rate_rad_s * p.lead_s)
        g = p.gain * e_beta_rad
        for j, w in ((past, 1.0 - 2 * p.smooth), ((past - 1) % n, p.smooth), ((past + 1) % n, p.smooth)):
            u[j] = min(max(u[j] + w * g, -p.limit_rad), p.limit_rad)
        leak = 1.0 - p.leak_per_s * dt_s
        mean = sum(u) / n
        for j in range(n):
            u[j] = (u[j] - mean) * leak
        return u[now]
