"""CAN ids and payloads against the examples of docs/vesc.md (Protocol); buffered replies; status frames."""

from __future__ import annotations

import pytest

from drivers.vesc import can_protocol as cp
from drivers.vesc import protocol


def test_reference_examples() -> None:
    assert cp.set_rpm(1, 10000) == (0x301, bytes.fromhex("00002710"))
    assert cp.set_current_brake(1, 20) == (0x201, bytes.fromhex("00004E20"))
    assert cp.set_servo_pos(1, 0x0A, 0.5) == (0x801, bytes.fromhex("0A020C01F4"))
    assert cp.ping(1, 0x0A) == (0x1101, bytes.fromhex("0A"))
    assert cp.pong(0x0A, 1)[0] == 0x120A


def test_set_current_is_always_four_bytes() -> None:
    arb, data = cp.set_current(3, 5.0)
    assert arb == 0x103 and data == bytes.fromhex("00001388") and len(data) == 4
    assert len(cp.set_current(3, 0.0)[1]) == 4


def test_ids_split_and_bounds() -> None:
    assert cp.split_id(0x1B05) == (5, cp.CanPacketId.STATUS_5)
    assert cp.can_id(255, cp.CanPacketId.STATUS) == 0x9FF
    with pytest.raises(ValueError, match=r"outside 0\.\.255"):
        cp.can_id(256, cp.CanPacketId.SET_RPM)
    with pytest.raises(ValueError, match="at most 6"):
        cp.short_buffer(1, 10, bytes(7))


def test_status_frames_round_trip() -> None:
    arb, data = cp.encode_status(1, cp.Status(-12000.0, 12.3, -0.456))
    assert arb == 0x901 and len(data) == 8
    assert cp.decode_status(data) == cp.Status(-12000.0, 12.3, -0.456)
    arb4, d4 = cp.encode_status4(1, cp.Status4(35.5, 40.1, 2.5, 10.0))
    assert arb4 == 0x1001 and cp.decode_status4(d4) == cp.Status4(35.5, 40.1, 2.5, 10.0)
    arb5, d5 = cp.encode_status5(1, cp.Status5(123456, 12.1))
    assert arb5 == 0x1B01 and len(d5) == 8 and cp.decode_status5(d5) == cp.Status5(123456, 12.1)
    with pytest.raises(ValueError, match="STATUS frame too short"):
        cp.decode_status(bytes(4))


def test_status_frames_truncate_as_the_firmware_does() -> None:
    # comm/comm_can.c comm_can_send_status1: (int32_t)rpm, (int16_t)(current * 1e1), (int16_t)(duty * 1e3)
    _, data = cp.encode_status(1, cp.Status(-12000.9, 12.39, -0.4569))
    assert cp.decode_status(data) == cp.Status(-12000.0, 12.3, -0.456)
    _, d5 = cp.encode_status5(1, cp.Status5(7, 12.19))
    assert cp.decode_status5(d5).v_in_v == 12.1


@pytest.mark.parametrize("size", [3, 6, 7, 30, 300])
def test_buffered_reply_reassembles(size: int) -> None:
    payload = bytes([0]) + bytes(range(1, size)) if size < 256 else bytes([0]) + bytes(i % 251 for i in range(size - 1))
    msgs = cp.reply_buffer(10, 1, payload)
    if size <= 6:
        assert len(msgs) == 1 and msgs[0][0] == 0x80A
    else:
        assert msgs[-1][0] == (cp.CanPacketId.PROCESS_RX_BUFFER << 8) | 10
    asm = cp.BufferAssembler()
    results = [asm.feed(cp.split_id(arb)[1], data) for arb, data in msgs]
    assert results[-1] == (1, payload)
    assert all(r is None for r in results[:-1])


def test_lost_chunk_is_a_crc_error() -> None:
    payload = protocol.encode_fw_version(protocol.FirmwareVersion(6, 2, "60", "0102030405060708090a0b0c"))
    msgs = cp.reply_buffer(10, 1, payload)
    asm = cp.BufferAssembler()
    for arb, data in msgs[:1] + msgs[2:]:
        assert asm.feed(cp.split_id(arb)[1], data) is None
    assert asm.crc_errors == 1
