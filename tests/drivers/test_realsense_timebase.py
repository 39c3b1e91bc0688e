"""The pure cores: camera clock -> host clock, and frameset -> RgbdFrame (skips, clamps, counters)."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.realsense import shim
from drivers.realsense.frames import FramesetConverter
from drivers.realsense.timebase import DeviceClockMap, ms_to_ns

MS = 1_000_000
PERIOD = 16_666_667


def test_offset_is_the_fastest_frames_and_queueing_does_not_fool_it() -> None:
    cm = DeviceClockMap(window_ns=2000 * MS)
    offset = 5_000_000_000_000  # the camera's epoch-based global_time vs host monotonic
    delays = [12, 30, 9, 45, 80, 80, 80, 10, 33] * 5  # ms: a consumer that stalls now and then
    for k, d in enumerate(delays):
        dev = k * PERIOD
        host = cm.update(dev, dev - offset + d * MS)
        assert host - (dev - offset) <= d * MS  # never later than the arrival
    assert cm.offset_ns == -offset + 9 * MS  # the smallest delay seen
    assert cm.resets == 0


def test_window_follows_a_drifting_camera_clock() -> None:
    cm = DeviceClockMap(window_ns=1000 * MS)
    drift = 100e-6  # 100 ppm: the camera clock runs fast
    for k in range(60 * 10):  # 10 s at 60 Hz
        host = k * PERIOD
        dev = round(host * (1 + drift))
        cm.update(dev, host + 10 * MS)
    # After 10 s the offset has moved by ~1 ms; the window's minimum is at most one window's drift behind.
    expected = 10 * MS - round((60 * 10 - 1) * PERIOD * drift)
    assert abs(cm.offset_ns - expected) <= 0.11 * MS


def test_camera_restart_is_a_reset_and_small_steps_back_are_backwards() -> None:
    cm = DeviceClockMap(reset_ns=500 * MS)
    cm.update(10_000 * MS, 20_000 * MS)
    cm.update(10_016 * MS, 20_016 * MS)
    assert cm.is_backwards(10_016 * MS) and cm.is_backwards(10_000 * MS)
    assert not cm.is_backwards(5 * MS)  # far back: a restarted camera clock, not a reordered frame
    host = cm.update(5 * MS, 20_040 * MS)
    assert cm.resets == 1 and host == 20_040 * MS


def test_ms_to_ns_keeps_sub_microsecond_resolution_at_epoch_times() -> None:
    t_ms = 1_765_000_000_123.4567
    assert abs(ms_to_ns(t_ms) - 1_765_000_000_123_456_700) < 300


def frameset(n: int, t_ms: float, color: np.ndarray | None = None, depth: np.ndarray | None = None) -> object:
    prof_c = shim.video_stream_profile(shim.stream.color, shim.format.bgr8, 60, shim.intrinsics(4, 3, 2, 2, 2, 1.5))
    prof_d = shim.video_stream_profile(shim.stream.depth, shim.format.z16, 60, shim.intrinsics(4, 3, 1, 1, 2, 1.5))
    c = shim.frame(np.zeros((3, 4, 3), np.uint8) if color is None else color, t_ms, n, prof_c)
    d = shim.frame(np.ones((3, 4), np.uint16) if depth is None else depth, t_ms, n, prof_d, units_m=0.00025)
    return shim.composite_frame((c, d))


def test_converter_skips_and_clamps() -> None:
    counters: dict[str, int] = {}
    conv = FramesetConverter(DeviceClockMap(), latency_ns=20 * MS, counters=counters)
    f1 = conv.convert(frameset(1, 100.0), arrival_ns=1_000 * MS)
    assert f1 is not None and f1.t_ns == 1_000 * MS - 20 * MS and f1.depth_scale_m == 0.00025
    assert conv.convert(frameset(2, 100.0), arrival_ns=1_017 * MS) is None  # same camera time: duplicate
    assert conv.convert(frameset(3, 133.0, color=np.zeros((3, 4), np.uint8)), 1_034 * MS) is None
    assert conv.convert(shim.composite_frame((shim.frame(),)), 1_040 * MS) is None
    # A frame that arrives unusually fast lowers the offset: t_ns still increases.
    f5 = conv.convert(frameset(5, 166.7), arrival_ns=1_045 * MS)
    f6 = conv.convert(frameset(6, 166.8), arrival_ns=1_046 * MS - 60 * MS + 1)
    assert f5 is not None and f6 is not None and f6.t_ns > f5.t_ns
    assert counters["skipped_backwards"] == 1 and counters["skipped_bad_format"] == 1
    assert counters["frames"] == 3 and counters["dropped"] == 1  # number 4 never came
    assert conv.color_intrinsics is not None and conv.color_intrinsics.pinhole().fx_px == 2.0
    assert conv.depth_intrinsics is not None and conv.depth_intrinsics.fx_px == 1.0


def test_converter_uses_the_device_depth_scale_when_given() -> None:
    conv = FramesetConverter(DeviceClockMap(), 0, {}, depth_scale_m=0.001)
    f = conv.convert(frameset(1, 1.0), arrival_ns=5 * MS)
    assert f is not None and f.depth_scale_m == pytest.approx(0.001)
