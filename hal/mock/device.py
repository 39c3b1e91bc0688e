"""The lifecycle every mock driver shares (:class:`hal.roles.Device` on the simulated world).

:class:`MockDevice` owns the open/closed state and the :class:`hal.mock.delivery.SampleScheduler`: ``open()`` needs
``ctx.world``, runs the mock's :meth:`MockDevice._on_open` (reset per-open state; may raise DeviceOpenError) and
starts the channels at the clock's now; ``close()`` runs :meth:`MockDevice._on_close` and ends the stream (it raises
DeviceLostError); both are idempotent. ``health()`` is OK while open, LOST or DEGRADED while one of the faults in
``LOST_WHEN`` / ``DEGRADED_WHEN`` (``(source, kind)`` pairs of ``hal.sim.faults``) is active, CLOSED otherwise.
In real time with ``ctx.sim_process`` set, this object is the daemon's end of the same mock in the simulator's
process (:mod:`hal.sim.process`): ``open()`` and ``close()`` run there (the hooks, the scheduler), and the stream
yields the samples that mock delivers. A mock adds its role's stream method (``return self._stream()``) and its
channels' ``produce`` functions.
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from typing import Any, ClassVar

from hal.context import DriverContext
from hal.errors import DeviceLostError, DeviceOpenError
from hal.mock.delivery import Channel, SampleScheduler
from hal.roles import Health, HealthState

FaultKeys = tuple[tuple[str, str], ...]


class MockDevice:
    """Base of the mock drivers: open, close, health and the not-open guard. See the module docstring."""

    name: ClassVar[str]
    LOST_WHEN: ClassVar[FaultKeys] = ()
    DEGRADED_WHEN: ClassVar[FaultKeys] = ()

    def __init__(self, params: Any, ctx: DriverContext, channels: list[Channel], counters: dict[str, int]) -> None:
        self.params, self.ctx, self.counters = params, ctx, counters
        self._sched = SampleScheduler(ctx.clock, ctx.faults, channels, counters)
        self._state = HealthState.CLOSED

    async def open(self) -> None:
        """Start sampling the world now. DeviceOpenError without a world (or when the mock refuses)."""
        if self._state is not HealthState.CLOSED:
            return
        if self.ctx.sim_process is not None:
            await self.ctx.sim_process.open_device(self.name)
            self._state = HealthState.OK
            return
        world = self.ctx.world
        if world is None or not hasattr(world, "state_at"):
            raise DeviceOpenError(f"{self.name}: a mock needs the simulated world (DriverContext.world is None)")
        t0_ns = self.ctx.clock.now_ns()
        self._on_open(t0_ns)
        self._sched.closed = False
        self._sched.start(t0_ns)
        self._state = HealthState.OK

    async def close(self) -> None:
        """End the stream; idempotent, never raises."""
        if self._state is HealthState.CLOSED:
            return
        if self.ctx.sim_process is not None:
            self.ctx.sim_process.close_device(self.name)
            self._state = HealthState.CLOSED
            return
        self._on_close(self.ctx.clock.now_ns())
        self._sched.closed = True
        self._state = HealthState.CLOSED

    def health(self) -> Health:
        return Health(state=self._health_state(), counters=dict(self.counters))

    def _health_state(self) -> HealthState:
        if self._state is HealthState.CLOSED:
            return HealthState.CLOSED
        now_ns = self.ctx.clock.now_ns()
        if self._any_active(self.LOST_WHEN, now_ns):
            return HealthState.LOST
        if self._any_active(self.DEGRADED_WHEN, now_ns):
            return HealthState.DEGRADED
        return self._state

    def _active(self, source: str, kind: str, t_ns: int) -> Any:
        """The fault of ``kind`` on ``source`` active at ``t_ns``, or None (also when nothing injects faults)."""
        faults = self.ctx.faults
        return None if faults is None else faults.active(source, kind, t_ns)

    def _any_active(self, keys: FaultKeys, t_ns: int) -> bool:
        return any(self._active(source, kind, t_ns) is not None for source, kind in keys)

    def _stream(self) -> AsyncIterator[Any]:
        """The scheduler's stream (the simulator's process's, when there is one); DeviceLostError when not open."""
        if self._state is HealthState.CLOSED:
            raise DeviceLostError(f"{self.name}: not open (call open() first)")
        sim_process = self.ctx.sim_process
        return self._sched.stream() if sim_process is None else sim_process.relay(self.name)

    def _on_open(self, t0_ns: int) -> None:
        """Reset what one open keeps (drift, counters of the run); raise DeviceOpenError to refuse. Default: none."""

    def _on_close(self, now_ns: int) -> None:
        """Last words before the stream ends (the actuator's neutral). Default: none."""
