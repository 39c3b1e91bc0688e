"""Circle planner: the reference radius that steers the car onto the reference circle (paper sec. 2.2).

With the circle centre ``(x0, y0)``, the velocity direction ``theta`` and the car at ``(x, y)``:

    phi   = wrap(theta - atan2(y - y0, x - x0))      # pi/2 on an anticlockwise circle through the car
    r_ref = r0 - gamma (pi/2 - phi)                   # clamped to [r0 - dr, r0 + dr] and >= r_ref_min

The radius loop then makes the fitted trajectory radius follow ``r_ref``; the paper's Lyapunov argument gives the
equilibrium ``phi = pi/2, d = r0`` (``d`` = distance to the centre). Clockwise circles are the mirror image
(reflect the ground Y axis): angles change sign, so ``phi_cw = -wrap(theta - bearing)``; :attr:`Reference.sign` is the
factor the controller applies to sideslip and steering.

A new reference (:meth:`CirclePlanner.set_reference`) is not applied at once: the *active* centre, radius and sideslip
move towards the target at bounded rates (m/s, rad/s) on every :meth:`CirclePlanner.advance`, so a reference jump does
not saturate ``r_ref`` nor kick the loops. The direction cannot be rate-limited; it switches at once and the
supervisor only allows that while the car is not drifting.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from hal.params import param
from hal.units import wrap_angle

DIRECTIONS = ("ccw", "cw")


@dataclass(frozen=True, slots=True)
class Reference:
    """A circle to drift on. ``beta_ref_rad`` is given for the anticlockwise manoeuvre (the paper's -1.4 rad); on a
    clockwise circle the car's actual sideslip reference is ``-beta_ref_rad``."""

    centre_x_m: float = 0.0
    centre_y_m: float = 0.0
    radius_m: float = 1.0
    beta_ref_rad: float = -1.4
    direction: str = "ccw"

    @property
    def sign(self) -> int:
        """+1 anticlockwise, -1 clockwise: multiplies sideslip, yaw rate and steering into the anticlockwise frame."""
        return 1 if self.direction == "ccw" else -1


CENTRE_LIMIT_M = 1000.0
"""A circle centre (configured or commanded) lies within this of the ground origin, per axis."""


@dataclass(frozen=True, slots=True)
class PlannerParams:
    centre_x_m: float = param(0.0, ge=-CENTRE_LIMIT_M, le=CENTRE_LIMIT_M, doc="initial circle centre, ground X (east)")
    centre_y_m: float = param(0.0, ge=-CENTRE_LIMIT_M, le=CENTRE_LIMIT_M, doc="initial circle centre, ground Y (north)")
    radius_m: float = param(1.0, gt=0.0, le=20.0, doc="initial reference radius r0")
    beta_ref_rad: float = param(-1.4, ge=-1.55, le=0.0, doc="sideslip reference, anticlockwise sense (paper: -1.4)")
    direction: str = param("ccw", choices=DIRECTIONS, doc="ccw: anticlockwise circle; cw: its mirror image")
    gamma_m_per_rad: float = param(0.3, ge=0.0, le=5.0, doc="radius adjustment rate gamma in r_ref")
    r_ref_span_m: float = param(0.5, gt=0.0, le=10.0, doc="r_ref is clamped to r0 +/- this")
    r_ref_min_m: float = param(0.3, gt=0.0, le=10.0, doc="r_ref never goes below this")
    radius_min_m: float = param(0.5, gt=0.0, le=20.0, doc="smallest radius set_reference accepts")
    radius_max_m: float = param(3.0, gt=0.0, le=20.0, doc="largest radius set_reference accepts")
    centre_rate_m_s: float = param(0.03, gt=0.0, le=10.0, doc="how fast the active centre moves to a new one")
    radius_rate_m_s: float = param(0.05, gt=0.0, le=10.0, doc="how fast the active radius moves to a new one")
    beta_rate_rad_s: float = param(0.05, gt=0.0, le=10.0, doc="how fast the active beta_ref moves to a new one")

    def initial_reference(self) -> Reference:
        return Reference(self.centre_x_m, self.centre_y_m, self.radius_m, self.beta_ref_rad, self.direction)


@dataclass(frozen=True, slots=True)
class Plan:
    """One planner output, anticlockwise frame. ``distance_m``: car to the active centre; ``phi_rad`` (pi/2 on
    the circle); ``r_ref_m``; ``beta_ref_rad`` (anticlockwise sense); ``sign`` (+1 ccw, -1 cw)."""

    phi_rad: float
    r_ref_m: float
    distance_m: float
    beta_ref_rad: float
    sign: int


class CirclePlanner:
    """The active reference (rate-limited towards the target) and the ``r_ref`` law. Pure; no clock of its own."""

    def __init__(self, params: PlannerParams | None = None) -> None:
        self.params = params or PlannerParams()
        problem = self.check(self.params.initial_reference())
        if problem:
            raise ValueError(f"planner params: {problem}")
        self._active = self.params.initial_reference()
        self._target = self._active

    @property
    def active(self) -> Reference:
        """The reference the loops use now."""
        return self._active

    @property
    def target(self) -> Reference:
        """The reference the active one moves towards."""
        return self._target

    def check(self, ref: Reference) -> str | None:
        """Why ``ref`` is not acceptable, or None."""
        p = self.params
        for name in ("centre_x_m", "centre_y_m", "radius_m", "beta_ref_rad"):
            v = getattr(ref, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                return f"{name} must be a finite number, got {v!r}"
        for name in ("centre_x_m", "centre_y_m"):
            if abs(getattr(ref, name)) > CENTRE_LIMIT_M:
                return f"{name} {getattr(ref, name)} is outside [-{CENTRE_LIMIT_M:g}, {CENTRE_LIMIT_M:g}] m"
        if not p.radius_min_m <= ref.radius_m <= p.radius_max_m:
            return f"radius_m {ref.radius_m} is outside [{p.radius_min_m}, {p.radius_max_m}] m"
        if not -1.55 <= ref.beta_ref_rad <= 0.0:
            return f"beta_ref_rad {ref.beta_ref_rad} is outside [-1.55, 0] rad (anticlockwise sense)"
        if ref.direction not in DIRECTIONS:
            return f"direction {ref.direction!r} is not one of {DIRECTIONS}"
        return None

    def set_reference(self, ref: Reference, immediate: bool = False) -> str | None:
        """Aim at ``ref``; returns why not (and changes nothing) or None. A direction change, or ``immediate``,
        applies at once (the caller allows that only while the car is not drifting)."""
        problem = self.check(ref)
        if problem:
            return problem
        self._target = ref
        if immediate or ref.direction != self._active.direction:
            self._active = ref
        return None

    def advance(self, dt_s: float) -> Reference:
        """Move the active reference towards the target by at most the configured rates times ``dt_s``."""
        a, t, p = self._active, self._target, self.params
        if a == t or not dt_s > 0.0:
            return a
        dx, dy = t.centre_x_m - a.centre_x_m, t.centre_y_m - a.centre_y_m
        dist = math.hypot(dx, dy)
        step = p.centre_rate_m_s * dt_s
        if dist <= step:
            cx, cy = t.centre_x_m, t.centre_y_m
        else:
            cx, cy = a.centre_x_m + dx * step / dist, a.centre_y_m + dy * step / dist
        self._active = replace(
            a, centre_x_m=cx, centre_y_m=cy,
            radius_m=_towards(a.radius_m, t.radius_m, p.radius_rate_m_s * dt_s),
            beta_ref_rad=_towards(a.beta_ref_rad, t.beta_ref_rad, p.beta_rate_rad_s * dt_s),
        )
        if self._active == t:
            self._active = t
        return self._active

    def snap(self) -> Reference:
        """Make the target active at once (while the car is not drifting)."""
        self._active = self._target
        return self._active

    def plan(self, x_m: float, y_m: float, theta_rad: float) -> Plan:
        """``phi`` and ``r_ref`` for the car at ``(x_m, y_m)`` moving in direction ``theta_rad`` (ground frame)."""
        a, p = self._active, self.params
        sign = a.sign
        bearing = math.atan2(y_m - a.centre_y_m, x_m - a.centre_x_m)
        phi = wrap_angle(sign * wrap_angle(theta_rad - bearing))
        r0 = a.radius_m
        r_ref = r0 - p.gamma_m_per_rad * (0.5 * math.pi - phi)
        r_ref = min(max(r_ref, r0 - p.r_ref_span_m, p.r_ref_min_m), r0 + p.r_ref_span_m)
        return Plan(phi_rad=phi, r_ref_m=r_ref, distance_m=math.hypot(x_m - a.centre_x_m, y_m - a.centre_y_m),
                    beta_ref_rad=a.beta_ref_rad, sign=sign)


def _towards(value: float, target: float, step: float) -> float:
    if abs(target - value) <= step:
        return target
    return value + math.copysign(step, target - value)

