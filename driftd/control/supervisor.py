"""The safety supervisor: the mode, the commands, and the failsafes with their debounces and reactions.

Pure and synchronous: the controller calls :meth:`Supervisor.assess` once per tick with what it knows (the estimate's
freshness and finiteness, the sideslip error, the distance to the centre, the runtime's consecutive deadline misses
and the actuator link flag) and :meth:`Supervisor.command` for each operator command. The supervisor changes the mode
through :data:`driftd.control.modes.TRANSITIONS` only, and queues one :class:`ModeEvent` per change.

Failsafes (:data:`FAILSAFES`; thresholds and debounces in :class:`SupervisorParams`). A condition must hold for its
debounce (seconds, measured on the tick times; 0 = the first tick it is seen) before it trips; it re-arms when it
clears. Reactions:

- ``neutral``: straight to ``fault``, neutral out (nothing can be trusted to drive a stop);
- ``stop``: controlled stop (``stopping``: wheel-speed ramp, steering centred), then ``fault``;
- ``brake``: straight to ``fault``, brake out for ``brake_hold_s``, then neutral.

Every failsafe latches (``fault`` until ``reset``): each one means a sensor, the loop or the car is outside what the
controller was tuned for, and restarting on its own after e.g. a spin-out or a geofence breach is what surprises the
people around the car (docs/benchmarks-peers.md, pain point 8). The entry's time-out is no failsafe: it stops, re-arms.
"""

from __future__ import annotations

from dataclasses import dataclass

from driftd.control.modes import LATCHED, MOVING, CommandResult, Mode, ModeEvent, next_mode, refusal
from hal.params import param
from hal.units import NS_PER_S


@dataclass(frozen=True, slots=True)
class Failsafe:
    name: str
    reaction: str  # "neutral" | "stop" | "brake"
    modes: frozenset[Mode]  # where it is watched
    cause: str


_DRIVING = frozenset({Mode.ENTRY, Mode.DRIFT})
_ACTIVE = frozenset({Mode.ARMED, Mode.ENTRY, Mode.DRIFT, Mode.STOPPING})

FAILSAFES: dict[str, Failsafe] = {f.name: f for f in (
    Failsafe("nonfinite_estimate", "brake", frozenset(MOVING), "a field the controller reads is NaN or infinite"),
    Failsafe("nonfinite_command", "brake", frozenset(MOVING), "the computed command is NaN or infinite"),
    Failsafe("stale_estimate", "neutral", frozenset(MOVING), "estimate older than stale_estimate_s, missing, "
             "invalid or from the future"),
    Failsafe("actuator_link_lost", "neutral", _ACTIVE, "the runtime reports the actuator link down"),
    Failsafe("position_lost", "stop", _DRIVING, "no position fix (ZED or anchor) for position_lost_s"),
    Failsafe("position_uncertain", "stop", _DRIVING, "the estimate's position std > position_std_max_m: fixes "
             "still come but none pins the position (e.g. the ZED alone, every anchor gone)"),
    Failsafe("deadline_misses", "stop", _DRIVING, "max_consecutive_misses control deadlines missed in a row"),
    Failsafe("spin_out", "brake", _DRIVING, "|beta error| > spin_beta_error_rad (drift) or over-rotation past the "
             "reference (entry), or |yaw rate| > spin_yaw_rate_rad_s"),
    Failsafe("geofence", "stop", _DRIVING, "distance to the circle centre > geofence_m"),
)}
PRIORITY = tuple(FAILSAFES)
"""Order of evaluation: the first tripped failsafe of a tick decides the reaction."""


@dataclass(frozen=True, slots=True)
class SupervisorParams:
    stale_estimate_s: float = param(0.03, gt=0.0, le=1.0, doc="an estimate older than this is stale")
    future_tolerance_s: float = param(0.005, ge=0.0, le=1.0, doc="an estimate dated later than now + this is stale")
    stale_debounce_s: float = param(0.0, ge=0.0, le=1.0, doc="stale for this long before the failsafe trips")
    position_lost_s: float = param(0.2, gt=0.0, le=10.0, doc="no position fix for this long = all sources lost")
    position_lost_debounce_s: float = param(0.0, ge=0.0, le=5.0, doc="debounce of position_lost")
    position_std_max_m: float = param(0.3, gt=0.0, le=10.0, doc="the estimate's position std (per axis, "
                                      "sqrt(pos_var_m2)) beyond this = position uncertain")
    position_std_debounce_s: float = param(0.5, ge=0.0, le=10.0, doc="debounce of position_uncertain")
    spin_beta_error_rad: float = param(0.7, gt=0.0, le=3.2, doc="|beta - beta_ref| beyond this is a spin-out")
    spin_yaw_rate_rad_s: float = param(8.0, gt=0.0, le=50.0, doc="|yaw rate| beyond this is a spin-out")
    spin_debounce_s: float = param(0.3, ge=0.0, le=5.0, doc="debounce of spin_out")
    geofence_m: float = param(3.0, gt=0.0, le=1000.0, doc="largest allowed distance to the circle centre")
    geofence_debounce_s: float = param(0.05, ge=0.0, le=5.0, doc="debounce of geofence")
    max_consecutive_misses: int = param(3, ge=1, le=1000, doc="this many missed deadlines in a row stop the car")
    link_lost_debounce_s: float = param(0.03, ge=0.0, le=5.0, doc="debounce of actuator_link_lost")
    brake_hold_s: float = param(2.0, ge=0.0, le=60.0, doc="a brake failsafe brakes this long, then neutral")
    rest_speed_m_s: float = param(0.2, gt=0.0, le=5.0, doc="start from rest (entry) below this speed")
    engage_min_speed_m_s: float = param(0.5, gt=0.0, le=10.0, doc="start goes straight to drift only above this "
                                        "speed: at rest the onboard estimate's speed (noise up to ~0.25 m/s) and "
                                        "its beta (the direction of a near-zero velocity) mean nothing")
    engage_beta_error_rad: float = param(0.2, gt=0.0, le=3.2, doc="start on a moving car (straight to drift) needs "
                                         "|beta error| below this and a ready radius fit")
    stopped_speed_m_s: float = param(0.15, gt=0.0, le=5.0, doc="a controlled stop ends below this speed")
    stop_timeout_s: float = param(4.0, gt=0.0, le=60.0, doc="a controlled stop ends after this at the latest")
    stop_wheel_decel_rad_s2: float = param(250.0, gt=0.0, le=1e5, doc="wheel-speed ramp rate of a controlled stop")
    stop_steer_rate_rad_s: float = param(2.0, gt=0.0, le=100.0, doc="steering centring rate of a controlled stop")


@dataclass(frozen=True, slots=True)
class Observation:
    """What the controller tells the supervisor on one tick. ``e_beta_rad``/``distance_m``/``yaw_rate_rad_s`` are
    NaN when no fresh finite estimate exists; ``entry_over_rotation_rad``: how far beta went past its reference in
    the turning sense during entry (> 0 = over-rotated), NaN outside entry."""

    now_ns: int
    fresh: bool
    stale_detail: str
    finite: bool
    nonfinite_detail: str
    position_age_s: float
    e_beta_rad: float
    entry_over_rotation_rad: float
    yaw_rate_rad_s: float
    distance_m: float
    speed_m_s: float
    radius_ready: bool
    consecutive_misses: int
    actuator_ok: bool
    position_std_m: float = 0.0  # sqrt(estimate.pos_var_m2); NaN (never trips) without a fresh finite estimate


class Supervisor:
    """Mode, commands and failsafes. ``events`` accumulate until :meth:`drain_events`."""

    def __init__(self, params: SupervisorParams | None = None) -> None:
        self.params = params or SupervisorParams()
        self.mode = Mode.DISARMED
        self.mode_since_ns = 0
        self.reason = "boot"
        self.fault_reason = ""
        self.fault_reaction = ""
        self._stop_failsafe = ""  # the failsafe whose controlled stop is running ("" = a commanded stop)
        self._since: dict[str, int] = {}
        self._events: list[ModeEvent] = []
        self._last: Observation | None = None

    # -- events -------------------------------------------------------------------------------------------------
    def drain_events(self) -> list[ModeEvent]:
        out, self._events = self._events, []
        return out

    def _go(self, trigger: str, now_ns: int, reason: str, detail: str = "") -> bool:
        to = next_mode(self.mode, trigger)
        if to is None:
            return False
        if trigger == "stopped" and self._stop_failsafe:
            to = Mode.FAULT
        frm = self.mode
        if to != frm:
            self._events.append(ModeEvent(now_ns, frm, to, trigger, reason, detail))
            self.mode_since_ns = now_ns
        self.mode = to
        self.reason = reason
        if to == Mode.DISARMED:
            self.fault_reason = self.fault_reaction = ""
            self._stop_failsafe = ""
            self._since.clear()
        return True

    def note(self, now_ns: int, trigger: str, reason: str, detail: str = "") -> None:
        """An event without a mode change (e.g. an accepted set_reference)."""
        self._events.append(ModeEvent(now_ns, self.mode, self.mode, trigger, reason, detail))

    # -- commands -----------------------------------------------------------------------------------------------
    def command(self, verb: str, now_ns: int) -> CommandResult:
        """Apply ``arm``/``disarm``/``start``/``stop``/``estop``/``reset``; preconditions use the last tick's
        observation. ``set_reference`` is the controller's (it owns the planner)."""
        if verb == "estop":
            self._go("estop", now_ns, "cmd_estop")
            self.fault_reason, self.fault_reaction = "estop", "brake"
            return CommandResult(True, self.mode)
        if verb not in ("arm", "disarm", "start", "stop", "reset"):
            return CommandResult(False, self.mode, f"unknown command {verb!r}")
        if next_mode(self.mode, verb) is None:
            return CommandResult(False, self.mode, refusal(self.mode, verb))
        why = self._precondition(verb)
        if why:
            return CommandResult(False, self.mode, why)
        if verb == "stop" and self.mode in (Mode.ENTRY, Mode.DRIFT):
            self._stop_failsafe = ""
        if verb == "start" and self._last is not None and self._last.speed_m_s > self.params.engage_min_speed_m_s:
            self._go("start_drifting", now_ns, "cmd_start", "the car already drifts: closed loop at once")
            return CommandResult(True, self.mode)
        self._go(verb, now_ns, f"cmd_{verb}")
        return CommandResult(True, self.mode)

    def _precondition(self, verb: str) -> str:
        o, p = self._last, self.params
        if verb in ("arm", "start"):
            if o is None:
                return "no control tick yet"
            if not o.fresh:
                return f"no fresh estimate ({o.stale_detail})"
            if not o.finite:
                return f"estimate not finite ({o.nonfinite_detail})"
            if not o.actuator_ok:
                return "actuator link down"
            if o.consecutive_misses >= p.max_consecutive_misses:
                return f"control loop missing deadlines ({o.consecutive_misses} in a row)"
        if verb == "start" and o is not None:
            # A car already drifting near the reference is taken over at once (the paper's hand-over): the
            # radius loop itself waits for a full trajectory memory, so the fit need not be ready yet — and
            # waiting for it would let the ESC's own command time-out release the motor mid-drift.
            if o.speed_m_s > p.engage_min_speed_m_s and not abs(o.e_beta_rad) < p.engage_beta_error_rad:
                return (f"car moving ({o.speed_m_s:.2f} m/s > {p.rest_speed_m_s} m/s) but not drifting near the "
                        f"reference (|beta error| {abs(o.e_beta_rad):.2f} rad)")
            if o.position_age_s > p.position_lost_s:
                return f"no position fix for {o.position_age_s:.2f} s"
            if not o.distance_m <= p.geofence_m:
                return f"outside the geofence: {o.distance_m:.2f} m from the centre > {p.geofence_m} m"
        if verb == "reset" and o is not None and o.fresh and o.finite and o.speed_m_s > p.rest_speed_m_s:
            return f"car still moving: {o.speed_m_s:.2f} m/s"
        return ""

    # -- per tick -----------------------------------------------------------------------------------------------
    def assess(self, obs: Observation) -> str:
        """Update debounces, trip failsafes, return the reason of the failsafe that tripped this tick ("" if none)."""
        self._last = obs
        tripped = ""
        for name in PRIORITY:
            fs = FAILSAFES[name]
            detail = self._condition(name, obs) if self.mode in fs.modes else ""
            if not detail:
                self._since.pop(name, None)
                continue
            since = self._since.setdefault(name, obs.now_ns)
            if (obs.now_ns - since) / NS_PER_S + 1e-12 < self._debounce(name):
                continue
            if not tripped:
                tripped = name
                self._trip(fs, obs.now_ns, detail)
        return tripped

    def entry_finished(self, now_ns: int, ok: bool, detail: str = "") -> None:
        if ok:
            self._go("entry_done", now_ns, "entry_done", detail)
        else:
            self._stop_failsafe = ""
            self._go("entry_failed", now_ns, "entry_failed", detail)

    def stop_finished(self, now_ns: int, detail: str = "") -> None:
        reason = self._stop_failsafe or "stopped"
        self._go("stopped", now_ns, reason, detail)
        if self.mode == Mode.FAULT:
            self.fault_reaction = "neutral"

    def trip(self, name: str, now_ns: int, detail: str) -> None:
        """Trip failsafe ``name`` now (for conditions the controller finds itself, e.g. a non-finite command)."""
        fs = FAILSAFES[name]
        if self.mode in fs.modes:
            self._trip(fs, now_ns, detail)

    def _trip(self, fs: Failsafe, now_ns: int, detail: str) -> None:
        if fs.reaction == "stop" and self.mode != Mode.STOPPING:
            self._stop_failsafe = fs.name
            self.fault_reason = fs.name
            self._go("failsafe_stop", now_ns, fs.name, detail)
        elif fs.reaction in ("neutral", "brake"):
            self.fault_reason, self.fault_reaction = fs.name, fs.reaction
            self._go("failsafe_fault", now_ns, fs.name, detail)

    def _debounce(self, name: str) -> float:
        p = self.params
        return {"stale_estimate": p.stale_debounce_s, "position_lost": p.position_lost_debounce_s,
                "position_uncertain": p.position_std_debounce_s,
                "spin_out": p.spin_debounce_s, "geofence": p.geofence_debounce_s,
                "actuator_link_lost": p.link_lost_debounce_s}.get(name, 0.0)

    def _condition(self, name: str, o: Observation) -> str:
        """A sentence when the failsafe's condition holds on this tick, else ""."""
        p = self.params
        if name == "nonfinite_estimate":
            return "" if o.finite else o.nonfinite_detail
        if name == "stale_estimate":
            return "" if o.fresh or not o.finite else o.stale_detail
        if name == "actuator_link_lost":
            return "" if o.actuator_ok else "actuator link down"
        if not (o.fresh and o.finite):
            return ""  # the checks below read the estimate
        if name == "position_lost":
            if o.position_age_s > p.position_lost_s:
                return f"last position fix {o.position_age_s:.3f} s ago > {p.position_lost_s} s"
            return ""
        if name == "position_uncertain":
            if o.position_std_m > p.position_std_max_m:
                return f"position std {o.position_std_m:.3f} m > {p.position_std_max_m} m"
            return ""
        if name == "deadline_misses":
            if o.consecutive_misses >= p.max_consecutive_misses:
                return f"{o.consecutive_misses} consecutive missed deadlines >= {p.max_consecutive_misses}"
            return ""
        if name == "spin_out":
            if abs(o.yaw_rate_rad_s) > p.spin_yaw_rate_rad_s:
                return f"|yaw rate| {abs(o.yaw_rate_rad_s):.2f} rad/s > {p.spin_yaw_rate_rad_s} rad/s"
            if self.mode == Mode.DRIFT and abs(o.e_beta_rad) > p.spin_beta_error_rad:
                return f"|beta error| {abs(o.e_beta_rad):.3f} rad > {p.spin_beta_error_rad} rad"
            if self.mode == Mode.ENTRY and o.entry_over_rotation_rad > p.spin_beta_error_rad:
                return f"entry over-rotated by {o.entry_over_rotation_rad:.3f} rad > {p.spin_beta_error_rad} rad"
            return ""
        if name == "geofence":
            if o.distance_m > p.geofence_m:
                return f"{o.distance_m:.2f} m from the centre > {p.geofence_m} m"
            return ""
        return ""

    # -- outputs ------------------------------------------------------------------------------------------------
    def brake_now(self, now_ns: int) -> bool:
        """True when the latched mode's output is the brake (e-stop; a brake failsafe within brake_hold_s)."""
        if self.mode == Mode.ESTOP:
            return True
        if self.mode == Mode.FAULT and self.fault_reaction == "brake":
            return (now_ns - self.mode_since_ns) / NS_PER_S < self.params.brake_hold_s
        return False

    @property
    def latched(self) -> bool:
        return self.mode in LATCHED
