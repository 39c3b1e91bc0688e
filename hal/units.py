"""Units and angles: the one place for the time-unit factors and the angle wrap every module uses.

Times are integer nanoseconds (``t_ns``) on one clock (hal/clock.py); angles are radians.
"""

from __future__ import annotations

import math

NS_PER_S = 1_000_000_000
NS_PER_MS = 1_000_000
NS_PER_US = 1_000
TAU = 2.0 * math.pi


def wrap_angle(angle_rad: float) -> float:
    """``angle_rad`` wrapped to (-pi, pi] (``math.remainder``: exact, no rounding of ``angle + pi``)."""
    a = math.remainder(angle_rad, TAU)
    return a + TAU if a <= -math.pi else a
