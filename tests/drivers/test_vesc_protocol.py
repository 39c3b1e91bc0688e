"""The UART codec against the frames of docs/vesc.md (Protocol), the parser against garbage, the reply decoders."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.vesc import protocol as p

KNOWN = [
    (p.set_rpm(10000), "02 05 08 00 00 27 10 8F 6D 03"),
    (p.set_rpm(-10000), "02 05 08 FF FF D8 F0 F5 7C 03"),
    (p.set_servo_pos(0.5), "02 03 0C 01 F4 E9 CB 03"),
    (p.get_values(), "02 01 04 40 84 03"),
    (p.fw_version(), "02 01 00 00 00 03"),
    (p.alive(), "02 01 1E F3 FF 03"),
    (p.set_current(5), "02 05 06 00 00 13 88 8B 25 03"),
    (p.set_current_brake(20), "02 05 07 00 00 4E 20 6D 75 03"),
]


@pytest.mark.parametrize(("payload", "hexframe"), KNOWN)
def test_known_frames_byte_for_byte(payload: bytes, hexframe: str) -> None:
    assert p.frame(payload) == bytes.fromhex(hexframe)


def test_crc_is_xmodem() -> None:
    assert p.crc16(b"123456789") == 0x31C3  # the CRC-16/XMODEM check value


def test_long_frame_uses_two_length_bytes() -> None:
    payload = bytes([4]) + bytes(299)
    f = p.frame(payload)
    assert f[:3] == bytes((0x03, 0x01, 0x2C)) and f[-1] == 0x03 and len(f) == 3 + 300 + 3
    assert p.FrameParser().feed(f) == [payload]


def test_frame_rejects_empty_payload() -> None:
    with pytest.raises(ValueError, match="empty"):
        p.frame(b"")


def test_builders_reject_nonfinite_and_clamp_servo() -> None:
    with pytest.raises(ValueError, match="erpm"):
        p.set_rpm(float("nan"))
    with pytest.raises(ValueError, match="int32"):
        p.set_rpm(3e9)
    assert p.set_servo_pos(1.7) == p.set_servo_pos(1.0)
    assert p.set_servo_pos(-0.2)[1:] == b"\x00\x00"


def test_parser_handles_split_frames_and_counts_errors() -> None:
    parser = p.FrameParser()
    f = p.frame(p.set_rpm(10000))
    assert parser.feed(f[:4]) == []
    assert parser.feed(f[4:]) == [p.set_rpm(10000)]
    bad_crc = bytearray(f)
    bad_crc[-2] ^= 0xFF
    bad_end = bytearray(f)
    bad_end[-1] = 0x00
    out = parser.feed(bytes(bad_crc) + bytes(bad_end) + b"\x02\x00" + p.frame(p.alive()))
    assert out == [p.alive()]
    assert parser.crc_errors == 1 and parser.end_errors == 1 and parser.length_errors >= 1
    assert parser.bytes_skipped > 0


def test_false_start_with_large_length_does_not_hold_up_a_later_frame() -> None:
    # 0x03 0x01 0xF0 claims a 496-byte payload; the real frame behind it must come out now, not 500 bytes later.
    parser = p.FrameParser()
    assert parser.feed(b"\x03\x01\xf0" + p.frame(p.get_values())) == [p.get_values()]


@settings(max_examples=300, deadline=None)
@given(
    st.lists(st.tuples(st.binary(max_size=40), st.binary(min_size=1, max_size=300)), min_size=1, max_size=8),
    st.binary(max_size=40),
    st.integers(min_value=1, max_value=64),
)
def test_garbage_interleaved_with_frames_recovers_every_frame(
        parts: list[tuple[bytes, bytes]], tail: bytes, chunk: int) -> None:
    stream = b"".join(garbage + p.frame(payload) for garbage, payload in parts) + tail
    parser = p.FrameParser()
    out: list[bytes] = []
    for i in range(0, len(stream), chunk):  # arbitrary read boundaries
        out.extend(parser.feed(stream[i:i + chunk]))
    # Garbage may itself contain valid frames; every real one must be there, in order.
    want = iter(out)
    for _, payload in parts:
        assert any(got == payload for got in want), f"lost frame {payload.hex()}"


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=600))
def test_parser_never_raises_on_noise(noise: bytes) -> None:
    parser = p.FrameParser()
    for payload in parser.feed(noise):
        assert 1 <= len(payload) <= p.MAX_PAYLOAD


def _values(**kw: object) -> p.VescValues:
    base = dict(temp_fet_c=31.5, temp_motor_c=40.2, avg_motor_current_a=-3.21, avg_input_current_a=1.5,
                avg_id_a=0.1, avg_iq_a=-3.2, duty=0.123, erpm=-12345.0, v_in_v=11.9, amp_hours=0.1234,
                amp_hours_charged=0.0021, watt_hours=1.5, watt_hours_charged=0.02, tachometer=-4321,
                tachometer_abs=98765, fault_code=0, pid_pos_deg=123.456789, controller_id=7,
                temp_mos_c=(30.1, 30.2, 30.3), avg_vd_v=0.5, avg_vq_v=-1.25, status=1)
    base.update(kw)
    return p.VescValues(**base)  # type: ignore[arg-type]


def test_get_values_reply_round_trip_and_layout() -> None:
    v = _values()
    payload = p.encode_values(v)
    assert len(payload) == 74
    assert payload[23:27] == (-12345).to_bytes(4, "big", signed=True)  # rpm at offset 22 after the id byte
    assert payload[58] == 7  # controller_id at offset 57
    assert payload[73] == 1  # status at offset 72
    got = p.decode_values(payload)
    assert got == v and got.timed_out


def test_get_values_reply_of_firmware_5_00_to_5_02_has_no_status_byte() -> None:
    # bldc 5.02 commands.c COMM_GET_VALUES ends with avg_vq (mask bit 20); 5.03 added the status byte (bit 21).
    v = _values(status=None)
    payload = p.encode_values(v)
    assert len(payload) == p.VALUES_LEN_NO_STATUS == 73
    got = p.decode_values(payload)
    assert got == v and got.erpm == -12345.0 and got.fault_code == 0 and got.timed_out is None
    assert p.firmware_has_status(5, 3) and p.firmware_has_status(7, 1) and not p.firmware_has_status(5, 2)


def test_get_values_reply_ignores_fields_a_later_firmware_appends() -> None:
    payload = p.encode_values(_values(status=0)) + bytes(8)
    assert p.decode_values(payload).status == 0


def test_get_values_encoding_truncates_as_the_firmware_does() -> None:
    # util/buffer.c: buffer_append_float32(b, x, scale) is (int32_t)(x * scale): towards zero, not rounded.
    got = p.decode_values(p.encode_values(_values(erpm=-12345.9, temp_fet_c=31.59, duty=0.1239)))
    assert (got.erpm, got.temp_fet_c, got.duty) == (-12345.0, 31.5, 0.123)


def test_get_values_decode_errors_name_the_problem() -> None:
    with pytest.raises(ValueError, match=r"too short: 11 bytes, need 73 \(firmware 5\.00-5\.02\) or 74"):
        p.decode_values(bytes([4]) + bytes(10))
    with pytest.raises(ValueError, match="not a GET_VALUES"):
        p.decode_values(bytes([0]) + bytes(80))


def test_fw_version_round_trip_and_old_firmware() -> None:
    fw = p.FirmwareVersion(6, 2, "60_MK5", "0102030405060708090a0b0c")
    assert p.decode_fw_version(p.encode_fw_version(fw)) == fw
    assert str(fw) == "6.02 on 60_MK5"
    assert p.decode_fw_version(bytes([0, 3, 1])) == p.FirmwareVersion(3, 1, "")
    with pytest.raises(ValueError, match="too short"):
        p.decode_fw_version(bytes([0, 3]))
