"""VESC CAN messages: 29-bit ids and payloads (pure; docs/vesc.md, firmware comm/comm_can.c).

- Extended id = ``controller_id | (packet_id << 8)``; 255 is the broadcast controller id.
- Motor commands carry exactly 4 bytes (firmware 6.00+ misreads a 6-byte SET_CURRENT).
- The servo has no CAN command: a UART payload (COMM_SET_SERVO_POS) travels in PROCESS_SHORT_BUFFER with data
  ``[sender id][send mode][payload]``; send mode 0 = process and reply, 2 = process, no reply.
- Replies to a buffered command come back to the sender: up to 6 bytes in one PROCESS_SHORT_BUFFER (mode 1); longer
  ones as FILL_RX_BUFFER chunks ``[offset][7 bytes]`` (FILL_RX_BUFFER_LONG ``[offset16][6 bytes]`` past 255) and a
  closing PROCESS_RX_BUFFER ``[sender][mode][len16][crc16]``; :class:`BufferAssembler` rebuilds them.

Messages are ``(arbitration_id, data)`` pairs so this module does not import python-can.
"""

from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass

from drivers.vesc import protocol

BROADCAST_ID = 255


class CanPacketId(enum.IntEnum):
    SET_DUTY = 0
    SET_CURRENT = 1
    SET_CURRENT_BRAKE = 2
    SET_RPM = 3
    SET_POS = 4
    FILL_RX_BUFFER = 5
    FILL_RX_BUFFER_LONG = 6
    PROCESS_RX_BUFFER = 7
    PROCESS_SHORT_BUFFER = 8
    STATUS = 9
    STATUS_2 = 14
    STATUS_3 = 15
    STATUS_4 = 16
    PING = 17
    PONG = 18
    STATUS_5 = 27


class SendMode(enum.IntEnum):
    PROCESS_AND_REPLY = 0
    REPLY = 1
    PROCESS_NO_REPLY = 2


CanMessage = tuple[int, bytes]


def can_id(controller_id: int, packet: CanPacketId | int) -> int:
    """The 29-bit extended id. Raises ValueError for a controller id outside 0..255."""
    if not 0 <= controller_id <= 255:
        raise ValueError(f"VESC CAN controller id {controller_id} is outside 0..255")
    return controller_id | (int(packet) << 8)


def split_id(arbitration_id: int) -> tuple[int, int]:
    """``(controller_id, packet_id)`` of an extended id."""
    return arbitration_id & 0xFF, (arbitration_id >> 8) & 0xFFFFF


def _i32(name: str, value: float, scale: float) -> bytes:
    if not math.isfinite(value):
        raise ValueError(f"{name}: {value!r} is not a finite number")
    product = value * scale
    if not math.isfinite(product):  # 1e306 A x 1000 overflows: clamp like every other too-large value
        product = math.copysign(2.0**31, product)
    return struct.pack(">i", max(-(2**31), min(2**31 - 1, round(product))))


def set_rpm(controller_id: int, erpm: float) -> CanMessage:
    return can_id(controller_id, CanPacketId.SET_RPM), _i32("erpm", erpm, 1.0)


def set_current(controller_id: int, amps: float) -> CanMessage:
    """Always exactly 4 bytes (no optional off-delay field: firmware 6.00+ would misread it)."""
    return can_id(controller_id, CanPacketId.SET_CURRENT), _i32("current_a", amps, 1000.0)


def set_current_brake(controller_id: int, amps: float) -> CanMessage:
    return can_id(controller_id, CanPacketId.SET_CURRENT_BRAKE), _i32("brake_current_a", amps, 1000.0)


def short_buffer(controller_id: int, sender_id: int, payload: bytes,
                 mode: SendMode = SendMode.PROCESS_NO_REPLY) -> CanMessage:
    """A UART payload of at most 6 bytes wrapped in PROCESS_SHORT_BUFFER."""
    if len(payload) > 6:
        raise ValueError(f"PROCESS_SHORT_BUFFER holds at most 6 payload bytes, got {len(payload)}")
    return can_id(controller_id, CanPacketId.PROCESS_SHORT_BUFFER), bytes((sender_id, int(mode))) + payload


def set_servo_pos(controller_id: int, sender_id: int, pos: float) -> CanMessage:
    """COMM_SET_SERVO_POS through PROCESS_SHORT_BUFFER, no reply (example: 0x801, 0A 02 0C 01 F4)."""
    return short_buffer(controller_id, sender_id, protocol.set_servo_pos(pos))


def fw_version_request(controller_id: int, sender_id: int) -> CanMessage:
    """COMM_FW_VERSION through PROCESS_SHORT_BUFFER with a reply (it comes back as FILL/PROCESS_RX_BUFFER)."""
    return short_buffer(controller_id, sender_id, protocol.fw_version(), SendMode.PROCESS_AND_REPLY)


def ping(controller_id: int, sender_id: int) -> CanMessage:
    """PING; the VESC answers PONG on ``sender_id | (PONG << 8)`` with data ``[controller id][hw type]``."""
    return can_id(controller_id, CanPacketId.PING), bytes((sender_id,))


def pong(host_id: int, controller_id: int, hw_type: int = 0) -> CanMessage:
    return can_id(host_id, CanPacketId.PONG), bytes((controller_id, hw_type))


def reply_buffer(host_id: int, controller_id: int, payload: bytes) -> list[CanMessage]:
    """How the firmware sends a reply ``payload`` back to ``host_id`` (comm_can_send_buffer with mode 1)."""
    if len(payload) <= 6:
        return [short_buffer(host_id, controller_id, payload, SendMode.REPLY)]
    msgs: list[CanMessage] = []
    offset = 0
    while offset < len(payload) and offset <= 255:
        msgs.append((can_id(host_id, CanPacketId.FILL_RX_BUFFER), bytes((offset,)) + payload[offset:offset + 7]))
        offset += 7
    while offset < len(payload):
        msgs.append((can_id(host_id, CanPacketId.FILL_RX_BUFFER_LONG),
                     struct.pack(">H", offset) + payload[offset:offset + 6]))
        offset += 6
    tail = bytes((controller_id, int(SendMode.REPLY))) + struct.pack(">HH", len(payload), protocol.crc16(payload))
    msgs.append((can_id(host_id, CanPacketId.PROCESS_RX_BUFFER), tail))
    return msgs


class BufferAssembler:
    """Rebuilds buffered replies addressed to one host id. ``feed`` returns ``(sender id, payload)`` when complete.

    A PROCESS_RX_BUFFER whose length or CRC does not match the chunks received is dropped and counted in
    ``crc_errors`` (a chunk was lost on the bus).
    """

    def __init__(self, max_len: int = protocol.MAX_PAYLOAD) -> None:
        self._buf = bytearray(max_len)
        self._max = max_len
        self.crc_errors = 0

    def feed(self, packet_id: int, data: bytes) -> tuple[int, bytes] | None:
        if packet_id == CanPacketId.PROCESS_SHORT_BUFFER and len(data) >= 2:
            return data[0], bytes(data[2:])
        if packet_id == CanPacketId.FILL_RX_BUFFER and len(data) >= 1:
            self._put(data[0], data[1:])
        elif packet_id == CanPacketId.FILL_RX_BUFFER_LONG and len(data) >= 2:
            self._put((data[0] << 8) | data[1], data[2:])
        elif packet_id == CanPacketId.PROCESS_RX_BUFFER and len(data) >= 6:
            length, crc = struct.unpack_from(">HH", data, 2)
            payload = bytes(self._buf[:length]) if length <= self._max else b""
            if not payload or protocol.crc16(payload) != crc:
                self.crc_errors += 1
                return None
            return data[0], payload
        return None

    def _put(self, offset: int, chunk: bytes) -> None:
        if offset + len(chunk) <= self._max:
            self._buf[offset:offset + len(chunk)] = chunk


# ---- status broadcasts ------------------------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class Status:
    """STATUS (9): ERPM, motor current, duty."""

    erpm: float
    current_a: float
    duty: float


@dataclass(frozen=True, slots=True)
class Status4:
    """STATUS_4 (16): FET and motor temperatures, input current, PID position."""

    temp_fet_c: float
    temp_motor_c: float
    current_in_a: float
    pid_pos_deg: float


@dataclass(frozen=True, slots=True)
class Status5:
    """STATUS_5 (27): tachometer (ERPM-counted steps) and input voltage."""

    tachometer: int
    v_in_v: float


def _scaled(name: str, value: float, scale: float, fmt: str) -> int:
    """``value * scale`` truncated towards zero for a struct field ``fmt`` ('i' or 'h'), as the firmware's
    ``(int16_t)(x * 1e1)`` casts do (bldc comm/comm_can.c comm_can_send_status1/4/5); ValueError naming the field
    otherwise (trunc() raised OverflowError on an infinity and struct.error on an out-of-range value)."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"{name}: {value!r} is not a finite number")
    lo, hi = (-(2**31), 2**31 - 1) if fmt == "i" else (-(2**15), 2**15 - 1)
    product = value * scale
    if not (math.isfinite(product) and lo <= math.trunc(product) <= hi):
        raise ValueError(f"{name}: {value!r} does not fit an int{32 if fmt == 'i' else 16} after scaling by {scale:g}")
    return math.trunc(product)


def _need(name: str, data: bytes, n: int) -> None:
    if len(data) < n:
        raise ValueError(f"{name} frame too short: {len(data)} bytes, need {n}")


def decode_status(data: bytes) -> Status:
    _need("STATUS", data, 8)
    erpm, cur, duty = struct.unpack_from(">ihh", data)
    return Status(float(erpm), cur / 10.0, duty / 1000.0)


def encode_status(controller_id: int, s: Status) -> CanMessage:
    return can_id(controller_id, CanPacketId.STATUS), struct.pack(
        ">ihh", _scaled("erpm", s.erpm, 1, "i"), _scaled("current_a", s.current_a, 10, "h"),
        _scaled("duty", s.duty, 1000, "h"))


def decode_status4(data: bytes) -> Status4:
    _need("STATUS_4", data, 8)
    t_fet, t_mot, i_in, pid = struct.unpack_from(">hhhh", data)
    return Status4(t_fet / 10.0, t_mot / 10.0, i_in / 10.0, pid / 50.0)


def encode_status4(controller_id: int, s: Status4) -> CanMessage:
    return can_id(controller_id, CanPacketId.STATUS_4), struct.pack(
        ">hhhh", _scaled("temp_fet_c", s.temp_fet_c, 10, "h"), _scaled("temp_motor_c", s.temp_motor_c, 10, "h"),
        _scaled("current_in_a", s.current_in_a, 10, "h"), _scaled("pid_pos_deg", s.pid_pos_deg, 50, "h"))


def decode_status5(data: bytes) -> Status5:
    _need("STATUS_5", data, 6)
    tach, v_in = struct.unpack_from(">ih", data)
    return Status5(tach, v_in / 10.0)


def encode_status5(controller_id: int, s: Status5) -> CanMessage:
    # The firmware appends two reserved zero bytes.
    return can_id(controller_id, CanPacketId.STATUS_5), struct.pack(
        ">ihh", _scaled("tachometer", s.tachometer, 1, "i"), _scaled("v_in_v", s.v_in_v, 10, "h"), 0)
