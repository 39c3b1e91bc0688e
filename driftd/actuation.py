"""The one way commands reach the actuator: the daemon's control task and ``driftd jog`` both send through it.

What it adds to the driver's own safety (the driver replaces a driving command older than its
``command_max_age_ms`` with neutral, and sends neutral when it closes): a lost link is logged once and kept in
``link_ok`` for the next tick (the daemon's supervisor turns it into the ``actuator_link_lost`` failsafe),
:meth:`ActuatorPath.final` sends the last command of a run: neutral, or brake after an e-stop or a brake failsafe,
and the servo's trim (``[vehicle] steering_trim_rad``) is taken out of every command :meth:`ActuatorPath.send`
sends (not the final neutral or brake: the driver's own, servo centred) and put back into the feedback's steering,
so everything upstream (controller, estimator, recording) works in the steering angle the wheels take.
"""

from __future__ import annotations

import dataclasses
from collections.abc import AsyncIterator
from typing import Any

from hal.errors import DeviceLostError, HalError
from hal.samples import ActuatorCommand, ActuatorFeedback


class ActuatorPath:
    """Commands to one opened actuator. ``last_command`` is the last one the driver took (trim taken out);
    ``commands_sent`` counts them. ``steering_trim_rad``: the servo centres this far left of its command."""

    def __init__(self, device: Any, clock: Any, log: Any, steering_trim_rad: float = 0.0) -> None:
        self.device = device
        self.clock = clock
        self.log = log
        self.steering_trim_rad = steering_trim_rad
        self.link_ok = True
        self.commands_sent = 0
        self.last_command: ActuatorCommand | None = None

    async def send(self, command: ActuatorCommand) -> bool:
        """One tick's command (the steering angle the wheels should take); False (logged once per loss) when the
        link is lost."""
        command = self.servo_command(command)
        try:
            await self.device.send(command)
        except DeviceLostError as exc:
            if self.link_ok:
                self.log.error("actuator_link_lost", error=str(exc))
            self.link_ok = False
            return False
        self.commands_sent += 1
        self.last_command = command
        if not self.link_ok:
            self.log.info("actuator_link_restored")
        self.link_ok = True
        return True

    def servo_command(self, command: ActuatorCommand) -> ActuatorCommand:
        """What the servo is sent for ``command``'s steering angle: the trim taken out (the same object when the
        trim is 0)."""
        if self.steering_trim_rad == 0.0:
            return command
        return dataclasses.replace(command, steering_rad=command.steering_rad - self.steering_trim_rad)

    async def feedback(self) -> AsyncIterator[ActuatorFeedback]:
        """The device's feedback with the trim put back into its steering (the servo command it reports), so that
        it is the angle the controller commanded."""
        trim = self.steering_trim_rad
        async for sample in self.device.feedback():
            yield sample if trim == 0.0 else dataclasses.replace(sample, steering_rad=sample.steering_rad + trim)

    async def final(self, brake: bool) -> bool:
        """The last command of a run, neutral (or brake); False when it could not be sent (the ESC's own time-out
        releases the motor then). Never raises for a device error."""
        now = self.clock.now_ns()
        cmd = ActuatorCommand.braking(now) if brake else ActuatorCommand.neutral(now)
        try:
            await self.device.send(cmd)
        except (HalError, OSError) as exc:
            self.log.error("final_command_failed", error=str(exc), note="the ESC's own time-out releases the motor")
            return False
        self.last_command = cmd
        self.log.info("final_command", steering_rad=cmd.steering_rad, wheel_speed_rad_s=cmd.wheel_speed_rad_s,
                      brake=cmd.brake)
        return True
