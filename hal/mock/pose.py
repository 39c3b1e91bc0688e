"""Mock ZED pose source, and the sample scheduler every non-camera mock uses.

:class:`SampleScheduler` turns periodic "channels" into one async stream in delivery order: each channel samples the
world at absolute deadlines ``t0 + k * period`` (``clock.sleep_until``, never relative sleeps), stamps the sample
with that true time and delivers it at ``t + latency``; several samples can be in flight (latency > period). It
applies the delivery faults of ``hal.sim.faults`` for the channel's source: ``dropout``, ``burst`` (held until the
window ends; for good = never delivered), ``reorder`` (swapped pairs), ``extra_latency``, ``nonfinite``, ``stuck``
(last value, fresh time stamps). Value faults (``jump``, ``tracking_loss``, ``outliers``) belong to each sensor's
``produce``. In real time a channel that fell behind by a whole period skips the missed samples (counted), never
bursts.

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
import heapq
import math
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from typing import Any

from hal.clock import Clock
from hal.context import DriverContext
from hal.errors import DeviceLostError, DeviceOpenError
from hal.params import param
from hal.roles import Health, HealthState
from hal.samples import PoseSample
from hal.sim.vehicle import wrap_angle

NS_PER_S = 1_000_000_000


@dataclass(slots=True, eq=False)
class Channel:
    """One periodic sample source inside a :class:`SampleScheduler`.

    ``produce(t_ns, t_recv_ns)`` builds the sample true at ``t_ns`` (value faults applied); ``corrupt(sample)``
    returns its non-finite version. ``drop_kinds``: fault kinds that suppress a sample (``dropout``; the actuator
    adds ``link_loss``).
    """

    source: str
    period_ns: int
    latency_ns: int
    produce: Callable[[int, int], Any]
    corrupt: Callable[[Any], Any]
    drop_kinds: tuple[str, ...] = ("dropout",)
    next_ns: int = 0
    last: Any = None
    held: tuple[int, Any] | None = None


class SampleScheduler:
    """Periodic channels -> one stream in delivery order, with the delivery faults. See the module docstring."""

    def __init__(self, clock: Clock, faults: Any, channels: list[Channel], counters: dict[str, int]) -> None:
        self.clock, self.faults, self.channels, self.counters = clock, faults, channels, counters
        for key in ("samples", "dropped", "missed", "reordered", "delayed"):
            counters.setdefault(key, 0)
        self._heap: list[tuple[int, int, Any]] = []
        self._seq = 0
        self.closed = False
        # Sources with any fault scheduled: the others skip the per-sample look-ups.
        specs = () if faults is None else getattr(faults, "faults", ())
        self._fault_sources = {ch.source for ch in channels if any(f.source in (ch.source, "*") for f in specs)}

    def start(self, t0_ns: int) -> None:
        """First sample of every channel one period after ``t0_ns``."""
        for ch in self.channels:
            ch.next_ns = t0_ns + ch.period_ns
            ch.last = ch.held = None
        self._heap.clear()

    def _push(self, deliver_ns: int, sample: Any) -> None:
        self._seq += 1
        heapq.heappush(self._heap, (deliver_ns, self._seq, sample))

    def _active(self, source: str, kind: str, t_ns: int) -> Any:
        if source not in self._fault_sources:
            return None
        return self.faults.active(source, kind, t_ns)

    def _sample(self, ch: Channel, t_ns: int) -> None:
        src = ch.source
        if any(self._active(src, kind, t_ns) for kind in ch.drop_kinds):
            self.counters["dropped"] += 1
            return
        deliver = t_ns + ch.latency_ns
        extra = self._active(src, "extra_latency", t_ns)
        if extra is not None:
            deliver += max(0, round(extra.magnitude * NS_PER_S))
        if ch.last is not None and self._active(src, "stuck", t_ns):
            sample = dataclasses.replace(ch.last, t_ns=t_ns, t_recv_ns=deliver)
        else:
            sample = ch.produce(t_ns, deliver)
            if self._active(src, "nonfinite", t_ns):
                sample = ch.corrupt(sample)
            ch.last = sample
        burst = self._active(src, "burst", t_ns)
        if burst is not None:
            end = self.faults.window_end_ns(burst)
            if end is None:  # held back for good: never delivered
                self.counters["dropped"] += 1
                return
            deliver = max(deliver, end)
            self.counters["delayed"] += 1
        if self._active(src, "reorder", t_ns):
            if ch.held is None:
                ch.held = (deliver, sample)
                return
            held_deliver, held = ch.held
            ch.held = None
            # The later sample first, the held (older) one right after it.
            self._push(max(deliver, held_deliver), sample)
            self._push(max(deliver, held_deliver), held)
            self.counters["reordered"] += 1
            return
        if ch.held is not None:
            self._push(*ch.held)
            ch.held = None
        self._push(deliver, sample)

    async def stream(self) -> AsyncIterator[Any]:
        """Samples in delivery order, each yielded at its delivery time. Raises DeviceLostError once closed."""
        clock = self.clock
        while not self.closed:
            ch = min(self.channels, key=lambda c: c.next_ns)
            t_ns = ch.next_ns
            if self._heap and self._heap[0][0] <= t_ns:
                deliver, _, sample = heapq.heappop(self._heap)
                if deliver > clock.now_ns():  # not awaiting a past deadline saves a loop turn per sample
                    await clock.sleep_until(deliver)
                if self.closed:
                    break
                # Stamp the arrival: the scheduled time in virtual time (the loop's jumps can overshoot a deadline
                # by a nanosecond of rounding), the real time otherwise. Held (burst, reorder) samples differ from
                # the time stamped when they were made.
                recv = deliver if clock.virtual else clock.now_ns()
                if recv != sample.t_recv_ns:
                    sample = dataclasses.replace(sample, t_recv_ns=recv)
                self.counters["samples"] += 1
                yield sample
                continue
            if t_ns > clock.now_ns():
                await clock.sleep_until(t_ns)
            if self.closed:
                break
            late = clock.now_ns() - t_ns
            if late >= ch.period_ns:  # real time only: skip what was missed, never burst
                skipped = late // ch.period_ns
                self.counters["missed"] += skipped
                t_ns += skipped * ch.period_ns
            ch.next_ns = t_ns + ch.period_ns
            # Real time: sample the world at the time it really is (other tasks may already have moved it past the
            # deadline, and it never goes backwards); virtual time: exactly at the deadline.
            self._sample(ch, t_ns if clock.virtual else max(t_ns, clock.now_ns()))
        raise DeviceLostError("mock device closed")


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


class MockPoseSource:
    """The ZED pose role (:class:`hal.roles.PoseSource`) on the simulated world. Fault source ``zed``.

    Faults: the scheduler's delivery faults, plus ``jump`` (ZED X offset of ``magnitude`` m while active),
    ``tracking_loss`` (``tracking_ok`` False, the pose frozen at the last tracked one, as the SDK does while
    SEARCHING) and ``outliers`` (with probability ``magnitude`` a sample jumps ``outlier_jump_m`` in a random
    direction).
    """

    Params = MockPoseParams
    name = "mock_zed"

    def __init__(self, params: MockPoseParams, ctx: DriverContext) -> None:
        self.params, self.ctx = params, ctx
        self._noise = ctx.rng("zed")
        self._drift_rng = ctx.rng("zed.drift")
        self._outlier_rng = ctx.rng("zed.outliers")
        self.counters: dict[str, int] = {"outliers": 0, "tracking_lost": 0}
        period_ns = max(1, round(NS_PER_S / params.rate_hz))
        self._channel = Channel("zed", period_ns, round(params.latency_ms * 1e6), self._produce, _nan_pose)
        self._sched = SampleScheduler(ctx.clock, ctx.faults, [self._channel], self.counters)
        self._state = HealthState.CLOSED
        self._origin = (0.0, 0.0, 0.0)
        self._drift = [0.0, 0.0, 0.0]
        self._drift_t_ns = 0
        self._last_good: PoseSample | None = None

    def _camera(self, t_ns: int) -> tuple[float, float, float]:
        s = self.ctx.world.state_at(t_ns)
        c, sn = math.cos(s.psi_rad), math.sin(s.psi_rad)
        r, f = self.params.lever_right_m, self.params.lever_fwd_m
        return (s.x_m + f * c + r * sn, s.y_m + f * sn - r * c, s.psi_rad)

    async def open(self) -> None:
        if self._state not in (HealthState.CLOSED,):
            return
        if self.ctx.world is None:
            raise DeviceOpenError(f"{self.name}: a mock needs the simulated world (DriverContext.world is None)")
        t0 = self.ctx.clock.now_ns()
        self._origin = self._camera(t0)
        self._drift = [0.0, 0.0, 0.0]
        self._drift_t_ns = t0
        self._last_good = None
        self._sched.closed = False
        self._sched.start(t0)
        self._state = HealthState.OK

    async def close(self) -> None:
        self._sched.closed = True
        self._state = HealthState.CLOSED

    def health(self) -> Health:
        state = self._state
        faults = self.ctx.faults
        if state is HealthState.OK and faults is not None:
            now = self.ctx.clock.now_ns()
            if faults.active("zed", "tracking_loss", now) or faults.active("zed", "dropout", now):
                state = HealthState.DEGRADED
        return Health(state=state, counters=dict(self.counters))

    def poses(self) -> AsyncIterator[PoseSample]:
        if self._state is HealthState.CLOSED:
            raise DeviceLostError(f"{self.name}: not open (call open() first)")
        return self._sched.stream()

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
