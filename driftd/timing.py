"""Loop timing: the absolute-deadline ticker and constant-memory latency histograms.

The ticker wakes at ``t0 + k * period`` (never "sleep the rest of the period", which drifts and bursts). When a
wake-up comes so late that one or more deadlines have already passed, those ticks are skipped and counted as
missed, and the ticker resumes on the grid: no burst of catch-up ticks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hal.clock import Clock


class Histogram:
    """Counts of durations in fixed bins (``bin_ns`` wide up to ``max_ns``; beyond goes into the last bin).

    Constant memory however long the run; percentiles are exact to one bin. Values are ns.
    """

    def __init__(self, bin_ns: int = 1_000, max_ns: int = 50_000_000) -> None:
        self.bin_ns = bin_ns
        self._counts = np.zeros(max_ns // bin_ns + 1, dtype=np.int64)
        self.n = 0
        self.max_seen_ns = 0
        self._sum_ns = 0

    def add(self, value_ns: int) -> None:
        v = max(int(value_ns), 0)
        i = min(v // self.bin_ns, len(self._counts) - 1)
        self._counts[i] += 1
        self.n += 1
        self._sum_ns += v
        if v > self.max_seen_ns:
            self.max_seen_ns = v

    def percentile_ns(self, q: float) -> float | None:
        """Upper edge of the bin holding the q-th percentile (0 < q <= 100), None when empty."""
        if self.n == 0:
            return None
        rank = max(1, int(np.ceil(q / 100.0 * self.n)))
        i = int(np.searchsorted(np.cumsum(self._counts), rank))
        return float(min((i + 1) * self.bin_ns, max(self.max_seen_ns, self.bin_ns)))

    def mean_ns(self) -> float | None:
        return self._sum_ns / self.n if self.n else None

    def summary_ms(self) -> dict[str, float | None]:
        def ms(v: float | None) -> float | None:
            return None if v is None else round(v / 1e6, 4)

        return {"p50_ms": ms(self.percentile_ns(50)), "p99_ms": ms(self.percentile_ns(99)),
                "max_ms": ms(float(self.max_seen_ns) if self.n else None), "n": self.n}


@dataclass(frozen=True, slots=True)
class Tick:
    """One wake-up: ``k`` its index on the grid, ``deadline_ns`` when it was due, ``woke_ns`` when it ran."""

    k: int
    deadline_ns: int
    woke_ns: int
    missed_before: int


class Ticker:
    """Absolute-deadline ticker on ``clock``; ``await next()`` returns the next :class:`Tick`."""

    def __init__(self, clock: Clock, period_ns: int, t0_ns: int | None = None) -> None:
        if period_ns <= 0:
            raise ValueError(f"period_ns must be > 0, got {period_ns}")
        self.clock = clock
        self.period_ns = period_ns
        self.t0_ns = clock.now_ns() if t0_ns is None else t0_ns
        self._k = 0
        self.ticks = 0
        self.missed = 0
        self.first_woke_ns: int | None = None
        self.last_woke_ns: int | None = None
        self.lateness = Histogram()

    def next_deadline_ns(self) -> int:
        """When the next tick is due (on the grid; a late wake-up may skip it)."""
        return self.t0_ns + self._k * self.period_ns

    async def next(self) -> Tick:
        deadline = self.next_deadline_ns()
        await self.clock.sleep_until(deadline, precise=True)
        woke = self.clock.now_ns()
        # A wake-up later than a whole period past its deadline means ticks were lost: skip them, count them.
        behind = (woke - deadline) // self.period_ns
        missed = 0
        if behind >= 1:
            missed = int(behind)
            self._k += missed
            deadline = self.t0_ns + self._k * self.period_ns
            self.missed += missed
        self.lateness.add(woke - deadline)
        tick = Tick(k=self._k, deadline_ns=deadline, woke_ns=woke, missed_before=missed)
        self._k += 1
        self.ticks += 1
        if self.first_woke_ns is None:
            self.first_woke_ns = woke
        self.last_woke_ns = woke
        return tick

    def rate_hz(self) -> float | None:
        """Ticks per second between the first and the last wake-up."""
        if self.ticks < 2 or self.first_woke_ns is None or self.last_woke_ns is None:
            return None
        span = self.last_woke_ns - self.first_woke_ns
        return (self.ticks - 1) / (span / 1e9) if span > 0 else None
