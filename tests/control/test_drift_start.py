"""A start on a car already in the drift (``start`` while drifting goes straight to the drift mode): the controller
holds the feed-forward until the estimate's sideslip is known (``controller.drift_start_beta_std_rad``), at most
``drift_start_hold_max_s``, then closes the loops from there. The filter's first velocities are guesses; acting on
them kicked the nominal simulated car to the wheel-speed limit and its integrals carried that for ~20 s."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import replace

import pytest
from drift_sim import ClosedLoop, engage, prefill_circle

from driftd.config import load
from driftd.control.controller import ControllerParams
from driftd.control.feedforward import equilibrium_feedforward
from driftd.control.modes import Mode
from driftd.control.statefeedback import model_gains
from hal.units import NS_PER_S
from hal.vehicle.equilibrium import equilibrium_state, solve_equilibrium
from hal.vehicle.model import VehicleParams

ONBOARD: ControllerParams = load().component("controller")
NOMINAL = VehicleParams()
UNSETTLED_S = 0.3  # how long the test's estimate is a poor guess
TRUE_CAR = replace(NOMINAL, tyre_d=0.19)  # a floor 5 % slipperier than the model's: the loops have work to do


class FreshFilter(ClosedLoop):
    """The truth as the estimate, except that for ``UNSETTLED_S`` after the start (or always, with ``forever``) it
    is a fresh filter's: sideslip standard deviation 0.1 rad and the velocity 0.1 rad off in direction."""

    def __init__(self, *args, forever: bool = False, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.forever = forever
        self.started_ns: int | None = None

    def estimate(self):
        est = super().estimate()
        if self.started_ns is None or (not self.forever and self.now_ns - self.started_ns >= UNSETTLED_S * NS_PER_S):
            return est
        c, s = math.cos(0.1), math.sin(0.1)
        vx, vy = c * est.vx_m_s - s * est.vy_m_s, s * est.vx_m_s + c * est.vy_m_s
        return dataclasses.replace(est, vx_m_s=vx, vy_m_s=vy, theta_rad=math.atan2(vy, vx),
                                   beta_rad=est.beta_rad + 0.1, beta_var_rad2=0.1**2)


@pytest.fixture(scope="module")
def eq():
    return solve_equilibrium(NOMINAL, radius_m=1.0, beta_rad=-1.4)


def _start(eq, forever: bool = False, **overrides) -> FreshFilter:
    params = replace(ONBOARD, delta_ff_rad=eq.delta_ff_rad, omega_ff_rad_s=eq.omega_ff_rad_s, **overrides)
    loop = FreshFilter(equilibrium_state(eq), params, feedforward=equilibrium_feedforward(NOMINAL),
                       gains=model_gains(NOMINAL, params.state_feedback, params.nominal_period_s), forever=forever,
                       vehicle=TRUE_CAR)
    prefill_circle(loop, (0.0, 0.0), 1.0, eq.speed_m_s)
    engage(loop)
    loop.started_ns = loop.now_ns
    return loop


def _commands(loop: FreshFilter, seconds: float) -> list[tuple[float, float, float]]:
    tr = loop.run(seconds, keep_outputs=True)
    return [(t, o.command.steering_rad, o.command.wheel_speed_rad_s) for t, o in zip(tr.t_s, tr.outputs,
                                                                                     strict=True)]


def test_the_feed_forward_is_held_until_the_sideslip_is_known_then_the_loops_close(eq) -> None:
    loop = _start(eq)
    cmds = _commands(loop, 1.0)
    t0 = cmds[0][0]
    held = [c for c in cmds if c[0] - t0 < UNSETTLED_S - 0.015]
    closed = [c for c in cmds if c[0] - t0 > UNSETTLED_S + 0.1]
    assert held and all(s == pytest.approx(eq.delta_ff_rad, abs=1e-12) and w == pytest.approx(eq.omega_ff_rad_s)
                        for _, s, w in held)
    assert any(abs(s - eq.delta_ff_rad) > 1e-4 for _, s, _ in closed)  # the loops act once it is known
    assert loop.ctl.mode == Mode.DRIFT
    # nothing of the guess went into the loops: no kick once they close (without the hold: the steering lock)
    assert max(abs(s - eq.delta_ff_rad) for _, s, _ in cmds) < 0.1


def test_without_the_hold_the_guess_kicks_the_commands(eq) -> None:
    loop = _start(eq, drift_start_beta_std_rad=0.0)
    cmds = _commands(loop, 1.0)
    assert max(abs(s - eq.delta_ff_rad) for _, s, _ in cmds) > 0.3


def test_the_hold_ends_after_its_longest_time_whatever_the_variance(eq) -> None:
    loop = _start(eq, forever=True, drift_start_hold_max_s=0.5)
    cmds = _commands(loop, 1.0)
    t0 = cmds[0][0]
    assert all(s == pytest.approx(eq.delta_ff_rad, abs=1e-12) for t, s, _ in cmds if t - t0 < 0.49)
    assert any(abs(s - eq.delta_ff_rad) > 1e-4 for t, s, _ in cmds if t - t0 > 0.55)
