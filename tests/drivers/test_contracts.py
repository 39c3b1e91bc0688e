"""One contract per device role, run against the mock and every real implementation that can run here.

- pose: the mock (virtual time) and ``zed`` on the fake pyzed (tests/drivers/fake_pyzed, real time);
- rgbd: the mock and ``realsense`` through its simulator shim (both virtual time), when drivers.realsense imports;
- imu: the mock and ``bno08x-rvc`` over a pty with the RVC emulator;
- actuator: the mock, ``vesc-serial`` (pty emulator), ``vesc-can`` (python-can virtual bus) and ``vesc-serial-sim``;
- every mock again as the daemon's end of the same mock in the simulator's process (hal/sim/process.py, real time).

The contract (hal/roles.py): construction does no I/O; an absent device makes ``open()`` raise DeviceOpenError and
leaves the driver CLOSED; open and close are idempotent; health is CLOSED / OK-or-DEGRADED / CLOSED across the
lifecycle; samples have ``t_ns`` first, strictly increasing per sample type and not after ``t_recv_ns``; ``close()``
ends a running stream (by returning or with DeviceLostError); an actuator's ``close()`` sends neutral.

Last, the daemon on config/sim-vesc.toml for ~8 s of real time: every command crosses the pty.
"""

from __future__ import annotations

import asyncio
import dataclasses
import importlib.util
import itertools
import sys
import uuid
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

import pytest

from hal.clock import MonotonicClock, VirtualClock, run
from hal.context import DriverContext
from hal.errors import DeviceLostError, DeviceOpenError
from hal.roles import Actuator, HealthState, ImuSource, PoseSource, RgbdSource
from hal.samples import ActuatorCommand
from hal.sim.world import SimWorld, WorldParams

FAKE_PYZED = Path(__file__).parent / "fake_pyzed"
REPO = Path(__file__).resolve().parents[2]
PROTOCOLS = {"pose": PoseSource, "rgbd": RgbdSource, "imu": ImuSource, "actuator": Actuator}
STREAMS = {"pose": "poses", "rgbd": "frames", "imu": "samples", "actuator": "feedback"}
LINK_TIMEOUT_MS = 400.0  # a loaded shared CI machine must not read as a lost link


class Impl:
    """How to build one implementation: ``make(ctx)`` (inside the running loop: emulators start there), ``absent``
    (a driver whose device is not there), ``neutral_received`` (actuators), ``cleanup``."""

    role = ""
    virtual = False
    n_samples = 20

    def __init__(self, monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
        self.monkeypatch, self.tmp_path = monkeypatch, tmp_path

    def context(self) -> DriverContext:
        clock: Any = VirtualClock() if self.virtual else MonotonicClock()
        return DriverContext(clock=clock, world=SimWorld(WorldParams(), clock, 0), seed=1)

    async def make(self, ctx: DriverContext) -> Any:
        raise NotImplementedError

    def absent(self, ctx: DriverContext) -> Any:
        raise NotImplementedError

    async def cleanup(self) -> None:
        pass

    async def neutral_received(self, dev: Any) -> bool:
        raise NotImplementedError


async def wait_for_condition(cond: Callable[[], bool], timeout_s: float = 2.0) -> bool:
    """Poll ``cond`` every millisecond of the loop's clock (a device on the other side of a pty needs real time)."""
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    while not cond():
        if loop.time() > end:
            return False
        await asyncio.sleep(0.001)
    return True


# ---------------------------------------------------------------------------------------------------- pose

class MockPose(Impl):
    role, virtual = "pose", True

    async def make(self, ctx: DriverContext) -> Any:
        from hal.mock.pose import MockPoseSource
        return MockPoseSource(MockPoseSource.Params(), ctx)

    def absent(self, ctx: DriverContext) -> Any:
        from hal.mock.pose import MockPoseSource
        return MockPoseSource(MockPoseSource.Params(), dataclasses.replace(ctx, world=None))


class ZedOnFake(Impl):
    role = "pose"

    def _fake(self) -> Any:
        self.monkeypatch.syspath_prepend(str(FAKE_PYZED))
        for name in ("pyzed", "pyzed.sl"):
            self.monkeypatch.delitem(sys.modules, name, raising=False)
        import pyzed.sl as sl
        return sl

    async def make(self, ctx: DriverContext) -> Any:
        from drivers.zed import ZedPoseSource
        sl = self._fake()
        sl.set_script(sl.Script(frames=sl.circle(3000)))
        return ZedPoseSource(ZedPoseSource.Params(), ctx)

    def absent(self, ctx: DriverContext) -> Any:
        from drivers.zed import ZedPoseSource
        sl = self._fake()
        sl.set_script(sl.Script(open_error=sl.ERROR_CODE.CAMERA_NOT_DETECTED))
        return ZedPoseSource(ZedPoseSource.Params(), ctx)

    async def cleanup(self) -> None:
        for name in ("pyzed", "pyzed.sl"):
            sys.modules.pop(name, None)


# ---------------------------------------------------------------------------------------------------- rgbd

class MockRgbd(Impl):
    role, virtual, n_samples = "rgbd", True, 5

    async def make(self, ctx: DriverContext) -> Any:
        from hal.mock.rgbd import MockRgbdSource
        return MockRgbdSource(MockRgbdSource.Params(), ctx)

    def absent(self, ctx: DriverContext) -> Any:
        from hal.mock.rgbd import MockRgbdSource
        return MockRgbdSource(MockRgbdSource.Params(), dataclasses.replace(ctx, world=None))


class RealsenseSimShim(Impl):
    role, virtual, n_samples = "rgbd", True, 5

    def _cls(self) -> Any:
        if importlib.util.find_spec("drivers.realsense") is None:
            pytest.skip("drivers.realsense is not there yet")
        source = pytest.importorskip("drivers.realsense.source")
        return source.RealsenseRgbdSource

    async def make(self, ctx: DriverContext) -> Any:
        cls = self._cls()
        return cls(cls.Params(backend="shim", shim_source="sim"), ctx)

    def absent(self, ctx: DriverContext) -> Any:
        cls = self._cls()
        # No camera here: pyrealsense2 is missing or sees none; either way open() must say so.
        return cls(cls.Params(backend="pyrealsense2", first_frame_timeout_ms=200), ctx)


# ---------------------------------------------------------------------------------------------------- imu

class MockImu(Impl):
    role, virtual = "imu", True

    async def make(self, ctx: DriverContext) -> Any:
        from hal.mock.imu import MockImuSource
        return MockImuSource(MockImuSource.Params(), ctx)

    def absent(self, ctx: DriverContext) -> Any:
        from hal.mock.imu import MockImuSource
        return MockImuSource(MockImuSource.Params(), dataclasses.replace(ctx, world=None))


class Bno08xOverPty(Impl):
    role = "imu"

    async def make(self, ctx: DriverContext) -> Any:
        from drivers.imu.bno08x import Bno08xRvcImuSource
        from drivers.imu.emulator import PtyRvcEmulator
        self.emu = PtyRvcEmulator(lambda t: 40.0 * t, clock=ctx.clock)
        path = self.emu.start()
        self.writer = asyncio.ensure_future(self.emu.run())
        return Bno08xRvcImuSource(Bno08xRvcImuSource.Params(port=path), ctx)

    def absent(self, ctx: DriverContext) -> Any:
        from drivers.imu.bno08x import Bno08xRvcImuSource
        return Bno08xRvcImuSource(Bno08xRvcImuSource.Params(port=str(self.tmp_path / "no-imu")), ctx)

    async def cleanup(self) -> None:
        if hasattr(self, "emu"):
            self.emu.unplug()
            await self.writer


# ---------------------------------------------------------------------------------------------------- actuator

class MockAct(Impl):
    role, virtual, n_samples = "actuator", True, 5

    async def make(self, ctx: DriverContext) -> Any:
        from hal.mock.actuator import MockActuator
        return MockActuator(MockActuator.Params(), ctx)

    def absent(self, ctx: DriverContext) -> Any:
        from hal.mock.actuator import MockActuator
        return MockActuator(MockActuator.Params(), dataclasses.replace(ctx, world=None))

    async def neutral_received(self, dev: Any) -> bool:
        c = dev.last_command
        return c is not None and c.steering_rad == 0.0 and c.wheel_speed_rad_s == 0.0 and not c.brake


class VescSerialPty(Impl):
    role, n_samples = "actuator", 5

    async def make(self, ctx: DriverContext) -> Any:
        from drivers.vesc.emulator import PtyVescEmulator, VescModel
        from drivers.vesc.serial import VescSerialActuator
        self.emu = PtyVescEmulator(VescModel(), clock=ctx.clock)
        path = self.emu.start()
        return VescSerialActuator(VescSerialActuator.Params(port=path, link_timeout_ms=LINK_TIMEOUT_MS), ctx)

    def absent(self, ctx: DriverContext) -> Any:
        from drivers.vesc.serial import VescSerialActuator
        return VescSerialActuator(VescSerialActuator.Params(port=str(self.tmp_path / "no-vesc")), ctx)

    async def neutral_received(self, dev: Any) -> bool:
        m, offset = self.emu.model, dev.params.units.servo_offset
        return await wait_for_condition(
            lambda: m.mode == "current" and m.target == 0.0 and abs(m.servo_pos - offset) < 1e-3)

    async def cleanup(self) -> None:
        if hasattr(self, "emu"):
            self.emu.close()


class VescCanVirtual(Impl):
    role, n_samples = "actuator", 5

    async def make(self, ctx: DriverContext) -> Any:
        import can

        from drivers.vesc.can import VescCanActuator
        from drivers.vesc.can_emulator import CanVescEmulator
        self.channel = f"contract-{uuid.uuid4().hex[:8]}"
        self.bus = can.Bus(interface="virtual", channel=self.channel)
        self.emu = CanVescEmulator(self.bus, status_rate_hz=50.0)
        self.emu.start()
        return VescCanActuator(VescCanActuator.Params(interface="virtual", channel=self.channel,
                                                      link_timeout_ms=LINK_TIMEOUT_MS), ctx)

    def absent(self, ctx: DriverContext) -> Any:
        from drivers.vesc.can import VescCanActuator
        # A virtual bus nobody else is on: no FW_VERSION / PONG comes back.
        return VescCanActuator(VescCanActuator.Params(interface="virtual", channel=f"nobody-{uuid.uuid4().hex[:8]}",
                                                      open_timeout_ms=100.0), ctx)

    async def neutral_received(self, dev: Any) -> bool:
        m, offset = self.emu.model, dev.params.units.servo_offset
        return await wait_for_condition(
            lambda: m.mode == "current" and m.target == 0.0 and abs(m.servo_pos - offset) < 1e-3)

    async def cleanup(self) -> None:
        if hasattr(self, "emu"):
            self.emu.stop()
            self.bus.shutdown()


class VescSerialSim(Impl):
    role, n_samples = "actuator", 5

    async def make(self, ctx: DriverContext) -> Any:
        from drivers.vesc.simlink import VescSerialSimActuator
        return VescSerialSimActuator(VescSerialSimActuator.Params(link_timeout_ms=LINK_TIMEOUT_MS), ctx)

    def absent(self, ctx: DriverContext) -> Any:
        from drivers.vesc.simlink import VescSerialSimActuator
        return VescSerialSimActuator(VescSerialSimActuator.Params(), dataclasses.replace(ctx, world=None))

    async def neutral_received(self, dev: Any) -> bool:
        def neutral() -> bool:
            last = dev.model.last_applied
            return last is not None and abs(last[1]) < 1e-3 and last[2] == 0.0 and not last[3]
        return await wait_for_condition(neutral)


# ---------------------------------------------------------------------------------------------------- sim process

class InSimProcess(Impl):
    """A mock whose world and scheduler run in the simulator's process (real time): ``make`` starts the process
    with that mock, ``absent`` with none (the child has no such device: open() must say so)."""

    mock: Callable[[], type[Any]]

    def context(self) -> DriverContext:
        return DriverContext(clock=MonotonicClock(), seed=1)

    def _start(self, ctx: DriverContext, devices: tuple[tuple[str, str, Any], ...]) -> DriverContext:
        from hal.sim.process import SimProcess, WorldSpec, frame_slot_bytes
        cls = self.mock()
        slot = frame_slot_bytes(cls.Params()) if self.role == "rgbd" else 0
        self.sim = SimProcess(WorldSpec(world=WorldParams(), devices=devices, seed=1, t0_ns=ctx.clock.now_ns(),
                                        frame_slot_bytes=slot))
        self.sim.start()
        return dataclasses.replace(ctx, world=self.sim, sim_process=self.sim)

    async def make(self, ctx: DriverContext) -> Any:
        cls = self.mock()
        return cls(cls.Params(), self._start(ctx, ((self.role, "mock", cls.Params()),)))

    def absent(self, ctx: DriverContext) -> Any:
        cls = self.mock()
        return cls(cls.Params(), self._start(ctx, ()))

    async def neutral_received(self, dev: Any) -> bool:
        return await MockAct.neutral_received(self, dev)  # type: ignore[arg-type]

    async def cleanup(self) -> None:
        if hasattr(self, "sim"):
            self.sim.stop()


def _mock(role: str) -> Callable[[], type[Any]]:
    from hal import registry
    return lambda: registry.resolve(role, "mock")


class MockPoseInSimProcess(InSimProcess):
    role, mock = "pose", staticmethod(_mock("pose"))


class MockRgbdInSimProcess(InSimProcess):
    role, n_samples, mock = "rgbd", 5, staticmethod(_mock("rgbd"))


class MockImuInSimProcess(InSimProcess):
    role, mock = "imu", staticmethod(_mock("imu"))


class MockActInSimProcess(InSimProcess):
    role, n_samples, mock = "actuator", 5, staticmethod(_mock("actuator"))


IMPLS = [MockPose, ZedOnFake, MockRgbd, RealsenseSimShim, MockImu, Bno08xOverPty, MockAct, VescSerialPty,
         VescCanVirtual, VescSerialSim, MockPoseInSimProcess, MockRgbdInSimProcess, MockImuInSimProcess,
         MockActInSimProcess]


@pytest.fixture(params=IMPLS, ids=lambda c: f"{c.role}-{c.__name__}")
def impl(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Impl:
    return request.param(monkeypatch, tmp_path)


def scenario(impl: Impl, body: Callable[[Impl, DriverContext], Any]) -> None:
    ctx = impl.context()

    async def main() -> None:
        try:
            await body(impl, ctx)
        finally:
            await impl.cleanup()

    run(main(), ctx.clock)


async def take(stream: AsyncIterator[Any], n: int, timeout_s: float = 5.0) -> list[Any]:
    out: list[Any] = []

    async def go() -> None:
        async for s in stream:
            out.append(s)
            if len(out) >= n:
                return

    await asyncio.wait_for(go(), timeout_s)
    return out


# ---------------------------------------------------------------------------------------------------- the contract

def test_construction_does_no_io_and_an_absent_device_fails_open_cleanly(impl: Impl) -> None:
    async def body(impl: Impl, ctx: DriverContext) -> None:
        dev = impl.absent(ctx)  # would raise here if the constructor touched the device
        assert isinstance(dev, PROTOCOLS[impl.role])
        assert dev.health().state is HealthState.CLOSED
        await dev.close()  # close before open: a no-op
        with pytest.raises(DeviceOpenError) as err:
            await dev.open()
        assert str(err.value)  # says why
        assert dev.health().state is HealthState.CLOSED
        await dev.close()

    scenario(impl, body)


def test_open_and_close_are_idempotent_and_health_follows(impl: Impl) -> None:
    async def body(impl: Impl, ctx: DriverContext) -> None:
        dev = await impl.make(ctx)
        assert dev.health().state is HealthState.CLOSED
        await dev.open()
        await dev.open()
        assert dev.health().state in (HealthState.OK, HealthState.DEGRADED)
        assert all(isinstance(v, int) for v in dev.health().counters.values())
        await dev.close()
        await dev.close()
        assert dev.health().state is HealthState.CLOSED
        # A stream asked for after close() yields nothing: it raises DeviceLostError or ends at once.
        with pytest.raises((DeviceLostError, StopAsyncIteration)):
            s = getattr(dev, STREAMS[impl.role])()
            await asyncio.wait_for(s.__anext__(), 2.0)

    scenario(impl, body)


def test_samples_carry_t_ns_first_increasing_and_not_after_arrival(impl: Impl) -> None:
    async def body(impl: Impl, ctx: DriverContext) -> None:
        dev = await impl.make(ctx)
        await dev.open()
        try:
            got = await take(getattr(dev, STREAMS[impl.role])(), impl.n_samples)
        finally:
            await dev.close()
        by_type: dict[type, list[Any]] = {}
        for s in got:
            assert dataclasses.fields(s)[0].name == "t_ns" and isinstance(s.t_ns, int)
            assert s.t_ns <= s.t_recv_ns
            by_type.setdefault(type(s), []).append(s.t_ns)
        for ts in by_type.values():
            assert all(b > a for a, b in itertools.pairwise(ts)), ts

    scenario(impl, body)


def test_close_ends_a_running_stream(impl: Impl) -> None:
    async def body(impl: Impl, ctx: DriverContext) -> None:
        dev = await impl.make(ctx)
        await dev.open()
        first = asyncio.Event()
        ended: list[str] = []

        async def consume() -> None:
            try:
                async for _ in getattr(dev, STREAMS[impl.role])():
                    first.set()
                ended.append("returned")
            except DeviceLostError:
                ended.append("device_lost")

        task = asyncio.ensure_future(consume())
        await asyncio.wait_for(first.wait(), 5.0)
        await dev.close()
        await asyncio.wait_for(task, 5.0)
        assert ended and ended[0] in ("returned", "device_lost")

    scenario(impl, body)


@pytest.mark.parametrize("impl_cls", [c for c in IMPLS if c.role == "actuator"], ids=lambda c: c.__name__)
def test_actuator_close_sends_neutral(impl_cls: type[Impl], monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    impl = impl_cls(monkeypatch, tmp_path)

    async def body(impl: Impl, ctx: DriverContext) -> None:
        dev = await impl.make(ctx)
        await dev.open()
        await dev.send(ActuatorCommand(ctx.clock.now_ns(), 0.2, 120.0))  # driving: not neutral
        await dev.close()
        assert await impl.neutral_received(dev)
        with pytest.raises(DeviceLostError):
            await dev.send(ActuatorCommand(ctx.clock.now_ns(), 0.0, 0.0))

    scenario(impl, body)


# ---------------------------------------------------------------------------------------------------- sim-vesc daemon

@pytest.mark.hardware_emulator
def test_daemon_on_sim_vesc_config_sends_every_command_through_the_pty() -> None:
    """~8 s of real time (pty I/O cannot run on virtual time). Asserts on counters, not on timing: the shared 2-core
    machine misses deadlines, so the deadline failsafe is relaxed here and nothing about the drift is asserted."""
    from driftd.config import load
    from driftd.runtime import Daemon

    cfg = load(REPO / "config" / "sim-vesc.toml",
               {"telemetry": {"enabled": False}, "controller": {"supervisor": {"max_consecutive_misses": 1000}}})
    daemon = Daemon(cfg, MonotonicClock(spin_ns=int(cfg.loop.spin_s * 1e9)), seed=2, duration_s=8.0)
    summary = run(daemon.run(), daemon.clock)
    act = daemon.devices["actuator"]
    counters = act.emulator_counters()
    counts = counters["counts"]
    sent = act.health().counters["commands"]  # every send() the daemon made, including the final neutral
    # ~800 at 100 Hz for 8 s; a core shared with other test runs gave 363. The counts below are the assertion.
    assert sent >= 200
    # Each send is one motor frame and one servo frame, none lost or garbled; close() adds one more neutral pair
    # unless the link was down at that moment.
    motor = counts.get("SET_RPM", 0) + counts.get("SET_CURRENT", 0) + counts.get("SET_CURRENT_BRAKE", 0)
    assert counts["SET_SERVO_POS"] == motor
    assert sent <= motor <= sent + 1
    assert counters["applied"] == counts["SET_SERVO_POS"] and counters["apply_errors"] == 0
    assert counts["SET_RPM"] > 100  # it did drive through the ERPM path
    assert counts["GET_VALUES"] >= 100  # polled at 50 Hz (~400), loaded-machine slack
    _, steering, wheel, brake = counters["last_applied"]
    assert abs(steering) < 1e-3 and wheel == 0.0 and not brake  # neutral last
    assert summary["sim_duration_s"] == pytest.approx(8.0, abs=0.5)
