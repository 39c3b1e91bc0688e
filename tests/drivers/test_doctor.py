"""``driftd doctor`` (driftd/doctor.py): the report's rules on data, every simulated device healthy in virtual time,
and the car's drivers against the device emulators and fakes with one device absent: the others are still opened,
sampled and reported, and the verdict names the absent one."""

from __future__ import annotations

import asyncio
import json
import sys
from pathlib import Path
from typing import Any

import pytest

from driftd import doctor
from driftd.config import from_table, load
from drivers.imu.emulator import PtyRvcEmulator
from drivers.vesc.emulator import ModelConfig, PtyVescEmulator, VescModel
from hal.clock import MonotonicClock, VirtualClock, run
from hal.roles import Health, HealthState
from hal.samples import PoseSample

FAKE_PYZED = Path(__file__).parent / "fake_pyzed"


def pose(t_ns: int, t_recv_ns: int, tracking_ok: bool = True) -> PoseSample:
    return PoseSample(t_ns=t_ns, t_recv_ns=t_recv_ns, x_m=0.0, y_m=0.0, z_m=0.0, yaw_rad=0.0, tracking_ok=tracking_ok)


HEALTHY = Health(HealthState.OK)


# ------------------------------------------------------------------------------------------------ the rules


def test_rate_is_taken_from_the_stamps_and_judged_against_the_configured_one():
    seen = doctor.Seen()
    for k in range(101):  # 100 Hz for 1 s, each delivered 20 ms late
        seen.add("zed", pose(k * 10_000_000, k * 10_000_000 + 20_000_000))
    r = doctor.role_report("pose", "zed", seen=seen, rates_hz={"zed": 100.0}, health=HEALTHY)
    assert r["ok"] and r["rate_hz"] == pytest.approx(100.0) and r["stamp_delay_ms"]["p50"] == pytest.approx(20.0)
    slow = doctor.role_report("pose", "zed", seen=seen, rates_hz={"zed": 120.0}, health=HEALTHY)
    assert not slow["ok"] and "below 90% of the configured 120 Hz" in slow["problems"][0]


def test_stamps_after_arrival_backwards_and_lost_tracking_are_problems():
    seen = doctor.Seen()
    seen.add("zed", pose(10, 5))  # stamped after it arrived: a clock that is not host time
    seen.add("zed", pose(10, 20, tracking_ok=False))  # same stamp again, and tracking lost
    seen.add("zed", pose(30, 40))
    r = doctor.role_report("pose", "zed", seen=seen, rates_hz={"zed": None}, health=HEALTHY)
    text = " | ".join(r["problems"])
    assert not r["ok"] and r["stamps_after_arrival"] == 1 and r["stamps_backwards"] == 1
    assert "timestamp domain" in text and "not after the previous" in text and "tracking not OK in 1 of 3" in text


def test_a_device_that_did_not_open_is_reported_with_its_error():
    r = doctor.role_report("rgbd", "realsense", error="not opened: no RealSense camera")
    assert r == {"driver": "realsense", "opened": False, "error": "not opened: no RealSense camera", "rate_hz": None,
                 "problems": ["not opened: no RealSense camera"], "ok": False}


def test_configured_rates_per_driver():
    cfg = load(None)
    assert doctor.configured_rates_hz("imu", "mock", cfg.devices["imu"].params) == {"gyro": 200.0, "heading": 100.0,
                                                                                   "accel": 100.0}
    quiet = from_table({"commands": {"allow_unauthenticated": True}, "telemetry": {"enabled": False},
                        "devices": {"imu": {"driver": "bno08x-rvc", "options": {"emit_gyro": False,
                                                                                 "emit_accel": False}},
                                    "actuator": {"driver": "vesc-can"}}})
    assert doctor.configured_rates_hz("imu", "bno08x-rvc", quiet.devices["imu"].params) == {"heading": 100.0}
    assert doctor.configured_rates_hz("actuator", "vesc-can", quiet.devices["actuator"].params) == {"wheel": None}


# ------------------------------------------------------------------------------------------------ the simulated car


def test_every_simulated_device_is_healthy_at_its_configured_rate():
    clock = VirtualClock()
    result = run(doctor.examine(load(None), clock, seconds=2.0), clock)
    assert result["ok"], doctor.format_text(result)
    assert list(result["devices"]) == ["pose", "rgbd", "imu", "actuator"]
    for role, r in result["devices"].items():
        for src, s in r["sources"].items():
            assert s["rate_hz"] == pytest.approx(s["configured_hz"], rel=0.01), (role, src)
    assert doctor.verdict(result) == "driftd doctor: all 4 devices healthy"


def test_cli_json_and_exit_code_with_one_device_unplugged(tmp_path, capsys):
    import structlog

    before = structlog.get_config()  # the CLI configures logging for the process: give the others theirs back
    try:
        _cli_with_actuator_unplugged(tmp_path, capsys)
    finally:
        structlog.configure(**before)


def _cli_with_actuator_unplugged(tmp_path, capsys):
    cfg = tmp_path / "car.toml"
    cfg.write_text('extends = "builtin:sim"\n[devices.actuator]\ndriver = "vesc-serial"\n'
                   f'[devices.actuator.options]\nport = "{tmp_path / "vesc"}"\n', encoding="utf-8")
    assert doctor.main(["--config", str(cfg), "--seconds", "1", "--json", "--virtual-time"]) == 1
    out, err = capsys.readouterr()
    devices = json.loads(out)["devices"]
    assert [devices[r]["ok"] for r in ("pose", "rgbd", "imu")] == [True, True, True]
    assert devices["actuator"]["opened"] is False and str(tmp_path / "vesc") in devices["actuator"]["error"]
    assert "1 failing: actuator (not opened:" in err


# ------------------------------------------------------------------------------------------------ emulators, fakes


@pytest.fixture
def fake_zed(monkeypatch: pytest.MonkeyPatch) -> Any:
    monkeypatch.syspath_prepend(str(FAKE_PYZED))
    for name in ("pyzed", "pyzed.sl"):
        monkeypatch.delitem(sys.modules, name, raising=False)
    import pyzed.sl as sl

    sl.set_script(sl.Script(frames=sl.circle(2000)))
    yield sl
    for name in ("pyzed", "pyzed.sl"):
        sys.modules.pop(name, None)


@pytest.mark.asyncio
async def test_car_drivers_on_emulators_with_the_camera_absent(tmp_path, fake_zed):
    vesc = PtyVescEmulator(VescModel(ModelConfig()), link_path=str(tmp_path / "vesc"))
    vesc.start()
    imu = PtyRvcEmulator(lambda t: 10.0 * t)
    imu.start()
    imu_task = asyncio.create_task(imu.run())
    cfg = from_table({
        "commands": {"allow_unauthenticated": True}, "telemetry": {"enabled": False},
        "devices": {
            "pose": {"driver": "zed"},
            "rgbd": {"driver": "realsense", "options": {"backend": "shim"}},  # no shim_source: as if unplugged
            "imu": {"driver": "bno08x-rvc", "options": {"port": imu.path}},
            "actuator": {"driver": "vesc-serial", "options": {"port": vesc.path, "link_timeout_ms": 400.0}},
        }})
    try:
        result = await doctor.examine(cfg, MonotonicClock(spin_ns=0), seconds=1.0)
    finally:
        imu_task.cancel()
        imu.close()
        vesc.close()
    d = result["devices"]
    assert not result["ok"] and not d["rgbd"]["opened"] and "rgbd (not opened:" in doctor.verdict(result)
    assert d["actuator"]["opened"] and d["actuator"]["firmware"].startswith("6.02")
    assert d["actuator"]["sources"]["wheel"]["samples"] > 0 and d["actuator"]["health"]["state"] == "ok"
    assert d["imu"]["opened"] and d["imu"]["sources"]["heading"]["samples"] > 0
    assert d["pose"]["opened"] and d["pose"]["tracking_state"] == "OK" and d["pose"]["clock_mapping"] == "monotonic"
    assert d["pose"]["stamps_after_arrival"] == 0 and d["pose"]["sources"]["zed"]["samples"] > 0
