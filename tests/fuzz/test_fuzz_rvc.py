"""BNO08x UART-RVC codec (drivers/imu/rvc.py) under hostile bytes and values.

Beyond tests/drivers/test_imu_bno08x.py (frames through garbage, random bytes never raise): every byte fed is
accounted for (in a frame, skipped as garbage, or still buffered), decoded values are finite and within the int16
ranges, ``decode_frame`` raises only ValueError, and ``encode_frame`` raises ValueError on non-finite, huge or
malformed arguments (an infinity raised OverflowError). Budget: tests/fuzz/fuzzkit.py.
"""

from __future__ import annotations

import math

from fuzzkit import HOSTILE_NUMBERS, fuzz
from hypothesis import example, given
from hypothesis import strategies as st

from drivers.imu import rvc

# 0xAA-heavy noise: every pair is a candidate header, so checksum rejections and one-byte moves dominate.
NOISY = st.lists(st.sampled_from([b"\xaa", b"\xaa\xaa", b"\x00", b"\xff"]) | st.binary(max_size=21), max_size=40)
NUMBER = st.floats() | HOSTILE_NUMBERS | st.integers(-(2**40), 2**40)
ACCEL_MAX = 32767 * rvc.MG_TO_M_S2


def _frame_ok(f: rvc.RvcFrame) -> bool:
    nums = (f.yaw_deg, f.pitch_deg, f.roll_deg, f.accel_x_m_s2, f.accel_y_m_s2, f.accel_z_m_s2)
    return (0 <= f.index <= 255 and all(math.isfinite(v) for v in nums)
            and all(abs(a) <= 327.68 for a in nums[:3]) and all(abs(a) <= ACCEL_MAX + 1e-6 for a in nums[3:]))


@fuzz(200)
@given(NOISY.map(b"".join), st.lists(st.integers(1, 30), max_size=30))
def test_every_byte_is_a_frame_garbage_or_buffered_and_values_are_bounded(stream, cuts):
    parser = rvc.RvcParser()
    frames, pos = [], 0
    for c in [*cuts, len(stream)]:
        frames.extend(parser.feed(stream[pos:pos + c]))
        pos += c
    assert all(_frame_ok(f) for f in frames)
    assert parser.frames == len(frames)
    assert len(frames) * rvc.FRAME_LEN + parser.garbage_bytes + len(parser._buf) == len(stream)
    assert len(parser._buf) < rvc.FRAME_LEN


@fuzz(200)
@given(st.binary(max_size=40))
def test_decode_frame_raises_only_value_error(data):
    for candidate in (data, rvc.HEADER + data[:17], rvc.HEADER + data[:16] + bytes((rvc.checksum(data[:16]),))):
        try:
            frame = rvc.decode_frame(candidate)
        except ValueError:
            continue
        assert _frame_ok(frame)


@fuzz(200)
@given(st.integers(-5, 300), NUMBER, st.tuples(NUMBER, NUMBER, NUMBER) | st.lists(NUMBER, max_size=5).map(tuple),
       st.tuples(st.integers(-2, 300), st.integers(0, 255), st.integers(0, 255)))
@example(0, math.inf, (0.0, 0.0, 9.8), (0, 0, 0))  # round(inf): OverflowError
@example(0, 0.0, (0.0, 0.0, 1.7629437265654273e306), (0, 0, 0))  # finite, overflows when scaled
@example(0, 0.0, (), (0, 0, 0))  # wrong length: struct.error
@example(0, 0.0, (0.0, 0.0, 9.8), (300, 0, 0))  # reserved out of range: struct.error
def test_encode_frame_round_trips_or_raises_value_error(index, yaw, accel, reserved):
    try:
        data = rvc.encode_frame(index, yaw, 0.0, 0.0, accel, reserved)
    except ValueError:
        return
    frame = rvc.decode_frame(data)
    assert frame.index == index and abs(frame.yaw_deg - yaw) <= 0.005 + 1e-9
