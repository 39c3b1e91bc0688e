"""VESC UART codec (drivers/vesc/protocol.py) under hostile bytes and values.

Beyond tests/drivers/test_vesc_protocol.py (frames through garbage, noise never raises): the memoised parser equals a
naive full rescan on any stream and chunking; its cost per byte stays bounded on the worst noise (it was quadratic:
~1 ms per byte read one at a time); reply decoders raise only ValueError and give finite values; builders and
the reply encoder refuse non-finite and out-of-range values with ValueError. Budget: tests/fuzz/fuzzkit.py.
"""

from __future__ import annotations

import math

from fuzzkit import HOSTILE_NUMBERS, fuzz
from hypothesis import example, given
from hypothesis import strategies as st

from drivers.vesc import protocol as p

STARTS = st.sampled_from([p.START_SHORT, p.START_LONG, p.END, 0x00, 0xFF, 0x01])
# Bytes rich in start/end markers and short lengths: the parser's hard cases, plus real frames inside.
STREAM = st.lists(st.binary(max_size=12) | st.lists(STARTS, max_size=16).map(bytes)
                  | st.binary(min_size=1, max_size=40).map(p.frame), max_size=30).map(b"".join)


class NaiveParser(p.FrameParser):
    """The parser before the memo: every pending start rescans the whole buffer (the reference behaviour)."""

    def _next_complete(self, j: int) -> int | None:
        saved = (self.length_errors, self.end_errors, self.crc_errors)
        try:
            for k in range(j, len(self._buf)):
                if self._buf[k] in (p.START_SHORT, p.START_LONG) and self._check(k)[0] == p._OK:
                    return k
            return None
        finally:
            self.length_errors, self.end_errors, self.crc_errors = saved


def _feed_all(parser: p.FrameParser, stream: bytes, cuts: list[int]) -> list[bytes]:
    out, pos = [], 0
    for c in cuts:
        out.extend(parser.feed(stream[pos:pos + c]))
        pos += c
    out.extend(parser.feed(stream[pos:]))
    return out


@fuzz(100)
@given(STREAM, st.lists(st.integers(0, 40), max_size=40))
def test_memoised_parser_equals_the_naive_rescan(stream, cuts):
    fast, slow = p.FrameParser(), NaiveParser()
    got, want = _feed_all(fast, stream, cuts), _feed_all(slow, stream, cuts)
    assert got == want
    assert (fast.frames, fast.bytes_skipped, fast.crc_errors, fast.length_errors, fast.end_errors) == (
        slow.frames, slow.bytes_skipped, slow.crc_errors, slow.length_errors, slow.end_errors)
    assert all(1 <= len(x) <= p.MAX_PAYLOAD for x in got)


@fuzz(40)
@given(STREAM, st.integers(0, 60))
def test_reset_between_feeds_forgets_the_half_frame(stream, cut):
    parser = p.FrameParser()
    parser.feed(stream[:cut])
    parser.reset()
    frame = p.frame(b"\x04hello")
    assert parser.feed(frame) == [b"\x04hello"]


class CountingParser(p.FrameParser):
    """Counts the candidate checks (each may CRC up to 512 bytes): the parser's work, independent of the CPU."""

    checks = 0

    def _check(self, i: int) -> tuple[int, int]:
        self.checks += 1
        return super()._check(i)


class CountingNaive(NaiveParser, CountingParser):
    pass


def test_worst_noise_read_byte_by_byte_costs_a_bounded_number_of_checks_per_byte():
    """Found by fuzzing: a false start pending behind start-byte noise made every 1-byte feed rescan (and re-CRC)
    the whole buffer: 20 kB took 26 s (~1 ms per byte). Counted in checks, so the assert does not time anything."""
    noise = bytes([0x03, 0x01, 0xFF]) + bytes((0x02, 0x03, 0xFF, 0x01)[(i * 7 + i // 5) % 4] for i in range(3000))
    fast, slow = CountingParser(), CountingNaive()
    for i in range(len(noise)):
        assert fast.feed(noise[i:i + 1]) == slow.feed(noise[i:i + 1])
    assert fast.checks <= 4 * len(noise), fast.checks
    assert slow.checks > 5 * fast.checks  # what the memo saves (in time: 26 s -> 0.7 s for 20 kB)
    assert len(fast._buf) <= 3 + p.MAX_PAYLOAD + 3


@fuzz(200)
@given(st.binary(max_size=120))
def test_reply_decoders_raise_only_value_error_and_decode_finite_values(payload):
    for decode, head in ((p.decode_values, p.CommPacketId.GET_VALUES),
                         (p.decode_fw_version, p.CommPacketId.FW_VERSION)):
        for data in (payload, bytes((head,)) + payload):
            try:
                v = decode(data)
            except ValueError:
                continue
            if isinstance(v, p.VescValues):
                nums = [getattr(v, f) for f in v.__slots__ if f != "temp_mos_c"] + list(v.temp_mos_c)
                assert all(math.isfinite(x) for x in nums)
            else:
                assert 0 <= v.major <= 255 and isinstance(v.hw_name, str) and len(v.uuid_hex) <= 24


NUMBER = st.floats() | HOSTILE_NUMBERS | st.integers(-(2**70), 2**70)


@fuzz(200)
@given(NUMBER)
@example(1.797693134862316e305)  # finite, but x 1000 overflows: round() raised OverflowError
def test_builders_take_any_number_or_raise_value_error(x):
    for build in (p.set_rpm, p.set_current, p.set_current_brake, p.set_servo_pos):
        try:
            payload = build(x)
        except ValueError:
            assert not math.isfinite(x) or abs(x) >= 2**31 / 1000 or build is p.set_servo_pos
            continue
        assert p.FrameParser().feed(p.frame(payload)) == [payload]


@fuzz(60)
@given(st.lists(NUMBER, min_size=22, max_size=22))
def test_values_encoder_raises_value_error_on_what_does_not_fit(xs):
    fields = dict(zip(p.VescValues.__slots__, [*xs[:21], 0], strict=True))
    fields["temp_mos_c"] = (xs[18], xs[19], xs[20])
    fields["status"] = xs[21]
    try:
        payload = p.encode_values(p.VescValues(**fields))
    except ValueError:
        return
    assert len(p.decode_values(payload).temp_mos_c) == 3
