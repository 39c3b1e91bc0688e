"""The paper's resilient sideslip estimator (sec. 3.4 (1)).

Given the filter's velocity (vx, vy) and heading psi at t_k, the raw velocity angle theta_k = atan2(vy, vx) is
accepted when it moved by less than ``h * dt`` from the previous *raw* angle (the paper's inequality compares the two
raw estimates, so an isolated outlier costs two predicted steps and the estimator recovers by itself); otherwise the
angle is predicted with the circular drift dynamic theta_k = theta_{k-1} + (v / r) dt from the last output.
beta = wrap_angle(theta - psi). Every angle difference is
wrapped, so the +-pi seam of atan2 never looks like a jump.

``h`` (rad/s) must exceed the steady velocity-direction rate v/r (1.38 rad/s at the paper's operating point):
the test compares the raw change, not the change relative to the prediction.
"""

from __future__ import annotations

import math

from hal.units import wrap_angle


class ResilientSideslip:
    """State: the last accepted-or-predicted velocity angle and its time. Pure, synchronous; not thread-safe."""

    def __init__(self, h_rad_s: float = 5.0, min_speed_m_s: float = 0.2) -> None:
        if not (math.isfinite(h_rad_s) and h_rad_s > 0.0):
            raise ValueError(f"h_rad_s must be a positive rate in rad/s, got {h_rad_s!r}")
        self.h_rad_s = float(h_rad_s)
        self.min_speed_m_s = float(min_speed_m_s)
        self.theta_rad = math.nan
        self.beta_rad = math.nan
        self._raw_rad = math.nan
        self._t_ns: int | None = None
        self.accepted = 0
        self.predicted = 0

    def reset(self) -> None:
        self._raw_rad = math.nan
        self.theta_rad = math.nan
        self.beta_rad = math.nan
        self._t_ns = None

    def update(self, t_ns: int, vx_m_s: float, vy_m_s: float, psi_rad: float, turn_rate_rad_s: float) -> float:
        """beta at ``t_ns`` (rad). ``turn_rate_rad_s`` is the signed v/r of the circle (counter-clockwise
        positive), used only when the raw velocity angle is rejected. Below ``min_speed_m_s`` the velocity angle
        is meaningless: it is predicted, never accepted (but the first sample is always taken)."""
        theta_new = math.atan2(vy_m_s, vx_m_s)
        speed = math.hypot(vx_m_s, vy_m_s)
        if self._t_ns is None or not math.isfinite(self.theta_rad):
            self.theta_rad = theta_new
            self.accepted += 1
        else:
            dt = max(0.0, (t_ns - self._t_ns) * 1e-9)
            if speed >= self.min_speed_m_s and abs(wrap_angle(theta_new - self._raw_rad)) < self.h_rad_s * dt:
                self.theta_rad = theta_new
                self.accepted += 1
            else:
                self.theta_rad = wrap_angle(self.theta_rad + turn_rate_rad_s * dt)
                self.predicted += 1
        self._raw_rad = theta_new
        self._t_ns = t_ns
        self.beta_rad = wrap_angle(self.theta_rad - psi_rad)
        return self.beta_rad
