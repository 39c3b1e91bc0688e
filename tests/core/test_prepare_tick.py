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


def fake_daemon(results, deadlines, now, step_ns=0, taps=0):
    """A daemon with only what ``_prepare_tick`` reads: spin 0.3 ms, budget 0.2 ms; each preparation ``step_ns``;
    ``taps`` radius taps pending."""
    calls = []
    taps = [taps]
    clock = SimpleNamespace(t=now)
    clock.now_ns = lambda: clock.t

    def prepare(now_ns, n):
        calls.append(n)
        clock.t += step_ns
        return results.pop(0)

    d = Daemon.__new__(Daemon)
    d.pipeline = SimpleNamespace(prepare_estimate=prepare, taps_pending=lambda: taps[0],
                                 run_taps=lambda: calls.append("taps") or taps.__setitem__(0, 0))
    d.ticker = SimpleNamespace(next_deadline_ns=lambda: next(deadlines))
    d.clock, d._spin_ns, d._fuse_budget_ns = clock, 300_000, 200_000
    return d, calls


def test_the_preparation_goes_on_a_loop_turn_at_a_time_until_done_or_the_tick_ran():
    d, calls = fake_daemon([False, True], iter([10_000_000] * 4), 9_000_000)
    asyncio.run(d._prepare_tick())
    assert calls == [2, 2]  # done at the second call
    d, calls = fake_daemon([True], iter([10_000_000] * 4), 9_000_000, taps=2)
    asyncio.run(d._prepare_tick())
    assert calls == ["taps", 2]  # the pending taps first, in a callback of their own
    d, calls = fake_daemon([False] * 4, iter([10_000_000] * 3 + [20_000_000]), 9_000_000)
    asyncio.run(d._prepare_tick())
    assert calls == [2, 2, 2]  # the tick ran after the third: stopped, nothing left to prepare for


def test_no_preparation_runs_into_the_ticker_s_wake_up():
    # From 0.98 ms before the deadline at 0.25 ms a call: the third would end past 0.35 ms before it (the ticker
    # wakes 0.3 ms before, and the loop needs its turn): the tick takes the rest.
    d, calls = fake_daemon([False] * 4, iter([10_000_000] * 5), 9_020_000, step_ns=250_000)
    asyncio.run(d._prepare_tick())
    assert calls == [2, 2]
    d, calls = fake_daemon([False], iter([10_000_000] * 2), 9_500_000)
    asyncio.run(d._prepare_tick())
    assert calls == []  # 0.5 ms before: a first call at the budget's guess would end too close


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
