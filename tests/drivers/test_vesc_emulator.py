"""The emulated firmware on virtual time: motor lag, the 1 s command time-out, replies, counters."""

from __future__ import annotations

import math

import pytest

from drivers.vesc import protocol as p
from drivers.vesc.emulator import ModelConfig, VescModel, _build_parser, main
from hal.clock import VirtualClock

MS = 1_000_000


def test_first_order_speed() -> None:
    clock = VirtualClock(0)
    m = VescModel(ModelConfig(tau_s=0.05), t0_ns=0)
    m.handle(p.set_rpm(10000), clock.now_ns())
    clock.advance(50 * MS)
    m.handle(p.alive(), clock.now_ns())
    assert m.erpm == pytest.approx(10000 * (1 - math.exp(-1)), rel=1e-6)
    values = p.decode_values(m.handle(p.get_values(), clock.now_ns())[0])
    assert values.erpm == math.trunc(m.erpm) and values.timed_out is False


def test_timeout_releases_the_motor_and_servo_does_not_reset_it() -> None:
    m = VescModel(ModelConfig(timeout_ms=1000.0), t0_ns=0)
    m.handle(p.set_rpm(10000), 0)
    for t_ms in range(100, 1500, 100):  # servo only: the firmware still times out at 1000 ms
        m.handle(p.set_servo_pos(0.4), t_ms * MS)
    assert m.mode == "released" and m.timeouts == 1 and m.servo_pos == pytest.approx(0.4)
    assert p.decode_values(m.handle(p.get_values(), 1500 * MS)[0]).timed_out


def test_alive_and_motor_commands_reset_the_timeout() -> None:
    m = VescModel(ModelConfig(timeout_ms=1000.0), t0_ns=0)
    m.handle(p.set_rpm(5000), 0)
    for t_ms in range(500, 3000, 500):
        m.handle(p.alive(), t_ms * MS)
    assert m.mode == "rpm" and m.timeouts == 0
    m.handle(p.set_current_brake(20), 3000 * MS)
    m.advance(3900 * MS)
    assert m.mode == "brake" and m.erpm < 5000 * math.exp(-8)
    m.advance(4100 * MS)
    assert m.mode == "released" and m.timeouts == 1


@pytest.mark.parametrize(("fw", "length"), [((5, 2), 73), ((5, 3), 74), ((6, 5), 74), ((7, 1), 74)])
def test_get_values_reply_has_the_layout_of_the_configured_firmware(fw: tuple[int, int], length: int) -> None:
    m = VescModel(ModelConfig(fw=p.FirmwareVersion(*fw, "60")))
    reply = m.handle(p.get_values(), 0)[0]
    assert len(reply) == length and (p.decode_values(reply).status is None) == (length == 73)


def test_fw_version_reply_and_mute() -> None:
    m = VescModel(ModelConfig(fw=p.FirmwareVersion(5, 3, "410")))
    assert p.decode_fw_version(m.handle(p.fw_version(), 0)[0]).major == 5
    m.mute = True
    assert m.handle(p.fw_version(), 1) == []


def test_rate_counter_over_a_window() -> None:
    m = VescModel()
    for k in range(300):  # 100 Hz for 3 s
        m.handle(p.set_rpm(1000), 1_000 * MS + k * 10 * MS)
    now = 1_000 * MS + 299 * 10 * MS
    assert m.counts["SET_RPM"] == 300
    assert m.rate_hz("SET_RPM", now, window_s=1.0) == pytest.approx(100.0)
    assert m.rate_hz("ALIVE", now) == 0.0


def test_cli_refuses_bad_arguments() -> None:
    with pytest.raises(SystemExit):
        main(["--pty", "--fw", "six"])
    with pytest.raises(SystemExit):
        main([])


def test_cli_sends_no_can_status_unless_asked() -> None:
    # bldc applications/appconf_default.h: APPCONF_CAN_STATUS_MSGS_R1 0 (6.00, 7.01), CAN_STATUS_DISABLED (5.x)
    assert _build_parser().parse_args(["--can", "virtual:x"]).status_rate_hz == 0.0
