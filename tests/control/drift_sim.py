"""Closed-loop harness for the control tests: the vehicle model (hal.vehicle.model) as truth, an Estimate built from
it (radius from a local Kasa fit over a sliding window), the DriftController in the loop.

Kept here (not in hal/sim) because it bypasses the estimator on purpose: it tests the controller on truth.
"""

from __future__ import annotations

import itertools
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from driftd.control.controller import ControllerParams, ControlOutput, DriftController
from driftd.control.feedforward import FeedForwardFn
from driftd.control.statefeedback import GainsFn, model_gains
from driftd.estimation.circle import kasa_solve
from driftd.estimation.estimate import Estimate
from hal.units import NS_PER_S
from hal.vehicle.model import VehicleParams, VehicleState, beta_rad, ground_velocity, step


class SlidingKasa:
    """Kasa circle fit over the last ``n`` positions, with running sums (O(1) per sample).

    Keeps the normal-equation sums of :func:`driftd.estimation.circle.kasa_solve` and solves them there.
    Coordinates are taken relative to a fixed origin near the data so the sums stay well conditioned."""

    def __init__(self, n: int, origin: tuple[float, float] = (0.0, 0.0)) -> None:
        self.n = n
        self.ox, self.oy = origin
        self.buf: deque[tuple[float, float]] = deque()
        self.s = [0.0] * 9  # x, y, xx, yy, xy, xz, yz, z, count

    def _acc(self, x: float, y: float, sign: float) -> None:
        z = x * x + y * y
        s = self.s
        for i, v in enumerate((x, y, x * x, y * y, x * y, x * z, y * z, z, 1.0)):
            s[i] += sign * v

    def add(self, x: float, y: float) -> None:
        x, y = x - self.ox, y - self.oy
        self.buf.append((x, y))
        self._acc(x, y, 1.0)
        if len(self.buf) > self.n:
            self._acc(*self.buf.popleft(), -1.0)

    def fit(self) -> tuple[float, float, float] | None:
        """(centre x, centre y, radius) in metres, None until the window is full or when the fit fails."""
        if len(self.buf) < self.n:
            return None
        sx, sy, sxx, syy, sxy, sxz, syz, sz, n = self.s
        # The sums in kasa_solve's terms: rows A_t = (2x, 2y, 1), b_t = z = x^2 + y^2.
        ata = ((4 * sxx, 4 * sxy, 2 * sx), (4 * sxy, 4 * syy, 2 * sy), (2 * sx, 2 * sy, n))
        fit = kasa_solve(np.array(ata), np.array((2 * sxz, 2 * syz, sz)), round(n))
        if not fit.ok:
            return None
        return fit.x0_m + self.ox, fit.y0_m + self.oy, fit.r_m


def truth_estimate(state: VehicleState, t_ns: int, kasa: SlidingKasa) -> Estimate:
    vx, vy = ground_velocity(state)
    speed = math.hypot(vx, vy)
    fit = kasa.fit()
    return Estimate(
        t_ns=t_ns, x_m=state.x_m, y_m=state.y_m, vx_m_s=vx, vy_m_s=vy, speed_m_s=speed,
        theta_rad=math.atan2(vy, vx), psi_rad=state.psi_rad, yaw_rate_rad_s=state.yaw_rate_rad_s,
        beta_rad=beta_rad(state), beta_var_rad2=0.0, pos_var_m2=0.0,
        radius_m=fit[2] if fit else math.nan, circle_x0_m=fit[0] if fit else math.nan,
        circle_y0_m=fit[1] if fit else math.nan, radius_ready=fit is not None, last_fix_ns=t_ns, valid=True)


@dataclass
class Trace:
    t_s: list[float] = field(default_factory=list)
    x_m: list[float] = field(default_factory=list)
    y_m: list[float] = field(default_factory=list)
    beta_rad: list[float] = field(default_factory=list)
    outputs: list[ControlOutput] = field(default_factory=list)


class ClosedLoop:
    """Physics at ``physics_hz`` (RK4) of ``vehicle`` (the true car), controller at ``control_hz``, commands held
    between ticks. ``feedforward`` / ``gains``: the controller's model (default: the configured constants, no state
    feedback under the pid law, the nominal model's gains under state_feedback). ``grip``: the floor's grip factor at
    the CG's (x, y) (default: 1 everywhere)."""

    def __init__(self, state: VehicleState, params: ControllerParams | None = None,
                 vehicle: VehicleParams | None = None, control_hz: int = 100, physics_hz: int = 200,
                 window_s: float = 1.5, t0_ns: int = NS_PER_S, feedforward: FeedForwardFn | None = None,
                 gains: GainsFn | None = None, grip: Callable[[float, float], float] | None = None) -> None:
        self.state = state
        self.vehicle = vehicle or VehicleParams()
        if gains is None and params is not None and params.law == "state_feedback":
            gains = model_gains(VehicleParams(), params.state_feedback, params.nominal_period_s)
        self.ctl = DriftController(params, feedforward, gains)
        self.grip = grip
        self.control_hz, self.substeps = control_hz, physics_hz // control_hz
        self.dt_s = 1.0 / physics_hz
        self.kasa = SlidingKasa(round(window_s * control_hz), origin=(state.x_m, state.y_m))
        self.now_ns = t0_ns
        self.t0_ns = t0_ns
        self.command = None
        self.trace = Trace()

    def estimate(self) -> Estimate:
        return truth_estimate(self.state, self.now_ns, self.kasa)

    def run(self, duration_s: float, on_tick=None, keep_outputs: bool = False) -> Trace:
        period_ns = NS_PER_S // self.control_hz
        for _ in range(round(duration_s * self.control_hz)):
            s = self.state
            self.kasa.add(s.x_m, s.y_m)
            est = self.estimate()
            if on_tick is not None:
                on_tick(self, est)
            out = self.ctl.tick(est, self.now_ns)
            self.command = out.command
            tr = self.trace
            tr.t_s.append((self.now_ns - self.t0_ns) / NS_PER_S)
            tr.x_m.append(s.x_m)
            tr.y_m.append(s.y_m)
            tr.beta_rad.append(est.beta_rad)
            if keep_outputs:
                tr.outputs.append(out)
            c = out.command
            for _ in range(self.substeps):
                g = 1.0 if self.grip is None else self.grip(self.state.x_m, self.state.y_m)
                self.state = step(self.state, c.steering_rad, c.wheel_speed_rad_s, self.dt_s, self.vehicle,
                                  brake=c.brake, grip_scale=g)
            self.now_ns += period_ns
        return self.trace


def prefill_circle(loop: ClosedLoop, centre_xy: tuple[float, float], radius_m: float, speed_m_s: float,
                   direction: int = 1) -> None:
    """Fill the radius fit's window with the last window of positions of a car that has been drifting on this
    circle (``direction`` +1 anticlockwise) and is now where ``loop.state`` is (runs that start at the
    equilibrium)."""
    cx, cy = centre_xy
    phase0 = math.atan2(loop.state.y_m - cy, loop.state.x_m - cx)
    w = direction * speed_m_s / radius_m
    for k in range(loop.kasa.n, 0, -1):
        ph = phase0 - w * k / loop.control_hz
        loop.kasa.add(cx + radius_m * math.cos(ph), cy + radius_m * math.sin(ph))


def engage(loop: ClosedLoop) -> None:
    """One tick at rest-of-the-world, then arm and start: on a drifting car, start goes straight to drift."""
    ctl = loop.ctl
    ctl.tick(loop.estimate(), loop.now_ns)
    for verb in ("arm", "start"):
        res = ctl.command(verb, loop.now_ns)
        assert res.ok, (verb, res)


def laps(x: list[float], y: list[float], centre_xy: tuple[float, float] = (0.0, 0.0)) -> float:
    """Signed number of turns about ``centre_xy`` (anticlockwise positive)."""
    cx, cy = centre_xy
    ang = [math.atan2(b - cy, a - cx) for a, b in zip(x, y, strict=True)]
    total = 0.0
    for a0, a1 in itertools.pairwise(ang):
        total += (a1 - a0 + math.pi) % (2.0 * math.pi) - math.pi
    return total / (2.0 * math.pi)
