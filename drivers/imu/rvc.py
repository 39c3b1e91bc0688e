"""BNO08x UART-RVC ("robot vacuum cleaner") frames: codec and a parser that resynchronises on any byte stream.

In RVC mode (pin PS0 high, PS1 low) the sensor sends, unasked, 100 frames per second at 115200 baud, 8N1. Each frame
is 19 bytes, multi-byte fields little-endian (layout as in the public Adafruit BNO08x RVC libraries):

| offset | size | field |
|---|---|---|
| 0 | 2 | header 0xAA 0xAA |
| 2 | 1 | index, +1 per frame, wraps at 256 |
| 3 | 2 | yaw, int16, 0.01 degree |
| 5 | 2 | pitch, int16, 0.01 degree |
| 7 | 2 | roll, int16, 0.01 degree |
| 9 | 6 | acceleration x, y, z, int16 each, milli-g (1 mg = 0.0098067 m/s^2) |
| 15 | 3 | reserved (motion intent, motion request, reserved) |
| 18 | 1 | checksum: sum of bytes 2..17 modulo 256 |

The yaw is the game rotation vector's (gyro + accelerometer, no magnetometer): relative to where the sensor was at
power-up, and it drifts slowly. RVC mode sends no angular rate: :mod:`drivers.imu.bno08x` differences the yaw.

:class:`RvcParser` never raises: it skips bytes until a header whose frame checksums, and counts what it skipped.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

HEADER = b"\xaa\xaa"
FRAME_LEN = 19
MG_TO_M_S2 = 0.0098067
_BODY = struct.Struct("<BhhhhhhBBB")  # index, yaw, pitch, roll, ax, ay, az, 3 reserved: bytes 2..17
_INT16 = (-32768, 32767)


@dataclass(frozen=True, slots=True)
class RvcFrame:
    """One decoded frame. Angles in degrees as the sensor sends them (yaw in (-180, 180]); acceleration in m/s^2
    along the sensor's axes."""

    index: int
    yaw_deg: float
    pitch_deg: float
    roll_deg: float
    accel_x_m_s2: float
    accel_y_m_s2: float
    accel_z_m_s2: float


def checksum(body: bytes) -> int:
    """The RVC checksum of bytes 2..17 of a frame: their sum modulo 256."""
    return sum(body) & 0xFF


def _to_int16(name: str, value: float, scale: float) -> int:
    if not isinstance(value, int | float) or isinstance(value, bool) or not math.isfinite(value):
        # round() raised OverflowError on an infinity (and TypeError on a non-number), not the documented ValueError
        raise ValueError(f"{name} {value!r} is not a finite number")
    product = value * scale  # finite values can overflow here too (1e306 m/s^2 in milli-g)
    if not (math.isfinite(product) and _INT16[0] <= round(product) <= _INT16[1]):
        raise ValueError(f"{name} {value!r} does not fit the RVC frame's int16 (x{scale:g})")
    return round(product)


def encode_frame(index: int, yaw_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0,
                 accel_m_s2: tuple[float, float, float] = (0.0, 0.0, 9.80665),
                 reserved: tuple[int, int, int] = (0, 0, 0)) -> bytes:
    """One 19-byte frame (what the sensor sends). ValueError for an index outside 0..255 or an unrepresentable value."""
    if not 0 <= index <= 255:
        raise ValueError(f"index must be 0..255, got {index}")
    angles = [_to_int16(n, v, 100.0) for n, v in (("yaw_deg", yaw_deg), ("pitch_deg", pitch_deg),
                                                    ("roll_deg", roll_deg))]
    if len(accel_m_s2) != 3 or len(reserved) != 3:
        raise ValueError(f"accel_m_s2 and reserved need 3 values each, got {len(accel_m_s2)} and {len(reserved)}")
    if not all(isinstance(r, int) and 0 <= r <= 255 for r in reserved):
        raise ValueError(f"reserved bytes must be 0..255, got {reserved!r}")
    accel = [_to_int16(f"accel_{a}", v, 1.0 / MG_TO_M_S2) for a, v in zip("xyz", accel_m_s2, strict=True)]
    body = _BODY.pack(index, *angles, *accel, *reserved)
    return HEADER + body + bytes((checksum(body),))


def decode_frame(frame: bytes) -> RvcFrame:
    """Decode one 19-byte frame. ValueError naming the problem (length, header, checksum)."""
    if len(frame) != FRAME_LEN:
        raise ValueError(f"an RVC frame is {FRAME_LEN} bytes, got {len(frame)}")
    if frame[:2] != HEADER:
        raise ValueError(f"an RVC frame starts with aa aa, got {frame[:2].hex(' ')}")
    body = frame[2:18]
    if checksum(body) != frame[18]:
        raise ValueError(f"RVC checksum mismatch: computed {checksum(body):#04x}, frame says {frame[18]:#04x}")
    index, yaw, pitch, roll, ax, ay, az, _, _, _ = _BODY.unpack(body)
    return RvcFrame(index, yaw / 100.0, pitch / 100.0, roll / 100.0, ax * MG_TO_M_S2, ay * MG_TO_M_S2,
                    az * MG_TO_M_S2)


class RvcParser:
    """Bytes in any chunking -> frames. Never raises.

    A candidate frame starts at each 0xAA 0xAA; when its checksum fails, the parser moves on by **one** byte (the
    real header may lie inside the bad candidate: 0xAA is a valid payload byte too). Counters: ``frames``,
    ``checksum_errors`` (candidates rejected), ``garbage_bytes`` (bytes skipped without being part of a frame).
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.frames = 0
        self.checksum_errors = 0
        self.garbage_bytes = 0

    def reset(self) -> None:
        self._buf.clear()

    def feed(self, data: bytes) -> list[RvcFrame]:
        buf = self._buf
        buf.extend(data)
        out: list[RvcFrame] = []
        pos = 0
        n = len(buf)
        while True:
            start = buf.find(HEADER, pos)
            if start < 0:
                # Keep a trailing 0xAA: it may be the first half of the next header.
                keep = 1 if n > pos and buf[n - 1] == 0xAA else 0
                self.garbage_bytes += n - pos - keep
                pos = n - keep
                break
            self.garbage_bytes += start - pos
            pos = start
            if n - start < FRAME_LEN:
                break  # wait for the rest
            body = bytes(buf[start + 2:start + 18])
            if checksum(body) != buf[start + 18]:
                self.checksum_errors += 1
                self.garbage_bytes += 1
                pos = start + 1
                continue
            index, yaw, pitch, roll, ax, ay, az, _, _, _ = _BODY.unpack(body)
            out.append(RvcFrame(index, yaw / 100.0, pitch / 100.0, roll / 100.0, ax * MG_TO_M_S2,
                                ay * MG_TO_M_S2, az * MG_TO_M_S2))
            self.frames += 1
            pos = start + FRAME_LEN
        del buf[:pos]
        return out
