"""VescCanActuator against the emulated VESC on python-can's virtual bus, and once over slcan on a pty pair."""

from __future__ import annotations

import asyncio
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import pytest
from structlog.testing import capture_logs

from drivers.vesc.can import VescCanActuator
from drivers.vesc.can_emulator import CanVescEmulator, SlcanAdapter
from drivers.vesc.emulator import ModelConfig, VescModel
from drivers.vesc.protocol import FirmwareVersion
from drivers.vesc.units import VescUnits
from hal.context import DriverContext
from hal.errors import DeviceOpenError, FirmwareMismatchError
from hal.roles import HealthState
from hal.samples import ActuatorCommand

pytestmark = [pytest.mark.asyncio, pytest.mark.hardware_emulator]

CI_LINK_TIMEOUT_MS = 400.0


@pytest.fixture
def channel() -> str:
    return f"vesc-{uuid.uuid4().hex[:8]}"


def serve(channel: str, status_rate_hz: float | None = 50.0,
          model: VescModel | None = None) -> Iterator[CanVescEmulator]:
    """The emulator on ``channel``, broadcasting STATUS at ``status_rate_hz`` (None: the emulator's default)."""
    bus = can.Bus(interface="virtual", channel=channel)
    rate = {} if status_rate_hz is None else {"status_rate_hz": status_rate_hz}
    emu = CanVescEmulator(bus, model or VescModel(), **rate)
    emu.start()
    try:
        yield emu
    finally:
        emu.stop()
        bus.shutdown()


@pytest.fixture
def emu(channel: str) -> Iterator[CanVescEmulator]:
    yield from serve(channel)


def make(channel: str, ctx: DriverContext, **kw: Any) -> VescCanActuator:
    kw.setdefault("link_timeout_ms", CI_LINK_TIMEOUT_MS)
    return VescCanActuator(VescCanActuator.Params(interface="virtual", channel=channel, **kw), ctx)


async def test_commands_servo_and_status_feedback(emu: CanVescEmulator, channel: str, ctx: DriverContext,
                                                  until: Any) -> None:
    drv = make(channel, ctx)
    await drv.open()
    try:
        assert drv.firmware.major == 6 and emu.pings >= 1
        for _ in range(20):
            await drv.send(ActuatorCommand(ctx.clock.now_ns(), -0.1, 60.0))
        m = emu.model
        await until(lambda: m.counts["SET_RPM"] == 20 and m.counts["SET_SERVO_POS"] == 20, what="commands")
        units = VescUnits()
        assert m.target == round(units.wheel_to_erpm(60.0))
        assert m.servo_pos == pytest.approx(units.steering_to_servo(-0.1), abs=1e-3)

        async def first_moving() -> float:
            async for fb in drv.feedback():
                if fb.wheel_speed_rad_s > 1.0:
                    return fb.steering_rad
            return 0.0
        steering = await asyncio.wait_for(first_moving(), 3.0)
        assert steering == pytest.approx(-0.1, abs=2e-3)
        # STATUS_5 is its own broadcast: the first moving STATUS can come before it (a race seen under load)
        await until(lambda: drv.status5 is not None, what="status5")
        assert drv.status5.v_in_v == pytest.approx(12.0)
        await drv.send(ActuatorCommand.braking(ctx.clock.now_ns()))
        await until(lambda: m.mode == "brake", what="brake")
    finally:
        await drv.close()
    await until(lambda: emu.model.mode == "current", what="neutral on close")


async def test_no_status_broadcast_warns(channel: str, ctx: DriverContext, until: Any) -> None:
    for emu in serve(channel, status_rate_hz=None):  # the emulator's default is the firmware's: no STATUS
        with capture_logs() as logs:
            drv = make(channel, ctx, status_timeout_s=0.2)
            await drv.open()
            try:
                await until(lambda d=drv: d.health().counters.get("status_missing", 0) == 1, what="warning")
            finally:
                await drv.close()
        warn = [e for e in logs if e["event"] == "vesc_status_missing"]
        assert len(warn) == 1 and "Status Message" in warn[0]["hint"]
        assert drv.health().counters.get("link_lost", 0) == 0  # no STATUS is not a lost link: PONGs prove it
        assert emu.status_sent == 0 and emu.pings >= 1


async def test_no_pong_and_firmware_mismatch(channel: str, ctx: DriverContext) -> None:
    drv = make(channel, ctx, open_timeout_ms=150.0, controller_id=7)
    with pytest.raises(DeviceOpenError, match="no PONG") as info:
        for _ in serve(channel):  # answers as id 1 only
            await drv.open()
    assert "VESC id 7 on virtual" in str(info.value)
    old = VescModel(ModelConfig(fw=FirmwareVersion(4, 1, "410")))
    for _ in serve(channel, model=old):
        with pytest.raises(FirmwareMismatchError, match=r"4\.01"):
            await make(channel, ctx).open()


async def test_silence_is_lost_and_comes_back(emu: CanVescEmulator, channel: str, ctx: DriverContext,
                                              until: Any) -> None:
    drv = make(channel, ctx, link_timeout_ms=100.0, reconnect_min_s=0.02, reconnect_max_s=0.1)
    await drv.open()
    try:
        emu.model.mute = True  # a VESC that lost power: no PONG, no STATUS
        await until(lambda: drv.health().state == HealthState.LOST, what="lost")
        assert "no reply" in drv.health().detail
        emu.model.mute = False
        assert drv.connected_event is not None
        await asyncio.wait_for(drv.connected_event.wait(), 3.0)
        assert drv.health().counters["reconnects"] == 1
    finally:
        await drv.close()


async def test_over_slcan_on_a_pty(tmp_path: Path, ctx: DriverContext, until: Any) -> None:
    adapter = SlcanAdapter(str(tmp_path / "slcan"))
    emu = CanVescEmulator(adapter, VescModel(), status_rate_hz=50.0)
    emu.start()
    drv = VescCanActuator(VescCanActuator.Params(interface="slcan", channel=adapter.path, sleep_after_open_s=0.0,
                                                 link_timeout_ms=CI_LINK_TIMEOUT_MS), ctx)
    try:
        await drv.open()
        assert "O" in adapter.commands and "S6" in adapter.commands  # opened at 500 kbit/s
        for _ in range(5):
            await drv.send(ActuatorCommand(ctx.clock.now_ns(), 0.0, 40.0))
        await until(lambda: emu.model.counts["SET_RPM"] == 5, what="commands over slcan")
        await until(lambda: drv.statuses > 0, what="status over slcan")
    finally:
        await drv.close()
        emu.stop()
        adapter.shutdown()
