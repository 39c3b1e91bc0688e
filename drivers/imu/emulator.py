"""A BNO08x in UART-RVC mode on a pty: frames of a scripted yaw at 100 Hz, plus injected garbage and unplugging.

``PtyRvcEmulator(yaw_deg_at)`` creates a pty whose slave (:attr:`path`) a driver opens; :meth:`run` (a coroutine, on
the given clock at absolute deadlines) writes one frame per period with ``yaw_deg_at(t_s)`` (seconds since start;
wrapped to (-180, 180]) and an index that counts up and wraps at 256. :meth:`write_raw` puts any bytes on the line
(garbage, corrupted frames, a batch of frames at once); :meth:`unplug` closes the pty as a USB unplug does. Frames
nobody reads are dropped and counted (a real sensor does not wait either).
"""

from __future__ import annotations

import contextlib
import math
import os
import tty
from collections.abc import Callable

from drivers.imu.rvc import encode_frame
from hal.clock import Clock, MonotonicClock
from hal.units import NS_PER_S


def wrap_deg(a: float) -> float:
    w = math.remainder(a, 360.0)
    return 180.0 if w == -180.0 else w


class PtyRvcEmulator:
    def __init__(self, yaw_deg_at: Callable[[float], float] = lambda t: 0.0, *, rate_hz: float = 100.0,
                 clock: Clock | None = None,
                 accel_m_s2: tuple[float, float, float] = (0.0, 0.0, 9.80665)) -> None:
        self.yaw_deg_at = yaw_deg_at
        self.accel_m_s2 = accel_m_s2  # the sensor's acceleration (x, y, z) in every frame
        self.rate_hz = rate_hz
        self.clock = clock or MonotonicClock()
        self.index = 0
        self.frames_sent = 0
        self.dropped = 0
        self._master = self._slave = -1
        self.path = ""

    def start(self) -> str:
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        self.path = os.ttyname(self._slave)
        return self.path

    def frame(self, t_s: float) -> bytes:
        """The next frame (advances the index)."""
        data = encode_frame(self.index, wrap_deg(self.yaw_deg_at(t_s)), accel_m_s2=self.accel_m_s2)
        self.index = (self.index + 1) % 256
        return data

    def write_raw(self, data: bytes) -> None:
        if self._master < 0:
            return
        try:
            os.write(self._master, data)
        except BlockingIOError:
            self.dropped += 1

    async def run(self, duration_s: float | None = None) -> None:
        """Write a frame every period until unplugged (or for ``duration_s``)."""
        period_ns = round(NS_PER_S / self.rate_hz)
        t0 = self.clock.now_ns()
        k = 0
        while self._master >= 0 and (duration_s is None or k * period_ns < duration_s * NS_PER_S):
            k += 1
            await self.clock.sleep_until(t0 + k * period_ns)
            self.write_raw(self.frame(k * period_ns / NS_PER_S))
            self.frames_sent += 1

    def unplug(self) -> None:
        for fd in (self._master, self._slave):
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = -1

    close = unplug
