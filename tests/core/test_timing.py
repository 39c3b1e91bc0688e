"""The control ticker under stalls of every length, on the virtual clock: on the grid, skipped ticks counted, never
a burst; the histogram's summary figures."""

from __future__ import annotations

import itertools
import random

import pytest

from driftd.timing import Histogram, Ticker
from hal.clock import VirtualClock, run

PERIOD = 10_000_000


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_random_stalls_keep_the_grid_count_every_lost_slot_and_never_burst(seed):
    rng = random.Random(seed)
    clock = VirtualClock(start_ns=0)
    ticks = []

    async def main() -> Ticker:
        t = Ticker(clock, PERIOD, t0_ns=0)
        for _ in range(400):
            tick = await t.next()
            ticks.append(tick)
            if rng.random() < 0.2:  # the tick's work (or anything else on the loop) holds it 0-95 ms
                clock.advance(rng.randrange(0, 95_000_000))
        return t

    t = run(main(), clock)
    ks = [tk.k for tk in ticks]
    assert all(tk.deadline_ns == tk.k * PERIOD for tk in ticks)  # always on the grid
    assert all(b > a for a, b in itertools.pairwise(ks))  # one tick per slot at most: no catch-up burst
    # Every slot up to the last one was either served or counted as missed, once.
    assert t.ticks + t.missed == ks[-1] + 1
    assert sum(tk.missed_before for tk in ticks) == t.missed
    # A served tick is less than a period late (a later wake-up would have skipped to the next slot).
    assert all(0 <= tk.woke_ns - tk.deadline_ns < PERIOD for tk in ticks)
    assert t.lateness.n == t.ticks and t.lateness.max_seen_ns < PERIOD
    assert t.missed > 0


def test_a_stall_shorter_than_a_period_only_makes_the_next_tick_late():
    clock = VirtualClock(start_ns=0)

    async def main() -> list:
        t = Ticker(clock, PERIOD, t0_ns=0)
        out = [await t.next()]
        clock.advance(PERIOD + 4_000_000)  # 14 ms: slot 1 is 4 ms late, not lost
        out.append(await t.next())
        out.append(await t.next())
        return out

    _, b, c = run(main(), clock)
    assert (b.k, b.missed_before, b.woke_ns - b.deadline_ns) == (1, 0, 4_000_000)
    assert (c.k, c.missed_before, c.woke_ns - c.deadline_ns) == (2, 0, 0)


def test_histogram_summary_and_mean():
    h = Histogram(bin_ns=10_000, max_ns=1_000_000_000)
    assert h.summary_ms() == {"p50_ms": None, "p99_ms": None, "max_ms": None, "n": 0} and h.mean_ns() is None
    for v in (80_000_000,) * 99 + (95_000_000,):
        h.add(v)
    s = h.summary_ms()
    assert s["p50_ms"] == pytest.approx(80.01) and s["p99_ms"] == pytest.approx(80.01) and s["max_ms"] == 95.0
    assert h.mean_ns() == pytest.approx(80_150_000)
    h.add(-5)  # a negative duration (clock misuse) counts as 0, never wraps around
    assert h.percentile_ns(0.5) == 10_000


def test_next_deadline_is_the_grid_slot_the_next_tick_is_due_at():
    clock = VirtualClock(start_ns=0)
    seen = []

    async def main() -> None:
        t = Ticker(clock, PERIOD, t0_ns=0)
        for stall_ns in (0, 25_000_000, 0):
            due = t.next_deadline_ns()
            tick = await t.next()
            seen.append((due, tick.deadline_ns, tick.missed_before))
            clock.advance(stall_ns)

    run(main(), clock)
    # the 25 ms stall after the 10 ms tick ends at 35 ms: the slot announced (20 ms) is a whole period gone, so the
    # tick runs on the 30 ms slot and counts one missed
    assert seen == [(0, 0, 0), (10_000_000, 10_000_000, 0), (20_000_000, 30_000_000, 1)]
