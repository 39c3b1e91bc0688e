"""Mock D435i in virtual time: rate, latency, drops, faults, and detections against the world's truth."""

from __future__ import annotations

import math

import numpy as np
import pytest
from vision_kit import FakeWorld

from driftd.perception.anchor import AnchorDetector
from hal.clock import VirtualClock, run
from hal.context import DriverContext
from hal.errors import DeviceLostError, DeviceOpenError
from hal.mock.rgbd import MockRgbdParams, MockRgbdSource
from hal.sim.faults import FaultSchedule, FaultSpec


def _collect(params: MockRgbdParams, duration_s: float, faults=(), world=None, seed: int = 1):
    clock = VirtualClock()
    world = world or FakeWorld()
    ctx = DriverContext(clock=clock, world=world, seed=seed,
                        faults=FaultSchedule(faults, t0_ns=clock.now_ns()) if faults else None)
    src = MockRgbdSource(params, ctx)

    async def main():
        await src.open()
        t_end = clock.now_ns() + round(duration_s * 1e9)
        out = []
        async for f in src.frames():
            assert 0 <= clock.now_ns() - f.t_recv_ns <= 1000  # delivered when stamped (virtual-loop rounding)
            out.append(f)
            if clock.now_ns() >= t_end:
                break
        await src.close()
        return out

    t0 = clock.now_ns()
    return run(main(), clock), src, t0


def test_rate_latency_and_numbering() -> None:
    frames, src, t0 = _collect(MockRgbdParams(image_noise_sigma=0.0), 1.0)
    period = round(1e9 / 60)
    assert 57 <= len(frames) <= 58  # delivered within 1 s: captured up to 0.96 s
    assert all(f.t_recv_ns - f.t_ns == 40_000_000 for f in frames)
    assert [f.frame_number for f in frames] == list(range(1, len(frames) + 1))
    assert all((f.t_ns - t0) % period == 0 for f in frames)  # absolute deadlines t0 + k period
    assert frames[0].color_bgr.shape == (480, 640, 3) and frames[0].depth_z16.dtype == np.uint16
    assert frames[0].color_bgr is not frames[1].color_bgr  # fresh arrays: consumers may keep them
    assert src.health().counters["samples"] == len(frames)


def test_random_drops_leave_gaps_in_frame_numbers() -> None:
    frames, src, _ = _collect(MockRgbdParams(drop_prob=0.2, image_noise_sigma=0.0), 5.0)
    numbers = [f.frame_number for f in frames]
    dropped = numbers[-1] - len(numbers)
    assert dropped == src.counters["random_drops"]
    assert 0.12 < dropped / numbers[-1] < 0.28  # 300 frames at p = 0.2
    assert src.health().counters["samples"] == len(frames)


def test_dropout_and_extra_latency_faults() -> None:
    faults = (FaultSpec(source="d435i", kind="dropout", start_s=0.5, duration_s=0.5),
              FaultSpec(source="d435i", kind="extra_latency", start_s=1.5, duration_s=0.5, magnitude=0.03))
    frames, _, t0 = _collect(MockRgbdParams(image_noise_sigma=0.0), 2.5, faults)
    rel = np.array([(f.t_ns - t0) / 1e9 for f in frames])
    lat = np.array([(f.t_recv_ns - f.t_ns) / 1e6 for f in frames])
    assert not np.any((rel >= 0.5) & (rel < 1.0))
    assert np.all(lat[(rel >= 1.5) & (rel < 2.0)] == pytest.approx(70.0))
    assert np.all(lat[(rel < 1.5) | (rel >= 2.0)] == pytest.approx(40.0))
    assert np.all(np.diff([f.t_recv_ns for f in frames]) >= 0)


def test_outliers_fault_puts_distractors_in_view() -> None:
    faults = (FaultSpec(source="d435i", kind="outliers", start_s=0.0, magnitude=1.0),)
    frames, src, _ = _collect(MockRgbdParams(image_noise_sigma=0.0), 0.5, faults)
    assert src.counters["distractors"] >= len(frames) > 20  # (and the frames still in flight at the end)
    clean, _, _ = _collect(MockRgbdParams(image_noise_sigma=0.0), 0.5)
    changed = sum(not np.array_equal(a.color_bgr, b.color_bgr) for a, b in zip(frames, clean, strict=False))
    assert changed == len(clean)


def test_detections_of_the_mock_frames_match_the_pose() -> None:
    # The car 1.15 m east of the anchor facing west: the camera (0.15 m ahead of the centre) is 1.0 m away.
    frames, _, _ = _collect(MockRgbdParams(), 0.3, world=FakeWorld(1.15, 0.0, math.pi))
    det = AnchorDetector()
    ranges = [det.detect(f)[0].range_m for f in frames]
    assert np.median(ranges) == pytest.approx(1.0, abs=0.01)
    bearing = det.detect(frames[0])[0].bearing_rad
    assert abs(bearing) < 0.005
    # Turned 0.2 rad to the left (CCW): the anchor appears to the right.
    frames, _, _ = _collect(MockRgbdParams(), 0.05, world=FakeWorld(1.15, 0.0, math.pi + 0.2))
    assert det.detect(frames[0])[0].bearing_rad > 0.1


def test_open_needs_a_world_and_frames_need_open() -> None:
    clock = VirtualClock()
    src = MockRgbdSource(MockRgbdParams(), DriverContext(clock=clock))
    with pytest.raises(DeviceOpenError, match="needs the simulated world"):
        run(src.open(), clock)
    with pytest.raises(DeviceLostError, match="not open"):
        src.frames()


def test_with_the_simulated_world_the_anchor_is_seen_while_drifting() -> None:
    world_mod = pytest.importorskip("hal.sim.world")
    world = world_mod.SimWorld(world_mod.WorldParams(), clock=VirtualClock())  # drifting around the anchor
    frames, _, _ = _collect(MockRgbdParams(), 1.0, world=world)
    det = AnchorDetector()
    found = [det.detect(f) for f in frames]
    assert sum(bool(d) for d in found) >= 0.9 * len(frames)
    # The camera is ~1 m from the anchor at the circle's centre, a little to the left of straight ahead.
    assert all(0.8 < d[0].range_m < 1.2 and -0.4 < d[0].bearing_rad < 0.1 for d in found if d)
