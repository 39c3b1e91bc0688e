"""Mapping the camera's frame timestamps onto the host monotonic clock.

librealsense stamps each frame in milliseconds; in its default ``global_time`` domain the camera's hardware clock is
already mapped onto a host clock, but not ours (it follows the host's system clock, which steps with NTP and starts
at the epoch), and in ``hardware_clock`` it is the camera's own counter. Either way the map is

    host_ns = device_ns + offset_ns,    offset_ns = min over a sliding window of (arrival_ns - device_ns)

The minimum over a window is the offset seen by the fastest recent frame: delivery delays only ever add to
``arrival - device``, so the minimum is the clock offset plus the *smallest* delivery delay, and it is not fooled by
frames that queued behind a slow consumer. That smallest delay cannot be told from timestamps alone: the driver
subtracts it as its configured ``latency_ms``. A window (not an all-time minimum) follows slow drift between the
clocks. A device time that goes back by more than ``reset_ns`` (or forward by more than that relative to arrival)
is a clock reset (camera restart): the window is cleared and the reset counted.
"""

from __future__ import annotations

import collections

from hal.units import NS_PER_MS


class DeviceClockMap:
    """Windowed-minimum offset between a device clock and the host clock. Pure: fed (device_ns, arrival_ns) pairs."""

    def __init__(self, window_ns: int = 2_000_000_000, reset_ns: int = 500_000_000) -> None:
        if window_ns <= 0 or reset_ns <= 0:
            raise ValueError(f"window_ns and reset_ns must be > 0, got {window_ns}, {reset_ns}")
        self.window_ns, self.reset_ns = window_ns, reset_ns
        self._window: collections.deque[tuple[int, int]] = collections.deque()  # (arrival_ns, raw), raw increasing
        self.last_device_ns: int | None = None
        self.resets = 0

    @property
    def offset_ns(self) -> int | None:
        return self._window[0][1] if self._window else None

    def is_backwards(self, device_ns: int) -> bool:
        """True for a device time at or before the last one, but within ``reset_ns`` of it (a duplicate or a
        reordered frame: the caller drops it). A bigger step back is a reset, handled by :meth:`update`."""
        last = self.last_device_ns
        return last is not None and last - self.reset_ns < device_ns <= last

    def update(self, device_ns: int, arrival_ns: int) -> int:
        """Feed one frame; return ``device_ns`` mapped to host ns (before any latency is subtracted)."""
        raw = arrival_ns - device_ns
        last = self.last_device_ns
        current = self.offset_ns
        if last is not None and (device_ns <= last - self.reset_ns
                                 or (current is not None and raw < current - self.reset_ns)):
            self._window.clear()
            self.resets += 1
        while self._window and self._window[-1][1] >= raw:
            self._window.pop()  # a later, smaller (or equal) raw offset makes older larger ones irrelevant
        self._window.append((arrival_ns, raw))
        while self._window[0][0] < arrival_ns - self.window_ns:
            self._window.popleft()
        self.last_device_ns = device_ns
        return device_ns + self._window[0][1]


def ms_to_ns(timestamp_ms: float) -> int:
    """librealsense's float milliseconds as integer ns (an epoch-based global_time keeps ~0.25 us resolution)."""
    return round(timestamp_ms * NS_PER_MS)
