"""The drift controller: one pure, synchronous ``tick`` per control period (paper sec. 2.2, docs/control.md).

    delta = delta_ff + PID_s(beta - beta_ref)         steering, rad (positive left)
    omega = omega_ff + PID_c(r - r_ref)               wheel speed, rad/s; the radius gains are NEGATIVE:
                                                      more wheel speed at a held sideslip widens the circle
                                                      (docs/vehicle-model.md: dR/domega ~ +0.014 m per rad/s)

``delta_ff, omega_ff`` are the nominal model's steady drift at the active reference (:class:`FeedForward`: solved
when a reference is accepted, never on the tick). The car is not the model: the loops' integrals learn the
difference (the steering one slowly, on the noisy sideslip estimate, and only near the reference:
``integral_band``), so the drift holds its sideslip on a car with other tyres, mass or trim (docs/control.md,
"Adaptation").

With ``law = "state_feedback"`` the loops' feed-forward also carries the LQR damping of
:mod:`driftd.control.statefeedback` (both commands on the state's deviation from its running mean) and the
steering follows the radius loop's integral by the model's slope (docs/control.md, "State feedback").

``r`` is the estimate's fitted trajectory radius; the radius loop holds (integral frozen, omega = omega_ff + I)
until the estimate says ``radius_ready``. ``r_ref`` and ``phi`` come from :class:`CirclePlanner`. Clockwise circles are
mirrored: the loops work on ``sign * beta`` and the steering is multiplied by ``sign``.

:meth:`DriftController.tick` takes the newest :class:`Estimate` (or None), the host time, the runtime's count of
consecutive missed deadlines and the actuator link flag; it returns a :class:`ControlOutput` whose ``command`` is what
goes to the actuator. Nothing reaches the actuator unless the mode drives the car (entry, drift, stopping) and the
estimate is fresh (``Supervisor``); otherwise the command is neutral, or the brake when a latched mode says so.
No I/O, no numpy, no clock: ``math`` on floats, tens of microseconds per tick.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from typing import Any

from driftd.control.entry import EntryManeuver, EntryParams
from driftd.control.feedforward import FeedForward, FeedForwardFn, constant_feedforward
from driftd.control.lap_learning import LapLearner, LapLearningParams
from driftd.control.modes import MOVING, CommandResult, Mode, ModeEvent
from driftd.control.pid import Pid, PidParams
from driftd.control.planner import CirclePlanner, Plan, PlannerParams, Reference
from driftd.control.statefeedback import GainsFn, StateFeedback, StateFeedbackParams
from driftd.control.supervisor import Observation, Supervisor, SupervisorParams
from driftd.estimation.estimate import Estimate
from hal.params import param
from hal.samples import ActuatorCommand
from hal.units import NS_PER_S, wrap_angle

STEERING_DEFAULT = PidParams(kp=2.0, ki=0.5, kd=0.4, derivative_tau_s=0.03, out_min=-0.46, out_max=0.46,
                             slew_per_s=8.0, integral_min=-0.3, integral_max=0.3)
RADIUS_DEFAULT = PidParams(kp=-500.0, ki=-100.0, kd=0.0, derivative_tau_s=0.1, out_min=0.0, out_max=350.0,
                           slew_per_s=2000.0, integral_min=-80.0, integral_max=80.0)

LAWS = ("pid", "state_feedback")
_ESTIMATE_FIELDS = ("x_m", "y_m", "vx_m_s", "vy_m_s", "speed_m_s", "theta_rad", "psi_rad", "yaw_rate_rad_s",
                    "beta_rad")


@dataclass(frozen=True, slots=True)
class ControllerParams:
    delta_ff_rad: float = param(0.0895, ge=-1.0, le=1.0, doc="feed-forward steering of a controller built without "
                                "a model (anticlockwise sense); the daemon solves it from [vehicle] "
                                "for every reference (hal.vehicle.equilibrium.solve_equilibrium)")
    omega_ff_rad_s: float = param(178.4, ge=0.0, le=2000.0, doc="feed-forward wheel speed of a controller built "
                                  "without a model; the daemon solves it like delta_ff_rad")
    nominal_period_s: float = param(0.01, gt=0.0, le=0.1, doc="control period, used for the first tick's dt")
    drift_start_beta_std_rad: float = param(0.03, ge=0.0, le=1.0, doc="a start on a car already in the drift (not "
                                            "from an entry) holds the feed-forward until the estimate's sideslip "
                                            "standard deviation is below this, then closes the loops from it (the "
                                            "filter's first velocities are guesses: acting on them kicked the "
                                            "nominal car to the wheel-speed limit); 0: close them at once")
    drift_start_hold_max_s: float = param(1.0, ge=0.0, le=10.0, doc="longest such hold: the loops close then "
                                          "whatever the estimate's variance")
    law: str = param("pid", choices=LAWS, doc="the drift mode's law: pid (the paper's two loops, [controller.steering] "
                     "and [controller.radius]) or state_feedback (an LQR with integrals on the nominal model, "
                     "[controller.state_feedback]; the loops' output limits still apply)")
    planner: PlannerParams = field(default_factory=PlannerParams)
    steering: PidParams = STEERING_DEFAULT
    radius: PidParams = RADIUS_DEFAULT
    supervisor: SupervisorParams = field(default_factory=SupervisorParams)
    entry: EntryParams = field(default_factory=EntryParams)
    state_feedback: StateFeedbackParams = field(default_factory=StateFeedbackParams)
    lap_learning: LapLearningParams = field(default_factory=LapLearningParams)


@dataclass(frozen=True, slots=True)
class ControlDiagnostics:
    """Per-tick figures for telemetry. Angles in the anticlockwise frame; NaN when not computed this tick."""

    e_beta_rad: float = math.nan
    e_r_m: float = math.nan
    r_ref_m: float = math.nan
    phi_rad: float = math.nan
    distance_m: float = math.nan
    beta_ref_rad: float = math.nan
    radius_m: float = math.nan
    centre_x_m: float = math.nan
    centre_y_m: float = math.nan
    estimate_age_s: float = math.nan
    position_age_s: float = math.nan
    steer_p: float = math.nan
    steer_i: float = math.nan
    delta_ff_rad: float = math.nan
    omega_ff_rad_s: float = math.nan
    steer_d: float = math.nan
    radius_p: float = math.nan
    radius_i: float = math.nan
    radius_loop_active: bool = False
    entry_phase: str = ""
    failsafe: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass(frozen=True, slots=True)
class ControlOutput:
    """One tick's result: the ``command`` for the actuator, the ``mode`` after the tick, ``reason`` (why this mode /
    this command), diagnostics and the mode events since the previous tick (commands' included)."""

    t_ns: int
    command: ActuatorCommand
    mode: Mode
    reason: str
    diagnostics: ControlDiagnostics
    events: tuple[ModeEvent, ...] = ()


class DriftController:
    """Planner + feed-forward + two PID loops + entry + supervisor. Not thread-safe: call from the control task only.

    ``feedforward``: the nominal model's steady drift per reference (:data:`FeedForwardFn`); without one, the
    configured ``delta_ff_rad`` / ``omega_ff_rad_s`` for every reference. Raises ValueError when it has none at the
    configured reference. ``gains``: the state feedback's design per reference (:data:`GainsFn`), needed when
    ``law = "state_feedback"`` (ValueError without it)."""

    def __init__(self, params: ControllerParams | None = None, feedforward: FeedForwardFn | None = None,
                 gains: GainsFn | None = None) -> None:
        self.params = p = params or ControllerParams()
        self.planner = CirclePlanner(p.planner)
        self.ff = FeedForward(feedforward or constant_feedforward(p.delta_ff_rad, p.omega_ff_rad_s),
                              self.planner.target)
        self._gains_fn = gains
        self.lap = LapLearner(p.lap_learning) if p.lap_learning.enabled else None
        self._lap_circle: Reference | None = None
        self.state_feedback: StateFeedback | None = None
        if p.law == "state_feedback":
            if gains is None:
                raise ValueError("controller.law = \"state_feedback\" needs the nominal model's gains: build the "
                                 "controller with gains=model_gains(...) or set controller.law = \"pid\"")
            target = self.planner.target
            self.state_feedback = StateFeedback(p.state_feedback, gains(target.radius_m, target.beta_ref_rad))
        self.steering = Pid(p.steering)
        self.radius = Pid(p.radius)
        self.supervisor = Supervisor(p.supervisor)
        lock = min(abs(p.steering.out_min), abs(p.steering.out_max))
        self.entry = EntryManeuver(p.entry, lock, p.steering.slew_per_s, p.radius.out_max)
        self._last_tick_ns: int | None = None
        self._mode_seen = self.supervisor.mode
        self._steer_cmd = 0.0  # last commanded, actual frame
        self._wheel_cmd = 0.0
        self._stop_ns = 0
        self._start_hold_ns: int | None = None  # a start in the drift: when the feed-forward hold began

    # -- commands -------------------------------------------------------------------------------------------------
    @property
    def mode(self) -> Mode:
        return self.supervisor.mode

    def arm(self, now_ns: int) -> CommandResult:
        return self.supervisor.command("arm", now_ns)

    def disarm(self, now_ns: int) -> CommandResult:
        return self.supervisor.command("disarm", now_ns)

    def start(self, now_ns: int) -> CommandResult:
        return self.supervisor.command("start", now_ns)

    def stop(self, now_ns: int) -> CommandResult:
        return self.supervisor.command("stop", now_ns)

    def estop(self, now_ns: int) -> CommandResult:
        return self.supervisor.command("estop", now_ns)

    def reset(self, now_ns: int) -> CommandResult:
        return self.supervisor.command("reset", now_ns)

    def set_reference(self, now_ns: int, ref: Reference) -> CommandResult:
        """A new circle. While entry/drift/stopping the centre, radius and sideslip move there at the planner's
        rates; a direction change is refused then. Otherwise it applies at once. The feed-forward is solved here
        for the new radius and sideslip (refused when the model has no steady drift there) and follows the
        active reference's move."""
        sup = self.supervisor
        if sup.mode in MOVING and ref.direction != self.planner.target.direction:
            return CommandResult(False, sup.mode, "the direction can only change while the car is not moving")
        problem = self.planner.check(ref)
        point = self.ff.solve(ref) if problem is None else problem
        if isinstance(point, str):
            return CommandResult(False, sup.mode, point)
        gains = self._solve_gains(ref)
        if isinstance(gains, str):
            return CommandResult(False, sup.mode, gains)
        self.planner.set_reference(ref, immediate=sup.mode not in MOVING)
        self.ff.retarget(self.planner.active, point)
        if gains is not None and self.state_feedback is not None:
            self.state_feedback.gains = gains
        sup.note(now_ns, "set_reference", "cmd_set_reference",
                 f"centre ({ref.centre_x_m}, {ref.centre_y_m}) m, radius {ref.radius_m} m, beta_ref "
                 f"{ref.beta_ref_rad} rad, {ref.direction}")
        return CommandResult(True, sup.mode)

    def _solve_gains(self, ref: Reference) -> Any:
        """The state feedback's gains at ``ref`` (None: not that law, or the same radius and sideslip), or why there
        are none."""
        sf = self.state_feedback
        if sf is None or self._gains_fn is None:
            return None
        if abs(sf.gains.radius_m - ref.radius_m) <= 1e-12 and abs(sf.gains.beta_ref_rad - ref.beta_ref_rad) <= 1e-12:
            return None
        try:
            return self._gains_fn(ref.radius_m, ref.beta_ref_rad)
        except ValueError as exc:
            return f"no state feedback at radius {ref.radius_m} m, beta {ref.beta_ref_rad} rad ({exc})"

    def command(self, verb: str, now_ns: int, args: Mapping[str, Any] | None = None) -> CommandResult:
        """Dispatch a named command (telemetry requests). Unknown verbs and bad arguments are refused."""
        if verb == "set_reference":
            base = self.planner.target
            args = dict(args or {})
            unknown = set(args) - {f.name for f in fields(Reference)}
            if unknown:
                return CommandResult(False, self.mode, f"unknown set_reference fields: {sorted(unknown)}")
            try:
                ref = replace(base, **args)
            except (TypeError, ValueError) as exc:
                return CommandResult(False, self.mode, f"bad set_reference arguments: {exc}")
            return self.set_reference(now_ns, ref)
        if args:
            return CommandResult(False, self.mode, f"{verb} takes no arguments")
        return self.supervisor.command(verb, now_ns)

    # -- the tick -------------------------------------------------------------------------------------------------
    def tick(self, estimate: Estimate | None, now_ns: int, *, consecutive_misses: int = 0,
             actuator_ok: bool = True) -> ControlOutput:
        """One control period. ``estimate``: the newest estimate (None before the first). ``now_ns``: host time of
        this tick. ``consecutive_misses``: deadlines missed in a row just before this tick (runtime's count)."""
        p, sup = self.params, self.supervisor
        if self._last_tick_ns is None or now_ns <= self._last_tick_ns:
            dt = p.nominal_period_s if self._last_tick_ns is None else 0.0
        else:
            dt = (now_ns - self._last_tick_ns) / NS_PER_S
        self._last_tick_ns = max(now_ns, self._last_tick_ns or now_ns)

        fresh, stale_detail, age_s = self._freshness(estimate, now_ns)
        finite, nf_detail = self._finite(estimate)
        usable = fresh and finite and estimate is not None
        plan: Plan | None = None
        e_beta = yaw = dist = speed = pos_age = math.nan
        if estimate is not None:
            pos_age = (now_ns - estimate.last_fix_ns) / NS_PER_S
            speed = estimate.speed_m_s
        if usable:
            assert estimate is not None
            if sup.mode == Mode.DRIFT:
                self.planner.advance(dt)
            else:
                self.planner.snap()
            plan = self.planner.plan(estimate.x_m, estimate.y_m, estimate.theta_rad)
            e_beta = wrap_angle(plan.sign * estimate.beta_rad - plan.beta_ref_rad)
            yaw, dist = estimate.yaw_rate_rad_s, plan.distance_m
        obs = Observation(now_ns=now_ns, fresh=fresh, stale_detail=stale_detail, finite=finite,
                          nonfinite_detail=nf_detail, position_age_s=pos_age, e_beta_rad=e_beta,
                          entry_over_rotation_rad=(-self.entry.trusted_e_beta(e_beta, speed, plan.beta_ref_rad)
                                                   if sup.mode == Mode.ENTRY and plan is not None else math.nan),
                          yaw_rate_rad_s=yaw, distance_m=dist, speed_m_s=speed if math.isfinite(speed) else math.nan,
                          radius_ready=bool(usable and estimate is not None and estimate.radius_ready),
                          consecutive_misses=int(consecutive_misses), actuator_ok=bool(actuator_ok),
                          position_std_m=(math.sqrt(estimate.pos_var_m2) if usable and estimate is not None
                                          and estimate.pos_var_m2 >= 0.0 else math.nan))
        failsafe = sup.assess(obs)
        if self._on_mode_change(now_ns, estimate, plan, e_beta) and usable:
            assert estimate is not None
            plan = self.planner.plan(estimate.x_m, estimate.y_m, estimate.theta_rad)

        diag: dict[str, Any] = {"estimate_age_s": age_s, "position_age_s": pos_age, "failsafe": failsafe}
        if plan is not None:
            diag.update(e_beta_rad=e_beta, phi_rad=plan.phi_rad, r_ref_m=plan.r_ref_m, distance_m=plan.distance_m,
                        beta_ref_rad=plan.beta_ref_rad, centre_x_m=self.planner.active.centre_x_m,
                        centre_y_m=self.planner.active.centre_y_m)
        mode = sup.mode
        steer = wheel = 0.0
        if mode == Mode.DRIFT and usable:
            assert estimate is not None and plan is not None
            steer, wheel = (self._held_start(plan) if self._holding_start(estimate, plan, now_ns)
                            else self._drift(estimate, plan, e_beta, dt, diag))
        elif mode == Mode.ENTRY and usable:
            assert estimate is not None and plan is not None
            steer, wheel = self._entry(estimate, plan, e_beta, dt, now_ns, diag)
        elif mode == Mode.STOPPING and usable:
            assert estimate is not None
            steer, wheel = self._stopping(estimate, dt, now_ns)
        # Mode may have changed inside entry/stopping; the gate below uses the final one.
        mode = sup.mode
        if mode in MOVING and usable and not (math.isfinite(steer) and math.isfinite(wheel)):
            sup.trip("nonfinite_command", now_ns, f"steering {steer!r} rad, wheel speed {wheel!r} rad/s")
            mode = sup.mode
        if mode in MOVING and usable:
            command = ActuatorCommand(t_ns=now_ns, steering_rad=steer, wheel_speed_rad_s=wheel)
        elif sup.brake_now(now_ns):
            command = ActuatorCommand.braking(now_ns)
        else:
            command = ActuatorCommand.neutral(now_ns)
        self._steer_cmd, self._wheel_cmd = command.steering_rad, command.wheel_speed_rad_s
        self._mode_seen = mode
        return ControlOutput(t_ns=now_ns, command=command, mode=mode, reason=sup.reason,
                             diagnostics=ControlDiagnostics(**diag), events=tuple(sup.drain_events()))

    # -- per mode -------------------------------------------------------------------------------------------------
    def _drift(self, est: Estimate, plan: Plan, e_beta: float, dt: float, diag: dict[str, Any]) -> tuple[float, float]:
        if self.state_feedback is not None:
            return self._drift_state_feedback(self.state_feedback, est, plan, e_beta, dt, diag)
        p = self.params
        sign = plan.sign
        delta_ff, omega_ff = self.ff.at(self.planner.active)
        delta = self.steering.update(e_beta, dt, feedforward=delta_ff)
        ready = est.radius_ready and math.isfinite(est.radius_m)
        if ready:
            e_r = est.radius_m - plan.r_ref_m
            omega = self.radius.update(e_r, dt, feedforward=omega_ff)
            diag.update(e_r_m=e_r, radius_m=est.radius_m, radius_p=self.radius.terms.p)
        else:
            # Radius loop waits: hold the integral, no proportional action on a fit that is not there yet.
            omega = min(max(omega_ff + self.radius.integral, p.radius.out_min), p.radius.out_max)
        t = self.steering.terms
        diag.update(steer_p=t.p, steer_i=t.i, steer_d=t.d, radius_i=self.radius.integral, radius_loop_active=ready,
                    delta_ff_rad=delta_ff, omega_ff_rad_s=omega_ff)
        return sign * delta, omega

    def _drift_state_feedback(self, sf: StateFeedback, est: Estimate, plan: Plan, e_beta: float, dt: float,
                              diag: dict[str, Any]) -> tuple[float, float]:
        """The PID loops plus the state feedback's damping of the motion about its running mean."""
        p = self.params
        sign = plan.sign
        delta_ff, omega_ff = self.ff.at(self.planner.active)
        d_steer, d_wheel = sf.damping(_velocity(est, sign), dt)
        # The radius loop's integral moves the wheel speed, which moves the sideslip's steady steering: follow it
        # with the model's slope at once instead of leaving it to the slow steering integral (the two integrals
        # otherwise swing against each other for tens of seconds after an entry: +/-0.02 rad of sideslip).
        decouple = sf.gains.steer_per_wheel * self.radius.integral
        learned = self._lap_correction(est, sign, e_beta, dt)
        delta = self.steering.update(e_beta, dt, feedforward=delta_ff + d_steer + decouple + learned)
        ready = est.radius_ready and math.isfinite(est.radius_m)
        if ready:
            e_r = est.radius_m - plan.r_ref_m
            omega = self.radius.update(e_r, dt, feedforward=omega_ff + d_wheel)
            diag.update(e_r_m=e_r, radius_m=est.radius_m, radius_p=self.radius.terms.p)
        else:
            omega = min(max(omega_ff + d_wheel + self.radius.integral, p.radius.out_min), p.radius.out_max)
        sf.applied(delta, omega, dt)
        t = self.steering.terms
        diag.update(steer_p=t.p, steer_i=t.i, steer_d=t.d, radius_i=self.radius.integral, radius_loop_active=ready,
                    delta_ff_rad=delta_ff, omega_ff_rad_s=omega_ff)
        return sign * delta, omega

    def _lap_correction(self, est: Estimate, sign: int, e_beta: float, dt: float) -> float:
        """The repetitive correction (driftd/control/lap_learning.py); 0 without it. What it learned belongs to
        one target circle: a new reference starts it again. While the active circle still moves towards the
        target (after an entry: ~0.03 m/s) it learns about the active centre; the patches shift slowly under
        that phase and the learning follows them."""
        lap = self.lap
        if lap is None:
            return 0.0
        if self.planner.target != self._lap_circle:
            lap.reset()
            self._lap_circle = self.planner.target
        circle = self.planner.active
        phase = sign * math.atan2(est.y_m - circle.centre_y_m, est.x_m - circle.centre_x_m)
        return lap.step(phase, est.yaw_rate_rad_s, e_beta, dt, steady=circle == self.planner.target)

    def _entry(self, est: Estimate, plan: Plan, e_beta: float, dt: float, now_ns: int,
               diag: dict[str, Any]) -> tuple[float, float]:
        delta_ff, omega_ff = self.ff.at(self.planner.active)
        r = self.entry.step(now_ns, dt, est.speed_m_s, e_beta, delta_ff, omega_ff,
                            est.radius_ready, est.radius_m, self.planner.active.radius_m, plan.beta_ref_rad)
        diag.update(entry_phase=r.phase, delta_ff_rad=delta_ff, omega_ff_rad_s=omega_ff)
        steer, wheel = plan.sign * r.steering_rad, r.wheel_speed_rad_s
        if r.status == "done":
            self.supervisor.entry_finished(now_ns, True, r.detail)
            self._begin_drift(est, plan, steer, wheel)
        elif r.status == "failed":
            self.supervisor.entry_finished(now_ns, False, r.detail)
            self._stop_ns = now_ns
            return self._stopping(est, dt, now_ns)
        return steer, wheel

    def _stopping(self, est: Estimate, dt: float, now_ns: int) -> tuple[float, float]:
        sp = self.params.supervisor
        wheel = max(0.0, self._wheel_cmd - sp.stop_wheel_decel_rad_s2 * dt)
        step = sp.stop_steer_rate_rad_s * dt
        steer = 0.0 if abs(self._steer_cmd) <= step else self._steer_cmd - math.copysign(step, self._steer_cmd)
        elapsed = (now_ns - self._stop_ns) / NS_PER_S
        if (wheel == 0.0 and est.speed_m_s < sp.stopped_speed_m_s) or elapsed > sp.stop_timeout_s:
            self.supervisor.stop_finished(now_ns, f"speed {est.speed_m_s:.2f} m/s after {elapsed:.2f} s")
            return 0.0, 0.0
        return steer, wheel

    # -- transitions ----------------------------------------------------------------------------------------------
    def _on_mode_change(self, now_ns: int, est: Estimate | None, plan: Plan | None, e_beta: float) -> bool:
        """Set up the mode entered since the last tick; True when there was one."""
        mode = self.supervisor.mode
        if mode == self._mode_seen:
            return False
        self._start_hold_ns = None
        if mode == Mode.ENTRY:
            self.entry.start(now_ns)
            self.steering.reset()
            self.radius.reset()
        elif mode == Mode.STOPPING:
            self._stop_ns = now_ns
        elif mode == Mode.DRIFT and est is not None and plan is not None:
            # start on a car that already drifts: the planner from the fitted circle
            self._start_loops(est, plan)
            self._start_planner_from_fit(est)
            self._start_hold_ns = now_ns if self.params.drift_start_beta_std_rad > 0.0 else None
        self._mode_seen = mode
        return True

    def _start_loops(self, est: Estimate, plan: Plan) -> None:
        """A start on a car that already drifts: loops from the feed-forward (the state feedback's mean from the
        estimate's velocities)."""
        self.steering.reset()
        self.radius.reset()
        if self.state_feedback is not None:
            delta_ff, omega_ff = self.ff.at(self.planner.active)
            self.state_feedback.reset(delta_ff, omega_ff, _velocity(est, plan.sign))

    def _holding_start(self, est: Estimate, plan: Plan, now_ns: int) -> bool:
        """Whether a start in the drift still holds the feed-forward: until the estimate's sideslip standard
        deviation is within ``drift_start_beta_std_rad`` (NaN holds) or ``drift_start_hold_max_s`` passed. When
        the hold ends the loops start again from the feed-forward and the now-settled estimate (bumpless); the
        planner keeps the circle it started from."""
        if self._start_hold_ns is None:
            return False
        p = self.params
        std = math.sqrt(est.beta_var_rad2) if est.beta_var_rad2 >= 0.0 else math.nan
        held_s = (now_ns - self._start_hold_ns) / NS_PER_S
        if not std <= p.drift_start_beta_std_rad and held_s < p.drift_start_hold_max_s:
            return True
        self._start_hold_ns = None
        self._start_loops(est, plan)
        return False

    def _held_start(self, plan: Plan) -> tuple[float, float]:
        """The feed-forward at the active circle, actual frame."""
        delta_ff, omega_ff = self.ff.at(self.planner.active)
        return plan.sign * delta_ff, omega_ff

    def _begin_drift(self, est: Estimate, plan: Plan, steer: float, wheel: float) -> None:
        """Bumpless hand-over from the entry: the sideslip loop continues from the entry loop's terms (its
        derivative then decays with the drift loop's filter), the radius loop from the entry's wheel command, and
        the planner starts from the fitted circle, then moves to the operator's reference at its rates."""
        p = self.params
        delta_ff, omega_ff = self.ff.at(self.planner.active)
        entry = self.entry.steering_loop
        e_beta = entry.last_error if entry.last_error is not None else 0.0
        d_entry = entry.terms.d
        # The integral takes only the entry's integral and the P gains' difference: the slow drift integral would
        # carry any transient put there (the entry's D term: measured -0.27 rad) for its whole time constant.
        integral = plan.sign * steer - delta_ff - p.steering.kp * e_beta - d_entry if p.steering.ki != 0.0 else 0.0
        # With ki = 0 nothing would integrate the preset away: take the small step instead.
        self.steering.reset(integral=integral, last_output=plan.sign * steer,
                            derivative=d_entry if p.steering.ki != 0.0 else 0.0, last_error=e_beta)
        self.radius.reset(integral=wheel - omega_ff, last_output=wheel)
        if self.state_feedback is not None:
            self.state_feedback.reset(plan.sign * steer, wheel, _velocity(est, plan.sign))
        self._start_planner_from_fit(est)
        self._lap_circle = None
        self._start_hold_ns = None
        self._mode_seen = Mode.DRIFT

    def _start_planner_from_fit(self, est: Estimate) -> None:
        if not (est.radius_ready and math.isfinite(est.radius_m)):
            return
        target = self.planner.target
        pp = self.planner.params
        fitted = replace(target, radius_m=min(max(est.radius_m, pp.radius_min_m), pp.radius_max_m))
        if math.isfinite(est.circle_x0_m) and math.isfinite(est.circle_y0_m):
            fitted = replace(fitted, centre_x_m=est.circle_x0_m, centre_y_m=est.circle_y0_m)
        target_point = self.ff.target
        self.planner.set_reference(fitted, immediate=True)
        # The feed-forward starts at the fitted circle's steady drift too and follows the planner from there: held at
        # the target's, it left the loops' integrals to carry the difference (an entry's 1.5 m circle: 0.014 rad of
        # steering, 30 rad/s) and to unwind it while the radius moved in, a slow sideslip wander of +/-0.02 rad.
        fitted_point = self.ff.solve(fitted)
        if not isinstance(fitted_point, str):
            self.ff.retarget(fitted, fitted_point)
            self.planner.set_reference(target)
            self.ff.retarget(self.planner.active, target_point)
        else:
            self.planner.set_reference(target)

    # -- checks ---------------------------------------------------------------------------------------------------
    def _freshness(self, est: Estimate | None, now_ns: int) -> tuple[bool, str, float]:
        sp = self.params.supervisor
        if est is None:
            return False, "no estimate yet", math.nan
        age = (now_ns - est.t_ns) / NS_PER_S
        if not est.valid:
            return False, "estimate not valid (filter not initialised or diverged)", age
        if age > sp.stale_estimate_s:
            return False, f"estimate {age * 1e3:.1f} ms old > {sp.stale_estimate_s * 1e3:.1f} ms", age
        if age < -sp.future_tolerance_s:
            return False, f"estimate dated {-age * 1e3:.1f} ms in the future", age
        return True, "", age

    @staticmethod
    def _finite(est: Estimate | None) -> tuple[bool, str]:
        if est is None or not est.valid:
            return True, ""  # nothing to read: freshness reports it
        bad = [n for n in _ESTIMATE_FIELDS if not math.isfinite(getattr(est, n))]
        if est.radius_ready and not math.isfinite(est.radius_m):
            bad.append("radius_m")
        if bad:
            return False, "non-finite estimate fields: " + ", ".join(bad)
        return True, ""


def _velocity(est: Estimate, sign: int) -> tuple[float, float, float]:
    """(v_fwd, v_left, yaw rate) of the estimate in the anticlockwise frame (clockwise circles mirrored)."""
    beta = sign * est.beta_rad
    return (est.speed_m_s * math.cos(beta), est.speed_m_s * math.sin(beta), sign * est.yaw_rate_rad_s)
