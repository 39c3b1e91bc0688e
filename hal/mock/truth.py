"""Records the simulated world's ground truth beside the estimates (like a motion-capture system would).

:class:`TruthRecorder` samples :meth:`hal.sim.world.SimWorld.truth_at` at ``rate_hz`` (120 Hz: a typical motion
capture rate) on absolute deadlines ``t0 + k * period``; the runtime runs :meth:`TruthRecorder.run` as one of its
tasks. Samples go to :attr:`TruthRecorder.samples` (a list, oldest dropped beyond ``max_samples``) and to an optional
``sink`` callable (e.g. the flight recorder's tap), which must not block.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from hal.context import DriverContext
from hal.errors import DeviceOpenError
from hal.params import param
from hal.samples import TruthSample
from hal.units import NS_PER_S


@dataclass(frozen=True, slots=True)
class TruthRecorderParams:
    rate_hz: float = param(120.0, gt=0.0, le=2000.0, doc="truth sampling rate")
    max_samples: int = param(120 * 3600, ge=1, le=100_000_000, doc="samples kept in memory (oldest dropped)")


class TruthRecorder:
    """Samples the world's truth periodically. ``run(until_ns)`` returns at ``until_ns`` (None: until cancelled)."""

    Params = TruthRecorderParams

    def __init__(self, params: TruthRecorderParams, ctx: DriverContext,
                 sink: Callable[[TruthSample], None] | None = None) -> None:
        if ctx.world is None:
            raise DeviceOpenError("truth recorder: needs the simulated world (DriverContext.world is None)")
        self.params, self.ctx, self.sink = params, ctx, sink
        self.samples: list[TruthSample] = []
        self.dropped = 0
        self.missed = 0

    async def run(self, until_ns: int | None = None) -> None:
        clock, world = self.ctx.clock, self.ctx.world
        period = max(1, round(NS_PER_S / self.params.rate_hz))
        t0 = clock.now_ns()
        k = 1
        limit = self.params.max_samples
        while True:
            t = t0 + k * period
            if until_ns is not None and t > until_ns:
                return
            await clock.sleep_until(t)
            late = clock.now_ns() - t
            if late >= period:  # real time only: skip, never burst
                self.missed += late // period
                k += late // period
                t = t0 + k * period
            k += 1
            sample = world.truth_at(t if clock.virtual else max(t, clock.now_ns()))
            self.samples.append(sample)
            if len(self.samples) > limit:
                cut = max(1, limit // 10)  # amortised: drop a tenth at a time
                del self.samples[:cut]
                self.dropped += cut
            if self.sink is not None:
                self.sink(sample)
