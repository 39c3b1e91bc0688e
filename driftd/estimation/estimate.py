"""The estimator's output: what the controller and telemetry read."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class Estimate:
    """The car's state at ``t_ns`` (predicted to "now" by the output predictor), ground frame, car centre.

    ``beta_rad`` = wrap_angle(theta - psi) with its variance. ``radius_m`` and the fitted circle centre come from the
    resilient radius estimator over the trajectory memory; ``radius_ready`` is False until that memory is full
    (the radius loop must not act before). ``last_fix_ns`` is the time of the newest position measurement fused
    (ZED or anchor): the supervisor's "all position sources lost" check reads it. ``valid`` is False before the
    filter is initialised or when anything in it is not finite.

    A model's ``outputs`` (:class:`~driftd.estimation.models.EkfModel`) is one of these with the radius fields unset;
    the core's output predictor fills them (``dataclasses.replace``).
    """

    t_ns: int
    x_m: float
    y_m: float
    vx_m_s: float
    vy_m_s: float
    speed_m_s: float
    theta_rad: float
    psi_rad: float
    yaw_rate_rad_s: float
    beta_rad: float
    beta_var_rad2: float
    pos_var_m2: float
    radius_m: float = math.nan
    circle_x0_m: float = math.nan
    circle_y0_m: float = math.nan
    radius_ready: bool = False
    last_fix_ns: int = 0
    valid: bool = True
