"""Drift initiation from rest: provoke the slide, catch it on the sideslip loop, hand over to the closed loop.

The car starts at rest, about ``r0`` from the centre, heading along the tangent of the circle in its sense. Phases
(times and rates in :class:`EntryParams`; all in the anticlockwise frame, mirrored by the controller):

1. ``roll``: wheel speed ramps up with the steering centred until the car rolls at ``roll_speed_m_s`` (on the
   tangent). A short roll keeps the slide close to the start: the longer the roll, the further the car travels
   before it turns (figures in docs/control.md).
2. ``kick``: the wheel-speed command steps to ``kick_wheel_rad_s`` (the wheels spin at several times the ground
   speed: the friction circle is used up longitudinally, the tyres lose their lateral grip) while the steering
   follows the sideslip loop, which starts at full lock into the turn because the sideslip error is large.
   The front tyre's force, pointing into the turn, yaws the car round.
3. ``catch``: once beta is within ``catch_beta_rad`` of its reference, the wheel command moves to ``omega_ff`` and
   the sideslip loop keeps beta at the reference (its derivative term damps the over-rotation).
4. hand-over: when |beta error| < ``handover_beta_rad`` has held for ``handover_hold_s`` (long enough for the
   radius fit's window to hold only sliding positions) and the estimate says ``radius_ready`` with a radius within
   ``handover_radius_span_m`` of r0, the entry is done. The controller then presets its loops' integrals to the
   entry's last command (bumpless) and starts the planner from the fitted circle.

``timeout_s`` without a hand-over fails the entry (a controlled stop follows, then ``armed``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from driftd.control.pid import Pid, PidParams
from hal.params import param


@dataclass(frozen=True, slots=True)
class EntryParams:
    roll_speed_m_s: float = param(0.0, ge=0.0, le=5.0, doc="speed reached on the tangent before the kick")
    roll_wheel_rad_s: float = param(20.0, ge=0.0, le=1000.0, doc="wheel-speed command while rolling")
    roll_timeout_s: float = param(2.0, gt=0.0, le=30.0, doc="kick anyway after rolling this long")
    kick_wheel_rad_s: float = param(178.4, gt=0.0, le=1000.0, doc="wheel-speed command of the kick")
    wheel_slew_rad_s2: float = param(2000.0, gt=0.0, le=1e5, doc="wheel-speed command slew during the entry")
    catch_beta_rad: float = param(0.3, gt=0.0, le=3.0, doc="kick ends when |beta error| is below this")
    handover_beta_rad: float = param(0.15, gt=0.0, le=3.0, doc="hand-over needs |beta error| below this ...")
    handover_hold_s: float = param(1.5, ge=0.0, le=30.0, doc="... for this long ...")
    handover_radius_span_m: float = param(0.6, gt=0.0, le=10.0, doc="... and |fitted radius - r0| below this")
    timeout_s: float = param(12.0, gt=0.0, le=120.0, doc="no hand-over by then: the entry failed")
    steer_kp: float = param(2.0, doc="entry sideslip loop: proportional gain, rad/rad")
    steer_ki: float = param(0.5, doc="entry sideslip loop: integral gain, rad/(rad s)")
    steer_kd: float = param(0.6, doc="entry sideslip loop: derivative gain, rad/(rad/s) (damps over-rotation)")
    steer_tau_s: float = param(0.03, ge=0.0, le=1.0, doc="entry sideslip loop: derivative filter")
    beta_min_speed_m_s: float = param(
        0.5, ge=0.0, le=5.0,
        doc="below this estimated speed the sideslip estimate is not used: beta is taken as 0 (the car accelerates "
            "along its heading), so the kick steers into the turn and cannot end on the noise of a near-zero "
            "velocity's direction")


@dataclass(frozen=True, slots=True)
class EntryStep:
    """One entry tick: commands in the anticlockwise frame, the phase, and ``status``: ``running``, ``done`` or
    ``failed`` (with ``detail``)."""

    steering_rad: float
    wheel_speed_rad_s: float
    phase: str
    status: str
    detail: str = ""


class EntryManeuver:
    """The entry state machine. ``start`` when the supervisor enters ``entry``; ``step`` every tick."""

    def __init__(self, params: EntryParams, steering_lock_rad: float, steer_slew_rad_s: float,
                 wheel_max_rad_s: float) -> None:
        self.params = params
        self.lock = steering_lock_rad
        self._steer = Pid(PidParams(kp=params.steer_kp, ki=params.steer_ki, kd=params.steer_kd,
                                    derivative_tau_s=params.steer_tau_s, out_min=-steering_lock_rad,
                                    out_max=steering_lock_rad, slew_per_s=steer_slew_rad_s))
        self.wheel_max = wheel_max_rad_s
        self.start(0)

    def start(self, now_ns: int) -> None:
        self.phase = "roll"
        self._t0_ns = now_ns
        self._phase_ns = now_ns
        self._hold_ns: int | None = None
        self._wheel = 0.0
        self._steer.reset()

    @property
    def steering_loop(self) -> Pid:
        """The entry's sideslip loop (its terms and last error, for the hand-over to the drift loop)."""
        return self._steer

    @property
    def wheel_command(self) -> float:
        return self._wheel

    def step(self, now_ns: int, dt_s: float, speed_m_s: float, e_beta_rad: float, delta_ff_rad: float,
             omega_ff_rad_s: float, radius_ready: bool, radius_m: float, r0_m: float,
             beta_ref_rad: float = -1.4) -> EntryStep:
        """Advance by ``dt_s``. ``e_beta_rad`` = beta - beta_ref in the anticlockwise frame (large and positive at
        rest); below ``beta_min_speed_m_s`` it is replaced by ``-beta_ref_rad`` (beta 0, see :meth:`trusted_e_beta`)."""
        p = self.params
        e_beta_rad = self.trusted_e_beta(e_beta_rad, speed_m_s, beta_ref_rad)
        t_s = (now_ns - self._t0_ns) / 1e9
        if t_s > p.timeout_s:
            return EntryStep(0.0, self._wheel, self.phase, "failed",
                             f"no hand-over within {p.timeout_s} s (phase {self.phase}, beta error {e_beta_rad:.2f})")
        if self.phase == "roll":
            steer = 0.0
            target = p.roll_wheel_rad_s
            if speed_m_s >= p.roll_speed_m_s or (now_ns - self._phase_ns) / 1e9 > p.roll_timeout_s:
                self._enter("kick", now_ns)
        if self.phase != "roll":
            steer = self._steer.update(e_beta_rad, dt_s, feedforward=delta_ff_rad)
            if self.phase == "kick":
                target = p.kick_wheel_rad_s
                if abs(e_beta_rad) < p.catch_beta_rad:
                    self._enter("catch", now_ns)
            if self.phase == "catch":
                target = omega_ff_rad_s
        step = p.wheel_slew_rad_s2 * dt_s
        target = min(max(target, 0.0), self.wheel_max)
        self._wheel = min(max(target, self._wheel - step), self._wheel + step)
        if self.phase == "catch":
            if abs(e_beta_rad) < p.handover_beta_rad:
                if self._hold_ns is None:
                    self._hold_ns = now_ns
            else:
                self._hold_ns = None
            held = self._hold_ns is not None and (now_ns - self._hold_ns) / 1e9 >= p.handover_hold_s
            if held and radius_ready and math.isfinite(radius_m) and abs(radius_m - r0_m) < p.handover_radius_span_m:
                return EntryStep(steer, self._wheel, self.phase, "done",
                                 f"beta error {e_beta_rad:.3f} rad, radius {radius_m:.2f} m after {t_s:.2f} s")
        return EntryStep(steer, self._wheel, self.phase, "running")

    def trusted_e_beta(self, e_beta_rad: float, speed_m_s: float, beta_ref_rad: float) -> float:
        """The sideslip error the entry acts on: the estimate's, or ``-beta_ref`` (beta = 0) while the car is slower
        than ``beta_min_speed_m_s`` (or the speed is not finite). On the onboard estimate at rest the velocity's
        direction is noise, so beta is anything in (-pi, pi]: measured, the kick then started at full lock the
        wrong way, or skipped straight to ``catch``."""
        if not speed_m_s >= self.params.beta_min_speed_m_s:
            return -beta_ref_rad
        return e_beta_rad

    def _enter(self, phase: str, now_ns: int) -> None:
        self.phase = phase
        self._phase_ns = now_ns
