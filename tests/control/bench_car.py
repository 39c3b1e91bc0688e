"""Synthetic estimates and a tick-by-tick driver for the mode and failsafe tests (pure data, virtual time)."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

from driftd.control.controller import ControllerParams, ControlOutput, DriftController
from driftd.control.feedforward import FeedForwardFn
from driftd.control.modes import Mode
from driftd.estimation.estimate import Estimate

T0_NS = 1_000_000_000
PERIOD_NS = 10_000_000


def drifting(t_ns: int, phase_rad: float = 0.0, **over: Any) -> Estimate:
    """The car in the reference drift (unit circle about the origin, anticlockwise, beta -1.4, 1.38 m/s)."""
    v, beta = 1.38, -1.4
    theta = phase_rad + math.pi / 2
    est = Estimate(t_ns=t_ns, x_m=math.cos(phase_rad), y_m=math.sin(phase_rad), vx_m_s=v * math.cos(theta),
                   vy_m_s=v * math.sin(theta), speed_m_s=v, theta_rad=theta, psi_rad=theta - beta,
                   yaw_rate_rad_s=v, beta_rad=beta, beta_var_rad2=1e-4, pos_var_m2=1e-4, radius_m=1.0,
                   circle_x0_m=0.0, circle_y0_m=0.0, radius_ready=True, last_fix_ns=t_ns, valid=True)
    return replace(est, **over)


def at_rest(t_ns: int, **over: Any) -> Estimate:
    """The car at rest on the circle, heading along the anticlockwise tangent."""
    est = Estimate(t_ns=t_ns, x_m=1.0, y_m=0.0, vx_m_s=0.0, vy_m_s=0.0, speed_m_s=0.0, theta_rad=0.0,
                   psi_rad=math.pi / 2, yaw_rate_rad_s=0.0, beta_rad=0.0, beta_var_rad2=1e-4, pos_var_m2=1e-4,
                   last_fix_ns=t_ns, valid=True)
    return replace(est, **over)


class Bench:
    """A controller and a virtual clock; each ``tick`` is one control period later."""

    def __init__(self, params: ControllerParams | None = None, feedforward: FeedForwardFn | None = None) -> None:
        self.ctl = DriftController(params, feedforward)
        self.now_ns = T0_NS
        self.events: list = []

    def tick(self, est: Estimate | None = None, kind: str = "drifting", **kw: Any) -> ControlOutput:
        """Tick once at the next period with ``est`` (default: a fresh estimate of ``kind``)."""
        self.now_ns += PERIOD_NS
        if est is None:
            est = (drifting if kind == "drifting" else at_rest)(self.now_ns)
        out = self.ctl.tick(est, self.now_ns, **kw)
        self.events.extend(out.events)
        return out

    def cmd(self, verb: str, **args: Any):
        return self.ctl.command(verb, self.now_ns, args or None)

    @property
    def mode(self) -> Mode:
        return self.ctl.mode


def drive_to(mode: Mode, params: ControllerParams | None = None) -> Bench:
    """A bench whose controller reached ``mode`` through legitimate commands and ticks."""
    b = Bench(params)
    if mode == Mode.DISARMED:
        b.tick(kind="rest")
    elif mode == Mode.ARMED:
        b.tick(kind="rest")
        assert b.cmd("arm").ok
        b.tick(kind="rest")
    elif mode == Mode.ENTRY:
        b.tick(kind="rest")
        assert b.cmd("arm").ok and b.cmd("start").ok
        b.tick(kind="rest")
    elif mode in (Mode.DRIFT, Mode.STOPPING, Mode.FAULT):
        b.tick()
        assert b.cmd("arm").ok and b.cmd("start").ok
        b.tick()
        if mode == Mode.STOPPING:
            assert b.cmd("stop").ok
            b.tick()
        if mode == Mode.FAULT:
            for _ in range(10):
                b.tick(actuator_ok=False)
    elif mode == Mode.ESTOP:
        b.tick(kind="rest")
        assert b.cmd("estop").ok
        b.tick(kind="rest")
    assert b.mode == mode, (b.mode, mode)
    return b
