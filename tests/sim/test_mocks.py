"""Mock ZED, IMU, actuator and truth recorder: rates, latency, noise and drift as configured; frames; determinism.

Truth at each sample's time comes from a replica world: with no commands (and a long ESC time-out) the world is a
pure function of time, and asking never changes its trajectory.
"""

from __future__ import annotations

import asyncio
import math
import statistics
from collections.abc import Iterable
from itertools import pairwise

import pytest
from sim_harness import simulate

from hal.clock import VirtualClock, run
from hal.context import DriverContext
from hal.errors import DeviceLostError, DeviceOpenError
from hal.mock.actuator import MockActuator
from hal.mock.imu import MockImuSource
from hal.mock.pose import MockPoseSource
from hal.mock.truth import TruthRecorder
from hal.samples import AccelSample, ActuatorCommand, GyroSample, HeadingSample
from hal.sim.world import SimWorld, WorldParams
from hal.units import wrap_angle
from hal.vehicle.model import VehicleState

MS = 1_000_000
FREE = WorldParams(esc_timeout_s=60.0)  # uncommanded, the car keeps drifting on its feed-forward


def replica(wp: WorldParams, times: Iterable[int]) -> dict[int, VehicleState]:
    w = SimWorld(wp, VirtualClock())
    return {t: w.state_at(t) for t in sorted(set(times))}


def camera(s: VehicleState, right: float = 0.0, fwd: float = -0.10) -> tuple[float, float]:
    c, n = math.cos(s.psi_rad), math.sin(s.psi_rad)
    return (s.x_m + fwd * c + right * n, s.y_m + fwd * n - right * c)


def zed_errors(r, wp: WorldParams = FREE) -> tuple[list[float], list[float], list[float]]:
    """Reported minus true ZED-frame pose, per sample (x, y, yaw)."""
    truth = replica(wp, [r.t0_ns] + [p.t_ns for p in r.poses])
    s0 = truth[r.t0_ns]
    ox, oy = camera(s0)
    c0, n0 = math.cos(s0.psi_rad), math.sin(s0.psi_rad)
    ex, ey, eyaw = [], [], []
    for p in r.poses:
        s = truth[p.t_ns]
        cx, cy = camera(s)
        dx, dy = cx - ox, cy - oy
        ex.append(p.x_m - (dx * n0 - dy * c0))
        ey.append(p.y_m - (dx * c0 + dy * n0))
        eyaw.append(wrap_angle(p.yaw_rad - (s.psi_rad - s0.psi_rad)))
    return ex, ey, eyaw


def test_pose_rate_latency_and_absolute_deadlines() -> None:
    r = simulate(5.0, FREE, command_until_s=0.0)
    ts = [p.t_ns for p in r.poses]
    assert len(ts) == 498  # t0 + k*10 ms, k >= 1, delivered 20 ms later, by the end at 5 s
    assert all(b - a == 10 * MS for a, b in pairwise(ts))
    assert ts[0] == r.t0_ns + 10 * MS
    assert {p.t_recv_ns - p.t_ns for p in r.poses} == {20 * MS}
    assert all(p.tracking_ok for p in r.poses)


def test_pose_noise_matches_sigma_and_frame_is_the_zed_start_frame() -> None:
    r = simulate(5.0, FREE, command_until_s=0.0,
                 pose=MockPoseSource.Params(drift_m_per_min=0.0, yaw_drift_rad_per_min=0.0))
    ex, ey, eyaw = zed_errors(r)
    errs = ex + ey
    assert statistics.fmean(errs) == pytest.approx(0.0, abs=0.0015)
    assert statistics.pstdev(errs) == pytest.approx(0.01, rel=0.1)
    assert statistics.pstdev(eyaw) == pytest.approx(0.002, rel=0.1)
    assert statistics.pstdev(p.z_m for p in r.poses) == pytest.approx(0.01, rel=0.15)


def test_pose_axes_straight_drive_is_along_zed_y() -> None:
    wp = WorldParams(start="rest", start_psi_rad=0.7, start_x_m=3.0)

    async def main() -> list:
        clock = asyncio.get_running_loop().clock
        w = SimWorld(wp, clock)
        ctx = DriverContext(clock=clock, world=w)
        zed = MockPoseSource(MockPoseSource.Params(noise_m=0.0, yaw_noise_rad=0.0, drift_m_per_min=0.0,
                                                   yaw_drift_rad_per_min=0.0), ctx)
        await zed.open()
        w.apply_command(w.t0_ns, 0.0, 40.0)
        out = []
        async for p in zed.poses():
            out.append(p)
            if len(out) == 200:
                return [out, w]
        return []

    poses, w = run(main(), VirtualClock())
    last = poses[-1]
    twin = SimWorld(wp, VirtualClock())  # the world itself has moved on: ask an identical one
    twin.apply_command(w.t0_ns, 0.0, 40.0)
    tr = twin.truth_at(last.t_ns)
    travelled = math.hypot(tr.x_m - 3.0, tr.y_m)
    assert travelled > 1.0
    assert last.y_m == pytest.approx(travelled, abs=1e-9)  # forward at start = ZED +Y
    assert abs(last.x_m) < 1e-9 and abs(last.yaw_rad) < 1e-9


def test_pose_random_walk_drift_has_the_configured_rate() -> None:
    per_min = 0.6
    r = simulate(5.0, FREE, command_until_s=0.0,
                 pose=MockPoseSource.Params(noise_m=0.0, yaw_noise_rad=0.0, drift_m_per_min=per_min,
                                            yaw_drift_rad_per_min=0.0))
    ex, ey, _ = zed_errors(r)
    steps = [b - a for e in (ex, ey) for a, b in pairwise(e)]
    assert statistics.pstdev(steps) == pytest.approx(per_min * math.sqrt(0.01 / 60.0), rel=0.1)


def test_pose_yaw_drift_and_constant_drift_rates() -> None:
    r = simulate(5.0, FREE, command_until_s=0.0,
                 pose=MockPoseSource.Params(noise_m=0.0, yaw_noise_rad=0.0, drift_m_per_min=0.0,
                                            yaw_drift_rad_per_min=0.0, drift_rate_x_m_per_min=0.6,
                                            drift_rate_y_m_per_min=-0.3))
    ex, ey, _ = zed_errors(r)
    for p, x, y in zip(r.poses, ex, ey, strict=True):
        elapsed_min = (p.t_ns - r.t0_ns) / 60e9
        assert x == pytest.approx(0.6 * elapsed_min, abs=1e-9)
        assert y == pytest.approx(-0.3 * elapsed_min, abs=1e-9)
    r = simulate(5.0, FREE, command_until_s=0.0,
                 pose=MockPoseSource.Params(noise_m=0.0, yaw_noise_rad=0.0, drift_m_per_min=0.0,
                                            yaw_drift_rad_per_min=0.3))
    _, _, eyaw = zed_errors(r)
    steps = [b - a for a, b in pairwise(eyaw)]
    assert statistics.pstdev(steps) == pytest.approx(0.3 * math.sqrt(0.01 / 60.0), rel=0.1)


def test_imu_rates_order_latency_bias_and_noise() -> None:
    r = simulate(5.0, FREE, command_until_s=0.0)
    gyro = [s for s in r.imu_samples if isinstance(s, GyroSample)]
    heading = [s for s in r.imu_samples if isinstance(s, HeadingSample)]
    assert len(gyro) == 999 and len(heading) == 499
    assert all(b.t_ns - a.t_ns == 5 * MS for a, b in pairwise(gyro))
    assert all(b.t_ns - a.t_ns == 10 * MS for a, b in pairwise(heading))
    recv = [s.t_recv_ns for s in r.imu_samples]
    assert recv == sorted(recv)  # one stream in time order
    assert {s.t_recv_ns - s.t_ns for s in r.imu_samples} == {5 * MS}
    truth = replica(FREE, [s.t_ns for s in r.imu_samples])
    g_err = [s.yaw_rate_rad_s - truth[s.t_ns].yaw_rate_rad_s for s in gyro]
    assert statistics.fmean(g_err) == pytest.approx(0.005, abs=0.0012)
    assert statistics.pstdev(g_err) == pytest.approx(0.01, rel=0.1)
    h_err = [wrap_angle(s.heading_rad - truth[s.t_ns].psi_rad) for s in heading]
    assert statistics.fmean(h_err) == pytest.approx(0.0, abs=0.001)
    assert statistics.pstdev(h_err) == pytest.approx(0.005, rel=0.1)


def test_imu_accelerometer_rate_bias_scale_and_noise() -> None:
    params = MockImuSource.Params(accel_bias_m_s2=(0.1, -0.2), accel_scale_error=0.05, accel_noise_m_s2=0.3)
    r = simulate(5.0, FREE, command_until_s=0.0, imu=params)
    acc = [s for s in r.imu_samples if isinstance(s, AccelSample)]
    assert len(acc) == 499 and all(b.t_ns - a.t_ns == 10 * MS for a, b in pairwise(acc))
    w = SimWorld(FREE, VirtualClock())
    true = {s.t_ns: w.specific_force_at(s.t_ns) for s in acc}
    e_fwd = [s.fwd_m_s2 - 1.05 * true[s.t_ns][0] for s in acc]
    e_left = [s.left_m_s2 - 1.05 * true[s.t_ns][1] for s in acc]
    assert statistics.fmean(e_fwd) == pytest.approx(0.1, abs=0.04)
    assert statistics.fmean(e_left) == pytest.approx(-0.2, abs=0.04)
    assert statistics.pstdev(e_fwd) == pytest.approx(0.3, rel=0.1)
    assert math.hypot(*true[acc[0].t_ns]) > 1.5  # the drift's centripetal force, ~v^2 / r


def test_imu_without_accelerometer() -> None:
    r = simulate(1.0, FREE, command_until_s=0.0, imu=MockImuSource.Params(accel_rate_hz=0.0))
    assert not any(isinstance(s, AccelSample) for s in r.imu_samples)


def test_imu_heading_offset() -> None:
    r = simulate(1.0, FREE, command_until_s=0.0, imu=MockImuSource.Params(heading_offset_rad=0.5,
                                                                         heading_noise_rad=0.0))
    heading = [s for s in r.imu_samples if isinstance(s, HeadingSample)]
    truth = replica(FREE, [s.t_ns for s in heading])
    assert all(wrap_angle(s.heading_rad - truth[s.t_ns].psi_rad) == pytest.approx(0.5) for s in heading)


def test_actuator_feedback_and_last_command() -> None:
    r = simulate(3.0)
    eq = r.world.equilibrium
    assert r.actuator.last_command.wheel_speed_rad_s == eq.omega_ff_rad_s
    assert len(r.actuator.history) == 300
    assert len(r.feedback) == 149  # 50 Hz, 2 ms latency
    assert {f.t_recv_ns - f.t_ns for f in r.feedback} == {2 * MS}
    err = [f.wheel_speed_rad_s - eq.omega_ff_rad_s for f in r.feedback]
    assert statistics.pstdev(err) == pytest.approx(0.5, rel=0.15)
    assert all(f.steering_rad == eq.delta_ff_rad for f in r.feedback[1:])
    assert not r.world.motor_released


def test_truth_recorder_120_hz() -> None:
    r = simulate(2.0)
    ts = [s.t_ns for s in r.truth.samples]
    assert len(ts) == 240
    assert ts[0] == r.t0_ns + 8_333_333
    assert all(b - a == 8_333_333 for a, b in pairwise(ts))
    assert all(abs(math.hypot(s.x_m, s.y_m) - 1.0) < 0.05 for s in r.truth.samples)


def test_same_seed_same_samples_other_seed_other_samples() -> None:
    a = simulate(1.0, seed=7)
    b = simulate(1.0, seed=7)
    c = simulate(1.0, seed=8)
    assert a.poses == b.poses and a.imu_samples == b.imu_samples and a.feedback == b.feedback
    assert a.truth.samples == b.truth.samples
    assert a.poses != c.poses and a.imu_samples != c.imu_samples


def test_actuator_close_sends_neutral_and_history_is_bounded() -> None:
    async def main() -> tuple:
        clock = asyncio.get_running_loop().clock
        w = SimWorld(WorldParams(), clock)
        act = MockActuator(MockActuator.Params(history_len=10), DriverContext(clock=clock, world=w))
        with pytest.raises(DeviceLostError, match="not open"):
            await act.send(ActuatorCommand.neutral(0))
        await act.open()
        for k in range(30):
            await clock.sleep_until(w.t0_ns + (k + 1) * 10 * MS)
            await act.send(ActuatorCommand(clock.now_ns(), 0.1, 150.0))
        with pytest.raises(ValueError, match="wheel_speed_rad_s"):
            await act.send(ActuatorCommand(clock.now_ns(), 0.1, math.nan))
        await act.close()
        await act.close()  # idempotent
        return act, w

    act, _ = run(main(), VirtualClock())
    assert len(act.history) == 10
    assert act.last_command.is_safe and act.last_command.steering_rad == 0.0
    assert act.health().state.value == "closed"


def test_mocks_refuse_to_open_without_a_world() -> None:
    ctx = DriverContext(clock=VirtualClock())
    for cls in (MockPoseSource, MockImuSource, MockActuator):
        with pytest.raises(DeviceOpenError, match="world"):
            run(cls(cls.Params(), ctx).open(), VirtualClock())
    with pytest.raises(DeviceOpenError, match="world"):
        TruthRecorder(TruthRecorder.Params(), ctx)
