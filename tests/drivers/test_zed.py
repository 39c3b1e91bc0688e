"""ZedPoseSource against a fake ``pyzed.sl`` (tests/drivers/fake_pyzed) that plays a scripted trajectory in real
time (the camera paces grab), and the pure time-stamp mapper and quaternion yaw on data."""

from __future__ import annotations

import asyncio
import itertools
import math
import sys
import threading
from pathlib import Path
from typing import Any

import pytest

from drivers.zed import DeviceClockMapper, ZedPoseSource, resolve_depth_mode, yaw_from_quaternion
from hal.clock import MonotonicClock
from hal.context import DriverContext
from hal.errors import DeviceLostError, DeviceOpenError
from hal.roles import HealthState, PoseSource
from hal.samples import PoseSample

FAKE = Path(__file__).parent / "fake_pyzed"


@pytest.fixture
def sl(monkeypatch: pytest.MonkeyPatch) -> Any:
    monkeypatch.syspath_prepend(str(FAKE))
    for name in ("pyzed", "pyzed.sl"):
        monkeypatch.delitem(sys.modules, name, raising=False)
    import pyzed.sl as fake

    yield fake
    for name in ("pyzed", "pyzed.sl"):
        sys.modules.pop(name, None)


def make(**kw: Any) -> ZedPoseSource:
    return ZedPoseSource(ZedPoseSource.Params(**kw), DriverContext(clock=MonotonicClock()))


async def collect(drv: ZedPoseSource, n: int | None = None, timeout_s: float = 5.0) -> tuple[list[PoseSample], Any]:
    """Poses until ``n`` (or the stream ends); returns them and the exception that ended it (or None)."""
    out: list[PoseSample] = []
    ended: Any = None

    async def run() -> None:
        nonlocal ended
        try:
            async for s in drv.poses():
                out.append(s)
                if n is not None and len(out) >= n:
                    return
        except DeviceLostError as exc:
            ended = exc

    await asyncio.wait_for(run(), timeout_s)
    return out, ended


# ------------------------------------------------------------------------------------------------ pure parts

def test_quaternion_yaw_is_ccw_about_z_up():
    for yaw in (0.0, 0.5, -2.0, 3.0):
        assert yaw_from_quaternion(0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)) == pytest.approx(yaw)


def test_clock_mapper_identity_offset_and_switch():
    m = DeviceClockMapper("auto")
    assert m.map(1_000_000_000, 1_002_000_000) == 1_000_000_000 and m.mode == "monotonic"
    assert m.map(3_000_000_000, 2_000_000_000) > 0 and m.mode == "offset" and m.switches == 1  # a stamp 1 s ahead
    wall = DeviceClockMapper("auto")
    epoch = 1_700_000_000_000_000_000
    # Arrival delays 5, 3, 8 ms: the mapper keeps the smallest (3 ms), so the third maps 5 ms before its arrival.
    out = [wall.map(epoch + k * 10_000_000, 50_000_000 + k * 10_000_000 + d)
           for k, d in enumerate((5_000_000, 3_000_000, 8_000_000))]
    assert wall.mode == "offset"
    assert out[2] == 50_000_000 + 20_000_000 + 3_000_000 + round(0.0002 * 10_000_000)
    slow = DeviceClockMapper("offset", slew_ppm=1000.0)  # device clock 500 ppm slow: followed from above
    errs = [slow.map(k * 10_000_000, round(k * 10_000_000 * 1.0005) + 1_000_000) - round(k * 10_000_000 * 1.0005)
            for k in range(2000)]
    assert max(abs(e) for e in errs) <= 1_000_000 + 1
    with pytest.raises(ValueError, match="auto, monotonic or offset"):
        DeviceClockMapper("gps")


def test_depth_mode_auto_is_none_where_tracking_needs_no_depth():
    assert resolve_depth_mode("auto", "5.4.0", has_gen3=True) == ("NONE", True)
    assert resolve_depth_mode("auto", "5.1.2", has_gen3=True) == ("NONE", True)  # GEN_3 asked for: 5.1 has GEN_1
    assert resolve_depth_mode("auto", "5.0.7", has_gen3=True) == ("PERFORMANCE", False)
    assert resolve_depth_mode("auto", "4.1.4", has_gen3=False) == ("PERFORMANCE", False)
    assert resolve_depth_mode("neural", "5.4.0", has_gen3=True) == ("NEURAL", False)
    assert resolve_depth_mode("none", "5.4.0", has_gen3=True) == ("NONE", True)
    with pytest.raises(DeviceOpenError, match=r"needs positional tracking GEN_3 .*5\.0\.7.*performance"):
        resolve_depth_mode("none", "5.0.7", has_gen3=True)


def test_fake_pyzed_has_the_real_defaults_and_names(sl: Any):
    """What stereolabs/zed-python-api src/pyzed/sl.pyx (5.4) has, so a driver passing here does not pass by accident."""
    init = sl.InitParameters()
    assert (init.camera_resolution, init.camera_fps, init.depth_mode) == (sl.RESOLUTION.AUTO, 0, sl.DEPTH_MODE.NEURAL)
    assert (init.coordinate_system, init.coordinate_units) == (sl.COORDINATE_SYSTEM.IMAGE, sl.UNIT.MILLIMETER)
    tracking = sl.PositionalTrackingParameters()
    assert tracking.enable_area_memory and tracking.mode is sl.POSITIONAL_TRACKING_MODE.GEN_3
    assert [c.name for c in sl.TIMESTAMP_CLOCK][:3] == ["SYSTEM_CLOCK", "MONOTONIC_CLOCK", "MONOTONIC_RAW_CLOCK"]
    assert {"IMAGE", "CURRENT"} <= {t.name for t in sl.TIME_REFERENCE}
    assert "UNAVAILABLE" in sl.POSITIONAL_TRACKING_STATE.__members__


# ------------------------------------------------------------------------------------------------ driver on the fake

@pytest.mark.asyncio
@pytest.mark.parametrize(("sdk", "depth", "mode"), [("5.4.0", "NONE", "GEN_3"), ("5.1.2", "NONE", "GEN_3"),
                                                    ("5.0.7", "PERFORMANCE", "GEN_1")])
async def test_opens_with_car_safe_depth_and_no_spatial_memory(sl: Any, sdk: str, depth: str, mode: str):
    sl.set_script(sl.Script(frames=sl.circle(20), sdk_version=sdk))
    drv = make()
    await drv.open()
    try:
        cam = sl.LAST_CAMERA
        assert cam.init.depth_mode is getattr(sl.DEPTH_MODE, depth) and cam.tracking
        assert cam.tracking_params.mode is getattr(sl.POSITIONAL_TRACKING_MODE, mode)
        assert cam.tracking_params.enable_area_memory is False
        got, _ = await collect(drv, 5)
        assert len(got) == 5
    finally:
        await drv.close()


@pytest.mark.asyncio
async def test_depth_mode_and_area_memory_are_options(sl: Any):
    sl.set_script(sl.Script(frames=sl.circle(20)))
    drv = make(depth_mode="neural_light", area_memory=True)
    await drv.open()
    try:
        cam = sl.LAST_CAMERA
        assert cam.init.depth_mode is sl.DEPTH_MODE.NEURAL_LIGHT and cam.tracking_params.enable_area_memory
    finally:
        await drv.close()
    sl.set_script(sl.Script(frames=sl.circle(20), sdk_version="5.0.7"))
    with pytest.raises(DeviceOpenError, match="depth_mode = none needs"):
        await make(depth_mode="none").open()


@pytest.mark.asyncio
async def test_missing_sdk_is_an_open_error_that_says_how_to_install(monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setitem(sys.modules, "pyzed", None)  # what an absent package looks like to import
    drv = make()
    assert drv.health().state is HealthState.CLOSED and isinstance(drv, PoseSource)
    with pytest.raises(DeviceOpenError, match=r"ZED SDK's Python API .* not installed.*get_python_api\.py"):
        await drv.open()
    assert drv.health().state is HealthState.CLOSED


@pytest.mark.asyncio
async def test_plays_the_trajectory_with_monotonic_stamps_then_lost_after_n_failed_grabs(sl: Any):
    frames = sl.circle(30)
    sl.set_script(sl.Script(frames=frames, after_end=sl.ERROR_CODE.CAMERA_NOT_DETECTED))
    drv = make(max_grab_failures=3)
    await drv.open()
    cam = sl.LAST_CAMERA
    ip = cam.init
    assert (ip.camera_resolution, ip.camera_fps) == (sl.RESOLUTION.VGA, 100)
    assert (ip.coordinate_system, ip.coordinate_units) == (sl.COORDINATE_SYSTEM.RIGHT_HANDED_Z_UP, sl.UNIT.METER)
    assert sl._clock is sl.TIMESTAMP_CLOCK.MONOTONIC_CLOCK and cam.tracking
    assert threading.get_ident() not in cam.threads  # grab blocks: never on the loop's thread
    try:
        got, ended = await collect(drv)
        assert isinstance(ended, DeviceLostError) and "3 failed grabs in a row" in str(ended)
        assert drv.health().state is HealthState.LOST
        assert len(got) == 30
        for s, f in zip(got, frames, strict=False):
            assert (s.x_m, s.y_m, s.z_m) == (f.x, f.y, f.z)
            assert s.yaw_rad == pytest.approx(f.yaw) and s.tracking_ok
        ts = [s.t_ns for s in got]
        assert all(b > a for a, b in itertools.pairwise(ts)) and all(s.t_ns <= s.t_recv_ns for s in got)
        assert all(s.t_recv_ns - s.t_ns < 50_000_000 for s in got)  # identity mapping: stamp ~ arrival
        assert drv.health().counters["grab_errors"] == 3
    finally:
        await drv.close()
    assert cam.closed_calls == 1 and not cam.tracking


@pytest.mark.asyncio
@pytest.mark.parametrize("state_name", ["SEARCHING", "UNAVAILABLE"])
async def test_tracking_loss_is_flagged_and_degrades_health(sl: Any, state_name: str):
    searching = getattr(sl.POSITIONAL_TRACKING_STATE, state_name)  # UNAVAILABLE: SDK 4.1+, no pose this frame
    frames = sl.circle(5) + [sl.Frame(x=9.0, state=searching)] * 5 + sl.circle(3)
    sl.set_script(sl.Script(frames=frames + [sl.Frame()] * 200))
    drv = make()
    await drv.open()
    try:
        got, _ = await collect(drv, 8)
        assert [s.tracking_ok for s in got] == [True] * 5 + [False] * 3
        assert drv.health().state is HealthState.DEGRADED and state_name in drv.health().detail
        got, _ = await collect(drv, 5)
        assert got[-1].tracking_ok and drv.health().state is HealthState.OK
        assert drv.health().counters["tracking_not_ok"] == 5
    finally:
        await drv.close()


@pytest.mark.asyncio
async def test_a_few_failed_grabs_are_counted_not_fatal(sl: Any):
    bad = sl.Frame(error=sl.ERROR_CODE.CORRUPTED_FRAME)
    sl.set_script(sl.Script(frames=[*sl.circle(3), bad, bad, *sl.circle(50)]))
    drv = make(max_grab_failures=3)
    await drv.open()
    try:
        got, _ = await collect(drv, 8)
        assert len(got) == 8 and drv.health().counters["grab_errors"] == 2
        assert drv.health().state is not HealthState.LOST
    finally:
        await drv.close()


@pytest.mark.asyncio
async def test_wall_clock_stamps_are_mapped_and_latency_subtracted(sl: Any, monkeypatch: pytest.MonkeyPatch):
    monkeypatch.delattr(sl, "set_timestamp_clock")  # an SDK without the clock choice: epoch-ns stamps
    sl.set_script(sl.Script(frames=sl.circle(20), latency_ns=15_000_000))
    drv = make(latency_ms=5.0)
    await drv.open()
    try:
        got, _ = await collect(drv, 20)
    finally:
        await drv.close()
    assert drv._mapper.mode == "offset"
    ages = [s.t_recv_ns - s.t_ns for s in got]
    # Offset mapping removes the constant 15 ms (it cannot see it); the configured 5 ms is subtracted.
    assert all(5_000_000 <= a < 60_000_000 for a in ages)
    assert min(ages) < 10_000_000
    ts = [s.t_ns for s in got]
    assert all(b > a for a, b in itertools.pairwise(ts))


@pytest.mark.asyncio
async def test_open_errors_name_the_cause_and_release_the_camera(sl: Any):
    sl.set_script(sl.Script(open_error=sl.ERROR_CODE.CAMERA_NOT_DETECTED))
    with pytest.raises(DeviceOpenError, match="CAMERA_NOT_DETECTED"):
        await make().open()
    sl.set_script(sl.Script(frames=sl.circle(5), tracking_error=sl.ERROR_CODE.FAILURE))
    drv = make()
    with pytest.raises(DeviceOpenError, match="enable_positional_tracking failed"):
        await drv.open()
    assert sl.LAST_CAMERA.closed_calls == 1 and drv.health().state is HealthState.CLOSED
    sl.set_script(sl.Script(frames=[], after_end=sl.ERROR_CODE.CAMERA_NOT_DETECTED))  # opens, never grabs
    drv = make(max_grab_failures=2)
    with pytest.raises(DeviceOpenError, match="2 failed grabs"):
        await drv.open()
    assert sl.LAST_CAMERA.closed_calls == 1


@pytest.mark.asyncio
async def test_close_ends_the_stream_cleanly_and_is_idempotent(sl: Any):
    sl.set_script(sl.Script(frames=sl.circle(500)))
    drv = make()
    await drv.open()
    consumer = asyncio.ensure_future(collect(drv))
    await asyncio.sleep(0)
    await drv.close()
    _got, ended = await asyncio.wait_for(consumer, 3.0)
    assert ended is None  # ended by returning, not by DeviceLostError
    await drv.close()
    assert sl.LAST_CAMERA.closed_calls == 1 and drv.health().state is HealthState.CLOSED
    with pytest.raises(DeviceLostError, match="not open"):
        drv.poses()
