"""BNO08x UART-RVC: the codec on known bytes and hypothesis streams, the yaw differencer on data, and the
``bno08x-rvc`` driver over a pty pair with the emulator (real I/O, so real time; waits have time-outs)."""

from __future__ import annotations

import asyncio
import itertools
import math
import struct
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.imu.bno08x import Bno08xRvcImuSource
from drivers.imu.emulator import PtyRvcEmulator
from drivers.imu.rvc import FRAME_LEN, MG_TO_M_S2, RvcParser, decode_frame, encode_frame
from drivers.imu.yawrate import YawRateDifferencer
from hal.clock import MonotonicClock
from hal.context import DriverContext
from hal.errors import DeviceLostError, DeviceOpenError
from hal.roles import HealthState, ImuSource
from hal.samples import AccelSample, GyroSample, HeadingSample

# ------------------------------------------------------------------------------------------------ codec (pure)

# Worked by hand from the layout: index 0, angles 0, az = 1000 mg (e8 03), checksum = 0xe8 + 0x03.
LEVEL_AT_REST = bytes.fromhex("aaaa 00 0000 0000 0000 0000 0000 e803 000000 eb")
# index 7, yaw -1.00 deg (-100 = 9c ff), pitch 2.50 (250 = fa 00), roll 0, accel 0: 7+0x9c+0xff+0xfa = 0x29c -> 9c
YAW_MINUS_1 = bytes.fromhex("aaaa 07 9cff fa00 0000 0000 0000 0000 000000 9c")


def test_known_frames_byte_for_byte():
    assert encode_frame(0, 0.0, accel_m_s2=(0.0, 0.0, 1000 * MG_TO_M_S2)) == LEVEL_AT_REST
    assert encode_frame(7, -1.0, 2.5, accel_m_s2=(0.0, 0.0, 0.0)) == YAW_MINUS_1
    f = decode_frame(YAW_MINUS_1)
    assert (f.index, f.yaw_deg, f.pitch_deg, f.roll_deg) == (7, -1.0, 2.5, 0.0)
    assert decode_frame(LEVEL_AT_REST).accel_z_m_s2 == pytest.approx(9.8067)


def test_layout_matches_the_adafruit_reading():
    # The public Adafruit library reads the 17 bytes after the header as "<BhhhhhhBBBB" (index, yaw, pitch, roll,
    # x, y, z accel, 3 reserved, checksum) and checks sum(bytes[0:16]) % 256.
    raw = encode_frame(200, 123.45, -10.0, 3.21, (1.0, -2.0, 9.0))
    fields = struct.unpack_from("<BhhhhhhBBBB", raw, 2)
    assert fields[:4] == (200, 12345, -1000, 321)
    assert fields[10] == sum(raw[2:18]) % 256


def test_decode_names_what_is_wrong():
    bad = bytearray(LEVEL_AT_REST)
    bad[18] ^= 1
    with pytest.raises(ValueError, match="checksum"):
        decode_frame(bytes(bad))
    with pytest.raises(ValueError, match="19 bytes"):
        decode_frame(LEVEL_AT_REST[:-1])
    with pytest.raises(ValueError, match="aa aa"):
        decode_frame(b"\x00" + LEVEL_AT_REST[1:])
    with pytest.raises(ValueError, match="int16"):
        encode_frame(0, 400.0)


angles = st.floats(-180.0, 180.0, allow_nan=False)
frames_st = st.lists(st.tuples(st.integers(0, 255), angles, angles, angles), min_size=1, max_size=12)


@settings(max_examples=60, deadline=None)
@given(frames=frames_st, garbage=st.lists(st.binary(max_size=25), min_size=13, max_size=13),
       cuts=st.lists(st.integers(1, 40), max_size=30))
def test_parser_finds_every_frame_through_garbage_and_any_chunking(frames, garbage, cuts):
    encoded = [encode_frame(i, y, p, r) for i, y, p, r in frames]
    # Garbage must not itself end in a header fragment that swallows the next frame's start: strip 0xAA from it.
    junk = [g.replace(b"\xaa", b"\x55") for g in garbage]
    stream = b"".join(j + f for j, f in zip(junk, encoded, strict=False)) + junk[-1]
    parser = RvcParser()
    out = []
    pos = 0
    for c in cuts:
        out += parser.feed(stream[pos:pos + c])
        pos += c
    out += parser.feed(stream[pos:])
    assert [(f.index, f.yaw_deg) for f in out] == [(i, round(y * 100) / 100) for i, y, _, _ in frames]
    assert parser.garbage_bytes + parser.frames * FRAME_LEN <= len(stream)


@settings(max_examples=60, deadline=None)
@given(st.binary(max_size=400))
def test_parser_never_raises_on_random_bytes(data):
    parser = RvcParser()
    for k in range(0, len(data), 7):
        for f in parser.feed(data[k:k + 7]):
            assert -327.68 <= f.yaw_deg <= 327.67


def test_bad_checksum_is_counted_and_the_next_frame_still_found():
    bad = bytearray(encode_frame(1, 10.0))
    bad[5] ^= 0xFF
    parser = RvcParser()
    out = parser.feed(bytes(bad) + encode_frame(2, 20.0))
    assert [f.index for f in out] == [2]
    assert parser.checksum_errors >= 1
    # A header hidden inside a bad candidate: aa aa aa <frame...> -> the frame one byte later is found.
    parser = RvcParser()
    assert [f.index for f in parser.feed(b"\xaa" + encode_frame(3, 0.0))] == [3]


# ------------------------------------------------------------------------------------------------ yaw rate (pure)

def test_differencer_wraps_the_seam_and_times_by_index():
    d = YawRateDifferencer(0.01, tau_s=0.0)
    yaw = math.radians(179.0)
    assert d.update(254, yaw) is None
    r = d.update(255, math.radians(-179.0))  # +2 degrees across the seam in 10 ms
    assert r is not None and r.rate_rad_s == pytest.approx(math.radians(200.0))
    r = d.update(1, math.radians(-175.0))  # index wrapped 255 -> 1: one frame missed, 20 ms
    assert r is not None and r.rate_rad_s == pytest.approx(math.radians(200.0)) and d.missed_frames == 1
    assert r.lag_ns == 10_000_000  # dt/2 with no filter
    assert d.update(1, 0.0) is None and d.restarts == 1  # repeated index: no rate across it


def test_differencer_low_pass_converges_and_reports_its_lag():
    d = YawRateDifferencer(0.01, tau_s=0.05)
    rate = 1.5
    out = [d.update(k % 256, (rate * k * 0.01 + math.pi) % (2 * math.pi) - math.pi) for k in range(300)]
    assert out[-1] is not None and out[-1].rate_rad_s == pytest.approx(rate, rel=1e-6)
    assert out[-1].lag_ns == 55_000_000
    d2 = YawRateDifferencer(0.01, tau_s=0.05, max_gap_frames=5)
    d2.update(0, 0.0)
    assert d2.update(6, 0.1) is None  # gap of 6 > 5


# ------------------------------------------------------------------------------------------------ driver over a pty

pytestmark_io = pytest.mark.hardware_emulator


def make(path: str, **kw) -> Bno08xRvcImuSource:
    return Bno08xRvcImuSource(Bno08xRvcImuSource.Params(port=path, **kw), DriverContext(clock=MonotonicClock()))


async def take(drv: Bno08xRvcImuSource, n_heading: int, timeout_s: float = 3.0) -> list:
    out: list = []

    async def run() -> None:
        async for s in drv.samples():
            out.append(s)
            if sum(isinstance(x, HeadingSample) for x in out) >= n_heading:
                return

    await asyncio.wait_for(run(), timeout_s)
    return out


@pytestmark_io
@pytest.mark.asyncio
async def test_heading_sign_offset_and_differenced_rate_over_a_pty():
    rate_deg_s = 90.0  # the sensor's yaw grows 90 deg/s; with yaw_sign -1 the car turns right at pi/2 rad/s
    emu = PtyRvcEmulator(lambda t: 30.0 + rate_deg_s * t)
    path = emu.start()
    drv = make(path, heading_offset_rad=1.0, gyro_tau_s=0.0)
    assert isinstance(drv, ImuSource)
    writer = asyncio.ensure_future(emu.run())
    try:
        await drv.open()
        assert drv.health().state is HealthState.OK
        got = await take(drv, 40)
    finally:
        await drv.close()
        emu.unplug()
        await writer
    heads = [s for s in got if isinstance(s, HeadingSample)]
    gyros = [s for s in got if isinstance(s, GyroSample)]
    assert len(gyros) >= 35
    for g in gyros:
        assert g.yaw_rate_rad_s == pytest.approx(-math.radians(rate_deg_s), abs=0.02)
    # heading = offset - yaw (yaw_sign -1); the emulator's yaw at frame k is 30 + 0.9 k degrees: k comes out whole
    for h in heads:
        k = (math.degrees(1.0 - h.heading_rad) - 30.0) / 0.9
        assert k == pytest.approx(round(k), abs=0.03) and round(k) >= 1
    steps = [math.remainder(b.heading_rad - a.heading_rad, 2 * math.pi) for a, b in itertools.pairwise(heads)]
    assert sum(steps) / len(steps) == pytest.approx(-math.radians(0.9), rel=0.1)  # it turns right
    for kind in (heads, gyros):
        ts = [s.t_ns for s in kind]
        assert all(b > a for a, b in itertools.pairwise(ts))
        assert all(s.t_ns <= s.t_recv_ns for s in kind)
    assert drv.health().state is HealthState.CLOSED


@pytestmark_io
@pytest.mark.asyncio
async def test_acceleration_in_body_axes_with_the_yaw_sign():
    emu = PtyRvcEmulator(accel_m_s2=(1.0, 0.5, 9.8))
    path = emu.start()
    drv = make(path)  # yaw_sign -1: the sensor's Z is down, its Y to the right
    writer = asyncio.ensure_future(emu.run())
    try:
        await drv.open()
        got = await take(drv, 10)
    finally:
        await drv.close()
        emu.unplug()
        await writer
    accels = [s for s in got if isinstance(s, AccelSample)]
    assert len(accels) >= 9
    for a in accels:
        assert (a.fwd_m_s2, a.left_m_s2) == pytest.approx((1.0, -0.5), abs=0.01)  # 1 mg steps
    assert all(b.t_ns > a.t_ns for a, b in itertools.pairwise(accels))


@pytestmark_io
@pytest.mark.asyncio
async def test_garbage_and_bad_frames_are_counted_and_batches_are_spaced_back():
    emu = PtyRvcEmulator()
    path = emu.start()
    drv = make(path, emit_gyro=False, emit_accel=False, open_timeout_ms=2000.0)
    bad = bytearray(emu.frame(0.0))
    bad[4] ^= 0x10
    opener = asyncio.ensure_future(drv.open())
    await asyncio.sleep(0)  # let open() register its reader before the bytes go out
    emu.write_raw(b"\x01\x02garbage\xaa" + bytes(bad) + b"".join(emu.frame(0.0) for _ in range(5)))
    try:
        await asyncio.wait_for(opener, 3.0)
        got = await take(drv, 5)
        c = drv.health().counters
        assert c["checksum_errors"] >= 1 and c["garbage_bytes"] >= 9 and c["frames"] == 5
        ts = [s.t_ns for s in got]
        assert all(b > a for a, b in itertools.pairwise(ts))
        # Five frames in one read: stamped a frame period (10 ms) apart, the last one latency_ms before arrival.
        if got[-1].t_recv_ns == got[0].t_recv_ns:
            assert ts[-1] - ts[0] == 4 * 10_000_000
    finally:
        await drv.close()
        emu.unplug()


@pytestmark_io
@pytest.mark.asyncio
async def test_unplug_ends_the_stream_with_device_lost():
    emu = PtyRvcEmulator(lambda t: 5.0)
    path = emu.start()
    drv = make(path)
    writer = asyncio.ensure_future(emu.run())
    try:
        await drv.open()
        await take(drv, 3)
        emu.unplug()
        with pytest.raises(DeviceLostError, match=r"hang-up|read failed"):
            await asyncio.wait_for(take(drv, 10_000), 3.0)
        assert drv.health().state is HealthState.LOST
    finally:
        await drv.close()
        await writer
    assert drv.health().state is HealthState.CLOSED


@pytestmark_io
@pytest.mark.asyncio
async def test_open_fails_fast_naming_what_came(tmp_path: Path):
    emu = PtyRvcEmulator()
    path = emu.start()
    drv = make(path, open_timeout_ms=100.0)
    try:
        opener = asyncio.ensure_future(drv.open())
        await asyncio.sleep(0)  # open() flushed stale input and is waiting now
        emu.write_raw(b"\x12\x34 not a frame")
        want = r"no UART-RVC frame within 100 ms \(got 14 bytes without a valid frame: 12 34"
        with pytest.raises(DeviceOpenError, match=want):
            await opener
        assert drv.health().state is HealthState.CLOSED
    finally:
        emu.unplug()
    with pytest.raises(DeviceOpenError, match="cannot open"):
        await make(str(tmp_path / "no-such-tty")).open()
