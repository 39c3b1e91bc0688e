"""Mock steering servo + ESC on the simulated car.

``send`` applies the command to the world at the clock's current time (the world clamps to the steering lock and
the wheel-speed limit and releases the motor after its ESC time-out, as the VESC does after ``timeout_msec``). The
last command is kept in :attr:`MockActuator.last_command` and the recent ones, with the time they were sent, in
:attr:`MockActuator.history` (bounded), so tests can check what the car was last told. ``feedback`` yields the
measured wheel speed (truth + noise) and the last servo command at ``feedback_rate_hz``.

Faults (source ``actuator``): ``link_loss`` -- ``send`` raises DeviceLostError and the world receives nothing (so
the ESC times out on its own), feedback stops, health is LOST; the scheduler's delivery faults
(``hal.mock.delivery.SampleScheduler``) apply to the feedback stream.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from collections import deque
from collections.abc import AsyncIterator
from dataclasses import dataclass

from hal.context import DriverContext
from hal.errors import DeviceLostError, DeviceOpenError
from hal.mock.delivery import Channel
from hal.mock.device import MockDevice
from hal.params import param
from hal.roles import HealthState
from hal.samples import ActuatorCommand, ActuatorFeedback
from hal.units import NS_PER_S


@dataclass(frozen=True, slots=True)
class MockActuatorParams:
    feedback_rate_hz: float = param(50.0, gt=0.0, le=1000.0, doc="wheel-speed feedback rate")
    feedback_latency_ms: float = param(2.0, ge=0.0, le=1000.0, doc="feedback delivery delay")
    wheel_speed_noise_rad_s: float = param(0.5, ge=0.0, le=100.0, doc="white noise on the measured wheel speed")
    history_len: int = param(1000, ge=1, le=1_000_000, doc="how many sent commands are kept")


class MockActuator(MockDevice):
    """The actuator role (:class:`hal.roles.Actuator`) on the simulated world. ``close()`` sends neutral first when
    the link still works."""

    Params = MockActuatorParams
    name = "mock_actuator"
    LOST_WHEN = ((ActuatorFeedback.SOURCE, "link_loss"),)

    def __init__(self, params: MockActuatorParams, ctx: DriverContext) -> None:
        ch = Channel(ActuatorFeedback.SOURCE, max(1, round(NS_PER_S / params.feedback_rate_hz)),
                     round(params.feedback_latency_ms * 1e6), self._feedback, _nan_feedback,
                     drop_kinds=("dropout", "link_loss"))
        super().__init__(params, ctx, [ch], {"sent": 0, "send_failed": 0})
        self._rng = ctx.rng("actuator")
        self.last_command: ActuatorCommand | None = None
        self.history: deque[tuple[int, ActuatorCommand]] = deque(maxlen=params.history_len)

    def _link_lost(self, t_ns: int) -> bool:
        return self._any_active(self.LOST_WHEN, t_ns)

    def _on_open(self, t0_ns: int) -> None:
        if self._link_lost(t0_ns):
            raise DeviceOpenError(f"{self.name}: no answer (injected link_loss)")

    def _on_close(self, now_ns: int) -> None:
        if not self._link_lost(now_ns):
            self.apply(now_ns, ActuatorCommand.neutral(now_ns))

    def apply(self, now: int, command: ActuatorCommand) -> None:
        """The servo and the ESC receive ``command`` at ``now`` (:meth:`send` once its checks passed; the
        simulator's process runs it for the daemon's sends, where it raises DeviceLostError once that is gone)."""
        sim_process = self.ctx.sim_process
        if sim_process is None:
            self.ctx.world.apply_command(now, command.steering_rad, command.wheel_speed_rad_s, command.brake)
        else:
            sim_process.command(self.name, now, command)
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
        self.apply(now, command)

    async def close(self) -> None:
        """Neutral first (when the link works), then closed. The daemon's end of the simulator's process sends it
        across like any command (the child's close sends it again there)."""
        now = self.ctx.clock.now_ns()
        if self.ctx.sim_process is not None and self._state is not HealthState.CLOSED and not self._link_lost(now):
            with contextlib.suppress(DeviceLostError):  # the process is gone: nothing left to tell
                self.apply(now, ActuatorCommand.neutral(now))
        await super().close()

    def feedback(self) -> AsyncIterator[ActuatorFeedback]:
        return self._stream()

    def _feedback(self, t_ns: int, t_recv_ns: int) -> ActuatorFeedback:
        truth = self.ctx.world.state_at(t_ns)
        steer = 0.0 if self.last_command is None else self.last_command.steering_rad
        return ActuatorFeedback(t_ns=t_ns, t_recv_ns=t_recv_ns,
                                wheel_speed_rad_s=truth.wheel_speed_rad_s
                                + self.params.wheel_speed_noise_rad_s * self._rng.normal(),
                                steering_rad=steer)


def _nan_feedback(s: ActuatorFeedback) -> ActuatorFeedback:
    return dataclasses.replace(s, wheel_speed_rad_s=math.nan, steering_rad=math.nan)
