"""Body-to-ground rotation in the paper's frames (docs/frames.md); the angle wrap is hal.units.wrap_angle.

Ground: X east, Y north. Body: X right, Y forward. Heading ``psi`` is the body-forward direction counter-clockwise
from ground X, so a body vector (b_right, b_fwd) is ``b_fwd (cos psi, sin psi) + b_right (sin psi, -cos psi)`` in
ground coordinates. Everything here is scalar ``math`` (no numpy): these run several times per EKF update and
numpy's per-call overhead on scalars is ten times that of ``math``.
"""

from __future__ import annotations

import math


def body_to_ground(b_right_m: float, b_fwd_m: float, psi_rad: float) -> tuple[float, float]:
    """A body vector (right, forward) expressed in ground axes (east, north) for heading ``psi_rad``."""
    c = math.cos(psi_rad)
    s = math.sin(psi_rad)
    return b_fwd_m * c + b_right_m * s, b_fwd_m * s - b_right_m * c


def body_to_ground_dpsi(b_right_m: float, b_fwd_m: float, psi_rad: float) -> tuple[float, float]:
    """Derivative of :func:`body_to_ground` with respect to ``psi_rad`` (the lever arm's sweep direction)."""
    c = math.cos(psi_rad)
    s = math.sin(psi_rad)
    return -b_fwd_m * s + b_right_m * c, b_fwd_m * c + b_right_m * s


def ground_to_body(g_east_m: float, g_north_m: float, psi_rad: float) -> tuple[float, float]:
    """A ground vector expressed in body axes: (right, forward)."""
    c = math.cos(psi_rad)
    s = math.sin(psi_rad)
    return g_east_m * s - g_north_m * c, g_east_m * c + g_north_m * s
