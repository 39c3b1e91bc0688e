"""The systemd units: `systemd-analyze verify` is clean, hardening exposure is within target, and the settings the
daemon depends on (notify, watchdog, devices, real time) are present and not "hardened" away."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

SYSTEMD_DIR = Path(__file__).resolve().parents[2] / "systemd"
UNITS = ["driftd.service", "driftd-router.service", "driftd-can@.service"]
# Measured with systemd 252 (Debian 12): driftd 1.9, router 1.1, can 2.0. The target for driftd.service is <= 3.0.
EXPOSURE_MAX = {"driftd.service": 3.0, "driftd-router.service": 2.0, "driftd-can@can0.service": 3.0}

ANALYZE = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(
    ANALYZE is None, reason="systemd-analyze not installed (Debian/Ubuntu package: systemd)"
)


def parse_unit(path: Path) -> dict[str, list[str]]:
    """``"Section.Key" -> [values in order]`` (unit files repeat keys, which configparser cannot hold)."""
    out: dict[str, list[str]] = {}
    section = ""
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("[") and line.endswith("]"):
            section = line[1:-1]
            continue
        key, sep, value = line.partition("=")
        assert sep, f"{path.name}: not KEY=value: {raw!r}"
        out.setdefault(f"{section}.{key.strip()}", []).append(value.strip())
    return out


@pytest.fixture
def staged_units(tmp_path: Path) -> Path:
    """Copies of the units whose ExecStart points at a fake executable (verify insists the binary exists)."""
    fake = tmp_path / "bin" / "driftd"
    fake.parent.mkdir()
    fake.write_text("#!/bin/sh\nexit 0\n")
    fake.chmod(0o755)
    for unit in UNITS:
        text = (SYSTEMD_DIR / unit).read_text().replace("/opt/driftd/venv/bin/driftd", str(fake))
        # A template cannot be verified by itself: verify an instance of it.
        (tmp_path / unit.replace("@.", "@can0.")).write_text(text)
    return tmp_path


def _analyze(*args: str) -> subprocess.CompletedProcess[str]:
    assert ANALYZE is not None
    return subprocess.run([ANALYZE, *args], capture_output=True, text=True, timeout=60, check=False)


@needs_analyze
@pytest.mark.parametrize("unit", ["driftd.service", "driftd-router.service", "driftd-can@can0.service"])
def test_verify_is_clean(staged_units: Path, unit: str):
    result = _analyze("verify", str(staged_units / unit))
    # systemd 252 exits 0 on unknown keys and unparsable values and only warns: any output is a defect here.
    assert result.returncode == 0, result.stderr
    assert result.stderr.strip() == "", result.stderr
    assert result.stdout.strip() == "", result.stdout


@needs_analyze
def test_verify_with_the_jetson_drop_in(staged_units: Path):
    drop_dir = staged_units / "driftd.service.d"
    drop_dir.mkdir()
    (drop_dir / "jetson-gpu.conf").write_text((SYSTEMD_DIR / "jetson-gpu.conf").read_text())
    # SYSTEMD_UNIT_PATH makes verify load drop-ins from beside the unit (the trailing ':' keeps the default path).
    env = {**os.environ, "SYSTEMD_UNIT_PATH": f"{staged_units}:"}
    result = subprocess.run(
        [ANALYZE, "verify", str(staged_units / "driftd.service")],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
        env=env,
    )
    assert result.returncode == 0 and result.stderr.strip() == "", result.stderr
    # the drop-in only adds device groups: the exposure stays where it was
    sec = subprocess.run(
        [ANALYZE, "security", "--offline=yes", "--no-pager", str(staged_units / "driftd.service")],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
        env=env,
    )
    match = re.search(r"Overall exposure level for \S+: (\d+\.\d+)", sec.stdout)
    assert match and float(match.group(1)) <= EXPOSURE_MAX["driftd.service"], sec.stdout[-300:]


@needs_analyze
def test_verify_catches_a_typo(staged_units: Path):
    """Guards the test above: a misspelt key does produce output."""
    bad = staged_units / "typo.service"
    bad.write_text((staged_units / "driftd.service").read_text().replace("WatchdogSec=", "WatchdogSecs="))
    assert "WatchdogSecs" in _analyze("verify", str(bad)).stderr


@needs_analyze
@pytest.mark.parametrize("unit", sorted(EXPOSURE_MAX))
def test_security_exposure(staged_units: Path, unit: str):
    result = _analyze("security", "--offline=yes", "--no-pager", str(staged_units / unit))
    assert result.returncode == 0, result.stderr
    match = re.search(r"Overall exposure level for \S+: (\d+\.\d+)", result.stdout)
    assert match, result.stdout[-500:]
    assert float(match.group(1)) <= EXPOSURE_MAX[unit], result.stdout


def test_driftd_unit_contract():
    u = parse_unit(SYSTEMD_DIR / "driftd.service")
    one = {k: v[-1] for k, v in u.items()}
    assert one["Service.Type"] == "notify"
    assert one["Service.NotifyAccess"] == "main"
    assert one["Service.ExecStart"] == "/opt/driftd/venv/bin/driftd run --config /etc/driftd/car.toml"
    assert one["Service.Restart"] == "on-failure"
    assert "Service.WatchdogSec" in one
    assert one["Service.User"] == "driftd"
    assert set(one["Service.SupplementaryGroups"].split()) == {"dialout", "video", "plugdev"}
    # Devices stay reachable: PrivateDevices=yes would hide the serial, video and USB nodes.
    assert one["Service.PrivateDevices"] == "no"
    assert one["Service.DevicePolicy"] == "closed"
    allowed = {v.split()[0] for v in u["Service.DeviceAllow"]}
    assert {"char-ttyACM", "char-ttyUSB", "char-ttyTHS", "char-video4linux", "char-usb_device"} <= allowed
    assert "modprobe@cdc_acm.service" in one["Unit.After"].split()  # else char-ttyACM may be silently dropped
    families = set(one["Service.RestrictAddressFamilies"].split())
    assert {"AF_UNIX", "AF_INET", "AF_CAN", "AF_NETLINK"} <= families
    # Real time for the control loop, so RestrictRealtime must stay off.
    assert one["Service.CPUSchedulingPolicy"] == "fifo"
    assert int(one["Service.CPUSchedulingPriority"]) <= int(one["Service.LimitRTPRIO"])
    assert one.get("Service.RestrictRealtime", "no") == "no"
    assert one["Service.ProtectSystem"] == "strict"
    assert one["Service.StateDirectory"] == "driftd"
    assert one["Service.LogsDirectory"] == "driftd"


def test_router_and_can_units_contract():
    r = parse_unit(SYSTEMD_DIR / "driftd-router.service")
    assert "tcp/127.0.0.1:7448" in r["Service.Environment"][0]  # loopback unless the car's router.env says otherwise
    assert r["Service.ExecStart"][0].endswith("driftd router --listen ${DRIFTD_ROUTER_LISTEN} $DRIFTD_ROUTER_EXTRA")
    c = parse_unit(SYSTEMD_DIR / "driftd-can@.service")
    assert "bitrate ${CAN_BITRATE}" in c["Service.ExecStart"][0]
    assert c["Service.Environment"] == ["CAN_BITRATE=500000"]
    assert c["Service.CapabilityBoundingSet"] == ["CAP_NET_ADMIN"]  # the one privilege the daemon does not have
