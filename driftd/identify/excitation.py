"""The identification manoeuvre ``driftd run`` performs when ``[identify] excite = true`` (docs/identify.md).

A steady drift at one sideslip cannot separate the tyres' B, C and D, nor the steering trim from them: every
operating point gives three equations (the steady drift's body accelerations are zero) and the tyres work at one
slip. So, once the car has drifted for ``start_after_s``, the manoeuvre

1. lifts the throttle ``cut_count`` times at the configured sideslip: for ``cut_s`` at the end of every
   ``cut_period_s`` the wheel-speed command is ``cut_fraction`` of the controller's. A drift spins the wheels ~7x
   faster than the ground, so its tyres always work at a combined slip ``|V - Omega| / |Omega|`` of ~0.9-1, below
   the Pacejka peak (``B s = 1.28`` for E = 1: slip ~1.4); only a wheel slowed to about the ground speed takes them
   through the peak (where the force is ``D`` whatever B and C are) to the saturation beyond it
   (``D sin(C atan(pi/2))``). Without the lifts B, C and D trade along a ridge the drift cannot resolve. First,
   because the controller is tuned at the configured sideslip, and so a lost sweep costs the lifts nothing;
2. sweeps the sideslip reference through ``beta_steps_rad``, each commanded for ``step_s`` (the planner moves the
   active reference at its ``beta_rate_rad_s``): quasi-steady drifts whose equilibrium steering varies with beta
   while the trim does not. Not below -1.2 rad: at -1.0 the state feedback (tuned at -1.4) with a 0.09 s servo
   spun a car out (bench/identify.py car02);
3. adds a square wave of +/-``dither_rad`` (period ``dither_period_s``) to the steering command over the sweep:
   the yaw response to its steps shows the servo's lag;

and then stops, at the sweep's last sideslip (by default the configured -1.4). It lives in the pipeline (pure,
driven by the tick time and the mode), so a recording of it replays exactly and the recorded ``/command`` holds the
dithered steering and the lifts.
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
    beta_steps_rad: tuple[float, ...] = param((-1.3, -1.2, -1.3, -1.4),
                                              doc="sideslip references of the sweep, anticlockwise sense, each "
                                                  "commanded for step_s")
    step_s: float = param(7.0, gt=0.0, le=600.0, doc="how long each sideslip step is commanded")
    dither_rad: float = param(0.02, ge=0.0, le=0.1, doc="steering square wave added during the sweep, +/-")
    dither_period_s: float = param(1.0, gt=0.02, le=60.0, doc="period of the steering square wave")
    cut_count: int = param(8, ge=0, le=100, doc="throttle lifts before the sweep (0: none)")
    cut_period_s: float = param(3.0, gt=0.0, le=60.0, doc="one throttle lift at the end of every such period")
    cut_s: float = param(0.3, ge=0.0, le=2.0, doc="how long each throttle lift lasts")
    cut_fraction: float = param(0.03, gt=0.0, le=1.0,
                                doc="the wheel-speed command during a lift, as a fraction of the controller's "
                                    "(about the ground speed over the drift's wheel speed)")

    def problems(self) -> list[str]:
        """Checks the field bounds cannot express (reported under ``identify.``)."""
        bad = [b for b in self.beta_steps_rad if not (isinstance(b, int | float) and -1.55 <= b <= 0.0)]
        if bad:
            return [f"beta_steps_rad: {bad!r} must be sideslips in [-1.55, 0] rad (the planner's range)"]
        return []


class Excitation:
    """The manoeuvre's clock: :meth:`reference_at` says which sideslip to command at a tick, :meth:`dither_rad`
    what to add to the steering, :meth:`wheel_scale` what to multiply the wheel speed by. All are inactive (None, 0,
    1) unless ``excite`` and the car is drifting."""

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

    def _lifts_s(self) -> float:
        return self.params.cut_count * self.params.cut_period_s

    def _step_index(self, t_s: float | None) -> int | None:
        """The sweep's step at ``t_s`` into the manoeuvre (None outside the sweep)."""
        if t_s is None or t_s < self._lifts_s():
            return None
        i = int((t_s - self._lifts_s()) // self.params.step_s)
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
        half = math.floor(2.0 * (t - self._lifts_s()) / self.params.dither_period_s)
        return self.params.dither_rad if half % 2 == 0 else -self.params.dither_rad

    def wheel_scale(self, now_ns: int, drifting: bool) -> float:
        """The factor on the wheel-speed command now: cut_fraction during a throttle lift, else 1."""
        t, p = self._elapsed_s(now_ns, drifting), self.params
        if t is None or p.cut_s == 0.0 or t >= self._lifts_s():
            return 1.0
        return p.cut_fraction if t % p.cut_period_s >= p.cut_period_s - p.cut_s else 1.0

    def apply(self, command: ActuatorCommand, now_ns: int, drifting: bool) -> ActuatorCommand:
        """``command`` with the dither added to its steering and the lift applied to its wheel speed (the same object
        when there is neither)."""
        d, k = self.dither_rad(now_ns, drifting), self.wheel_scale(now_ns, drifting)
        if d == 0.0 and k == 1.0:
            return command
        return dataclasses.replace(command, steering_rad=command.steering_rad + d,
                                   wheel_speed_rad_s=command.wheel_speed_rad_s * k)
