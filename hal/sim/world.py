"""The simulated world: one car (hal.vehicle) on a flat floor with hanging anchors, integrated lazily.

**Lazy physics.** There is no world task: :meth:`SimWorld.state_at` integrates fixed physics steps from the last
committed state up to the asked time, so whichever mock asks first moves the world, and virtual time stays
deterministic for a seed whatever the order of the asks. The committed grid is ``t0 + k * physics_dt``, restarted at
every command (a command takes effect at exactly its time) and at the ESC time-out. A time between grid points is
answered with one extra RK4 step from the last grid point that is *not* committed, so asking never changes the
trajectory. Time never goes backwards: asking for a time before the last committed one returns the committed state
(its time is in :attr:`SimWorld.time_ns`; :meth:`truth_at` stamps what it returns with the time it really is).

**ESC time-out.** Like the VESC's ``timeout_msec``, the motor is released when no command arrived for
``esc_timeout_s``: the wheels then roll with the ground (``VehicleParams.coast_slip``), the servo holds its last
command. An "equilibrium" start counts as commanded at ``t0`` (the car is in steady drift with the feed-forward
commands held), so the controller has ``esc_timeout_s`` to take over; a "rest" start begins released.

**The car is not its model** when asked (:mod:`hal.sim.imperfections`, all off by default): the commands reach the
physics through the servo's trim and deadband and the ESC's gain error and battery sag, and the tyres' grip can vary
around the floor (``floor_patch_*``). An "equilibrium" start then holds the *true* car's drift (the equilibrium of
``vehicle`` on the scaled floor, the commands that give it with the actuator errors inverted).

Works with :class:`hal.clock.VirtualClock` (tests, simulation) and :class:`hal.clock.MonotonicClock` (real time):
``t0`` is the clock's time at construction.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import structlog

from hal.anchors import AnchorSpec
from hal.clock import Clock, VirtualClock
from hal.params import param, validate
from hal.samples import TruthSample
from hal.sim.imperfections import Actuators, GripField, SimVehicleParams, as_sim_vehicle
from hal.vehicle.equilibrium import Equilibrium, equilibrium_state, solve_equilibrium
from hal.vehicle.model import VehicleState, accel_forward_left, beta_rad, constants, ground_velocity, step

log = structlog.get_logger("hal.sim.world")

STARTS = ("equilibrium", "rest")


@dataclass(frozen=True, slots=True)
class WorldParams:
    """The world: the car, the floor, the anchors, where the car starts, the physics step and the ESC time-out."""

    # Filled from [vehicle] / [[anchors]] by driftd.config (hal.params: filled_from); set here they override them.
    vehicle: SimVehicleParams = dataclasses.field(default_factory=SimVehicleParams, metadata={
        "doc": "the simulated car's true parameters: each key set here overrides [vehicle]'s; the imperfections "
               "(trim, deadband, ESC gain, sag) are the simulated car's only",
        "filled_from": "vehicle", "overrides": True})
    floor_friction_scale: float = param(1.0, gt=0.0, le=5.0, doc="multiplies the tyres' peak friction D")
    floor_patch_amplitude: float = param(0.0, ge=0.0, le=0.5,
                                         doc="grip patches: D varies by up to +/- this fraction around the floor "
                                             "(0: a uniform floor; 0.15: +/-15 %)")
    floor_patch_size_m: float = param(0.75, ge=0.1, le=20.0, doc="grip patches: their typical size")
    floor_patch_seed: int = param(0, ge=0, le=2**31 - 1, doc="grip patches: the seed of the field (same seed, "
                                                               "same floor, whatever the run's seed)")
    anchors: tuple[AnchorSpec, ...] = dataclasses.field(default_factory=lambda: (AnchorSpec(),), metadata={
        "doc": "the simulated world's true anchors (when set, instead of [[anchors]])",
        "filled_from": "anchors", "overrides": True})
    start: str = param("equilibrium", choices=STARTS,
                       doc="equilibrium: in steady drift on the configured circle; rest: standing still")
    centre_x_m: float = param(0.0, doc="drift circle centre, ground X (equilibrium start)")
    centre_y_m: float = param(0.0, doc="drift circle centre, ground Y (equilibrium start)")
    radius_m: float = param(1.0, gt=0.0, le=50.0, doc="drift circle radius (equilibrium start)")
    beta_rad: float = param(-1.4, gt=-1.5707, lt=1.5707, doc="sideslip of the anticlockwise drift (equilibrium)")
    direction: int = param(1, choices=(1, -1), doc="+1 anticlockwise, -1 clockwise (mirror)")
    start_phase_rad: float = param(0.0, doc="angle of the start point seen from the centre, CCW from ground X")
    start_offset_x_m: float = param(0.0, ge=-50.0, le=50.0, doc="start position offset from the circle, ground X")
    start_offset_y_m: float = param(0.0, ge=-50.0, le=50.0, doc="start position offset from the circle, ground Y")
    start_x_m: float = param(0.0, doc="rest start: CG position, ground X")
    start_y_m: float = param(0.0, doc="rest start: CG position, ground Y")
    start_psi_rad: float = param(0.0, doc="rest start: heading")
    physics_dt_s: float = param(0.005, gt=0.0, le=0.02, doc="fixed RK4 step (200 Hz matches 1 kHz to < 0.1 mm)")
    esc_timeout_s: float = param(1.0, gt=0.0, le=60.0, doc="motor released after this long without a command")
    handover_max_s: float = param(2.0, ge=0.0, le=60.0,
                                  doc="equilibrium start: the drift is held until the first driving command, at most "
                                      "this long (the paper's motion-capture entry); 0 = no hand-over")


class SimWorld:
    """The car and the anchors. ``seed`` is kept for world randomness (the physics itself is deterministic)."""

    def __init__(self, params: WorldParams | None = None, clock: Clock | None = None, seed: int = 0) -> None:
        self.params = params = params or WorldParams()
        problems = validate(params)
        for i, a in enumerate(params.anchors):
            if not isinstance(a, AnchorSpec):
                problems.append(f"anchors[{i}]: expected an AnchorSpec, got {type(a).__name__}")
            else:
                problems.extend(validate(a, f"anchors[{i}]."))
        if problems:
            raise ValueError("invalid world parameters: " + "; ".join(problems))
        self.clock: Clock = clock or VirtualClock()
        self.seed = seed
        self.anchors: tuple[AnchorSpec, ...] = params.anchors
        car = as_sim_vehicle(params.vehicle)
        self.vehicle_params = dataclasses.replace(car, tyre_d=car.tyre_d * params.floor_friction_scale)
        self.t0_ns = self.clock.now_ns()
        self._actuators = Actuators(self.vehicle_params, self.t0_ns)
        self.grip: GripField | None = None
        if params.floor_patch_amplitude > 0.0:
            self.grip = GripField(params.floor_patch_amplitude, params.floor_patch_size_m, params.floor_patch_seed)
        self._dt_ns = max(1, round(params.physics_dt_s * 1e9))
        self._timeout_ns = round(params.esc_timeout_s * 1e9)
        self.equilibrium: Equilibrium | None = None
        if params.start == "equilibrium":
            self.equilibrium = solve_equilibrium(self.vehicle_params, params.radius_m, params.beta_rad,
                                                 params.direction)
            state = equilibrium_state(self.equilibrium, (params.centre_x_m, params.centre_y_m), params.radius_m,
                                      params.start_phase_rad, (params.start_offset_x_m, params.start_offset_y_m))
            # The commands that hold the true car in its drift: the actuator errors inverted.
            self._actuators.hold_steering(self.equilibrium.delta_ff_rad)
            self._wheel_cmd: float | None = self._actuators.wheel_command_for(self.equilibrium.omega_ff_rad_s)
            self._last_cmd_ns: int | None = self.t0_ns
        else:
            state = VehicleState(x_m=params.start_x_m, y_m=params.start_y_m, psi_rad=params.start_psi_rad)
            self._wheel_cmd, self._last_cmd_ns = None, None
        self._brake = False
        self._holding = params.start == "equilibrium" and params.handover_max_s > 0.0
        self._t_ns = self.t0_ns
        self._state = state
        self._peek: tuple[int, VehicleState] | None = None
        self.commands_applied = 0
        self.timeouts = 0
        eq = self.equilibrium
        log.info("sim_world_created", start=params.start, t0_ns=self.t0_ns, anchors=len(self.anchors),
                 delta_ff_rad=eq and eq.delta_ff_rad, omega_ff_rad_s=eq and eq.omega_ff_rad_s,
                 speed_m_s=eq and eq.speed_m_s, stable=eq and eq.stable)

    # -- time --------------------------------------------------------------------------------------------------

    @property
    def time_ns(self) -> int:
        """The time of the last committed state (grid point, command or time-out)."""
        return self._t_ns

    @property
    def motor_released(self) -> bool:
        """True while nothing drives the wheels: ESC time-out, a neutral (zero wheel speed) command, or a rest start
        before any command. The wheels then roll with the ground."""
        return self._wheel_cmd is None and not self._brake

    def _step_to(self, t_ns: int) -> VehicleState:
        """One physics step from the committed state to ``t_ns``: the actuators' targets, the grip under the car."""
        s = self._state
        grip = 1.0 if self.grip is None else self.grip.scale_at(s.x_m, s.y_m)
        return step(s, self._actuators.steering_target_rad,
                    self._actuators.wheel_target_rad_s(self._wheel_cmd, self._t_ns), (t_ns - self._t_ns) / 1e9,
                    self.vehicle_params, self._brake, grip)

    def _commit(self, t_ns: int) -> None:
        self._state = self._step_to(t_ns)
        self._t_ns = t_ns
        self._peek = None

    def _advance(self, t_ns: int) -> None:
        """Commit grid steps (and the ESC time-out, at its exact time) up to the last one at or before ``t_ns``."""
        dt = self._dt_ns
        while True:
            nxt = self._t_ns + dt
            if self._last_cmd_ns is not None and (self._wheel_cmd is not None or self._brake):
                t_out = self._last_cmd_ns + self._timeout_ns
                if t_out <= min(nxt, t_ns):
                    if t_out > self._t_ns:
                        self._commit(t_out)
                    self._wheel_cmd, self._brake = None, False
                    self.timeouts += 1
                    log.info("esc_timeout", t_ns=t_out, since_last_command_s=self.params.esc_timeout_s)
                    continue
            if nxt > t_ns:
                return
            self._commit(nxt)

    def state_at(self, t_ns: int) -> VehicleState:
        """The car at ``t_ns`` (host ns); at the last committed time when ``t_ns`` is earlier (never backwards)."""
        if t_ns <= self._t_ns:
            return self._state
        self._advance(t_ns)
        if t_ns == self._t_ns:
            return self._state
        peek = self._peek
        if peek is not None and peek[0] == t_ns:
            return peek[1]
        s = self._step_to(t_ns)
        self._peek = (t_ns, s)
        return s

    def now(self) -> VehicleState:
        """The car at the clock's current time."""
        return self.state_at(self.clock.now_ns())

    # -- commands ----------------------------------------------------------------------------------------------

    def apply_command(self, t_ns: int, steering_rad: float, wheel_speed_rad_s: float, brake: bool = False) -> None:
        """The ESC/servo receive a command at ``t_ns``: advance to it, then hold the new targets from there.

        Restarts the ESC time-out. ``wheel_speed_rad_s == 0`` without ``brake`` releases the motor (coast), as the
        real drivers do for a neutral command; ``brake`` stops the wheels. Non-finite values raise ValueError
        (nothing is applied).
        """
        if not math.isfinite(steering_rad):
            raise ValueError(f"steering_rad is not finite: {steering_rad!r}")
        if not math.isfinite(wheel_speed_rad_s):
            raise ValueError(f"wheel_speed_rad_s is not finite: {wheel_speed_rad_s!r}")
        if self._holding:
            # The paper entered the drift under motion capture and handed over once the onboard estimate ran:
            # until the daemon first drives (or handover_max_s passes), its neutral commands do not reach the car.
            drives = wheel_speed_rad_s != 0.0 and not brake
            if not drives and t_ns < self.t0_ns + int(self.params.handover_max_s * 1e9):
                self._advance(t_ns)
                self._last_cmd_ns = max(t_ns, self._t_ns)
                return
            self._holding = False
            log.info("sim_handover", t_ns=t_ns, driving=drives)
        if t_ns > self._t_ns:
            self._advance(t_ns)
            if t_ns > self._t_ns:
                self._commit(t_ns)
        self._actuators.command_steering(float(steering_rad))
        # Wheel speed 0 without brake is "not driven" (ActuatorCommand.neutral): the VESC drivers send SET_CURRENT 0,
        # so the motor coasts rather than holding 0 rad/s (which would brake a 4WD car hard).
        self._wheel_cmd = None if wheel_speed_rad_s == 0.0 and not brake else float(wheel_speed_rad_s)
        self._brake = bool(brake)
        self._last_cmd_ns = max(t_ns, self._t_ns)
        self._peek = None
        self.commands_applied += 1

    # -- truth -------------------------------------------------------------------------------------------------

    def specific_force_at(self, t_ns: int) -> tuple[float, float]:
        """What an accelerometer at the CG measures at ``t_ns``: the tyres' force over the mass in body axes
        (forward, left), m/s^2, on the grip under the car (the flat floor: gravity is along body z)."""
        s = self.state_at(t_ns)
        k = constants(self.vehicle_params)
        if self.grip is not None:
            k = k.with_grip(self.grip.scale_at(s.x_m, s.y_m))
        u, v, r = s.v_fwd_m_s, -s.v_right_m_s, s.yaw_rate_rad_s
        du, dv, _ = accel_forward_left(k, u, v, r, s.steering_rad, s.wheel_speed_rad_s)
        return du - r * v, dv + r * u

    def truth_at(self, t_ns: int) -> TruthSample:
        """Ground truth at ``t_ns`` (CG, ground frame), stamped with the time it is really for."""
        s = self.state_at(t_ns)
        vx, vy = ground_velocity(s)
        return TruthSample(t_ns=max(t_ns, self._t_ns), x_m=s.x_m, y_m=s.y_m, psi_rad=s.psi_rad, vx_m_s=vx,
                           vy_m_s=vy, yaw_rate_rad_s=s.yaw_rate_rad_s, beta_rad=beta_rad(s),
                           steering_rad=s.steering_rad, wheel_speed_rad_s=s.wheel_speed_rad_s)
