"""The four device roles as small Protocols, plus the health report every device gives.

Lifecycle (after ros2_control's hardware interfaces): construct (no I/O), ``await open()`` (probe, fail fast with
:class:`hal.errors.DeviceOpenError`), stream or send, ``await close()`` (idempotent, never raises for a lost device).
Streams are async iterators that end by raising :class:`hal.errors.DeviceLostError` when the device goes away; a
stream that simply has nothing new waits.
"""

from __future__ import annotations

import enum
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

from hal.samples import ActuatorCommand, ActuatorFeedback, ImuSample, PoseSample, RgbdFrame


class HealthState(str, enum.Enum):
    OK = "ok"
    DEGRADED = "degraded"
    LOST = "lost"
    CLOSED = "closed"


@dataclass(frozen=True, slots=True)
class Health:
    """A device's own view of itself. ``counters`` are monotonically increasing event counts (e.g. ``crc_errors``)."""

    state: HealthState
    detail: str = ""
    counters: dict[str, int] = field(default_factory=dict)


@runtime_checkable
class Device(Protocol):
    name: str

    async def open(self) -> None: ...

    async def close(self) -> None: ...

    def health(self) -> Health: ...


@runtime_checkable
class PoseSource(Device, Protocol):
    """Visual odometry (ZED 2): poses in the camera's own world frame, ~100 Hz."""

    def poses(self) -> AsyncIterator[PoseSample]: ...


@runtime_checkable
class RgbdSource(Device, Protocol):
    """Colour + depth camera (D435i): frame pairs, ~60 Hz."""

    def frames(self) -> AsyncIterator[RgbdFrame]: ...


@runtime_checkable
class ImuSource(Device, Protocol):
    """Gyro yaw rate and heading as separate samples, each at its own rate."""

    def samples(self) -> AsyncIterator[ImuSample]: ...


@runtime_checkable
class Actuator(Device, Protocol):
    """Steering servo + ESC.

    ``send`` must be called at the control rate: the ESC releases the motor when commands stop (the VESC after its
    ``timeout_msec``). It raises :class:`hal.errors.DeviceLostError` when the link is gone. A real driver sends
    neutral instead of a driving command older than its ``command_max_age_ms`` (``ActuatorCommand.too_old``; the VESC
    drivers; the simulation's actuator sends at once in virtual time, so it never sees one). ``feedback`` yields the
    measured wheel speed. ``close`` sends neutral (or brake) first when the link still works.
    """

    async def send(self, command: ActuatorCommand) -> None: ...

    def feedback(self) -> AsyncIterator[ActuatorFeedback]: ...
