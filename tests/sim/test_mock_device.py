"""hal.mock.device.MockDevice, the lifecycle the mocks share: the open hook may refuse, health follows the fault
tables, the stream needs an open device and ends on close; open and close are idempotent."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from hal.clock import VirtualClock, run
from hal.context import DriverContext
from hal.errors import DeviceLostError, DeviceOpenError
from hal.mock.delivery import Channel
from hal.mock.device import MockDevice
from hal.roles import HealthState
from hal.sim.faults import FaultSchedule, FaultSpec
from hal.units import NS_PER_S


@dataclass(frozen=True, slots=True)
class _Tick:
    t_ns: int
    t_recv_ns: int


class _World:
    def state_at(self, t_ns: int) -> None:
        return None


class _Probe(MockDevice):
    name = "probe"
    LOST_WHEN = (("wheel", "link_loss"),)
    DEGRADED_WHEN = (("zed", "dropout"),)

    def __init__(self, ctx: DriverContext, refuse: bool = False) -> None:
        channel = Channel("zed", NS_PER_S // 10, 0, _Tick, lambda s: s)
        super().__init__(None, ctx, [channel], {})
        self.refuse = refuse
        self.calls: list[tuple[str, int]] = []

    def _on_open(self, t0_ns: int) -> None:
        if self.refuse:
            raise DeviceOpenError("probe: refused")
        self.calls.append(("open", t0_ns))

    def _on_close(self, now_ns: int) -> None:
        self.calls.append(("close", now_ns))


def _ctx(*faults: FaultSpec, world: object = _World()) -> DriverContext:
    clock = VirtualClock()
    return DriverContext(clock=clock, world=world, faults=FaultSchedule(faults, t0_ns=clock.now_ns()))


def test_open_needs_the_world_and_a_refusing_hook_leaves_it_closed() -> None:
    with pytest.raises(DeviceOpenError, match="probe: a mock needs the simulated world"):
        run(_Probe(_ctx(world=None)).open(), VirtualClock())
    dev = _Probe(_ctx(), refuse=True)
    with pytest.raises(DeviceOpenError, match="refused"):
        run(dev.open(), dev.ctx.clock)
    assert dev.health().state is HealthState.CLOSED
    with pytest.raises(DeviceLostError, match="probe: not open"):
        dev._stream()


def test_open_and_close_run_their_hooks_once() -> None:
    dev = _Probe(_ctx())
    t0 = dev.ctx.clock.now_ns()

    async def cycle() -> None:
        await dev.open()
        await dev.open()
        await dev.close()
        await dev.close()

    run(cycle(), dev.ctx.clock)
    assert dev.calls == [("open", t0), ("close", t0)]
    assert dev.health().state is HealthState.CLOSED


def test_health_follows_the_fault_tables_lost_before_degraded() -> None:
    dev = _Probe(_ctx(FaultSpec("zed", "dropout", 1.0, 1.0), FaultSpec("wheel", "link_loss", 1.5, 1.0)))
    clock = dev.ctx.clock
    run(dev.open(), clock)
    t0 = clock.now_ns()
    seen = []
    for t_s in (0.5, 1.2, 1.7, 2.2, 2.8):
        clock.advance_to(t0 + round(t_s * NS_PER_S))
        seen.append(dev.health().state)
    assert seen == [HealthState.OK, HealthState.DEGRADED, HealthState.LOST, HealthState.LOST, HealthState.OK]


def test_the_stream_delivers_until_close_then_raises() -> None:
    dev = _Probe(_ctx())

    async def read_two_then_close() -> list[int]:
        await dev.open()
        stream = dev._stream()
        got = [(await anext(stream)).t_ns, (await anext(stream)).t_ns]
        await dev.close()
        with pytest.raises(DeviceLostError):
            await anext(stream)
        return got

    t0 = dev.ctx.clock.now_ns()
    assert run(read_two_then_close(), dev.ctx.clock) == [t0 + NS_PER_S // 10, t0 + 2 * NS_PER_S // 10]
