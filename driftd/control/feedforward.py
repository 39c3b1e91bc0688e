"""The drift loops' feed-forward: the nominal model's steady drift at the active reference.

The steady drift's steering and wheel speed depend on the circle's radius and sideslip (nominal model, beta -1.4:
r 0.8 m -> 0.099 rad, 164 rad/s; r 1.0 m -> 0.090 rad, 178 rad/s; r 1 m at beta -1.2 -> 0.187 rad, 82 rad/s). A
constant feed-forward leaves a new reference's difference to the loops, whose integrals (slow: they learn the car's
steady difference from the model on a noisy sideslip estimate) take many seconds over it. So the feed-forward is
solved from the nominal model (a :data:`FeedForwardFn`, injected where the controller is built) when a reference is
accepted and when the drift begins, never on any other tick. The first solve (at start-up) is tens of milliseconds
of Newton iterations (hal.vehicle.equilibrium), each later one starts at the previous point (``track_equilibrium``:
one Newton run, 0.5-2.5 ms for a move of 0.2 m or 0.2 rad; a far jump falls back to the full solve). When the drift
begins the planner starts from the fitted circle (an entry's is ~1.5 m), and so does the feed-forward
(driftd.control.controller ``_start_planner_from_fit``). While the planner moves the active
reference towards the new one, the feed-forward moves on the straight line from where it was to the solved point, by
the active reference's progress: it follows the planner without a step.

Pure: no clock, no numpy (the model's solver is imported only by :func:`equilibrium_feedforward`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from driftd.control.planner import Reference

FeedForwardFn = Callable[[float, float], tuple[float, float]]
"""``(radius_m, beta_ref_rad) -> (delta_ff_rad, omega_ff_rad_s)``, anticlockwise sense; raises ValueError when the
model has no steady drift there."""

_SAME = 1e-12  # radius (m) and sideslip (rad) differences below this are the same reference point


def constant_feedforward(delta_ff_rad: float, omega_ff_rad_s: float) -> FeedForwardFn:
    """The same feed-forward for every reference (a controller built without a model: the configured values)."""

    def feedforward(radius_m: float, beta_ref_rad: float) -> tuple[float, float]:
        return delta_ff_rad, omega_ff_rad_s

    return feedforward


def equilibrium_feedforward(vehicle: Any, steady: Any = None) -> FeedForwardFn:
    """The steady drift of ``vehicle`` (hal.vehicle.model.VehicleParams, the nominal model) on the reference circle,
    through ``steady`` (hal.vehicle.equilibrium.steady_drift of ``vehicle``, shared with the state feedback; one of
    its own when None): the first call solves it whole, each later one tracks the branch (so a ``set_reference`` on
    the command path costs one Newton run, not a 60-start search)."""
    if steady is None:
        from hal.vehicle.equilibrium import steady_drift

        steady = steady_drift(vehicle)

    def feedforward(radius_m: float, beta_ref_rad: float) -> tuple[float, float]:
        eq = steady(radius_m, beta_ref_rad)
        return eq.delta_ff_rad, eq.omega_ff_rad_s

    return feedforward


@dataclass(frozen=True, slots=True)
class FeedForwardPoint:
    """The feed-forward at one reference point (anticlockwise sense)."""

    radius_m: float
    beta_ref_rad: float
    delta_ff_rad: float
    omega_ff_rad_s: float


class FeedForward:
    """The feed-forward along the planner's reference moves. ``solve`` at a new target (the command path), then
    ``retarget``; ``at`` (every tick) only interpolates. ``solves`` counts the calls of the model."""

    def __init__(self, fn: FeedForwardFn, ref: Reference) -> None:
        self._fn = fn
        self.solves = 0
        point = self._model(ref)
        if isinstance(point, str):
            raise ValueError(f"controller feed-forward: {point}")
        self._from = self._to = point

    @property
    def target(self) -> FeedForwardPoint:
        return self._to

    def solve(self, ref: Reference) -> FeedForwardPoint | str:
        """The feed-forward at ``ref``'s radius and sideslip, or why there is none. The current target's point is
        reused (a centre move needs no solve)."""
        if _same(self._to, ref.radius_m, ref.beta_ref_rad):
            return self._to
        return self._model(ref)

    def _model(self, ref: Reference) -> FeedForwardPoint | str:
        self.solves += 1
        try:
            delta, omega = self._fn(ref.radius_m, ref.beta_ref_rad)
        except ValueError as exc:
            return f"the nominal model has no steady drift at radius {ref.radius_m} m, beta {ref.beta_ref_rad} rad " \
                   f"({exc})"
        if not (math.isfinite(delta) and math.isfinite(omega)):
            return f"the feed-forward at radius {ref.radius_m} m, beta {ref.beta_ref_rad} rad is not finite " \
                   f"({delta!r} rad, {omega!r} rad/s)"
        return FeedForwardPoint(ref.radius_m, ref.beta_ref_rad, float(delta), float(omega))

    def retarget(self, active: Reference, target: FeedForwardPoint) -> None:
        """Move towards ``target`` from the feed-forward at ``active`` (the planner's active reference now)."""
        if _same(target, active.radius_m, active.beta_ref_rad):
            self._from = target
        else:
            delta, omega = self.at(active)
            self._from = FeedForwardPoint(active.radius_m, active.beta_ref_rad, delta, omega)
        self._to = target

    def at(self, active: Reference) -> tuple[float, float]:
        """``(delta_ff_rad, omega_ff_rad_s)`` at the active reference: the point reached by its progress from the
        last retarget's start to its target (the mean progress of radius and sideslip when both move)."""
        a, b = self._from, self._to
        shares = [min(max((now - start) / (end - start), 0.0), 1.0)
                  for now, start, end in ((active.radius_m, a.radius_m, b.radius_m),
                                          (active.beta_ref_rad, a.beta_ref_rad, b.beta_ref_rad))
                  if abs(end - start) > _SAME]
        s = sum(shares) / len(shares) if shares else 1.0
        return (a.delta_ff_rad + s * (b.delta_ff_rad - a.delta_ff_rad),
                a.omega_ff_rad_s + s * (b.omega_ff_rad_s - a.omega_ff_rad_s))


def _same(point: FeedForwardPoint, radius_m: float, beta_ref_rad: float) -> bool:
    return abs(point.radius_m - radius_m) <= _SAME and abs(point.beta_ref_rad - beta_ref_rad) <= _SAME
