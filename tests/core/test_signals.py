"""driftd/signals.py: a stop signal is recorded before the loop runs, forwarded once it does, and handlers restore."""

from __future__ import annotations

import asyncio
import os
import signal

from driftd.signals import StopSignals, stop_signals


def test_the_usual_terminating_signals_are_stop_signals():
    assert {signal.SIGHUP, signal.SIGINT, signal.SIGQUIT, signal.SIGTERM, signal.SIGUSR1, signal.SIGUSR2,
            signal.SIGALRM} <= set(stop_signals())
    assert signal.SIGABRT not in stop_signals() and signal.SIGKILL not in stop_signals()


def test_an_early_signal_is_recorded_then_handed_to_the_stop_and_the_handlers_come_back():
    before = signal.getsignal(signal.SIGUSR1)
    stops = StopSignals().install()
    try:
        os.kill(os.getpid(), signal.SIGUSR1)  # delivered to this (main) thread before kill returns
        assert stops.first == "SIGUSR1" and stops.count == 1
        got: list[str] = []

        async def main() -> None:
            stops.attach(asyncio.get_running_loop(), got.append)
            await asyncio.sleep(0)  # the early signal's stop is scheduled at once
            os.kill(os.getpid(), signal.SIGHUP)
            await asyncio.sleep(0)
            await asyncio.sleep(0)
            stops.detach()

        asyncio.run(main())
        assert got == ["SIGUSR1", "SIGHUP"] and stops.count == 2
    finally:
        stops.restore()
    assert signal.getsignal(signal.SIGUSR1) is before
