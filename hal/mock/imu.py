"""Mock IMU: gyro yaw rate (200 Hz), AHRS heading (100 Hz) and accelerometer (100 Hz) of the simulated car, one
stream in time order.

Gyro: true yaw rate + bias + white noise; the bias is ``gyro_bias_rad_s`` plus an optional random walk
(``gyro_bias_walk_rad_s_per_min``: RMS change after one minute). Heading: true psi + ``heading_offset_rad`` (the
AHRS's own zero, e.g. magnetic north or where a game rotation vector started) + optional random-walk drift + white
noise, wrapped. Accelerometer: the true specific force in body axes
(:meth:`hal.sim.world.SimWorld.specific_force_at`) times (1 + ``accel_scale_error``) + a constant bias
(``accel_bias_m_s2``; a mounting tilt is one too) + white noise (``accel_noise_m_s2``: a drifting car's motor and
floor shake the sensor; the value is a guess, not a measurement). All carry ``t_ns`` = true time and arrive
``latency_ms`` later. Fault sources ``gyro``, ``heading`` and ``accel`` (each its own): the scheduler's delivery
faults (``hal.mock.delivery.SampleScheduler``) and ``outliers`` (gyro and heading only, with probability
``magnitude``: gyro a uniform value in +/-``gyro_outlier_rad_s``, heading a uniform angle).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import AsyncIterator
from dataclasses import dataclass

from hal.context import DriverContext
from hal.mock.delivery import Channel
from hal.mock.device import MockDevice
from hal.params import param
from hal.samples import AccelSample, GyroSample, HeadingSample, ImuSample
from hal.units import NS_PER_S, wrap_angle


@dataclass(frozen=True, slots=True)
class MockImuParams:
    gyro_rate_hz: float = param(200.0, gt=0.0, le=2000.0, doc="gyro sample rate")
    heading_rate_hz: float = param(100.0, gt=0.0, le=2000.0, doc="heading sample rate")
    latency_ms: float = param(5.0, ge=0.0, le=1000.0, doc="delivery delay after the time a sample is true")
    gyro_bias_rad_s: float = param(0.005, ge=-1.0, le=1.0, doc="constant gyro bias")
    gyro_bias_walk_rad_s_per_min: float = param(0.0, ge=0.0, le=1.0, doc="gyro bias random walk, RMS after 1 min")
    gyro_noise_rad_s: float = param(0.01, ge=0.0, le=1.0, doc="white gyro noise, sigma")
    heading_noise_rad: float = param(0.005, ge=0.0, le=1.0, doc="white heading noise, sigma")
    heading_offset_rad: float = param(0.0, ge=-math.pi, le=math.pi, doc="AHRS zero relative to ground X")
    heading_drift_rad_per_min: float = param(0.0, ge=0.0, le=1.0, doc="heading random-walk drift, RMS after 1 min")
    gyro_outlier_rad_s: float = param(10.0, ge=0.0, le=100.0, doc="range of a gyro outlier (fault 'outliers')")
    accel_rate_hz: float = param(100.0, ge=0.0, le=2000.0, doc="accelerometer sample rate (0: no accelerometer)")
    accel_noise_m_s2: float = param(0.3, ge=0.0, le=50.0, doc="white accelerometer noise per axis, sigma")
    accel_bias_m_s2: tuple[float, float] = param((0.0, 0.0), doc="constant accelerometer bias (forward, left)")
    accel_scale_error: float = param(0.0, ge=-0.5, le=0.5, doc="accelerometer scale error (both axes)")


class MockImuSource(MockDevice):
    """The IMU role (:class:`hal.roles.ImuSource`) on the simulated world."""

    Params = MockImuParams
    name = "mock_imu"
    DEGRADED_WHEN = (("gyro", "dropout"), ("heading", "dropout"))

    def __init__(self, params: MockImuParams, ctx: DriverContext) -> None:
        latency_ns = round(params.latency_ms * 1e6)
        channels = [
            Channel("gyro", max(1, round(NS_PER_S / params.gyro_rate_hz)), latency_ns, self._gyro, _nan_gyro),
            Channel("heading", max(1, round(NS_PER_S / params.heading_rate_hz)), latency_ns, self._heading,
                    _nan_heading),
        ]
        if params.accel_rate_hz > 0.0:
            channels.append(Channel("accel", max(1, round(NS_PER_S / params.accel_rate_hz)), latency_ns, self._accel,
                                    _nan_accel))
        super().__init__(params, ctx, channels, {"outliers": 0})
        self._accel_rng = ctx.rng("accel")
        self._gyro_rng = ctx.rng("gyro")
        self._heading_rng = ctx.rng("heading")
        self._outlier_rng = ctx.rng("imu.outliers")
        self._bias = params.gyro_bias_rad_s
        self._heading_drift = 0.0
        self._bias_t_ns = self._drift_t_ns = 0

    def _on_open(self, t0_ns: int) -> None:
        self._bias, self._heading_drift = self.params.gyro_bias_rad_s, 0.0
        self._bias_t_ns = self._drift_t_ns = t0_ns

    def samples(self) -> AsyncIterator[ImuSample]:
        return self._stream()

    def _outlier(self, source: str, t_ns: int) -> bool:
        f = self._active(source, "outliers", t_ns)
        if f is not None and self._outlier_rng.random() < f.magnitude:
            self.counters["outliers"] += 1
            return True
        return False

    def _gyro(self, t_ns: int, t_recv_ns: int) -> GyroSample:
        p = self.params
        dt_s = (t_ns - self._bias_t_ns) / NS_PER_S
        self._bias_t_ns = t_ns
        if dt_s > 0.0 and p.gyro_bias_walk_rad_s_per_min > 0.0:
            self._bias += p.gyro_bias_walk_rad_s_per_min * math.sqrt(dt_s / 60.0) * self._gyro_rng.normal()
        rate = self.ctx.world.state_at(t_ns).yaw_rate_rad_s + self._bias + p.gyro_noise_rad_s * self._gyro_rng.normal()
        if self._outlier("gyro", t_ns):
            rate = self._outlier_rng.uniform(-p.gyro_outlier_rad_s, p.gyro_outlier_rad_s)
        return GyroSample(t_ns=t_ns, t_recv_ns=t_recv_ns, yaw_rate_rad_s=rate)

    def _heading(self, t_ns: int, t_recv_ns: int) -> HeadingSample:
        p = self.params
        dt_s = (t_ns - self._drift_t_ns) / NS_PER_S
        self._drift_t_ns = t_ns
        if dt_s > 0.0 and p.heading_drift_rad_per_min > 0.0:
            self._heading_drift += p.heading_drift_rad_per_min * math.sqrt(dt_s / 60.0) * self._heading_rng.normal()
        psi = self.ctx.world.state_at(t_ns).psi_rad
        heading = wrap_angle(psi + p.heading_offset_rad + self._heading_drift
                             + p.heading_noise_rad * self._heading_rng.normal())
        if self._outlier("heading", t_ns):
            heading = wrap_angle(self._outlier_rng.uniform(-math.pi, math.pi))
        return HeadingSample(t_ns=t_ns, t_recv_ns=t_recv_ns, heading_rad=heading)


    def _accel(self, t_ns: int, t_recv_ns: int) -> AccelSample:
        p = self.params
        fwd, left = self.ctx.world.specific_force_at(t_ns)
        k = 1.0 + p.accel_scale_error
        n = self._accel_rng.normal(size=2) * p.accel_noise_m_s2
        return AccelSample(t_ns=t_ns, t_recv_ns=t_recv_ns, fwd_m_s2=k * fwd + p.accel_bias_m_s2[0] + float(n[0]),
                           left_m_s2=k * left + p.accel_bias_m_s2[1] + float(n[1]))


def _nan_accel(s: AccelSample) -> AccelSample:
    return dataclasses.replace(s, fwd_m_s2=math.nan, left_m_s2=math.nan)


def _nan_gyro(s: GyroSample) -> GyroSample:
    return dataclasses.replace(s, yaw_rate_rad_s=math.nan)


def _nan_heading(s: HeadingSample) -> HeadingSample:
    return dataclasses.replace(s, heading_rad=math.nan)
