"""VescSerialActuator against the emulated VESC over a pty pair (real I/O, so real time; waits have time-outs)."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import pytest
import pytest_asyncio

from drivers.vesc.emulator import ModelConfig, PtyVescEmulator, VescModel
from drivers.vesc.protocol import FirmwareVersion
from drivers.vesc.serial import VescSerialActuator
from drivers.vesc.units import VescUnits
from hal.clock import MonotonicClock
from hal.context import DriverContext
from hal.errors import DeviceLostError, DeviceOpenError, FirmwareMismatchError
from hal.roles import Actuator, HealthState
from hal.samples import ActuatorCommand

pytestmark = [pytest.mark.asyncio, pytest.mark.hardware_emulator]

# CI shares two cores with other suites: the silence time-out gets slack so that a preempted loop is not a lost
# link. The detection latency itself is measured on the hang-up path, which does not depend on it.
CI_LINK_TIMEOUT_MS = 400.0
DETECT_BOUND_MS = 50.0  # the requirement
CI_MARGIN_MS = 150.0  # scheduling slack on a loaded 2-core machine


@pytest_asyncio.fixture
async def emu(tmp_path: Path) -> AsyncIterator[PtyVescEmulator]:
    e = PtyVescEmulator(VescModel(ModelConfig()), link_path=str(tmp_path / "vesc"))
    e.start()
    yield e
    e.close()


def make(emu: PtyVescEmulator, ctx: DriverContext, **kw: Any) -> VescSerialActuator:
    kw.setdefault("link_timeout_ms", CI_LINK_TIMEOUT_MS)
    return VescSerialActuator(VescSerialActuator.Params(port=emu.path, **kw), ctx)


async def run_at_100hz(drv: VescSerialActuator, clock: MonotonicClock, n: int, steering: float, wheel: float) -> None:
    t0 = clock.now_ns()
    for k in range(n):
        await clock.sleep_until(t0 + k * 10_000_000)  # absolute deadlines, as the control loop does
        await drv.send(ActuatorCommand(clock.now_ns(), steering, wheel))


async def test_commands_arrive_at_100hz_converted_and_feedback_flows(emu: PtyVescEmulator, ctx: DriverContext,
                                                                     until: Any) -> None:
    drv = make(emu, ctx)
    assert isinstance(drv, Actuator)
    await drv.open()
    try:
        assert drv.health().state == HealthState.OK and drv.firmware.major == 6
        n = 60
        await run_at_100hz(drv, ctx.clock, n, steering=0.1, wheel=50.0)  # type: ignore[arg-type]
        m = emu.model
        await until(lambda: m.counts["SET_RPM"] == n and m.counts["SET_SERVO_POS"] == n, what="all commands")
        units = VescUnits()
        assert m.target == round(units.wheel_to_erpm(50.0))
        assert m.servo_pos == pytest.approx(units.steering_to_servo(0.1), abs=1e-3)
        assert m.rate_hz("SET_RPM", ctx.clock.now_ns(), window_s=0.5) >= 70.0  # 100 Hz, loaded-CI slack
        assert m.counts["GET_VALUES"] >= 10  # polled at 50 Hz for 0.6 s
        latest = None
        async def take() -> None:
            nonlocal latest
            async for fb in drv.feedback():
                latest = fb
                if fb.wheel_speed_rad_s > 45.0:
                    return
        await asyncio.wait_for(take(), 3.0)
        assert latest is not None and latest.t_ns <= latest.t_recv_ns
        assert latest.steering_rad == pytest.approx(0.1, abs=2e-3)
    finally:
        await drv.close()


async def test_brake_and_neutral_commands(emu: PtyVescEmulator, ctx: DriverContext, until: Any) -> None:
    drv = make(emu, ctx, brake_current_a=15.0)
    await drv.open()
    try:
        await drv.send(ActuatorCommand.braking(ctx.clock.now_ns()))
        await until(lambda: emu.model.mode == "brake", what="brake")
        assert emu.model.target == pytest.approx(15.0)
        await drv.send(ActuatorCommand.neutral(ctx.clock.now_ns()))
        await until(lambda: emu.model.mode == "current", what="neutral")
        assert emu.model.target == 0.0
    finally:
        await drv.close()


async def test_close_sends_neutral(emu: PtyVescEmulator, ctx: DriverContext, until: Any) -> None:
    drv = make(emu, ctx)
    await drv.open()
    await drv.send(ActuatorCommand(ctx.clock.now_ns(), 0.2, 80.0))
    await drv.close()
    await until(lambda: emu.model.counts["SET_CURRENT"] == 1, what="neutral on close")
    assert emu.model.mode == "current" and emu.model.servo_pos == pytest.approx(VescUnits().servo_offset, abs=1e-3)
    assert drv.health().state == HealthState.CLOSED
    with pytest.raises(DeviceLostError, match="closed"):
        await drv.send(ActuatorCommand.neutral(0))
    await drv.close()  # idempotent


async def test_firmware_mismatch_is_refused_with_a_clear_message(tmp_path: Path, ctx: DriverContext) -> None:
    e = PtyVescEmulator(VescModel(ModelConfig(fw=FirmwareVersion(3, 40, "410"))), link_path=str(tmp_path / "v"))
    e.start()
    try:
        drv = make(e, ctx)
        with pytest.raises(FirmwareMismatchError) as info:
            await drv.open()
        msg = str(info.value)
        assert e.path in msg and "3.40" in msg and "5, 6" in msg
        assert drv.health().state == HealthState.CLOSED
    finally:
        e.close()


async def test_no_reply_is_refused(emu: PtyVescEmulator, ctx: DriverContext) -> None:
    emu.model.mute = True
    drv = make(emu, ctx, open_timeout_ms=150.0)
    with pytest.raises(DeviceOpenError, match="no reply to FW_VERSION") as info:
        await drv.open()
    assert emu.path in str(info.value) and "got nothing" in str(info.value)


async def test_missing_port_is_refused(tmp_path: Path, ctx: DriverContext) -> None:
    drv = VescSerialActuator(VescSerialActuator.Params(port=str(tmp_path / "nope")), ctx)
    with pytest.raises(DeviceOpenError, match="cannot open"):
        await drv.open()


async def test_unplug_is_detected_fast_and_replug_reconnects(emu: PtyVescEmulator, ctx: DriverContext,
                                                             until: Any, record_property: Any) -> None:
    drv = make(emu, ctx, reconnect_min_s=0.02, reconnect_max_s=0.1)
    await drv.open()
    try:
        await run_at_100hz(drv, ctx.clock, 10, 0.0, 20.0)  # type: ignore[arg-type]
        t_unplug = ctx.clock.now_ns()
        emu.unplug()
        await until(lambda: drv.health().state == HealthState.LOST, timeout_s=2.0, what="link lost")
        assert drv.lost_at_ns is not None
        latency_ms = (drv.lost_at_ns - t_unplug) / 1e6
        record_property("vesc_serial_unplug_detect_ms", latency_ms)
        print(f"vesc serial unplug detected after {latency_ms:.2f} ms")
        assert latency_ms <= DETECT_BOUND_MS + CI_MARGIN_MS
        assert "hang-up" in drv.health().detail or "failed" in drv.health().detail
        with pytest.raises(DeviceLostError, match="link lost"):
            await drv.send(ActuatorCommand.neutral(ctx.clock.now_ns()))
        await asyncio.sleep(0)  # let a reconnect attempt fail on the missing link
        emu.replug()
        assert drv.connected_event is not None
        await asyncio.wait_for(drv.connected_event.wait(), 3.0)
        assert drv.health().state == HealthState.OK and drv.health().counters["reconnects"] == 1
        assert emu.model.counts["FW_VERSION"] == 2  # the firmware was checked again
        before = emu.model.counts["SET_RPM"]
        await drv.send(ActuatorCommand(ctx.clock.now_ns(), 0.0, 30.0))
        await until(lambda: emu.model.counts["SET_RPM"] == before + 1, what="command after reconnect")
    finally:
        await drv.close()


async def test_silence_while_polling_is_a_lost_link(emu: PtyVescEmulator, ctx: DriverContext, until: Any) -> None:
    drv = make(emu, ctx, link_timeout_ms=100.0)
    await drv.open()
    try:
        emu.model.mute = True
        t_mute = ctx.clock.now_ns()
        await until(lambda: drv.health().state == HealthState.LOST, timeout_s=2.0, what="silence detected")
        assert "no reply for 100 ms" in drv.health().detail
        assert drv.lost_at_ns is not None and (drv.lost_at_ns - t_mute) / 1e6 <= 100.0 + CI_MARGIN_MS
        emu.model.mute = False
        assert drv.connected_event is not None
        await asyncio.wait_for(drv.connected_event.wait(), 3.0)
    finally:
        await drv.close()


async def first_feedback_above(drv: VescSerialActuator, wheel_rad_s: float) -> float:
    async def take() -> float:
        async for fb in drv.feedback():
            if fb.wheel_speed_rad_s > wheel_rad_s:
                return fb.wheel_speed_rad_s
        raise AssertionError("feedback ended")
    return await asyncio.wait_for(take(), 3.0)


@pytest.mark.parametrize("fw", [(5, 2), (7, 1)])
async def test_firmware_5_02_and_7_01_give_wheel_speed(fw: tuple[int, int], tmp_path: Path,
                                                        ctx: DriverContext) -> None:
    """5.00-5.02 reply with 73 bytes (no status byte), 7.x with the 74 of 5.03/6.x: both are read."""
    model = VescModel(ModelConfig(fw=FirmwareVersion(*fw, "60")), t0_ns=ctx.clock.now_ns())
    model.erpm = 5000.0  # spinning down (released, 1 s coast): the reply carries a wheel speed
    e = PtyVescEmulator(model, link_path=str(tmp_path / "v"))
    e.start()
    drv = make(e, ctx)
    try:
        await drv.open()
        wheel = await first_feedback_above(drv, 1.0)
        assert wheel == pytest.approx(VescUnits().erpm_to_wheel(model.erpm), rel=0.2)
        health = drv.health()
        assert health.state == HealthState.OK and health.counters.get("bad_replies", 0) == 0
    finally:
        await drv.close()
        e.close()


async def test_unknown_firmware_is_refused_in_one_line_naming_it(tmp_path: Path, ctx: DriverContext) -> None:
    e = PtyVescEmulator(VescModel(ModelConfig(fw=FirmwareVersion(8, 0, "60"))), link_path=str(tmp_path / "v"))
    e.start()
    try:
        with pytest.raises(FirmwareMismatchError) as info:
            await make(e, ctx).open()
        msg = str(info.value)
        assert "8.00" in msg and "5, 6, 7" in msg and "\n" not in msg
    finally:
        e.close()


class ShortValuesModel(VescModel):
    """Firmware that answers FW_VERSION 6.02 but GET_VALUES in a layout nobody knows (60 bytes)."""

    short = True

    def handle(self, payload: bytes, t_ns: int) -> list[bytes]:
        replies = super().handle(payload, t_ns)
        return [r[:60] if self.short and r[:1] == b"\x04" else r for r in replies]


async def test_a_get_values_layout_not_understood_is_degraded_not_healthy(tmp_path: Path, ctx: DriverContext,
                                                                          until: Any) -> None:
    model = ShortValuesModel()
    e = PtyVescEmulator(model, link_path=str(tmp_path / "v"))
    e.start()
    drv = make(e, ctx)
    try:
        await drv.open()
        await until(lambda: drv.health().state == HealthState.DEGRADED, what="degraded")
        detail = drv.health().detail
        assert "60 bytes" in detail and "6.02" in detail and "no wheel-speed feedback" in detail
        assert drv.health().counters["bad_replies"] >= 1
        model.short = False
        await until(lambda: drv.health().state == HealthState.OK, what="ok again")
    finally:
        await drv.close()
        e.close()
