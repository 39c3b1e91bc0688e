"""hal/sim/thread.py: the simulator's thread keeps each stream's samples, their order and their time stamps, hands
over the stream's end, and runs the world's calls under its lock."""

from __future__ import annotations

import asyncio
import threading

import pytest

from hal.clock import MonotonicClock
from hal.context import DriverContext
from hal.errors import DeviceLostError
from hal.mock.imu import MockImuParams, MockImuSource
from hal.samples import GyroSample
from hal.sim.thread import LockedWorld, SimThread
from hal.sim.world import SimWorld


@pytest.fixture
def sim_thread():
    t = SimThread()
    t.start()
    yield t
    t.stop()


def test_relay_yields_every_item_in_order_on_the_callers_loop_and_raises_the_streams_end(sim_thread):
    made_on: set[int] = set()

    async def stream():
        for k in range(200):
            made_on.add(threading.get_ident())
            yield GyroSample(t_ns=1000 + k, t_recv_ns=2000 + k, yaw_rate_rad_s=float(k))
            if k % 50 == 0:
                await asyncio.sleep(0)
        raise DeviceLostError("mock device closed")

    async def consume():
        got = []
        with pytest.raises(DeviceLostError, match="closed"):
            async for s in sim_thread.relay(stream):
                got.append((s.t_ns, s.t_recv_ns, s.yaw_rate_rad_s, threading.get_ident()))
        return got

    got = asyncio.run(consume())
    assert [g[:3] for g in got] == [(1000 + k, 2000 + k, float(k)) for k in range(200)]
    assert {g[3] for g in got} == {threading.get_ident()}
    assert made_on and threading.get_ident() not in made_on


def test_closing_the_relay_cancels_the_stream_on_the_simulators_thread(sim_thread):
    ended = threading.Event()

    async def endless():
        try:
            k = 0
            while True:
                k += 1
                yield k
                await asyncio.sleep(0)
        finally:
            ended.set()

    async def take_three():
        relay = sim_thread.relay(endless)
        got = [await relay.__anext__() for _ in range(3)]
        await relay.aclose()
        return got

    assert asyncio.run(take_three()) == [1, 2, 3]
    assert ended.wait(10)


def test_a_mock_on_the_simulators_thread_keeps_its_order_and_its_delivery_delay(sim_thread):
    clock = MonotonicClock(spin_ns=0)
    reads: set[int] = set()

    class Spy(LockedWorld):
        def state_at(self, t_ns):
            reads.add(threading.get_ident())
            return super().state_at(t_ns)

    async def run():
        world = Spy(SimWorld(clock=clock))
        imu = MockImuSource(MockImuParams(latency_ms=5.0), DriverContext(clock=clock, world=world,
                                                                         sim_thread=sim_thread))
        await imu.open()
        t0 = clock.now_ns()
        got = []
        async for s in imu.samples():
            got.append(s)
            if len(got) == 12:
                break
        await imu.close()
        return t0, got

    t0, got = asyncio.run(run())
    gyro = [s.t_ns for s in got if isinstance(s, GyroSample)]
    assert gyro and gyro == sorted(gyro) and gyro[0] >= t0 + 5_000_000  # the first one period after open()
    assert all(s.t_recv_ns >= s.t_ns + 5_000_000 for s in got)
    assert [s.t_recv_ns for s in got] == sorted(s.t_recv_ns for s in got)
    assert reads and threading.get_ident() not in reads


def test_locked_world_passes_calls_and_attributes_through():
    world = SimWorld()
    locked = LockedWorld(world)
    t = world.t0_ns + 20_000_000
    assert locked.state_at(t) == world.state_at(t)
    assert locked.truth_at(t) == world.truth_at(t)
    assert locked.specific_force_at(t) == world.specific_force_at(t)
    locked.apply_command(t, 0.1, 100.0)
    assert locked.commands_applied == world.commands_applied == 1
    assert locked.params is world.params and locked.time_ns == world.time_ns
