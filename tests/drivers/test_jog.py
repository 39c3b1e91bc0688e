"""``driftd jog`` against the VESC emulator: it drives at the control rate through the daemon's actuator path, and
every ending (duration, stop signal, e-stop in the process or over Zenoh, lost link, exception) leaves the VESC in
neutral."""

from __future__ import annotations

import asyncio
import signal
import sys
from pathlib import Path
from typing import Any

import pytest
import pytest_asyncio

from driftd import jog as jogmod
from driftd.config import from_table
from driftd.signals import StopSignals
from drivers.vesc.emulator import ModelConfig, PtyVescEmulator, VescModel
from drivers.vesc.units import VescUnits
from hal.clock import MonotonicClock

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "telemetry"))  # the live-bus helpers of tests/telemetry
from zenoh_live import client_session, free_port


@pytest_asyncio.fixture
async def emu(tmp_path: Path) -> Any:
    e = PtyVescEmulator(VescModel(ModelConfig()), link_path=str(tmp_path / "vesc"))
    e.start()
    yield e
    e.close()


def config(emu: PtyVescEmulator, telemetry: dict[str, Any] | None = None) -> Any:
    """The jog's config: the emulator's VESC, telemetry off unless ``telemetry`` (the [telemetry] table)."""
    return from_table({"commands": {"allow_unauthenticated": True}, "car": {"id": "j1"},
                       "telemetry": telemetry or {"enabled": False},
                       "devices": {"actuator": {"driver": "vesc-serial",
                                                "options": {"port": emu.path, "link_timeout_ms": 400.0}}}})


def in_neutral(model: VescModel) -> bool:
    """Motor released (SET_CURRENT 0) and the servo at straight ahead: what neutral writes."""
    return model.mode == "current" and model.target == 0.0 and model.servo_pos == pytest.approx(
        VescUnits().servo_offset, abs=1e-3)


async def wait_until(cond: Any, what: str, timeout_s: float = 5.0) -> None:
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s  # a time-out only: the wait is on the condition
    while not cond():
        assert loop.time() < end, f"timed out waiting for {what}"
        await asyncio.sleep(0.001)


async def run_jog(emu: PtyVescEmulator, duration_s: float = 5.0, during: Any = None, telemetry: Any = None,
                  **kw: Any) -> str:
    """The jog (0.1 rad, 50 rad/s); ``during(job)`` runs beside it once it drives."""
    tasks = []

    def started(job: jogmod.Jog) -> None:
        if during is not None:
            tasks.append(asyncio.ensure_future(during(job)))

    request = jogmod.JogRequest(steering_rad=0.1, wheel_speed_rad_s=50.0, duration_s=duration_s)
    try:
        return await jogmod.jog(config(emu, telemetry), request, MonotonicClock(spin_ns=0), started=started, **kw)
    finally:
        for t in tasks:
            await t


@pytest.mark.asyncio
async def test_duration_over_drives_at_the_control_rate_then_neutral(emu):
    assert await run_jog(emu, duration_s=0.3) == "duration"
    assert emu.model.counts["SET_RPM"] >= 10  # 100 Hz for 0.3 s, with room for a loaded machine
    await wait_until(lambda: in_neutral(emu.model), "neutral")  # the last bytes may still be in the pty


@pytest.mark.asyncio
async def test_a_stop_signal_ends_in_neutral(emu):
    stops = StopSignals()  # not installed: the handler is called as the signal would call it

    async def interrupt(job: jogmod.Jog) -> None:
        await wait_until(lambda: emu.model.counts["SET_RPM"] >= 5, "driving")
        stops._on_signal(signal.SIGINT, None)

    assert await run_jog(emu, during=interrupt, stops=stops) == "signal SIGINT"
    await wait_until(lambda: in_neutral(emu.model), "neutral")  # the last bytes may still be in the pty


@pytest.mark.asyncio
async def test_estop_brakes_then_neutral_and_other_verbs_are_refused(emu):
    async def estop(job: jogmod.Jog) -> None:
        await wait_until(lambda: emu.model.counts["SET_RPM"] >= 5, "driving")
        assert not job.command("start", 0).ok
        assert job.command("estop", 0).ok

    assert await run_jog(emu, during=estop) == "estop"
    await wait_until(lambda: emu.model.counts["SET_CURRENT_BRAKE"] >= 1, "brake")  # an e-stop brakes last ...
    await wait_until(lambda: in_neutral(emu.model), "neutral")  # ... and the driver's close releases


@pytest.mark.asyncio
async def test_an_estop_over_zenoh_brakes_then_neutral(emu):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    telemetry = {"listen": [endpoint], "connect": [], "multicast_scouting": False}
    replies: list[Any] = []

    def estop_over_the_bus() -> None:  # a plain client, as `driftd cmd estop` is; blocking: on a thread
        session = client_session(endpoint)
        try:
            replies.extend(r for r in session.get("driftd/j1/cmd/estop", payload=b"", timeout=5.0) if r.ok)
        finally:
            session.close()

    async def estop(job: jogmod.Jog) -> None:
        await wait_until(lambda: emu.model.counts["SET_RPM"] >= 5, "driving")
        await asyncio.to_thread(estop_over_the_bus)

    assert await run_jog(emu, during=estop, telemetry=telemetry) == "estop"
    assert len(replies) == 1
    await wait_until(lambda: emu.model.counts["SET_CURRENT_BRAKE"] >= 1, "brake")  # an e-stop brakes last ...
    await wait_until(lambda: in_neutral(emu.model), "neutral")  # ... and the driver's close releases


@pytest.mark.asyncio
async def test_a_lost_link_stops_driving_and_neutral_follows_when_it_is_back(emu):
    async def unplug(job: jogmod.Jog) -> None:
        await wait_until(lambda: emu.model.counts["SET_RPM"] >= 5, "driving")
        emu.unplug()
        await wait_until(lambda: job.stop_event.is_set(), "the jog to see the loss")
        rpm = emu.model.counts["SET_RPM"]
        emu.start()  # replugged behind the same path
        await wait_until(lambda: in_neutral(emu.model), "neutral after the reconnect")
        assert emu.model.counts["SET_RPM"] == rpm  # nothing drove after the loss

    assert await run_jog(emu, during=unplug) == "link lost"


@pytest.mark.asyncio
async def test_an_exception_still_ends_in_neutral(emu, monkeypatch):
    calls = []

    def failing(self: jogmod.Jog, t_ns: int) -> Any:
        calls.append(t_ns)
        if len(calls) > 5:
            raise RuntimeError("boom")
        return original(self, t_ns)

    original = jogmod.Jog.command_at
    monkeypatch.setattr(jogmod.Jog, "command_at", failing)
    with pytest.raises(RuntimeError, match="boom"):
        await run_jog(emu)
    assert emu.model.counts["SET_RPM"] >= 5
    await wait_until(lambda: in_neutral(emu.model), "neutral")


def test_arguments_are_checked():
    with pytest.raises(SystemExit):
        jogmod.parse(["--duration", "600"])
    with pytest.raises(SystemExit):
        jogmod.parse(["--steering", "nan"])
    args = jogmod.parse(["--steering", "0.2", "--wheel-speed", "-30", "--duration", "1.5"])
    assert (args.steering, args.wheel_speed, args.duration) == (0.2, -30.0, 1.5)
