"""Benchmark: the 100 Hz loop's timing on this machine, against its baselines, in one run.

Three measurements, one after the other, each ``--seconds`` long:

1. *gaps*: a busy loop that only reads the monotonic clock; every gap > 2 ms is time the process did not run
   (other tasks on its core, the host not running the VM's vCPU). No loop can be more punctual than this.
   ``bench/bench_realtime.py`` splits those gaps by cause (on this VM about half is other tasks on the core,
   reported host steal under 1 %) and compares SCHED_FIFO, mlockall and a loop thread; docs/realtime.md.
2. *naive*: ``await asyncio.sleep(period)`` per tick (donkeycar's relative sleep): drifts and bursts.
3. *driftd*: :class:`driftd.timing.Ticker` on :class:`hal.clock.MonotonicClock` (absolute deadlines, short spin).

    python bench/bench_loop.py [--seconds 10] [--load]     # --load: a CPU hog on the other core meanwhile

Period error = wake-up time - deadline; a miss = a deadline skipped because the wake-up came a period late.
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing
import time

from driftd.timing import Histogram, Ticker
from hal.clock import MonotonicClock, run

PERIOD_NS = 10_000_000


def gaps(seconds: float) -> dict[str, float]:
    end = time.monotonic_ns() + int(seconds * 1e9)
    last = time.monotonic_ns()
    seen: list[int] = []
    while True:
        now = time.monotonic_ns()
        if now - last > 2_000_000:
            seen.append(now - last)
        last = now
        if now > end:
            break
    return {"gaps_over_2ms": len(seen), "lost_ms": round(sum(seen) / 1e6, 1),
            "longest_ms": round(max(seen, default=0) / 1e6, 1), "lost_share": round(sum(seen) / (seconds * 1e9), 4)}


async def naive(seconds: float) -> dict[str, float | None]:
    hist = Histogram()
    t0 = time.monotonic_ns()
    n = int(seconds * 1e9 // PERIOD_NS)
    for k in range(1, n + 1):
        await asyncio.sleep(PERIOD_NS / 1e9)
        hist.add(time.monotonic_ns() - (t0 + k * PERIOD_NS))  # where tick k should have been
    drift_ms = (time.monotonic_ns() - (t0 + n * PERIOD_NS)) / 1e6
    return {**hist.summary_ms(), "drift_after_run_ms": round(drift_ms, 1)}


async def ticker(seconds: float) -> dict[str, float | None]:
    clock = MonotonicClock()
    t = Ticker(clock, PERIOD_NS)
    end = clock.now_ns() + int(seconds * 1e9)
    while clock.now_ns() < end:
        await t.next()
    return {**t.lateness.summary_ms(), "misses": t.missed, "rate_hz": round(t.rate_hz() or 0.0, 3)}


def _hog(stop: multiprocessing.synchronize.Event) -> None:  # type: ignore[name-defined]
    x = 0
    while not stop.is_set():
        x += 1


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--load", action="store_true", help="run a CPU hog process meanwhile")
    args = ap.parse_args()
    stop = multiprocessing.Event()
    hog = multiprocessing.Process(target=_hog, args=(stop,), daemon=True) if args.load else None
    if hog:
        hog.start()
    try:
        print(f"gaps   (busy loop, {args.seconds:.0f} s): {gaps(args.seconds)}")
        print(f"naive  asyncio.sleep(period):        {run(naive(args.seconds), MonotonicClock())}")
        print(f"driftd Ticker (absolute + spin):     {run(ticker(args.seconds), MonotonicClock())}")
    finally:
        stop.set()
        if hog:
            hog.join(timeout=5)


if __name__ == "__main__":
    main()
