"""A virtual-time harness for the mock drivers: world + mocks + optional feed-forward commander, samples collected."""

from __future__ import annotations

import asyncio
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from hal.clock import VirtualClock, run
from hal.context import DriverContext
from hal.mock.actuator import MockActuator
from hal.mock.imu import MockImuSource
from hal.mock.pose import MockPoseSource
from hal.mock.truth import TruthRecorder
from hal.samples import ActuatorCommand
from hal.sim.faults import FaultSchedule, FaultSpec
from hal.sim.world import SimWorld, WorldParams


@dataclass
class SimRun:
    world: SimWorld
    pose: MockPoseSource
    imu: MockImuSource
    actuator: MockActuator
    truth: TruthRecorder
    t0_ns: int
    poses: list[Any] = field(default_factory=list)
    imu_samples: list[Any] = field(default_factory=list)
    feedback: list[Any] = field(default_factory=list)
    send_errors: int = 0


def simulate(duration_s: float = 3.0, world: WorldParams | None = None, seed: int = 0,
             faults: Sequence[FaultSpec] = (), pose: MockPoseSource.Params | None = None,
             imu: MockImuSource.Params | None = None, actuator: MockActuator.Params | None = None,
             command_until_s: float | None = None) -> SimRun:
    """Run everything for ``duration_s`` of virtual time. Samples delivered after the end are not collected.

    ``command_until_s``: send the equilibrium feed-forward at 100 Hz until then (None: for the whole run; the
    run's start is 0). Commands that fail (link loss) are counted in ``send_errors``.
    """
    clock = VirtualClock()

    async def main() -> SimRun:
        w = SimWorld(world or WorldParams(), clock, seed)
        ctx = DriverContext(clock=clock, world=w, seed=seed, faults=FaultSchedule(faults, t0_ns=w.t0_ns))
        r = SimRun(world=w, pose=MockPoseSource(pose or MockPoseSource.Params(), ctx),
                   imu=MockImuSource(imu or MockImuSource.Params(), ctx),
                   actuator=MockActuator(actuator or MockActuator.Params(), ctx),
                   truth=TruthRecorder(TruthRecorder.Params(), ctx), t0_ns=w.t0_ns)
        for dev in (r.pose, r.imu, r.actuator):
            await dev.open()
        end = w.t0_ns + round(duration_s * 1e9)

        async def consume(stream: Any, out: list[Any]) -> None:
            async for s in stream:
                if s.t_recv_ns > end:
                    return
                out.append(s)

        async def commander() -> None:
            from hal.errors import DeviceLostError

            stop = end if command_until_s is None else w.t0_ns + round(command_until_s * 1e9)
            eq = w.equilibrium
            t = w.t0_ns
            while True:
                t += 10_000_000
                if t > stop:
                    return
                await clock.sleep_until(t)
                cmd = ActuatorCommand(t, eq.delta_ff_rad, eq.omega_ff_rad_s) if eq else ActuatorCommand.neutral(t)
                try:
                    await r.actuator.send(cmd)
                except DeviceLostError:
                    r.send_errors += 1

        consumers = [asyncio.ensure_future(consume(r.pose.poses(), r.poses)),
                     asyncio.ensure_future(consume(r.imu.samples(), r.imu_samples)),
                     asyncio.ensure_future(consume(r.actuator.feedback(), r.feedback))]
        await asyncio.gather(r.truth.run(end), commander())
        await clock.sleep_until(end + 1)  # a stream that stays silent (a fault for good) must not hang the run
        for task in consumers:
            task.cancel()
        await asyncio.gather(*consumers, return_exceptions=True)
        return r

    return run(main(), clock)
