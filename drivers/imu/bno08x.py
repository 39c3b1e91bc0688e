"""BNO08x (BNO080/085/086) in UART-RVC mode on a serial port: the ``bno08x-rvc`` IMU driver.

What it yields (:class:`hal.roles.ImuSource`), per valid frame (100 Hz):

- :class:`hal.samples.HeadingSample`: ``heading_rad = wrap(heading_offset_rad + yaw_sign x yaw)``. The project's
  heading psi is the body-forward direction counter-clockwise from ground X (east). The RVC yaw is relative to the
  sensor's start-up orientation (game rotation vector, no magnetometer), so ``heading_offset_rad`` is the car's psi
  when the sensor reads yaw 0, minus the angle of the sensor's X axis ("nose") from body forward if it is not
  mounted nose-forward. ``yaw_sign`` is +1 when the sensor's yaw grows as the car turns left (counter-clockwise seen
  from above), -1 otherwise; the default -1 follows the Adafruit statement that a positive RVC yaw turns the nose
  to the right. **Check on the car**: turn it left by hand; ``heading_rad`` must increase.
- :class:`hal.samples.GyroSample`: RVC mode has **no gyro output**; the yaw rate is differenced from successive yaws
  (:mod:`drivers.imu.yawrate`: wrapped, index-timed, low-passed with ``gyro_tau_s``) and stamped at the middle of
  the difference interval minus the filter lag. It is quantised and delayed compared with a real gyro; a separate
  rate gyro (the SH-2 protocol of the same chip over I2C/SPI/UART, or the D435i's gyro) is future work.
  ``emit_gyro = false`` turns it off.
- :class:`hal.samples.AccelSample`: the frame's acceleration, ``fwd = x``, ``left = yaw_sign x y`` (the sensor
  mounted flat with its X axis along the nose, right-handed: Z up gives yaw_sign +1 and Y to the left, Z down
  -1 and Y to the right). **Check on the car**: in a steady left turn ``left_m_s2`` is positive (towards the
  centre). ``emit_accel = false`` turns it off.

Time: a frame's ``t_ns`` is its arrival minus ``latency_ms`` (transmission of 19 bytes at 115200 baud is 1.65 ms,
plus the sensor's own delay), and frames that arrive in one read are spaced back by the frame period (a USB-serial
adapter delivers them in batches). Time stamps are forced strictly increasing per sample kind.

I/O through :mod:`drivers.serialport` (as ``vesc-serial``): pyserial opens the port; ``loop.add_reader`` reads it;
the loop never blocks.
``open()`` waits up to ``open_timeout_ms`` for one valid frame (DeviceOpenError naming what came instead).
A hang-up or read error, or silence for ``link_timeout_ms``, is a loss: health LOST and the stream raises
:class:`hal.errors.DeviceLostError` (no automatic reconnect). ``close()`` ends the stream cleanly; idempotent.
"""

from __future__ import annotations

import asyncio
import collections
import math
from collections.abc import AsyncIterator
from dataclasses import dataclass
from typing import Any

from drivers.imu.rvc import RvcFrame, RvcParser
from drivers.imu.yawrate import YawRateDifferencer
from drivers.serialport import close_port, describe_received, open_port, read_port
from hal.context import DriverContext
from hal.errors import DeviceLostError, DeviceOpenError
from hal.feed import LatestFeed
from hal.params import param
from hal.roles import Health, HealthState
from hal.samples import AccelSample, GyroSample, HeadingSample, ImuSample
from hal.units import NS_PER_S, wrap_angle

QUEUE_LEN = 256


@dataclass(frozen=True, slots=True)
class Bno08xRvcParams:
    port: str = param("/dev/imu", doc="serial device path (udev name) or a pyserial URL with a file descriptor")
    baud: int = param(115200, gt=0, doc="RVC mode always sends at 115200 baud")
    heading_offset_rad: float = param(0.0, ge=-math.pi, le=math.pi,
                                      doc="heading psi (CCW from ground X) when the sensor reads yaw 0")
    yaw_sign: int = param(-1, choices=(1, -1), doc="+1 if the sensor's yaw grows turning left (CCW), else -1")
    frame_rate_hz: float = param(100.0, gt=0.0, le=1000.0, doc="RVC frame rate (the sensor's is fixed at 100)")
    latency_ms: float = param(2.0, ge=0.0, le=100.0, doc="from when a frame is true to its last byte arriving")
    emit_gyro: bool = param(True, doc="also yield a yaw rate differenced from the yaw (RVC has no gyro output)")
    emit_accel: bool = param(True, doc="also yield the frame's acceleration (forward = x, left = yaw_sign x y)")
    gyro_tau_s: float = param(0.02, ge=0.0, le=1.0, doc="low-pass time constant on the differenced yaw rate")
    max_gap_frames: int = param(10, ge=1, le=128, doc="a longer frame gap restarts the yaw differencing")
    open_timeout_ms: float = param(500.0, gt=0.0, le=10000.0, doc="wait for the first valid frame on open")
    link_timeout_ms: float = param(200.0, gt=0.0, le=10000.0, doc="silence that means the sensor is lost")


class Bno08xRvcImuSource:
    """The ``bno08x-rvc`` ImuSource. See the module docstring for frames, signs and timing."""

    Params = Bno08xRvcParams
    name = "bno08x_rvc"

    def __init__(self, params: Bno08xRvcParams, ctx: DriverContext) -> None:
        self.params, self.ctx, self.clock = params, ctx, ctx.clock
        self._log = ctx.logger(self.name)
        self._state, self._detail = HealthState.CLOSED, "not open"
        self.counters: collections.Counter[str] = collections.Counter()
        self._parser = RvcParser()
        self._rate = YawRateDifferencer(1.0 / params.frame_rate_hz, params.gyro_tau_s, params.max_gap_frames)
        self._period_ns = round(NS_PER_S / params.frame_rate_hz)
        self._latency_ns = round(params.latency_ms * 1e6)
        self._ser: Any = None
        self._fd = -1
        self._loop: asyncio.AbstractEventLoop | None = None
        self._feed: LatestFeed[ImuSample] = LatestFeed(QUEUE_LEN)
        self._first: asyncio.Future[None] | None = None
        self._watchdog: asyncio.TimerHandle | None = None
        self._last_rx_ns = 0
        self._last_heading_ns = 0
        self._last_gyro_ns = 0
        self._rx_log = bytearray()

    @property
    def where(self) -> str:
        return f"BNO08x RVC on {self.params.port}"

    # ---- ImuSource ----
    async def open(self) -> None:
        if self._state is not HealthState.CLOSED:
            return
        p = self.params
        loop = self._loop = asyncio.get_running_loop()
        self._ser, fd = open_port(p.port, p.baud, self.where)
        self._fd = fd
        self._parser = RvcParser()
        self._rate.reset()
        self._rx_log.clear()
        self._feed.reset()
        self._first = loop.create_future()
        self._last_heading_ns = self._last_gyro_ns = 0
        self._state, self._detail = HealthState.OK, "waiting for the first frame"
        loop.add_reader(fd, self._on_readable)
        try:
            await asyncio.wait_for(asyncio.shield(self._first), p.open_timeout_ms / 1000.0)
        except asyncio.TimeoutError:
            got = describe_received(self._rx_log)
            self._teardown()
            self._state, self._detail = HealthState.CLOSED, "open failed"
            raise DeviceOpenError(
                f"{self.where}: no UART-RVC frame within {p.open_timeout_ms:g} ms ({got}); is the sensor powered, "
                "in RVC mode (PS0 high, PS1 low) and its TX wired to our RX at 115200 baud?") from None
        except DeviceLostError as exc:
            self._teardown()
            self._state, self._detail = HealthState.CLOSED, "open failed"
            raise DeviceOpenError(f"{self.where}: {exc}") from exc
        self._detail = "frames arriving"
        self._arm_watchdog()
        self._log.info("imu_open", where=self.where, yaw_sign=p.yaw_sign, heading_offset_rad=p.heading_offset_rad)

    async def close(self) -> None:
        if self._state is HealthState.CLOSED:
            return
        self._teardown()
        self._state, self._detail = HealthState.CLOSED, "closed"
        self._feed.end()
        self._log.info("imu_closed", where=self.where, **dict(self.counters))

    def health(self) -> Health:
        state, detail = self._state, self._detail
        if state is HealthState.OK and self._last_rx_ns:
            silent_ns = self.clock.now_ns() - self._last_rx_ns
            if silent_ns > self.params.link_timeout_ms * 1e6:
                state, detail = HealthState.LOST, f"no frame for {silent_ns / 1e6:.0f} ms"
            elif silent_ns > 5 * self._period_ns:
                state, detail = HealthState.DEGRADED, f"no frame for {silent_ns / 1e6:.0f} ms"
        return Health(state, detail, self._counter_snapshot())

    def samples(self) -> AsyncIterator[ImuSample]:
        if self._state is HealthState.CLOSED:
            raise DeviceLostError(f"{self.where}: not open (call open() first)")
        return self._feed.stream()

    # ---- internals ----
    def _counter_snapshot(self) -> dict[str, int]:
        c = dict(self.counters)
        c["dropped"] = self._feed.dropped
        c.update(frames=self._parser.frames, checksum_errors=self._parser.checksum_errors,
                 garbage_bytes=self._parser.garbage_bytes, missed_frames=self._rate.missed_frames)
        return c


    def _teardown(self) -> None:
        if self._watchdog is not None:
            self._watchdog.cancel()
            self._watchdog = None
        if self._loop is not None and self._fd >= 0:
            self._loop.remove_reader(self._fd)
        if self._ser is not None:
            close_port(self._ser)
        self._ser, self._fd = None, -1
        if self._first is not None and not self._first.done():
            self._first.cancel()

    def _lost(self, reason: str) -> None:
        if self._state is not HealthState.OK:
            return
        if self._first is not None and not self._first.done():
            self._first.set_exception(DeviceLostError(reason))
            return
        self._teardown()
        self._state, self._detail = HealthState.LOST, reason
        self.counters["lost"] += 1
        self._log.warning("imu_lost", where=self.where, reason=reason)
        self._feed.fail(DeviceLostError(f"{self.where}: {reason}"))

    def _arm_watchdog(self) -> None:
        if self._loop is not None:
            self._watchdog = self._loop.call_later(self.params.link_timeout_ms / 2000.0, self._check_silence)

    def _check_silence(self) -> None:
        silent_ns = self.clock.now_ns() - self._last_rx_ns
        if silent_ns > self.params.link_timeout_ms * 1e6:
            self._on_readable()  # a busy loop may not have run the reader yet
            silent_ns = self.clock.now_ns() - self._last_rx_ns
            if silent_ns > self.params.link_timeout_ms * 1e6:
                self._lost(f"no frame for {self.params.link_timeout_ms:g} ms")
                return
        self._arm_watchdog()

    def _on_readable(self) -> None:
        if self._fd < 0:
            return
        data = read_port(self._fd, self._lost)
        if not data:
            return
        if len(self._rx_log) < 64:
            self._rx_log.extend(data[:64])
        frames = self._parser.feed(data)
        if not frames:
            return
        now = self.clock.now_ns()
        self._last_rx_ns = now
        last = len(frames) - 1
        for j, frame in enumerate(frames):
            self._emit(frame, now - self._latency_ns - (last - j) * self._period_ns, now)
        if self._first is not None and not self._first.done():
            self._first.set_result(None)

    def _emit(self, frame: RvcFrame, t_ns: int, t_recv_ns: int) -> None:
        p = self.params
        yaw_rad = p.yaw_sign * math.radians(frame.yaw_deg)
        t_ns = max(t_ns, self._last_heading_ns + 1)
        self._last_heading_ns = t_ns
        self._feed.put(HeadingSample(t_ns=t_ns, t_recv_ns=t_recv_ns,
                                     heading_rad=wrap_angle(p.heading_offset_rad + yaw_rad)))
        if p.emit_accel:
            self._feed.put(AccelSample(t_ns=t_ns, t_recv_ns=t_recv_ns, fwd_m_s2=frame.accel_x_m_s2,
                                       left_m_s2=p.yaw_sign * frame.accel_y_m_s2))
        if not p.emit_gyro:
            return
        rate = self._rate.update(frame.index, yaw_rad)
        if rate is None:
            return
        t_gyro = max(t_ns - rate.lag_ns, self._last_gyro_ns + 1)
        self._last_gyro_ns = t_gyro
        self._feed.put(GyroSample(t_ns=t_gyro, t_recv_ns=t_recv_ns, yaw_rate_rad_s=rate.rate_rad_s))
