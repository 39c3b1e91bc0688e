"""hal/sim/process.py: the simulated world in its own process. The samples cross with their time stamps and in
order, frames through the shared ring (slots come back), commands reach the child's actuator, truth is carried
forward on its arc; the child's death ends every stream and fails every send, and the child never outlives the
daemon. (The contract per role: tests/drivers/test_contracts.py, ``*InSimProcess``.)"""

from __future__ import annotations

import asyncio
import itertools
import os
import select
import signal
import subprocess
import sys
import textwrap
from collections.abc import AsyncIterator
from typing import Any

import pytest

from hal import registry
from hal.clock import MonotonicClock, VirtualClock, run
from hal.context import DriverContext
from hal.errors import DeviceLostError
from hal.samples import ActuatorCommand, ActuatorFeedback
from hal.sim.process import FRAME_SLOTS, SimProcess, WorldSpec, carry_truth, frame_slot_bytes
from hal.sim.world import SimWorld, WorldParams

ROLES = ("pose", "rgbd", "imu", "actuator")


def _spec(roles: tuple[str, ...] = ROLES) -> WorldSpec:
    devices = tuple((role, "mock", registry.resolve(role, "mock").Params()) for role in roles)
    rgbd = registry.resolve("rgbd", "mock").Params()
    return WorldSpec(world=WorldParams(), devices=devices, seed=1, t0_ns=MonotonicClock().now_ns(),
                     frame_slot_bytes=frame_slot_bytes(rgbd) if "rgbd" in roles else 0)


async def _open(sim: SimProcess, role: str) -> Any:
    cls = registry.resolve(role, "mock")
    ctx = DriverContext(clock=MonotonicClock(), world=sim, seed=1, sim_process=sim)
    device = cls(cls.Params(), ctx)
    await device.open()
    return device


async def _take(stream: AsyncIterator[Any], n: int, keep: bool = True) -> list[Any]:
    """``n`` items of ``stream`` (a guard of 10 s against a hang: nothing here waits for a time)."""
    out: list[Any] = []

    async def go() -> None:
        async for item in stream:
            out.append(item if keep else item.frame_number)
            if len(out) >= n:
                return

    await asyncio.wait_for(go(), 10.0)
    return out


def _in_process(body: Any, roles: tuple[str, ...] = ROLES) -> Any:
    async def main() -> Any:
        sim = SimProcess(_spec(roles))
        sim.start()
        try:
            return await body(sim)
        finally:
            sim.stop()

    return run(main(), MonotonicClock())


def test_truth_carried_on_its_arc_matches_the_worlds_truth_a_physics_step_later() -> None:
    world = SimWorld(WorldParams(), VirtualClock(), 0)  # the equilibrium drift: r = 1 m, beta -1.4 rad
    t0 = world.t0_ns + 1_000_000_000
    before = world.truth_at(t0)
    for dt_ns in (1_000_000, 5_000_000, 10_000_000):
        carried, true = carry_truth(before, t0 + dt_ns), world.truth_at(t0 + dt_ns)
        assert carried.t_ns == true.t_ns
        assert abs(carried.x_m - true.x_m) < 2e-4 and abs(carried.y_m - true.y_m) < 2e-4, dt_ns
        assert abs(carried.psi_rad - true.psi_rad) < 1e-3 and abs(carried.beta_rad - true.beta_rad) < 1e-3
    assert carry_truth(before, t0 - 1) is before  # never backwards


def test_every_stream_crosses_in_order_with_its_time_stamps_and_truth_comes_with_it() -> None:
    async def body(sim: SimProcess) -> None:
        streams = {"pose": "poses", "imu": "samples", "actuator": "feedback"}
        for role, method in streams.items():
            got = await _take(getattr(await _open(sim, role), method)(), 30)
            for kind, group in itertools.groupby(sorted(got, key=lambda s: type(s).__name__), key=type):
                ts = [s.t_ns for s in group]
                assert ts == sorted(ts) and len(set(ts)) == len(ts), kind
            assert all(s.t_ns < s.t_recv_ns for s in got)  # every mock has a delivery delay
        truth = sim.truth_at(MonotonicClock().now_ns())
        assert truth is not None and abs(truth.x_m ** 2 + truth.y_m ** 2 - 1.0) < 0.05  # on the 1 m circle

    _in_process(body, ("pose", "imu", "actuator"))


def test_frames_come_through_the_ring_and_their_slots_come_back() -> None:
    async def body(sim: SimProcess) -> None:
        frames = (await _open(sim, "rgbd")).frames()
        first = (await _take(frames, 1))[0]
        assert first.color_bgr.shape == (480, 640, 3) and first.depth_z16.dtype.name == "uint16"
        assert first.color_bgr.any() and first.depth_z16.any()
        del first
        numbers = await _take(frames, 3 * FRAME_SLOTS, keep=False)  # each frame freed at once
        assert numbers == list(range(numbers[0], numbers[0] + 3 * FRAME_SLOTS))  # no frame dropped for a slot

    _in_process(body, ("rgbd",))


def test_a_command_reaches_the_childs_actuator() -> None:
    async def body(sim: SimProcess) -> None:
        actuator = await _open(sim, "actuator")
        await actuator.send(ActuatorCommand(MonotonicClock().now_ns(), 0.123, 0.0))
        async for fb in actuator.feedback():
            assert isinstance(fb, ActuatorFeedback)
            if fb.steering_rad == pytest.approx(0.123):  # the child's servo reports it
                break
        assert actuator.last_command.steering_rad == pytest.approx(0.123)

    _in_process(body, ("actuator",))


def test_the_childs_death_ends_every_stream_and_fails_every_send() -> None:
    async def body(sim: SimProcess) -> None:
        pose, actuator = await _open(sim, "pose"), await _open(sim, "actuator")
        poses = pose.poses()
        await _take(poses, 1)
        assert sim.pid is not None
        os.kill(sim.pid, signal.SIGKILL)
        with pytest.raises(DeviceLostError):
            await _take(poses, 10_000)  # ends with the link, whatever was still queued
        with pytest.raises(DeviceLostError):
            await actuator.send(ActuatorCommand(MonotonicClock().now_ns(), 0.0, 0.0))
        pid = sim.pid
        sim.stop()
        with pytest.raises(ChildProcessError):
            os.waitpid(pid, os.WNOHANG)  # reaped: no zombie left

    _in_process(body, ("pose", "actuator"))


def test_the_child_never_outlives_its_daemon() -> None:
    """A daemon that dies at once (SIGKILL: no stop, no close) takes the simulator's process with it."""
    code = textwrap.dedent("""
        import asyncio, os, signal, sys
        sys.path.insert(0, sys.argv[1])
        from tests.sim.test_sim_process import _spec
        from hal.sim.process import SimProcess

        async def main():
            sim = SimProcess(_spec(("pose",)))
            sim.start()
            print("child", sim.pid, flush=True)
            os.kill(os.getpid(), signal.SIGKILL)

        asyncio.run(main())
    """)
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    daemon = subprocess.run([sys.executable, "-c", code, root], capture_output=True, text=True, timeout=60)
    assert daemon.returncode == -signal.SIGKILL, daemon.stderr
    child = int(next(line.split()[1] for line in daemon.stdout.splitlines() if line.startswith("child ")))
    try:
        fd = os.pidfd_open(child)
    except ProcessLookupError:
        return  # already gone
    try:
        readable, _, _ = select.select([fd], [], [], 30.0)  # readable once it exits; 30 s is a guard, not a wait
        assert readable, f"the simulator's process {child} outlived its daemon"
    finally:
        os.close(fd)


class _ChildOnThisLoop:
    """The simulator's process's side of the link on the daemon's own (virtual) loop: the same mocks with the
    world, driven by the daemon's remote ends exactly as the child drives them; from ``dies_at_ns`` on it is a
    dead child (every stream ends, every command raises), as :class:`SimProcess` reports one."""

    def __init__(self, ctx: DriverContext, devices: dict[str, Any], dies_at_ns: int) -> None:
        self.ctx, self.world, self.devices, self.dies_at_ns = ctx, ctx.world, devices, dies_at_ns
        self.params = ctx.world.params
        self.closing: list[asyncio.Task[None]] = []

    def _check(self) -> None:
        if self.ctx.clock.now_ns() >= self.dies_at_ns:
            raise DeviceLostError("the simulator's process ended")

    async def open_device(self, name: str) -> None:
        await self.devices[name][1].open()

    def close_device(self, name: str) -> None:
        self.closing.append(asyncio.ensure_future(self.devices[name][1].close()))

    async def relay(self, name: str) -> AsyncIterator[Any]:
        role, device = self.devices[name]
        async for sample in getattr(device, {"pose": "poses", "rgbd": "frames", "imu": "samples",
                                             "actuator": "feedback"}[role])():
            self._check()
            yield sample

    def command(self, name: str, now_ns: int, command: Any) -> None:
        self._check()
        self.devices[name][1].apply(now_ns, command)

    def truth_at(self, t_ns: int) -> Any:
        return self.world.truth_at(t_ns)


def test_the_daemon_whose_simulator_dies_stops_the_car_and_ends_safe(monkeypatch: pytest.MonkeyPatch) -> None:
    """Virtual time: the simulator's process dies 12 s into a drift; the daemon loses every source and its
    actuator link, its failsafe latches a fault at the first failed send, and every command from 0.1 s after the death
    on is safe (the simulated ESC's own time-out released the motor)."""
    import driftd.runtime as runtime
    from driftd.config import load
    from driftd.observers import Observer

    real_context = runtime.driver_context
    dies_at: list[int] = []

    def context_with_a_child(cfg: Any, clock: Any, seed: int, t0_ns: int) -> DriverContext:
        local = real_context(cfg, clock, seed, t0_ns)  # the child's world and mocks
        devices = {}
        for role in ROLES:
            device = runtime.make_device(cfg.devices[role], local)
            devices[device.name] = (role, device)
        dies_at.append(t0_ns + 12_000_000_000)
        link = _ChildOnThisLoop(local, devices, dies_at[0])
        return DriverContext(clock=clock, world=link, seed=seed, faults=local.faults, sim_process=link)

    monkeypatch.setattr(runtime, "driver_context", context_with_a_child)
    ticks: list[tuple[int, str, Any]] = []

    class Ticks(Observer):
        def on_tick(self, step: Any, missed: int) -> None:
            ticks.append((step.t_ns, step.mode, step.command))

    cfg = load(None, {"telemetry": {"enabled": False}})
    daemon = runtime.Daemon(cfg, VirtualClock(), seed=1, duration_s=20.0, observers=[Ticks()])
    summary = run(daemon.run(), daemon.clock)
    before = [mode for t, mode, _ in ticks if t < dies_at[0]]
    after = [(mode, command) for t, mode, command in ticks if t > dies_at[0] + 100_000_000]
    assert before[-1] == "drift"  # it was drifting when the simulator died
    assert after and all(command.is_safe for _, command in after)
    assert summary["mode_final"] == "fault" and summary["faults"][0] == "actuator_link_lost"  # the first send after
    assert not daemon.link_ok  # the sends failed: the link is known lost
