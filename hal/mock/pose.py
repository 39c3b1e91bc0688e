"""Mock ZED pose source; its delivery (deadlines, latency, delivery faults) is :mod:`hal.mock.delivery`.

:class:`MockPoseSource` is the ZED 2's positional tracking (see :class:`hal.samples.PoseSample`): the pose of a
camera mounted at ``(lever_right_m, lever_fwd_m)`` in body axes, in the ZED's own world frame (origin where the
camera was at ``open()``, X its right and Y its forward axis then, yaw 0 then), with white noise, a drifting frame
and latency.

Drift model: the reported pose is the true camera pose seen through a slowly moving frame,
``p = Rot(e) p_true + b``, ``yaw = yaw_true + e``, where ``b`` (m) and ``e`` (rad) are random walks plus optional
constant rates. ``drift_m_per_min`` is the RMS of each axis of ``b`` after one minute (it grows with sqrt(t));
``yaw_drift_rad_per_min`` likewise for ``e``. The defaults (5 cm and 1 degree per minute) are what the estimator is
tested against; set them to 0 for an ideal ZED.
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
from hal.samples import PoseSample
from hal.units import NS_PER_S, wrap_angle


@dataclass(frozen=True, slots=True)
class MockPoseParams:
    rate_hz: float = param(100.0, gt=0.0, le=1000.0, doc="pose rate")
    latency_ms: float = param(20.0, ge=0.0, le=1000.0, doc="delivery delay after the time the pose is true")
    lever_right_m: float = param(0.0, ge=-1.0, le=1.0, doc="camera position from the CG, body right")
    lever_fwd_m: float = param(-0.10, ge=-1.0, le=1.0, doc="camera position from the CG, body forward")
    noise_m: float = param(0.01, ge=0.0, le=1.0, doc="white position noise, sigma per axis (x, y, z)")
    yaw_noise_rad: float = param(0.002, ge=0.0, le=1.0, doc="white yaw noise, sigma")
    drift_m_per_min: float = param(0.05, ge=0.0, le=10.0, doc="frame drift random walk: RMS per axis after 1 min")
    yaw_drift_rad_per_min: float = param(0.01745, ge=0.0, le=1.0, doc="yaw drift random walk: RMS after 1 min")
    drift_rate_x_m_per_min: float = param(0.0, ge=-10.0, le=10.0, doc="constant frame drift, ZED X")
    drift_rate_y_m_per_min: float = param(0.0, ge=-10.0, le=10.0, doc="constant frame drift, ZED Y")
    yaw_drift_rate_rad_per_min: float = param(0.0, ge=-1.0, le=1.0, doc="constant yaw drift")
    reported_var_xy_m2: float = param(1e-4, gt=0.0, le=1.0, doc="the variance the ZED claims (stays small)")
    outlier_jump_m: float = param(0.5, ge=0.0, le=10.0, doc="size of an outlier (fault 'outliers')")


class MockPoseSource(MockDevice):
    """The ZED pose role (:class:`hal.roles.PoseSource`) on the simulated world. Fault source ``zed``.

    Faults: the scheduler's delivery faults, plus ``jump`` (ZED X offset of ``magnitude`` m while active),
    ``tracking_loss`` (``tracking_ok`` False, the pose frozen at the last tracked one, as the SDK does while
    SEARCHING) and ``outliers`` (with probability ``magnitude`` a sample jumps ``outlier_jump_m`` in a random
    direction).
    """

    Params = MockPoseParams
    name = "mock_zed"
    DEGRADED_WHEN = (("zed", "tracking_loss"), ("zed", "dropout"))

    def __init__(self, params: MockPoseParams, ctx: DriverContext) -> None:
        period_ns = max(1, round(NS_PER_S / params.rate_hz))
        channel = Channel("zed", period_ns, round(params.latency_ms * 1e6), self._produce, _nan_pose)
        super().__init__(params, ctx, [channel], {"outliers": 0, "tracking_lost": 0})
        self._noise = ctx.rng("zed")
        self._drift_rng = ctx.rng("zed.drift")
        self._outlier_rng = ctx.rng("zed.outliers")
        self._origin = (0.0, 0.0, 0.0)
        self._drift = [0.0, 0.0, 0.0]
        self._drift_t_ns = 0
        self._last_good: PoseSample | None = None

    def _camera(self, t_ns: int) -> tuple[float, float, float]:
        s = self.ctx.world.state_at(t_ns)
        c, sn = math.cos(s.psi_rad), math.sin(s.psi_rad)
        r, f = self.params.lever_right_m, self.params.lever_fwd_m
        return (s.x_m + f * c + r * sn, s.y_m + f * sn - r * c, s.psi_rad)

    def _on_open(self, t0_ns: int) -> None:
        self._origin = self._camera(t0_ns)
        self._drift = [0.0, 0.0, 0.0]
        self._drift_t_ns = t0_ns
        self._last_good = None

    def poses(self) -> AsyncIterator[PoseSample]:
        return self._stream()

    def _produce(self, t_ns: int, t_recv_ns: int) -> PoseSample:
        p = self.params
        faults = self.ctx.faults
        # Frame drift: random walk over the time since the last sample (rates per minute -> per second).
        dt_s = (t_ns - self._drift_t_ns) / NS_PER_S
        self._drift_t_ns = t_ns
        if dt_s > 0.0:
            walk = math.sqrt(dt_s / 60.0)
            d = self._drift
            d[0] += p.drift_rate_x_m_per_min * dt_s / 60.0 + p.drift_m_per_min * walk * self._drift_rng.normal()
            d[1] += p.drift_rate_y_m_per_min * dt_s / 60.0 + p.drift_m_per_min * walk * self._drift_rng.normal()
            d[2] += p.yaw_drift_rate_rad_per_min * dt_s / 60.0 \
                + p.yaw_drift_rad_per_min * walk * self._drift_rng.normal()
        if faults is not None and faults.active("zed", "tracking_loss", t_ns):
            self.counters["tracking_lost"] += 1
            last = self._last_good
            x, y, z, yaw = (last.x_m, last.y_m, last.z_m, last.yaw_rad) if last else (0.0, 0.0, 0.0, 0.0)
            return PoseSample(t_ns=t_ns, t_recv_ns=t_recv_ns, x_m=x, y_m=y, z_m=z, yaw_rad=yaw, tracking_ok=False,
                              var_xy_m2=p.reported_var_xy_m2)
        cx, cy, psi = self._camera(t_ns)
        ox, oy, psi0 = self._origin
        dx, dy = cx - ox, cy - oy
        c0, s0 = math.cos(psi0), math.sin(psi0)
        xz, yz = dx * s0 - dy * c0, dx * c0 + dy * s0  # onto the start's (right, forward) axes
        bx, by, e = self._drift
        ce, se = math.cos(e), math.sin(e)
        n = self._noise
        x = ce * xz - se * yz + bx + p.noise_m * n.normal()
        y = se * xz + ce * yz + by + p.noise_m * n.normal()
        z = p.noise_m * n.normal()
        yaw = wrap_angle(psi - psi0 + e + p.yaw_noise_rad * n.normal())
        if faults is not None:
            jump = faults.active("zed", "jump", t_ns)
            if jump is not None:
                x += jump.magnitude
            out = faults.active("zed", "outliers", t_ns)
            if out is not None and self._outlier_rng.random() < out.magnitude:
                a = self._outlier_rng.uniform(-math.pi, math.pi)
                x += p.outlier_jump_m * math.cos(a)
                y += p.outlier_jump_m * math.sin(a)
                self.counters["outliers"] += 1
        sample = PoseSample(t_ns=t_ns, t_recv_ns=t_recv_ns, x_m=x, y_m=y, z_m=z, yaw_rad=yaw, tracking_ok=True,
                            var_xy_m2=p.reported_var_xy_m2)
        self._last_good = sample
        return sample


def _nan_pose(s: PoseSample) -> PoseSample:
    nan = math.nan
    return dataclasses.replace(s, x_m=nan, y_m=nan, z_m=nan, yaw_rad=nan)
