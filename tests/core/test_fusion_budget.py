"""Fusion in batches bounded in time (real time, ``loop.fuse_budget_s``): the same filter as one batch, a batch that
ends before the budget or the tick's guard, and a recording of partial batches that replays exactly."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from driftd import runtime
from driftd.config import load
from driftd.pipeline import Pipeline
from driftd.recording import replay as rp
from driftd.recording import schema as rs
from driftd.recording.reader import read_recording
from driftd.runtime import Daemon
from hal.clock import VirtualClock, run
from hal.samples import GyroSample, HeadingSample, PoseSample

MS = 1_000_000
T0_NS = 10**9
HORIZON_NS = 80 * MS  # the shipped queue.horizon_s


def samples(n: int) -> list:
    """``n`` ms of a car turning on the spot, a gyro, heading and pose sample each ms from T0_NS."""
    out: list = []
    for i in range(n):
        t = T0_NS + i * MS
        out += [GyroSample(t, t, 0.5), HeadingSample(t + 1, t + 1, 0.0005 * i),
                PoseSample(t + 2, t + 2, 0.0, 0.0, 0.0, 0.0005 * i, True)]
    return out


def pipeline_with(n_ms: int) -> Pipeline:
    p = Pipeline(load(None, {"telemetry": {"enabled": False}}), T0_NS)
    for m in samples(n_ms):
        assert p.push(m, m.t_ns) is None
    return p


def test_fusing_in_partial_batches_gives_the_filter_of_one_batch_and_leaves_the_rest_due():
    whole, parts = pipeline_with(40), pipeline_with(40)
    now = T0_NS + 40 * MS + HORIZON_NS
    assert len(whole.fuse_due(now)) == 120
    sizes = []
    while batch := parts.fuse_due(now, lambda n: n < 7):
        sizes.append(len(batch))
    assert sizes == [7] * 17 + [1]  # 120 = 17 * 7 + 1: each stopped when told, the rest stayed due
    assert parts.fuse_due(now) == [] and len(parts.queue) == 0
    a, b = whole.estimator, parts.estimator
    assert a.t_ns == b.t_ns and np.array_equal(a.ekf.x, b.ekf.x) and np.array_equal(a.ekf.P, b.ekf.P)


def test_a_batch_fuses_at_least_one_even_when_told_to_stop():
    p = pipeline_with(3)
    assert len(p.fuse_due(T0_NS + 3 * MS + HORIZON_NS, lambda n: False)) == 1


def real_time_daemon(now_ns: int, fuse_budget_s: float = 0.0002) -> Daemon:
    cfg = load(None, {"telemetry": {"enabled": False}, "loop": {"fuse_budget_s": fuse_budget_s}})
    d = Daemon(cfg, SimpleNamespace(virtual=False, now_ns=lambda: now_ns))  # type: ignore[arg-type]
    d.pipeline = pipeline_with(40)
    return d


def fake_perf(monkeypatch: pytest.MonkeyPatch, times_us: list[int]) -> None:
    it = iter(t * 1000 for t in times_us)
    monkeypatch.setattr(runtime, "perf_ns", lambda: next(it))


def test_the_budget_stops_before_one_more_fuse_at_the_mean_cost_would_pass_it(monkeypatch):
    d = real_time_daemon(T0_NS + 5 * MS + HORIZON_NS)  # budget 200 us; the oldest sample came due 5 ms ago
    fake_perf(monkeypatch, [0, 60, 130, 210])  # the batch starts at 0; each answer reads the clock once
    more = d._fuse_budget(d.clock.now_ns())
    assert more is not None
    assert more(1)  # 60 us for 1: a second ends at ~120 us
    assert more(2)  # 130 us for 2: a third ends at ~195 us
    assert not more(3)  # 210 us for 3: a fourth would end at ~280 us


def test_the_batch_stops_when_the_tick_comes_due_within_the_guard(monkeypatch):
    now = T0_NS + 5 * MS + HORIZON_NS
    d = real_time_daemon(now)
    fake_perf(monkeypatch, [0, 10])
    d.ticker = SimpleNamespace(next_deadline_ns=lambda: now + 500_000)  # type: ignore[assignment]  # guard 1 ms
    more = d._fuse_budget(now)
    assert more is not None and not more(1)


@pytest.mark.parametrize(("late_ns", "budget_s", "virtual"), [(11 * MS, 0.0002, False), (0, 0.0, False),
                                                              (0, 0.0002, True)])
def test_no_budget_when_behind_by_a_period_off_or_in_virtual_time(late_ns, budget_s, virtual):
    d = real_time_daemon(T0_NS + HORIZON_NS + late_ns, budget_s)  # the oldest sample came due late_ns ago
    d.clock.virtual = virtual  # type: ignore[misc]
    assert d._fuse_budget(d.clock.now_ns()) is None


def test_a_recording_of_partial_batches_replays_exactly(tmp_path, monkeypatch):
    # Virtual time has no budget; a count limit in its place makes the daemon fuse (and record) partial batches.
    monkeypatch.setattr(Daemon, "_fuse_budget", lambda self, now_ns: lambda n: n < 2)
    path = tmp_path / "partial.mcap"
    cfg = load(None, {"telemetry": {"enabled": False}})
    daemon = Daemon(cfg, VirtualClock(), seed=1, duration_s=4.0, record=str(path))
    run(daemon.run(), daemon.clock)
    fuses = read_recording(path).topic(rs.FUSE)
    assert fuses and max(m["n"] for m in fuses) == 2
    mismatch, summary = rp.replay(path)
    assert mismatch is None and summary["equal"]
    assert summary["fused"] == sum(m["n"] for m in fuses)
