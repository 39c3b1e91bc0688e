"""The identification manoeuvre ``driftd run`` performs when ``[identify] excite = true`` (docs/identify.md).

A steady drift at one sideslip cannot separate the tyres' B, C and D, nor the steering trim from them: every
operating point gives three equations (the steady drift's body accelerations are zero) and the tyres work at one
slip. So, once the car has drifted for ``start_after_s``, the manoeuvre

- sweeps the sideslip reference through ``beta_steps_rad``, each commanded for ``step_s`` (the planner moves the
  active reference at its ``beta_rate_rad_s``): quasi-steady drifts at tyre slips from ~0.9 to ~1 (below -1.0 rad the radius loop, tuned at -1.4, no longer holds the circle), which fix the
  shape of the tyre curve and the trim;
- adds a square wave of +/-``dither_rad`` (period ``dither_period_s``) to the steering command over the whole
  sweep: the yaw response to its steps shows the servo's lag;

then returns to the configured reference and stops dithering. It lives in the pipeline (pure, driven by the tick
time and the mode), so a recording of it replays exactly and the recorded ``/command`` holds the dithered steering.
Off by default; off, the pipeline's outputs are untouched.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from hal.params import param
from hal.samples import ActuatorCommand
from hal.units import NS_PER_S


@dataclass(frozen=True, slots=True)
class IdentifyParams:
    excite: bool = param(False, doc="perform the identification manoeuvre once drifting (docs/identify.md)")
    start_after_s: float = param(8.0, ge=0.0, le=600.0, doc="the manoeuvre starts this long after the drift began")
    beta_steps_rad: tuple[float, ...] = param((-1.25, -1.1, -1.0, -1.1, -1.25, -1.4),
                                              doc="sideslip references of the sweep, anticlockwise sense, each "
                                                  "commanded for step_s")
    step_s: float = param(7.0, gt=0.0, le=600.0, doc="how long each sideslip step is commanded")
    dither_rad: float = param(0.02, ge=0.0, le=0.1, doc="steering square wave added during the sweep, +/-")
    dither_period_s: float = param(1.0, gt=0.02, le=60.0, doc="period of the steering square wave")

    def problems(self) -> list[str]:
        """Checks the field bounds cannot express (reported under ``identify.``)."""
        bad = [b for b in self.beta_steps_rad if not (isinstance(b, int | float) and -1.55 <= b <= 0.0)]
        if bad:
            return [f"beta_steps_rad: {bad!r} must be sideslips in [-1.55, 0] rad (the planner's range)"]
        return []


class Excitation:
    """The manoeuvre's clock: :meth:`reference_at` says which sideslip to command at a tick, :meth:`dither_rad`
    what to add to the steering. Both are inactive (None, 0) unless ``excite`` and the car is drifting."""

    def __init__(self, params: IdentifyParams) -> None:
        self.params = params
        self._drift_ns: int | None = None
        self._commanded: float | None = None

    def _elapsed_s(self, now_ns: int, drifting: bool) -> float | None:
        """Seconds into the manoeuvre (None before it, or when not exciting / not drifting)."""
        if not self.params.excite or not drifting:
            return None
        if self._drift_ns is None:
            self._drift_ns = now_ns
        t = (now_ns - self._drift_ns) / NS_PER_S - self.params.start_after_s
        return t if t >= 0.0 else None

    def _step_index(self, t_s: float | None) -> int | None:
        if t_s is None:
            return None
        i = int(t_s // self.params.step_s)
        return i if i < len(self.params.beta_steps_rad) else None

    def reference_at(self, now_ns: int, drifting: bool) -> float | None:
        """The sideslip reference to command now when it differs from the last one commanded, else None."""
        i = self._step_index(self._elapsed_s(now_ns, drifting))
        if i is None:
            return None
        beta = self.params.beta_steps_rad[i]
        if beta == self._commanded:
            return None
        self._commanded = beta
        return beta

    def dither_rad(self, now_ns: int, drifting: bool) -> float:
        """The steering offset now: +/-dither_rad while the sweep runs, else 0."""
        t = self._elapsed_s(now_ns, drifting)
        if self._step_index(t) is None or self.params.dither_rad == 0.0:
            return 0.0
        half = math.floor(2.0 * t / self.params.dither_period_s)
        return self.params.dither_rad if half % 2 == 0 else -self.params.dither_rad

    def apply(self, command: ActuatorCommand, now_ns: int, drifting: bool) -> ActuatorCommand:
        """``command`` with the dither added to its steering (the same object when there is none)."""
        d = self.dither_rad(now_ns, drifting)
        return command if d == 0.0 else dataclasses.replace(command, steering_rad=command.steering_rad + d)
