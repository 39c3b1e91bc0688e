"""The VESC UART packet codec: framing, command payloads, a resynchronising parser, reply decoders.

Pure functions on bytes, no I/O (docs/vesc.md, firmware comm/packet.c and comm/commands.c):

- a frame is ``0x02 len8 payload crc16 0x03`` for payloads of 1..255 bytes, ``0x03 len16 payload crc16 0x03`` up to
  65535 (the firmware accepts at most :data:`MAX_PAYLOAD` = 512);
- the CRC is CRC-16/XMODEM over the payload only, high byte first;
- a payload is ``[command id][arguments, big-endian]``.

Builders return **payloads**; :func:`frame` wraps them. The same payloads travel over CAN inside
PROCESS_SHORT_BUFFER (see :mod:`drivers.vesc.can_protocol`).
"""

from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass

MAX_PAYLOAD = 512
"""Largest payload the firmware accepts; longer length fields are treated as garbage by the parser."""

START_SHORT = 0x02
START_LONG = 0x03
END = 0x03


class CommPacketId(enum.IntEnum):
    """COMM_PACKET_ID values used here (identical in firmware 5.03, 6.00, 7.01)."""

    FW_VERSION = 0
    GET_VALUES = 4
    SET_DUTY = 5
    SET_CURRENT = 6
    SET_CURRENT_BRAKE = 7
    SET_RPM = 8
    SET_POS = 9
    SET_HANDBRAKE = 10
    SET_SERVO_POS = 12
    ALIVE = 30
    FORWARD_CAN = 34


TIMEOUT_RESETTING = frozenset({
    CommPacketId.SET_DUTY, CommPacketId.SET_CURRENT, CommPacketId.SET_CURRENT_BRAKE, CommPacketId.SET_RPM,
    CommPacketId.SET_POS, CommPacketId.SET_HANDBRAKE, CommPacketId.ALIVE,
})
"""Commands that reset the firmware's ``timeout_msec`` watchdog. SET_SERVO_POS is **not** one of them."""


def _crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


_CRC_TABLE = _crc_table()


def crc16(data: bytes) -> int:
    """CRC-16/XMODEM: poly 0x1021, init 0, no reflection, no final xor (firmware util/crc.c)."""
    crc = 0
    for b in data:
        crc = ((crc << 8) & 0xFFFF) ^ _CRC_TABLE[((crc >> 8) ^ b) & 0xFF]
    return crc


def frame(payload: bytes) -> bytes:
    """Wrap a payload (command id first) in a UART frame. Raises ValueError for an empty or oversized payload."""
    n = len(payload)
    if n == 0:
        raise ValueError("VESC payload is empty: it must at least hold the command id")
    if n > 0xFFFF:
        raise ValueError(f"VESC payload of {n} bytes does not fit a frame (max 65535)")
    head = bytes((START_SHORT, n)) if n <= 0xFF else bytes((START_LONG, n >> 8, n & 0xFF))
    return head + payload + struct.pack(">H", crc16(payload)) + bytes((END,))


# ---- command payloads -------------------------------------------------------------------------------------------

def _i32(name: str, value: float, scale: float) -> bytes:
    if not math.isfinite(value):
        raise ValueError(f"{name}: {value!r} is not a finite number")
    product = value * scale
    if not math.isfinite(product):  # a finite value can overflow when scaled (round() raised OverflowError)
        raise ValueError(f"{name}: {value!r} does not fit an int32 after scaling by {scale:g}")
    scaled = round(product)
    if not -(2**31) <= scaled < 2**31:
        raise ValueError(f"{name}: {value!r} does not fit an int32 after scaling by {scale:g}")
    return struct.pack(">i", scaled)


def set_rpm(erpm: float) -> bytes:
    """COMM_SET_RPM: electrical rpm, int32, unscaled (rounded to the nearest integer)."""
    return bytes((CommPacketId.SET_RPM,)) + _i32("erpm", erpm, 1.0)


def set_current(amps: float) -> bytes:
    """COMM_SET_CURRENT: motor current in A (int32 mA). 0 A releases the motor (coast)."""
    return bytes((CommPacketId.SET_CURRENT,)) + _i32("current_a", amps, 1000.0)


def set_current_brake(amps: float) -> bytes:
    """COMM_SET_CURRENT_BRAKE: braking current in A (int32 mA)."""
    return bytes((CommPacketId.SET_CURRENT_BRAKE,)) + _i32("brake_current_a", amps, 1000.0)


def set_servo_pos(pos: float) -> bytes:
    """COMM_SET_SERVO_POS: position 0..1 (1000..2000 us pulse), int16 x 1000. Clamped to 0..1 here.

    It does not reset the firmware's command time-out: send a motor command (or ALIVE) as well.
    """
    if not math.isfinite(pos):
        raise ValueError(f"servo position: {pos!r} is not a finite number")
    return bytes((CommPacketId.SET_SERVO_POS,)) + struct.pack(">h", round(min(max(pos, 0.0), 1.0) * 1000.0))


def get_values() -> bytes:
    """COMM_GET_VALUES request (no arguments); the reply decodes with :func:`decode_values`."""
    return bytes((CommPacketId.GET_VALUES,))


def alive() -> bytes:
    """COMM_ALIVE: resets the command time-out without changing the motor command."""
    return bytes((CommPacketId.ALIVE,))


def fw_version() -> bytes:
    """COMM_FW_VERSION request; the reply decodes with :func:`decode_fw_version`."""
    return bytes((CommPacketId.FW_VERSION,))


# ---- parser -----------------------------------------------------------------------------------------------------

class FrameParser:
    """Turns a byte stream into payloads, resynchronising after garbage.

    ``feed`` never raises on bad input. At any position that does not start a valid frame (not a start byte,
    a length of 0 or above :data:`MAX_PAYLOAD`, a wrong CRC, a missing end byte) it drops **one** byte and rescans,
    so a valid frame hidden behind a false start is still found. Counters: ``bytes_skipped``, ``crc_errors``,
    ``length_errors``, ``end_errors``, ``frames``.
    """

    def __init__(self, max_payload: int = MAX_PAYLOAD) -> None:
        self.max_payload = max_payload
        self._buf = bytearray()
        self._payload_len = 0
        # Memo of the forward scan behind a pending start (absolute stream offsets, so it survives the
        # buffer's trimming): every start byte before ``_frontier`` was checked and is either final-bad or in
        # ``_pending`` (incomplete then, with the total length it needs). Without it each feed rescanned the
        # whole buffer: noise read one byte at a time cost ~1 ms per byte.
        self._base = 0
        self._frontier = 0
        self._pending: list[tuple[int, int]] = []
        self.frames = 0
        self.bytes_skipped = 0
        self.crc_errors = 0
        self.length_errors = 0
        self.end_errors = 0

    @property
    def errors(self) -> int:
        return self.crc_errors + self.length_errors + self.end_errors

    def reset(self) -> None:
        """Drop buffered bytes (after a reconnect: a half frame from the old link must not join the new one)."""
        self._buf.clear()
        self._base = self._frontier = 0
        self._pending.clear()

    def feed(self, data: bytes) -> list[bytes]:
        """Append ``data`` and return every complete, valid payload now available, in order."""
        self._buf.extend(data)
        out: list[bytes] = []
        buf = self._buf
        i = 0
        n = len(buf)
        while i < n:
            status, total = self._check(i)
            if status == _OK:
                out.append(bytes(buf[i + total - 3 - self._payload_len:i + total - 3]))
                self.frames += 1
                i += total
                continue
            if status == _INCOMPLETE:
                # A false start with a large length would hold up every later frame until its length is reached:
                # if a complete valid frame starts further on, trust it (a 16-bit CRC plus start, length and end
                # byte matching by chance inside a real payload is a ~1e-7 event) and drop the pending start.
                j = self._next_complete(i + 1)
                if j is None:
                    break
                self.bytes_skipped += j - i
                i = j
                continue
            i += 1
            self.bytes_skipped += 1
        del buf[:i]
        self._base += i
        return out

    def _check(self, i: int) -> tuple[int, int]:
        """Classify the candidate frame at ``i``: (status, total length); counts errors."""
        buf = self._buf
        avail = len(buf) - i
        start = buf[i]
        if start == START_SHORT:
            head = 2
            if avail < head:
                return _INCOMPLETE, 0
            length = buf[i + 1]
        elif start == START_LONG:
            head = 3
            if avail < head:
                return _INCOMPLETE, 0
            length = (buf[i + 1] << 8) | buf[i + 2]
        else:
            return _BAD, 0
        if length == 0 or length > self.max_payload:
            self.length_errors += 1
            return _BAD, 0
        total = head + length + 3
        if avail < total:
            return _INCOMPLETE, total
        if buf[i + total - 1] != END:
            self.end_errors += 1
            return _BAD, total
        crc = (buf[i + head + length] << 8) | buf[i + head + length + 1]
        if crc != crc16(bytes(buf[i + head:i + head + length])):
            self.crc_errors += 1
            return _BAD, total
        self._payload_len = length
        return _OK, total

    def _next_complete(self, j: int) -> int | None:
        """Index of the first complete valid frame at or after ``j``, without counting errors on the way.

        Amortised: a start byte is classified once when bad, rechecked only once its frame can be complete."""
        saved = (self.length_errors, self.end_errors, self.crc_errors)
        buf, base, n = self._buf, self._base, len(self._buf)
        try:
            if self._frontier < base + j:  # nothing memoised at or after j
                self._frontier, self._pending = base + j, []
            pending: list[tuple[int, int]] = []
            found = None
            for idx, (k_abs, total) in enumerate(self._pending):
                k = k_abs - base
                if k < j:
                    continue
                if total and k + total > n:
                    pending.append((k_abs, total))  # still cannot be complete
                    continue
                status, total = self._check(k)
                if status == _OK:
                    found = k
                    pending.extend(self._pending[idx:])
                    break
                if status == _INCOMPLETE:
                    pending.append((k_abs, total))
            if found is None:
                for k in range(self._frontier - base, n):
                    if buf[k] not in (START_SHORT, START_LONG):
                        continue
                    status, total = self._check(k)
                    if status == _OK:
                        found = k
                        self._frontier = base + k  # rescanned (and found again) next time
                        break
                    if status == _INCOMPLETE:
                        pending.append((base + k, total))
                else:
                    self._frontier = base + n
            self._pending = pending
            return found
        finally:
            self.length_errors, self.end_errors, self.crc_errors = saved


_OK, _INCOMPLETE, _BAD = 0, 1, 2


# ---- reply decoders ---------------------------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class VescValues:
    """The COMM_GET_VALUES reply, in SI units (docs/vesc.md, Protocol). ``status``: bit0 timeout, bit1 kill switch;
    ``None`` when the firmware does not send it (5.00-5.02: the 73-byte reply)."""

    temp_fet_c: float
    temp_motor_c: float
    avg_motor_current_a: float
    avg_input_current_a: float
    avg_id_a: float
    avg_iq_a: float
    duty: float
    erpm: float
    v_in_v: float
    amp_hours: float
    amp_hours_charged: float
    watt_hours: float
    watt_hours_charged: float
    tachometer: int
    tachometer_abs: int
    fault_code: int
    pid_pos_deg: float
    controller_id: int
    temp_mos_c: tuple[float, float, float]
    avg_vd_v: float
    avg_vq_v: float
    status: int | None

    @property
    def timed_out(self) -> bool | None:
        """The firmware released the motor because no time-out-resetting command arrived in time; ``None`` when the
        firmware does not report it (no status byte)."""
        return None if self.status is None else bool(self.status & 0x01)


# The reply of bldc comm/commands.c ``case COMM_GET_VALUES`` (mask 0xFFFFFFFF), one field per mask bit 0..20, then
# bit 21, the status byte (``timeout_has_timeout() | timeout_kill_sw_active() << 1``), which firmware 5.03 added:
# 5.00-5.02 (and 4.x) stop after avg_vq (73 bytes with the id), 5.03, 6.00 and 7.01 send 74 (identical apart from the
# dual-motor temp_mos branch, which keeps the size). Values go out as ``(int32_t)(number * scale)`` /
# ``(int16_t)(...)`` (util/buffer.c buffer_append_float32/16): truncated towards zero, not rounded.
_VALUES = struct.Struct(">hhiiiihihiiiiiiBiBhhhii")
assert _VALUES.size == 72  # 73 with the id byte (5.00-5.02); the status byte makes 74 (5.03+)
_VALUES_SCALE = (10, 10, 100, 100, 100, 100, 1000, 1, 10, 10000, 10000, 10000, 10000, 1, 1, 1, 1e6, 1,
                 10, 10, 10, 1000, 1000)
VALUES_LEN_NO_STATUS = 1 + _VALUES.size
"""GET_VALUES reply length (id included) of firmware 5.00-5.02: no status byte."""
VALUES_LEN = VALUES_LEN_NO_STATUS + 1
"""GET_VALUES reply length (id included) of firmware 5.03 and later (7.01 included)."""


def decode_values(payload: bytes) -> VescValues:
    """Decode a GET_VALUES reply payload (id byte included): 73 bytes (5.00-5.02, ``status`` None) or 74 and more
    (5.03+; bytes after the status byte, fields a later firmware may append, are ignored). Raises ValueError naming
    what is wrong."""
    if not payload or payload[0] != CommPacketId.GET_VALUES:
        raise ValueError(f"not a GET_VALUES reply (id {payload[:1].hex() or 'missing'})")
    if len(payload) < VALUES_LEN_NO_STATUS:
        raise ValueError(f"GET_VALUES reply too short: {len(payload)} bytes, need {VALUES_LEN_NO_STATUS} "
                         f"(firmware 5.00-5.02) or {VALUES_LEN} (5.03+)")
    raw = _VALUES.unpack_from(payload, 1)
    v = [r / s if s != 1 else r for r, s in zip(raw, _VALUES_SCALE, strict=True)]
    return VescValues(
        temp_fet_c=v[0], temp_motor_c=v[1], avg_motor_current_a=v[2], avg_input_current_a=v[3], avg_id_a=v[4],
        avg_iq_a=v[5], duty=v[6], erpm=float(v[7]), v_in_v=v[8], amp_hours=v[9], amp_hours_charged=v[10],
        watt_hours=v[11], watt_hours_charged=v[12], tachometer=raw[13], tachometer_abs=raw[14], fault_code=raw[15],
        pid_pos_deg=v[16], controller_id=raw[17], temp_mos_c=(v[18], v[19], v[20]), avg_vd_v=v[21], avg_vq_v=v[22],
        status=payload[VALUES_LEN_NO_STATUS] if len(payload) >= VALUES_LEN else None,
    )


def encode_values(values: VescValues) -> bytes:
    """The GET_VALUES reply payload for ``values`` as the firmware sends it (used by the emulator): each value
    scaled and truncated towards zero, then the status byte unless ``status`` is None (the 73-byte reply of
    5.00-5.02). ValueError when a value is not finite or does not fit its scaled field."""
    fields = (values.temp_fet_c, values.temp_motor_c, values.avg_motor_current_a, values.avg_input_current_a,
              values.avg_id_a, values.avg_iq_a, values.duty, values.erpm, values.v_in_v, values.amp_hours,
              values.amp_hours_charged, values.watt_hours, values.watt_hours_charged, values.tachometer,
              values.tachometer_abs, values.fault_code, values.pid_pos_deg, values.controller_id,
              *values.temp_mos_c, values.avg_vd_v, values.avg_vq_v)
    try:
        scaled = [math.trunc(f * s) for f, s in zip(fields, _VALUES_SCALE, strict=True)]
        status = b"" if values.status is None else struct.pack(">B", values.status)
        return bytes((CommPacketId.GET_VALUES,)) + _VALUES.pack(*scaled) + status
    except (OverflowError, ValueError, TypeError, struct.error) as exc:  # the documented error is ValueError
        raise ValueError(f"GET_VALUES reply: a value does not fit its field ({exc})") from exc


def firmware_has_status(major: int, minor: int) -> bool:
    """Whether this firmware's GET_VALUES reply carries the status byte (5.03 and later: bldc 5.03 commands.c)."""
    return (major, minor) >= (5, 3)


@dataclass(frozen=True, slots=True)
class FirmwareVersion:
    """The COMM_FW_VERSION reply: firmware major.minor, hardware name, 12-byte STM32 uuid (hex)."""

    major: int
    minor: int
    hw_name: str
    uuid_hex: str = ""

    def __str__(self) -> str:
        return f"{self.major}.{self.minor:02d} on {self.hw_name or '?'}"


def decode_fw_version(payload: bytes) -> FirmwareVersion:
    """Decode a FW_VERSION reply payload (id byte included). Older firmware may omit the name and uuid."""
    if not payload or payload[0] != CommPacketId.FW_VERSION:
        raise ValueError(f"not a FW_VERSION reply (id {payload[:1].hex() or 'missing'})")
    if len(payload) < 3:
        raise ValueError(f"FW_VERSION reply too short: {len(payload)} bytes, need at least 3")
    major, minor = payload[1], payload[2]
    rest = payload[3:]
    nul = rest.find(b"\x00")
    if nul < 0:
        return FirmwareVersion(major, minor, rest.decode("ascii", "replace"))
    name = rest[:nul].decode("ascii", "replace")
    uuid = rest[nul + 1:nul + 13]
    return FirmwareVersion(major, minor, name, uuid.hex())


def encode_fw_version(fw: FirmwareVersion) -> bytes:
    """The FW_VERSION reply payload the firmware sends (plus pairing, test version, hw type: 0)."""
    uuid = bytes.fromhex(fw.uuid_hex) if fw.uuid_hex else bytes(12)
    return (bytes((CommPacketId.FW_VERSION, fw.major, fw.minor)) + fw.hw_name.encode("ascii") + b"\x00"
            + uuid[:12].ljust(12, b"\x00") + bytes((0, 0, 0)))
