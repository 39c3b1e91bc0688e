"""VESC CAN codec (drivers/vesc/can_protocol.py) under hostile frames and values.

Any (id, data) sequence through :class:`BufferAssembler` never raises and returns only CRC-checked payloads; status
decoders raise only ValueError and give finite values; command builders clamp any finite number and refuse the rest
with ValueError; status encoders (the emulator's side) raise ValueError naming the field on what does not fit
(they raised OverflowError and struct.error). Budget: tests/fuzz/fuzzkit.py.
"""

from __future__ import annotations

import math
import struct

from fuzzkit import HOSTILE_NUMBERS, fuzz
from hypothesis import example, given
from hypothesis import strategies as st

from drivers.vesc import can_protocol as c
from drivers.vesc import protocol as p

PACKET = st.sampled_from([int(x) for x in c.CanPacketId]) | st.integers(0, 0xFFFFF)
FRAME = st.tuples(PACKET, st.binary(max_size=8))
NUMBER = st.floats() | HOSTILE_NUMBERS | st.integers(-(2**70), 2**70)


@fuzz(120)
@given(st.lists(FRAME, max_size=60), st.integers(8, 600))
def test_assembler_never_raises_and_hands_out_only_checked_payloads(frames, max_len):
    asm = c.BufferAssembler(max_len)
    for packet, data in frames:
        out = asm.feed(packet, data)
        if out is None:
            continue
        sender, payload = out
        assert 0 <= sender <= 255 and isinstance(payload, bytes)
        if packet == c.CanPacketId.PROCESS_RX_BUFFER:
            length, crc = struct.unpack_from(">HH", data, 2)
            assert len(payload) == length <= max_len and p.crc16(payload) == crc
        else:
            assert packet == c.CanPacketId.PROCESS_SHORT_BUFFER and len(payload) <= 6


@fuzz(60)
@given(st.binary(min_size=7, max_size=p.MAX_PAYLOAD), st.lists(FRAME, max_size=10), st.randoms())
def test_a_reply_survives_interleaved_junk_that_is_not_a_buffer_frame(payload, junk, rnd):
    asm = c.BufferAssembler()
    msgs = [(c.split_id(i)[1], d) for i, d in c.reply_buffer(1, 2, payload)]
    stream = list(msgs)
    for frame in junk:  # junk of any other packet kind, anywhere (the reply's own order kept)
        if frame[0] not in (5, 6, 7, 8):
            stream.insert(rnd.randint(0, len(stream)), frame)
    got = [out for k, d in stream if (out := asm.feed(k, d)) is not None]
    assert got == [(2, payload)]


@fuzz(200)
@given(st.integers(-(2**40), 2**40))
def test_split_id_inverts_can_id_and_bounds_are_value_errors(raw):
    try:
        ident = c.can_id(raw & 0x1FF if raw >= 0 else raw, c.CanPacketId.STATUS)
    except ValueError:
        assert not 0 <= (raw & 0x1FF if raw >= 0 else raw) <= 255
        return
    assert c.split_id(ident) == (raw & 0x1FF, c.CanPacketId.STATUS)


@fuzz(200)
@given(st.binary(max_size=12))
def test_status_decoders_raise_only_value_error_and_give_finite_values(data):
    for decode in (c.decode_status, c.decode_status4, c.decode_status5):
        try:
            s = decode(data)
        except ValueError:
            assert len(data) < 8
            continue
        assert all(math.isfinite(getattr(s, f)) for f in s.__slots__)


@fuzz(200)
@given(NUMBER)
@example(1.797693134862316e305)  # finite, x 1000 overflows: round() raised OverflowError
def test_command_builders_clamp_finite_numbers_and_refuse_the_rest(x):
    for build in (c.set_rpm, c.set_current, c.set_current_brake):
        try:
            ident, data = build(3, x)
        except ValueError:
            assert not math.isfinite(x)
            continue
        assert len(data) == 4 and c.split_id(ident)[0] == 3
    try:
        c.set_servo_pos(3, 1, x)
    except ValueError:
        assert not math.isfinite(x)


@fuzz(80)
@given(NUMBER, NUMBER, NUMBER, NUMBER)
@example(0.0, 0.0, 0.0, 3.595386269724632e306)  # x 50 overflows: round() raised OverflowError
@example(1e6, 4000.0, 0.0, 0.0)  # out of int16 range: struct.error
def test_status_encoders_raise_value_error_naming_the_field(a, b, d, e):
    for make, build in ((lambda: c.Status(a, b, d), c.encode_status),
                        (lambda: c.Status4(a, b, d, e), c.encode_status4),
                        (lambda: c.Status5(a if isinstance(a, int) else 0, b), c.encode_status5)):
        try:
            _, data = build(5, make())
        except ValueError as exc:
            assert any(name in str(exc) for name in ("erpm", "current", "duty", "temp", "pid", "tach", "v_in"))
            continue
        assert len(data) >= 6
