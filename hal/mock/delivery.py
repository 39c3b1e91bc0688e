"""The delivery machinery every non-camera mock (and the camera mock's scheduling) shares.

:class:`SampleScheduler` turns periodic "channels" into one async stream in delivery order: each channel samples the
world at absolute deadlines ``t0 + k * period`` (``clock.sleep_until``, never relative sleeps), stamps the sample
with that true time and delivers it at ``t + latency``; several samples can be in flight (latency > period). It
applies the delivery faults of ``hal.sim.faults`` for the channel's source: ``dropout``, ``burst`` (held until the
window ends; for good = never delivered), ``reorder`` (swapped pairs), ``extra_latency``, ``nonfinite``, ``stuck``
(last value, fresh time stamps). Value faults (``jump``, ``tracking_loss``, ``outliers``) belong to each sensor's
``produce``. In real time a channel that fell behind by a whole period skips the missed samples (counted), never
bursts.
"""

from __future__ import annotations

import dataclasses
import heapq
import operator
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from typing import Any

from hal.clock import Clock
from hal.errors import DeviceLostError
from hal.units import NS_PER_S

_next_ns = operator.attrgetter("next_ns")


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
        if src not in self._fault_sources:  # no fault can touch it: the ~1,100 samples per simulated second
            deliver = t_ns + ch.latency_ns
            ch.last = sample = ch.produce(t_ns, deliver)
            self._seq += 1
            heapq.heappush(self._heap, (deliver, self._seq, sample))
            return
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
        channels = self.channels
        while not self.closed:
            ch = channels[0] if len(channels) == 1 else min(channels, key=_next_ns)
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
