"""Benchmark: 50 simulated seconds of physics + every sensor mock in virtual time.

Prints wall seconds for (a) the physics alone (the world asked at 100 Hz), (b) the non-camera simulation:
world + MockPoseSource (100 Hz) + MockImuSource (200 + 100 Hz) + MockActuator (commands at 100 Hz, feedback 50 Hz)
+ TruthRecorder (120 Hz), consumed by trivial tasks, and (c) the same plus the D435i mock rendering 640x480 colour
and depth at 60 Hz (hal.mock.rgbd + hal.sim.render). Target for (c): <= 3 s.

Each figure is wall time and, in brackets, the process's CPU time over the same stretch: on a shared machine the wall
time also counts the other processes' turns, the CPU time mostly does not (compare that one across runs).

    /work/venv/bin/python bench/bench_sim.py [--seconds 50] [--repeat 3] [--dt 0.005]
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import time

import structlog

from hal.clock import VirtualClock, run
from hal.context import DriverContext
from hal.mock.actuator import MockActuator
from hal.mock.imu import MockImuSource
from hal.mock.pose import MockPoseSource
from hal.mock.truth import TruthRecorder
from hal.samples import ActuatorCommand
from hal.sim.faults import FaultSchedule
from hal.sim.world import SimWorld, WorldParams
from hal.units import NS_PER_S


def physics_only(seconds: float, dt_s: float) -> tuple[float, float]:
    """(wall s, CPU s)."""
    w = SimWorld(WorldParams(physics_dt_s=dt_s), VirtualClock())
    eq = w.equilibrium
    t0, c0 = time.perf_counter(), time.process_time()
    for k in range(1, round(seconds * 100) + 1):
        t = w.t0_ns + k * 10_000_000
        w.apply_command(t, eq.delta_ff_rad, eq.omega_ff_rad_s)
    return time.perf_counter() - t0, time.process_time() - c0


def full(seconds: float, dt_s: float, camera: bool = False) -> tuple[float, dict[str, int], float]:
    """(wall s, samples delivered per stream, CPU s)."""
    clock = VirtualClock()
    counts: dict[str, int] = {}

    async def main() -> None:
        world = SimWorld(WorldParams(physics_dt_s=dt_s), clock)
        ctx = DriverContext(clock=clock, world=world, seed=1, faults=FaultSchedule((), world.t0_ns))
        pose = MockPoseSource(MockPoseSource.Params(), ctx)
        imu = MockImuSource(MockImuSource.Params(), ctx)
        act = MockActuator(MockActuator.Params(), ctx)
        truth = TruthRecorder(TruthRecorder.Params(), ctx)
        devices: list = [pose, imu, act]
        if camera:
            from hal.mock.rgbd import MockRgbdSource

            rgbd = MockRgbdSource(MockRgbdSource.Params(), ctx)
            devices.append(rgbd)
        for dev in devices:
            await dev.open()
        end = world.t0_ns + round(seconds * NS_PER_S)

        async def consume(name: str, stream) -> None:  # type: ignore[no-untyped-def]
            n = 0
            async for s in stream:
                if s.t_recv_ns > end:
                    break
                n += 1
            counts[name] = n

        async def control() -> None:
            eq = world.equilibrium
            t = world.t0_ns
            while t < end:
                t += 10_000_000
                await clock.sleep_until(t)
                await act.send(ActuatorCommand(t, eq.delta_ff_rad, eq.omega_ff_rad_s))

        streams = [consume("zed", pose.poses()), consume("imu", imu.samples()), consume("feedback", act.feedback())]
        if camera:
            streams.append(consume("d435i", rgbd.frames()))
        await asyncio.gather(*streams, truth.run(end), control())
        counts["truth"] = len(truth.samples)
        counts["physics_steps_committed"] = round(seconds / dt_s)

    t0, c0 = time.perf_counter(), time.process_time()
    run(main(), clock)
    return time.perf_counter() - t0, counts, time.process_time() - c0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=50.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--dt", type=float, default=0.005, help="physics step, s")
    args = ap.parse_args()
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))
    phys = [physics_only(args.seconds, args.dt) for _ in range(args.repeat)]
    runs = [full(args.seconds, args.dt) for _ in range(args.repeat)]
    print(f"simulated seconds:            {args.seconds:.0f} (physics step {args.dt * 1e3:.1f} ms)")
    print(f"physics alone:                {_fig(phys)} ({min(p[0] for p in phys) / args.seconds * 1e3:.2f} ms "
          "per simulated s)")
    print(f"physics + ZED/IMU/act/truth:  {_fig([(r[0], r[2]) for r in runs])} "
          f"({args.seconds / min(r[0] for r in runs):.0f}x real time)")
    print(f"samples delivered:            {runs[0][1]}")
    cams = [full(args.seconds, args.dt, camera=True) for _ in range(args.repeat)]
    print(f"... + D435i rendering 60 Hz:  {_fig([(r[0], r[2]) for r in cams])} (target <= 3 s; "
          f"{cams[0][1].get('d435i', 0)} frame pairs)")


def _fig(runs: list[tuple[float, float]]) -> str:
    """Best wall of the runs and the range of their CPU times."""
    cpu = sorted(r[1] for r in runs)
    return f"{min(r[0] for r in runs):.3f} s wall, best of {len(runs)} (CPU {cpu[0]:.2f}-{cpu[-1]:.2f} s)"

if __name__ == "__main__":
    main()
