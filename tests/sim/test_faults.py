"""Every fault kind that applies to the non-camera mocks has an observable effect, and only for its own source."""

from __future__ import annotations

import math
from itertools import pairwise

import pytest
from sim_harness import simulate

from hal.clock import VirtualClock, run
from hal.context import DriverContext
from hal.errors import DeviceLostError, DeviceOpenError
from hal.mock.actuator import MockActuator
from hal.mock.pose import MockPoseSource
from hal.samples import GyroSample, HeadingSample
from hal.sim.faults import FaultSchedule, FaultSpec
from hal.sim.world import SimWorld, WorldParams

MS = 1_000_000
FREE = WorldParams(esc_timeout_s=60.0)
QUIET = MockPoseSource.Params(noise_m=0.0, yaw_noise_rad=0.0, drift_m_per_min=0.0, yaw_drift_rad_per_min=0.0)


def zed(kind: str, magnitude: float = 0.0, start_s: float = 0.5, duration_s: float = 0.5, **kw):
    return simulate(1.5, FREE, command_until_s=0.0, pose=kw.pop("pose", QUIET),
                    faults=[FaultSpec("zed", kind, start_s, duration_s, magnitude)], **kw)


def window(r, t_ns: int, start_s: float = 0.5, duration_s: float = 0.5) -> bool:
    return start_s <= (t_ns - r.t0_ns) / 1e9 < start_s + duration_s


def test_dropout_removes_the_window_and_only_for_its_source() -> None:
    r = zed("dropout")
    assert r.poses and not any(window(r, p.t_ns) for p in r.poses)
    assert r.pose.counters["dropped"] == 50
    gyro = [s for s in r.imu_samples if isinstance(s, GyroSample)]
    assert any(window(r, s.t_ns) for s in gyro)  # the IMU is not affected


def test_burst_holds_samples_until_the_window_ends() -> None:
    r = zed("burst")
    held = [p for p in r.poses if window(r, p.t_ns)]
    assert len(held) == 50
    # Delivered when the window ends (and never before its own latency).
    assert all(p.t_recv_ns == max(r.t0_ns + 1000 * MS, p.t_ns + 20 * MS) for p in held)
    assert [p.t_ns for p in r.poses] == sorted(p.t_ns for p in r.poses)  # still in order


def test_reorder_swaps_pairs() -> None:
    r = zed("reorder")
    ts = [p.t_ns for p in r.poses]
    swaps = sum(1 for a, b in pairwise(ts) if b < a)
    assert swaps == 25
    assert sorted(ts) == sorted(set(ts))  # nothing lost or duplicated
    recv = [p.t_recv_ns for p in r.poses]
    assert recv == sorted(recv)


def test_extra_latency_adds_magnitude_seconds() -> None:
    r = zed("extra_latency", 0.1)
    lat = {p.t_ns: p.t_recv_ns - p.t_ns for p in r.poses}
    assert {v for t, v in lat.items() if window(r, t)} == {120 * MS}
    assert {v for t, v in lat.items() if not window(r, t)} == {20 * MS}


def test_nonfinite_and_stuck() -> None:
    r = zed("nonfinite")
    bad = [p for p in r.poses if window(r, p.t_ns)]
    assert bad and all(math.isnan(p.x_m) and math.isnan(p.yaw_rad) for p in bad)
    assert all(math.isfinite(p.x_m) for p in r.poses if not window(r, p.t_ns))
    r = zed("stuck")
    stuck = [p for p in r.poses if window(r, p.t_ns)]
    before = [p for p in r.poses if (p.t_ns - r.t0_ns) / 1e9 < 0.5][-1]
    assert len(stuck) == 50
    assert {(p.x_m, p.y_m, p.yaw_rad) for p in stuck} == {(before.x_m, before.y_m, before.yaw_rad)}
    assert len({p.t_ns for p in stuck}) == 50  # fresh time stamps
    after = [p for p in r.poses if (p.t_ns - r.t0_ns) / 1e9 >= 1.0]
    assert after[0].x_m != before.x_m


def test_jump_offsets_zed_x_while_active() -> None:
    clean, jumped = zed("dropout", start_s=10.0), zed("jump", 0.3)
    for a, b in zip(clean.poses, jumped.poses, strict=True):
        assert b.x_m - a.x_m == pytest.approx(0.3 if window(jumped, b.t_ns) else 0.0, abs=1e-9)
        assert b.y_m == pytest.approx(a.y_m, abs=1e-12)


def test_tracking_loss_flags_and_freezes_the_pose() -> None:
    r = zed("tracking_loss")
    lost = [p for p in r.poses if window(r, p.t_ns)]
    assert lost and not any(p.tracking_ok for p in lost)
    assert len({(p.x_m, p.y_m) for p in lost}) == 1
    assert all(p.tracking_ok for p in r.poses if not window(r, p.t_ns))
    assert r.pose.counters["tracking_lost"] == 50


def test_outliers_jump_half_a_metre_with_the_given_probability() -> None:
    clean, wild = zed("dropout", start_s=10.0), zed("outliers", 0.5, duration_s=1.0)
    jumps = [math.hypot(b.x_m - a.x_m, b.y_m - a.y_m) for a, b in zip(clean.poses, wild.poses, strict=True)
             if window(wild, b.t_ns, duration_s=1.0)]
    n_out = sum(1 for d in jumps if d > 1e-9)
    assert 30 <= n_out <= 70  # 100 samples at p = 0.5
    assert all(d == pytest.approx(0.5) for d in jumps if d > 1e-9)
    assert wild.pose.counters["outliers"] == n_out


def test_gyro_and_heading_faults_are_separate_sources() -> None:
    r = simulate(1.5, FREE, command_until_s=0.0, faults=[FaultSpec("gyro", "nonfinite", 0.5, 0.5),
                                                         FaultSpec("heading", "dropout", 0.5, 0.5)])
    gyro = [s for s in r.imu_samples if isinstance(s, GyroSample)]
    heading = [s for s in r.imu_samples if isinstance(s, HeadingSample)]
    assert all(math.isnan(s.yaw_rate_rad_s) == window(r, s.t_ns) for s in gyro)
    assert not any(window(r, s.t_ns) for s in heading)
    assert all(math.isfinite(s.heading_rad) for s in heading)
    clean = simulate(1.5, FREE, command_until_s=0.0)
    r = simulate(1.5, FREE, command_until_s=0.0, faults=[FaultSpec("gyro", "outliers", 0.5, 0.5, 1.0)])
    pairs = [(a, b) for a, b in zip(clean.imu_samples, r.imu_samples, strict=True) if isinstance(a, GyroSample)]
    assert all((a.yaw_rate_rad_s != b.yaw_rate_rad_s) == window(r, a.t_ns) for a, b in pairs)
    assert all(abs(b.yaw_rate_rad_s) <= 10.0 for _, b in pairs)
    assert r.imu.counters["outliers"] == 100


def test_wildcard_source_hits_every_sensor() -> None:
    r = simulate(1.5, FREE, command_until_s=0.0, faults=[FaultSpec("*", "dropout", 0.5, 0.5)])
    for samples in (r.poses, r.imu_samples, r.feedback):
        assert samples and not any(window(r, s.t_ns) for s in samples)


def test_link_loss_send_raises_and_the_esc_times_out() -> None:
    r = simulate(3.0, WorldParams(), faults=[FaultSpec("wheel", "link_loss", 0.5, 0.0)])
    assert r.send_errors == 251  # every command from 0.5 s to 3.0 s (100 Hz) failed
    assert r.world.commands_applied == 49
    assert r.world.motor_released and r.world.timeouts == 1
    assert r.actuator.health().state.value == "lost"
    assert not any(f.t_ns - r.t0_ns >= 500 * MS for f in r.feedback)  # feedback stopped


def test_link_loss_window_then_recovery() -> None:
    r = simulate(3.0, WorldParams(), faults=[FaultSpec("wheel", "link_loss", 0.5, 1.2)])
    assert r.send_errors == 120
    assert r.world.timeouts == 1  # 1.2 s without commands > the 1 s time-out...
    assert not r.world.motor_released  # ...and commands re-engaged the motor afterwards
    assert r.actuator.health().state.value == "ok"


def test_actuator_does_not_open_while_the_link_is_down() -> None:
    clock = VirtualClock()
    w = SimWorld(WorldParams(), clock)
    faults = FaultSchedule([FaultSpec("wheel", "link_loss", 0.0, 0.0)], t0_ns=w.t0_ns)
    act = MockActuator(MockActuator.Params(), DriverContext(clock=clock, world=w, faults=faults))
    with pytest.raises(DeviceOpenError, match="link_loss"):
        run(act.open(), clock)


def test_closed_stream_ends_with_device_lost() -> None:
    async def main() -> None:
        import asyncio

        clock = asyncio.get_running_loop().clock
        pose = MockPoseSource(MockPoseSource.Params(), DriverContext(clock=clock, world=SimWorld(None, clock)))
        with pytest.raises(DeviceLostError, match="not open"):
            pose.poses()
        await pose.open()
        stream = pose.poses()
        await stream.__anext__()
        await pose.close()
        with pytest.raises(DeviceLostError):
            await stream.__anext__()

    run(main(), VirtualClock())
