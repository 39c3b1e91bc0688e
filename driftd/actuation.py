"""The one way commands reach the actuator: the daemon's control task and ``driftd jog`` both send through it.

What it adds to the driver's own safety (the driver replaces a driving command older than its
``command_max_age_ms`` with neutral, and sends neutral when it closes): a lost link is logged once and kept in
``link_ok`` for the next tick (the daemon's supervisor turns it into the ``actuator_link_lost`` failsafe), and
:meth:`ActuatorPath.final` sends the last command of a run: neutral, or brake after an e-stop or a brake failsafe.
"""

from __future__ import annotations

from typing import Any

from hal.errors import DeviceLostError, HalError
from hal.samples import ActuatorCommand


class ActuatorPath:
    """Commands to one opened actuator. ``last_command`` is the last one the driver took; ``commands_sent``
    counts them."""

    def __init__(self, device: Any, clock: Any, log: Any) -> None:
        self.device = device
        self.clock = clock
        self.log = log
        self.link_ok = True
        self.commands_sent = 0
        self.last_command: ActuatorCommand | None = None

    async def send(self, command: ActuatorCommand) -> bool:
        """One tick's command; False (logged once per loss) when the link is lost."""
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
