"""The D435i driver on the real pyrealsense2 (a software device behind an rs.syncer) and on the shim (image files
written here), with the same scenario and the same assertions; then the shim's ``sim`` source in virtual time."""

from __future__ import annotations

import hashlib
import itertools
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from structlog.testing import capture_logs

from drivers.realsense import shim
from drivers.realsense.source import RealsenseParams, RealsenseRgbdSource
from hal.camera import CameraMount, D435iRig
from hal.clock import MonotonicClock, VirtualClock, run
from hal.context import DriverContext
from hal.errors import DeviceLostError, DeviceOpenError
from hal.roles import HealthState, RgbdSource
from hal.sim.faults import FaultSchedule, FaultSpec
from hal.sim.render import BarrelRenderer, RenderParams
from hal.sim.world import SimWorld

W, H, N = 64, 48, 8
PERIOD_MS = 1000.0 / 60
PX = (5, 7)  # (x, y) of the marked depth pixel
EXPECTED_NUMBERS = [2, 3, 5, 6, 7, 8]  # 1: unmatched at start (syncer) / no depth file; 4: depth missing


def color_of(n: int) -> np.ndarray:
    return np.full((H, W, 3), 10 * n, np.uint8)


def depth_of(n: int) -> np.ndarray:
    d = np.full((H, W), 1000 + n, np.uint16)
    d[PX[1], PX[0]] = 2000 + n
    return d


TIMEOUT_PARAMS = {"wait_timeout_ms": 30, "first_frame_timeout_ms": 2000, "max_consecutive_timeouts": 3,
                  "latency_ms": 0.0}


async def collect(drv: RealsenseRgbdSource) -> tuple[list[Any], Exception | None, Any]:
    await drv.open()
    out, lost = [], None
    try:
        async for f in drv.frames():
            out.append(f)
    except DeviceLostError as exc:
        lost = exc
    health = drv.health()
    await drv.close()
    return out, lost, health


def check_scenario(drv: RealsenseRgbdSource, out: list[Any], lost: Exception | None, health: Any) -> None:
    """The assertions both backends must pass."""
    assert [f.frame_number for f in out] == EXPECTED_NUMBERS
    for f in out:
        n = f.frame_number
        assert f.color_bgr.shape == (H, W, 3) and f.color_bgr.dtype == np.uint8
        assert f.depth_z16.shape == (H, W) and f.depth_z16.dtype == np.uint16
        assert f.color_bgr.flags.writeable and f.depth_z16.flags.writeable  # copies, not the library's buffers
        assert int(f.color_bgr[3, 3, 1]) == 10 * n
        assert int(f.depth_z16[0, 0]) == 1000 + n
        assert f.depth_z16[PX[1], PX[0]] * f.depth_scale_m == pytest.approx((2000 + n) * 0.001, rel=1e-6)
        assert f.t_ns <= f.t_recv_ns
    ts = [f.t_ns for f in out]
    assert all(b > a for a, b in itertools.pairwise(ts))
    c = health.counters
    assert c["frames"] == len(EXPECTED_NUMBERS)
    assert c["skipped_no_depth"] == 2  # frame 1's lone colour frame and frame 4
    assert c["dropped"] == 0
    assert c["timeouts"] == 3
    assert isinstance(lost, DeviceLostError) and "timed out" in str(lost)
    assert health.state is HealthState.LOST
    assert drv.color_intrinsics is not None and drv.color_intrinsics.width_px == W
    assert drv.depth_intrinsics is not None and drv.depth_intrinsics.height_px == H


# ---------------------------------------------------------------------------------------- real pyrealsense2


class SoftwareD435:
    """An rs.software_device with a Depth and a Color sensor streaming into an rs.syncer (no camera needed)."""

    def __init__(self, rs: Any, fx: float = 50.0) -> None:
        self.rs = rs
        self.dev = rs.software_device()
        self.depth_sensor = self.dev.add_sensor("Depth")
        self.color_sensor = self.dev.add_sensor("Color")
        intr = rs.intrinsics()
        intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy = W, H, fx, fx, W / 2, H / 2
        intr.model, intr.coeffs = rs.distortion.brown_conrady, [0.0] * 5

        def stream(kind: Any, uid: int, bpp: int, fmt: Any) -> Any:
            vs = rs.video_stream()
            vs.type, vs.index, vs.uid, vs.width, vs.height = kind, 0, uid, W, H
            vs.fps, vs.bpp, vs.fmt, vs.intrinsics = 60, bpp, fmt, intr
            return vs

        self.depth_profile = rs.video_stream_profile(
            self.depth_sensor.add_video_stream(stream(rs.stream.depth, 0, 2, rs.format.z16)))
        self.color_profile = rs.video_stream_profile(
            self.color_sensor.add_video_stream(stream(rs.stream.color, 1, 3, rs.format.bgr8)))
        self.depth_sensor.add_read_only_option(rs.option.depth_units, 0.001)
        # The D435i's RGB camera has the option (src/ds/d400/d400-color.cpp registers it), on by default.
        self.color_sensor.add_option(rs.option.auto_exposure_priority, rs.option_range(0, 1, 1, 1), True)
        self.domain = rs.timestamp_domain.global_time
        self.dev.create_matcher(rs.matchers.default)
        self.syncer = rs.syncer(100)  # big queue: the test pushes everything before the driver reads
        self.depth_sensor.open(self.depth_profile)
        self.color_sensor.open(self.color_profile)
        self.depth_sensor.start(self.syncer)
        self.color_sensor.start(self.syncer)

    def push(self, n: int, with_depth: bool = True) -> None:
        """Frame ``n`` of both sensors at n frame periods (the syncer matches on timestamps that keep pace with the
        stream's fps; timestamps far from n x period keep it from pairing for many frames)."""
        rs = self.rs
        t_ms = n * PERIOD_MS
        if with_depth:
            f = rs.software_video_frame()
            f.pixels, f.stride, f.bpp = depth_of(n), W * 2, 2
            f.timestamp, f.domain, f.frame_number = t_ms, self.domain, n
            f.profile, f.depth_units = self.depth_profile, 0.001
            self.depth_sensor.on_video_frame(f)
        g = rs.software_video_frame()
        g.pixels, g.stride, g.bpp = color_of(n), W * 3, 3
        g.timestamp, g.domain, g.frame_number = t_ms, self.domain, n
        g.profile = self.color_profile
        self.color_sensor.on_video_frame(g)

    def close(self) -> None:
        for s in (self.depth_sensor, self.color_sensor):
            s.stop()
            s.close()


@pytest.fixture
def rs() -> Any:
    # exc_type: a wheel without libusb-1.0 raises a plain ImportError, which must skip too.
    return pytest.importorskip("pyrealsense2", exc_type=ImportError,
                               reason="pyrealsense2 cannot be imported (pip install pyrealsense2; "
                                      "it needs Debian's libusb-1.0-0)")


def test_scenario_on_real_pyrealsense2(rs: Any) -> None:
    sw = SoftwareD435(rs)
    try:
        for n in range(1, N + 1):
            sw.push(n, with_depth=n != 4)
        drv = RealsenseRgbdSource(RealsenseParams(**TIMEOUT_PARAMS), DriverContext(clock=MonotonicClock()),
                                  frame_source=sw.syncer,
                                  depth_scale_m=sw.dev.first_depth_sensor().get_depth_scale())
        out, lost, health = run(collect(drv), MonotonicClock())
        check_scenario(drv, out, lost, health)
        assert health.counters["skipped_no_color"] == 1  # the syncer's lone depth frame 1
        assert drv.color_intrinsics.fx_px == pytest.approx(50.0) and drv.color_intrinsics.model == "brown_conrady"
        assert drv.backend == "injected"
    finally:
        sw.close()


def open_software_d435(rs: Any, sw: SoftwareD435, **params: Any) -> tuple[list[Any], list[dict[str, Any]]]:
    """Push the scenario, read it through the driver (device injected); the frames and the driver's log events."""
    for n in range(1, N + 1):
        sw.push(n, with_depth=n != 4)
    drv = RealsenseRgbdSource(RealsenseParams(**TIMEOUT_PARAMS, **params), DriverContext(clock=MonotonicClock()),
                              frame_source=sw.syncer, depth_scale_m=0.001, device=sw.dev)
    with capture_logs() as logs:
        out, _lost, _health = run(collect(drv), MonotonicClock())
    return out, logs


@pytest.mark.parametrize(("wanted", "expected"), [({}, 0.0), ({"auto_exposure_priority": True}, 1.0)])
def test_auto_exposure_priority_is_off_unless_asked(rs: Any, wanted: dict[str, Any], expected: float) -> None:
    sw = SoftwareD435(rs)
    try:
        assert sw.color_sensor.get_option(rs.option.auto_exposure_priority) == 1.0  # the camera's default
        _out, logs = open_software_d435(rs, sw, **wanted)
        assert sw.color_sensor.get_option(rs.option.auto_exposure_priority) == expected
        opened = [e for e in logs if e["event"] == "device_opened"]
        assert opened[0]["auto_exposure_priority"] == f"Color={expected:g}"
    finally:
        sw.close()


@pytest.mark.parametrize("domain", ["global_time", "hardware_clock", "system_time"])
def test_timestamp_domain_is_logged_once_and_system_time_warns(rs: Any, domain: str) -> None:
    sw = SoftwareD435(rs)
    sw.domain = getattr(rs.timestamp_domain, domain)
    try:
        out, logs = open_software_d435(rs, sw)
    finally:
        sw.close()
    assert [f.frame_number for f in out] == EXPECTED_NUMBERS
    seen = [e for e in logs if e["event"] == "timestamp_domain"]
    assert len(seen) == 1 and seen[0]["domain"] == domain
    warned = [e for e in logs if e["event"] == "realsense_system_time_stamps"]
    assert len(warned) == (domain == "system_time")
    if warned:
        assert "patch-realsense-ubuntu-L4T.sh" in warned[0]["fix"] and "FORCE_RSUSB_BACKEND" in warned[0]["fix"]


def test_real_library_without_a_camera_fails_fast_naming_it(rs: Any) -> None:
    if rs.context().query_devices().size() > 0:
        pytest.skip("a RealSense camera is plugged in")
    drv = RealsenseRgbdSource(RealsenseParams(backend="pyrealsense2"), DriverContext(clock=MonotonicClock()))
    with pytest.raises(DeviceOpenError, match="no RealSense camera"):
        run(drv.open(), MonotonicClock())
    auto = RealsenseRgbdSource(RealsenseParams(backend="auto"), DriverContext(clock=MonotonicClock()))
    with pytest.raises(DeviceOpenError, match="no shim_source"):
        run(auto.open(), MonotonicClock())


# ------------------------------------------------------------------------------------------------ shim: files


def write_files(root: Path, missing_depth: set[int]) -> str:
    for n in range(1, N + 1):
        assert cv2.imwrite(str(root / f"color_{n:04d}.png"), color_of(n))
        if n not in missing_depth:
            assert cv2.imwrite(str(root / f"depth_{n:04d}.png"), depth_of(n))
    return f"files:{root}/color_*.png"


def files_params(source: str, **kw: Any) -> RealsenseParams:
    return RealsenseParams(**{**TIMEOUT_PARAMS, "backend": "shim", "shim_source": source, "width": W, "height": H,
                              "replay_realtime": False, **kw})


def test_scenario_on_the_shim_files(tmp_path: Path) -> None:
    source = write_files(tmp_path, missing_depth={1, 4})
    drv = RealsenseRgbdSource(files_params(source), DriverContext(clock=MonotonicClock()))
    with capture_logs() as logs:
        out, lost, health = run(collect(drv), MonotonicClock())
    check_scenario(drv, out, lost, health)
    assert drv.backend == "shim:files"
    assert drv.depth_scale_m == pytest.approx(0.001)
    # Files are stamped on arrival, as librealsense without metadata does: the same warning, the shim's fix.
    assert drv.timestamp_domain == "system_time"
    warned = [e for e in logs if e["event"] == "realsense_system_time_stamps"]
    assert len(warned) == 1 and "OpenCV shim" in warned[0]["fix"]
    opened = [e for e in logs if e["event"] == "device_opened"]
    assert opened[0]["auto_exposure_priority"].startswith("not applicable")


def test_auto_falls_back_to_the_shim_and_file_numbers_show_drops(tmp_path: Path) -> None:
    source = write_files(tmp_path, missing_depth=set())
    (tmp_path / "color_0003.png").unlink()
    (tmp_path / "depth_0003.png").unlink()
    params = files_params(source, backend="auto")
    drv = RealsenseRgbdSource(params, DriverContext(clock=MonotonicClock()))
    out, _, health = run(collect(drv), MonotonicClock())
    assert drv.backend == "shim:files"  # no camera here, whether pyrealsense2 imports or not
    assert [f.frame_number for f in out] == [1, 2, 4, 5, 6, 7, 8]
    assert health.counters["dropped"] == 1


def test_files_paced_in_virtual_time_are_one_period_apart(tmp_path: Path) -> None:
    source = write_files(tmp_path, missing_depth=set())
    clock = VirtualClock()
    t0 = clock.now_ns()
    drv = RealsenseRgbdSource(files_params(source, replay_realtime=True), DriverContext(clock=clock))
    out, lost, _ = run(collect(drv), clock)
    period = round(1e9 / 60)
    assert [f.t_recv_ns - t0 for f in out] == [pytest.approx(k * period, abs=2) for k in range(1, N + 1)]
    assert isinstance(lost, DeviceLostError)


@pytest.mark.parametrize(("params", "match"), [
    ({"backend": "shim"}, "needs shim_source"),
    ({"backend": "shim", "shim_source": "usb:3"}, "is not one of"),
    ({"backend": "shim", "shim_source": "v4l2:/dev/nonexistent-video9"}, "no V4L2 node /dev/nonexistent-video9"),
    ({"backend": "shim", "shim_source": "files:/nonexistent/color_*.png"}, "no colour images match"),
    ({"backend": "shim", "shim_source": "video:/nonexistent.mkv"}, "no video file"),
    ({"backend": "shim", "shim_source": "sim"}, "needs the simulated world"),
])
def test_open_errors_name_what_is_missing(params: dict[str, Any], match: str) -> None:
    drv = RealsenseRgbdSource(RealsenseParams(**params), DriverContext(clock=MonotonicClock()))
    with pytest.raises(DeviceOpenError, match=match):
        run(drv.open(), MonotonicClock())
    with pytest.raises(DeviceLostError, match="not open"):
        drv.frames()


def test_wrong_image_size_is_an_open_error(tmp_path: Path) -> None:
    source = write_files(tmp_path, missing_depth=set())
    drv = RealsenseRgbdSource(files_params(source, width=640, height=480), DriverContext(clock=MonotonicClock()))
    with pytest.raises(DeviceOpenError, match="is 64x48, the config asks for 640x480"):
        run(drv.open(), MonotonicClock())


def test_video_source_round_trip(tmp_path: Path) -> None:
    cpath, dpath = str(tmp_path / "color.mkv"), str(tmp_path / "depth.mkv")
    fourcc = cv2.VideoWriter_fourcc(*"FFV1")
    wc = cv2.VideoWriter(cpath, cv2.CAP_FFMPEG, fourcc, 60, (W, H))
    wd = cv2.VideoWriter(dpath, cv2.CAP_FFMPEG, fourcc, 60, (W, H),
                         [cv2.VIDEOWRITER_PROP_DEPTH, cv2.CV_16U, cv2.VIDEOWRITER_PROP_IS_COLOR, 0])
    if not (wc.isOpened() and wd.isOpened()):
        pytest.skip("this OpenCV build cannot write FFV1")
    for n in range(1, 4):
        wc.write(color_of(n))
        wd.write(depth_of(n))
    wc.release()
    wd.release()
    drv = RealsenseRgbdSource(files_params(f"video:{cpath},{dpath}"), DriverContext(clock=MonotonicClock()))
    out, lost, _ = run(collect(drv), MonotonicClock())
    assert [f.frame_number for f in out] == [1, 2, 3]
    for f in out:
        assert np.array_equal(f.depth_z16, depth_of(f.frame_number))  # FFV1 gray16le is lossless
        assert np.abs(f.color_bgr.astype(int) - 10 * f.frame_number).max() <= 2
    assert isinstance(lost, DeviceLostError)


def test_shim_api_behaves_like_pyrealsense2(tmp_path: Path) -> None:
    source = write_files(tmp_path, missing_depth=set())
    clock = MonotonicClock()
    pipe = shim.pipeline(shim.context(source, clock=clock, realtime=False))
    cfg = shim.config()
    cfg.enable_stream(shim.stream.color, W, H, shim.format.bgr8, 60)
    cfg.enable_stream(shim.stream.depth, W, H, shim.format.z16, 60)
    profile = pipe.start(cfg)
    assert profile.get_device().first_depth_sensor().get_depth_scale() == pytest.approx(0.001)
    fs = pipe.wait_for_frames(100)
    depth, color = fs.get_depth_frame(), fs.get_color_frame()
    assert depth.get_distance(*PX) == pytest.approx(2.001)
    assert np.asanyarray(color.get_data()).shape == (H, W, 3)
    assert np.asanyarray(depth.get_data()).dtype == np.uint16
    intr = color.profile.as_video_stream_profile().get_intrinsics()
    assert (intr.width, intr.height) == (W, H) and intr.fx > 0 and len(intr.coeffs) == 5
    assert isinstance(color.get_timestamp(), float) and color.get_frame_number() == 1
    for _ in range(N - 1):
        assert pipe.poll_for_frames()
    assert not pipe.poll_for_frames()
    assert not fs.__class__().get_color_frame()  # a missing frame is falsy, not None
    assert pipe.try_wait_for_frames(10)[0] is False
    with pytest.raises(RuntimeError, match="Frame didn't arrive within 10"):
        pipe.wait_for_frames(10)
    pipe.stop()
    with pytest.raises(RuntimeError):
        pipe.poll_for_frames()


# ---------------------------------------------------------------------------------------- shim: simulator


def sim_run(seed: int, n_frames: int | None, faults: list[FaultSpec] = (), **kw: Any) -> tuple[Any, ...]:
    clock = VirtualClock()
    world = SimWorld(clock=clock, seed=seed)
    schedule = FaultSchedule(faults, t0_ns=clock.now_ns())
    ctx = DriverContext(clock=clock, world=world, seed=seed, faults=schedule)
    params = RealsenseParams(**{"shim_source": "sim", "latency_ms": 40.0, "wait_timeout_ms": 50,
                                "max_consecutive_timeouts": 5, **kw})
    drv = RealsenseRgbdSource(params, ctx)
    assert isinstance(drv, RgbdSource)
    t0 = clock.now_ns()

    async def go() -> tuple[list[Any], Exception | None, Any]:
        await drv.open()
        out, lost = [], None
        try:
            async for f in drv.frames():
                out.append(f)
                if n_frames is not None and len(out) >= n_frames:
                    break
        except DeviceLostError as exc:
            lost = exc
        health = drv.health()
        await drv.close()
        return out, lost, health

    out, lost, health = run(go(), clock)
    return out, lost, health, t0, clock.now_ns(), drv


def test_sim_frames_are_the_renderers_at_capture_time() -> None:
    out, lost, health, t0, _, drv = sim_run(3, 20, sim_noise=False)
    assert lost is None and drv.backend == "shim:sim"
    period = round(1e9 / 60)
    truth_world = SimWorld(clock=VirtualClock(t0), seed=3)
    renderer = BarrelRenderer(CameraMount(), D435iRig(), RenderParams())
    for k, f in enumerate(out, start=1):
        assert f.frame_number == k
        assert f.t_ns == pytest.approx(t0 + k * period, abs=2)
        assert f.t_recv_ns - f.t_ns == pytest.approx(40_000_000, abs=2)
        s = truth_world.state_at(t0 + k * period)
        color, depth = renderer.render_car(s.x_m, s.y_m, s.psi_rad, truth_world.params.anchors)
        assert np.array_equal(f.color_bgr, color) and np.array_equal(f.depth_z16, depth)
        assert f.color_bgr.shape == (480, 640, 3) and f.depth_z16.dtype == np.uint16
    assert (out[-1].depth_z16 > 0).any()
    assert drv.color_intrinsics.fx_px == pytest.approx(D435iRig().color.fx_px)
    assert health.counters["frames"] == 20 and health.counters["timeouts"] == 0
    assert drv.timestamp_domain == "global_time"  # capture times: no warning


def test_sim_is_deterministic_for_a_seed() -> None:
    def digest(out: list[Any]) -> list[tuple[int, int, str]]:
        return [(f.t_ns, f.frame_number, hashlib.sha1(f.color_bgr.tobytes() + f.depth_z16.tobytes()).hexdigest())
                for f in out]

    a, b = sim_run(7, 12)[0], sim_run(7, 12)[0]
    assert digest(a) == digest(b)
    assert digest(a) != digest(sim_run(8, 12)[0])  # the noise follows the seed


def test_sim_dropout_counts_time_outs_and_drops_then_resumes() -> None:
    out, lost, health, _t0, _, _ = sim_run(1, 20, [FaultSpec("d435i", "dropout", start_s=0.2, duration_s=0.1)])
    numbers = [f.frame_number for f in out]
    assert lost is None
    assert numbers == list(range(1, 12)) + list(range(18, 27))  # captures 12..17 fall in [0.2 s, 0.3 s)
    assert health.counters["dropped"] == 6
    assert health.counters["timeouts"] == 2  # 50 ms waits across the 117 ms silence


def test_sim_permanent_dropout_is_a_lost_device_after_n_timeouts() -> None:
    out, lost, health, _t0, t_end, _ = sim_run(1, None, [FaultSpec("d435i", "dropout", start_s=0.5)])
    assert isinstance(lost, DeviceLostError) and "5 waits of 50 ms" in str(lost)
    assert health.state is HealthState.LOST and health.counters["timeouts"] == 5
    last = out[-1]
    assert last.frame_number == 29  # capture 30 is at 0.500000010 s
    assert t_end - last.t_recv_ns == pytest.approx(5 * 50_000_000, abs=10)
