"""The virtual clock: time jumps to the next timer, deterministically; the ticker skips missed deadlines."""

from __future__ import annotations

import asyncio

import pytest

from driftd.timing import Histogram, Ticker
from hal.clock import MonotonicClock, VirtualClock, run
from hal.units import NS_PER_S


def test_virtual_time_jumps_to_the_next_timer():
    clock = VirtualClock(start_ns=NS_PER_S)
    seen = []

    async def sleeper(name: str, delay_s: float) -> None:
        await asyncio.sleep(delay_s)
        seen.append((name, clock.now_ns()))

    async def main() -> None:
        await asyncio.gather(sleeper("b", 3600.0), sleeper("a", 0.25))

    run(main(), clock)
    assert seen == [("a", NS_PER_S + 250_000_000), ("b", NS_PER_S + 3600 * NS_PER_S)]


def test_sleep_until_never_returns_early():
    clock = VirtualClock(start_ns=7)
    out = []

    async def main() -> None:
        for k in range(1, 2000):
            target = 7 + k * 3_333_333
            await clock.sleep_until(target)
            out.append(clock.now_ns() - target)

    run(main(), clock)
    assert min(out) >= 0 and max(out) <= 1


def test_ticker_runs_on_the_grid_and_counts_skipped_ticks():
    clock = VirtualClock(start_ns=0)
    period = 10_000_000
    got = []

    async def main() -> None:
        t = Ticker(clock, period, t0_ns=0)
        for i in range(10):
            tick = await t.next()
            got.append((tick.k, tick.deadline_ns, tick.missed_before))
            if i == 3:
                clock.advance(35_000_000)  # a 35 ms stall after tick 3: ticks 4 and 5 are lost, 6 runs 5 ms late
        assert t.missed == 2
        assert t.rate_hz() is not None

    run(main(), clock)
    assert got[:4] == [(0, 0, 0), (1, period, 0), (2, 2 * period, 0), (3, 3 * period, 0)]
    assert got[4] == (6, 6 * period, 2)
    assert got[5] == (7, 7 * period, 0)


def test_histogram_percentiles():
    h = Histogram(bin_ns=1000, max_ns=1_000_000)
    for v in range(1, 101):
        h.add(v * 1000)
    # Percentiles are the upper edge of their bin: exact to one bin, never optimistic.
    assert 50_000 <= h.percentile_ns(50) <= 51_000
    assert 99_000 <= h.percentile_ns(99) <= 100_000
    assert h.max_seen_ns == 100_000
    h.add(10**9)  # beyond the last bin: counted there, max still exact
    assert h.max_seen_ns == 10**9


def test_clock_rejects_nonsense():
    with pytest.raises(ValueError):
        MonotonicClock(spin_ns=-1)
    with pytest.raises(ValueError):
        VirtualClock().advance(-5)


def test_precise_sleep_on_the_timerfd_never_returns_early():
    import asyncio

    from hal.clock import MonotonicClock, TimerFd

    clock = MonotonicClock(spin_ns=0)

    async def sleeps():
        out = []
        for _ in range(5):
            t = clock.now_ns() + 2_000_000
            await clock.sleep_until(t, precise=True)
            out.append(clock.now_ns() - t)
        return out

    assert all(d >= 0 for d in asyncio.run(sleeps()))
    timer = TimerFd.create()
    if timer is None:
        pytest.skip("no timerfd here (not Linux)")
    timer.close()
    assert clock._timerfd() is not None  # the ticker's sleeps above used it
