"""Mock steering servo + ESC on the simulated car.

``send`` applies the command to the world at the clock's current time (the world clamps to the steering lock and
the wheel-speed limit and releases the motor after its ESC time-out, as the VESC does after ``timeout_msec``). The
last command is kept in :attr:`MockActuator.last_command` and the recent ones, with the time they were sent, in
:attr:`MockActuator.history` (bounded), so tests can check what the car was last told. ``feedback`` yields the
measured wheel speed (truth + noise) and the last servo command at ``feedback_rate_hz``.

Faults (source ``actuator``): ``link_loss`` -- ``send`` raises DeviceLostError and the world receives nothing (so
the ESC times out on its own), feedback stops, health is LOST; the scheduler's delivery faults
(``hal.mock.pose.SampleScheduler``) apply to the feedback stream.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from collections.abc import AsyncIterator
from dataclasses import dataclass

from hal.context import DriverContext
from hal.errors import DeviceLostError, DeviceOpenError
from hal.mock.delivery import NS_PER_S, Channel, SampleScheduler
from hal.params import param
from hal.roles import Health, HealthState
from hal.samples import ActuatorCommand, ActuatorFeedback


@dataclass(frozen=True, slots=True)
class MockActuatorParams:
    feedback_rate_hz: float = param(50.0, gt=0.0, le=1000.0, doc="wheel-speed feedback rate")
    feedback_latency_ms: float = param(2.0, ge=0.0, le=1000.0, doc="feedback delivery delay")
    wheel_speed_noise_rad_s: float = param(0.5, ge=0.0, le=100.0, doc="white noise on the measured wheel speed")
    history_len: int = param(1000, ge=1, le=1_000_000, doc="how many sent commands are kept")


class MockActuator:
    """The actuator role (:class:`hal.roles.Actuator`) on the simulated world."""

    Params = MockActuatorParams
    name = "mock_actuator"

    def __init__(self, params: MockActuatorParams, ctx: DriverContext) -> None:
        self.params, self.ctx = params, ctx
        self._rng = ctx.rng("actuator")
        self.counters: dict[str, int] = {"sent": 0, "send_failed": 0}
        self.last_command: ActuatorCommand | None = None
        self.history: deque[tuple[int, ActuatorCommand]] = deque(maxlen=params.history_len)
        ch = Channel("actuator", max(1, round(NS_PER_S / params.feedback_rate_hz)),
                     round(params.feedback_latency_ms * 1e6), self._feedback, _nan_feedback,
                     drop_kinds=("dropout", "link_loss"))
        self._sched = SampleScheduler(ctx.clock, ctx.faults, [ch], self.counters)
        self._state = HealthState.CLOSED

    def _link_lost(self, t_ns: int) -> bool:
        faults = self.ctx.faults
        return faults is not None and faults.active("actuator", "link_loss", t_ns) is not None

    async def open(self) -> None:
        if self._state is not HealthState.CLOSED:
            return
        if self.ctx.world is None:
            raise DeviceOpenError(f"{self.name}: a mock needs the simulated world (DriverContext.world is None)")
        now = self.ctx.clock.now_ns()
        if self._link_lost(now):
            raise DeviceOpenError(f"{self.name}: no answer (injected link_loss)")
        self._sched.closed = False
        self._sched.start(now)
        self._state = HealthState.OK

    async def close(self) -> None:
        """Sends neutral first when the link still works; idempotent, never raises."""
        if self._state is HealthState.CLOSED:
            return
        now = self.ctx.clock.now_ns()
        if not self._link_lost(now):
            self._apply(now, ActuatorCommand.neutral(now))
        self._sched.closed = True
        self._state = HealthState.CLOSED

    def health(self) -> Health:
        state = self._state
        if state is not HealthState.CLOSED and self._link_lost(self.ctx.clock.now_ns()):
            state = HealthState.LOST
        return Health(state=state, counters=dict(self.counters))

    def _apply(self, now: int, command: ActuatorCommand) -> None:
        self.ctx.world.apply_command(now, command.steering_rad, command.wheel_speed_rad_s, command.brake)
        self.last_command = command
        self.history.append((now, command))
        self.counters["sent"] += 1

    async def send(self, command: ActuatorCommand) -> None:
        """Apply ``command`` now. DeviceLostError when not open or the link is down; ValueError for NaN/inf."""
        if self._state is HealthState.CLOSED:
            raise DeviceLostError(f"{self.name}: not open (call open() first)")
        if not isinstance(command, ActuatorCommand):
            raise ValueError(f"{self.name}: expected an ActuatorCommand, got {type(command).__name__}")
        for field in ("steering_rad", "wheel_speed_rad_s"):
            value = getattr(command, field)
            if not (isinstance(value, int | float) and math.isfinite(value)):
                raise ValueError(f"{self.name}: command {field} is not a finite number: {value!r}")
        now = self.ctx.clock.now_ns()
        if self._link_lost(now):
            self.counters["send_failed"] += 1
            raise DeviceLostError(f"{self.name}: link lost (injected link_loss)")
        self._apply(now, command)

    def feedback(self) -> AsyncIterator[ActuatorFeedback]:
        if self._state is HealthState.CLOSED:
            raise DeviceLostError(f"{self.name}: not open (call open() first)")
        return self._sched.stream()

    def _feedback(self, t_ns: int, t_recv_ns: int) -> ActuatorFeedback:
        truth = self.ctx.world.state_at(t_ns)
        steer = 0.0 if self.last_command is None else self.last_command.steering_rad
        return ActuatorFeedback(t_ns=t_ns, t_recv_ns=t_recv_ns,
                                wheel_speed_rad_s=truth.wheel_speed_rad_s
                                + self.params.wheel_speed_noise_rad_s * self._rng.normal(),
                                steering_rad=steer)


def _nan_feedback(s: ActuatorFeedback) -> ActuatorFeedback:
    return dataclasses.replace(s, wheel_speed_rad_s=math.nan, steering_rad=math.nan)
