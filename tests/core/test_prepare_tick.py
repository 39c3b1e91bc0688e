"""The output predictor's work ahead of the tick (real time, ``Daemon._prepare_tick``): the same estimates as
without it, shown by a recording that replays exactly, and the preparation's loop."""

from __future__ import annotations

import asyncio
from types import SimpleNamespace

from driftd.config import load
from driftd.pipeline import Pipeline
from driftd.recording import replay as rp
from driftd.runtime import Daemon
from hal.clock import VirtualClock, run


def test_a_run_that_prepares_every_tick_replays_exactly(tmp_path, monkeypatch):
    # Virtual time does not prepare; here every fusion batch is followed by a partial preparation (two samples, as
    # the runtime's callbacks take them), so the ticks' estimates resume from it. Replay prepares nothing: any
    # difference in an estimate would show in the recorded commands.
    fuse_due = Pipeline.fuse_due
    resumed = []

    def fuse_and_prepare(self, now_ns, more=None):
        fused = fuse_due(self, now_ns, more)
        done = self.prepare_estimate(now_ns, 2)
        resumed.append(not done)
        return fused

    monkeypatch.setattr(Pipeline, "fuse_due", fuse_and_prepare)
    path = tmp_path / "prepared.mcap"
    cfg = load(None, {"telemetry": {"enabled": False}})
    daemon = Daemon(cfg, VirtualClock(), seed=1, duration_s=4.0, record=str(path))
    run(daemon.run(), daemon.clock)
    assert sum(resumed) > 100  # preparations that stopped part-way (the estimate took the rest)
    monkeypatch.setattr(Pipeline, "fuse_due", fuse_due)
    mismatch, summary = rp.replay(path)
    assert mismatch is None and summary["equal"]


def test_the_preparation_goes_on_a_loop_turn_at_a_time_until_done_or_the_tick_ran():
    calls = []

    async def go(results):
        deadlines = iter([5, 5, 5, 15])  # the tick runs after the third call's turn: its next deadline moves on
        d = Daemon.__new__(Daemon)
        d.pipeline = SimpleNamespace(prepare_estimate=lambda now, n: calls.append(n) or results.pop(0))
        d.ticker = SimpleNamespace(next_deadline_ns=lambda: next(deadlines))
        d.clock = SimpleNamespace(now_ns=lambda: 0)
        await d._prepare_tick()

    asyncio.run(go([False, True]))
    assert calls == [2, 2]  # done at the second call
    calls.clear()
    asyncio.run(go([False, False, False, False]))
    assert calls == [2, 2, 2]  # the tick ran after the third: stopped, nothing left to prepare for


def test_the_estimator_wakes_inside_the_tick_guard_to_prepare():
    cfg = load(None, {"telemetry": {"enabled": False}})  # loop.tick_guard_s = 1 ms
    now = [0]
    d = Daemon(cfg, SimpleNamespace(virtual=False, now_ns=lambda: now[0]))  # type: ignore[arg-type]
    d.ticker = SimpleNamespace(next_deadline_ns=lambda: 10_000_000)  # type: ignore[assignment]
    inside = 10_000_000 - 1_000_000 + 20_000
    assert d._wake_ns(None) == inside  # nothing queued: the guard's wake all the same
    assert d._wake_ns(5_000_000) == 5_000_000 and d._wake_ns(9_500_000) == inside  # whichever comes first
    now[0] = inside
    assert d._wake_ns(12_000_000) == 12_000_000 and d._wake_ns(None) is None  # inside the guard already
    d.clock.virtual = True  # type: ignore[misc]
    now[0] = 0
    assert d._wake_ns(None) is None and d._wake_ns(9_500_000) == 9_500_000  # virtual time: as before
