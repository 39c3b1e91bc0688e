"""The measurement queue: order, horizon, and every bad kind of sample counted, never raised."""

from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from driftd.queue import MeasurementQueue, QueueParams
from hal.samples import AnchorFix, GyroSample, HeadingSample, PoseSample

MS = 1_000_000


def gyro(t_ns: int, v: float = 0.1) -> GyroSample:
    return GyroSample(t_ns=t_ns, t_recv_ns=t_ns, yaw_rate_rad_s=v)


def pose(t_ns: int, x: float = 0.0) -> PoseSample:
    return PoseSample(t_ns=t_ns, t_recv_ns=t_ns, x_m=x, y_m=0.0, z_m=0.0, yaw_rad=0.0, tracking_ok=True)


def fix(t_ns: int) -> AnchorFix:
    return AnchorFix(t_ns=t_ns, t_recv_ns=t_ns, anchor_id=0, range_m=1.0, bearing_rad=0.1, range_var_m2=1e-4,
                     bearing_var_rad2=1e-5)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(["gyro", "pose", "fix", "heading"]), st.integers(0, 70)),
                min_size=1, max_size=80, unique_by=lambda x: x), st.randoms())
def test_any_arrival_order_inside_the_horizon_comes_out_in_t_ns_order(items, rnd):
    # Each source's samples arrive in its own order (a driver never reorders itself), sources interleave freely.
    make = {"gyro": gyro, "pose": pose, "fix": fix,
            "heading": lambda t: HeadingSample(t_ns=t, t_recv_ns=t, heading_rad=0.0)}
    per_source: dict[str, list[int]] = {}
    for src, t in items:
        per_source.setdefault(src, []).append(t)
    streams = {src: sorted(ts) for src, ts in per_source.items()}
    arrival = []
    while streams:
        src = rnd.choice(sorted(streams))
        arrival.append(make[src](1000 * MS + streams[src].pop(0) * MS))
        if not streams[src]:
            del streams[src]
    q = MeasurementQueue(QueueParams(horizon_s=0.08))
    now = 1000 * MS + 71 * MS  # every sample is within the 80 ms horizon of now
    for m in arrival:
        assert q.push(m, now) is None
    assert q.pop_due(now) == []  # nothing is older than the horizon yet
    out = q.pop_due(now + 200 * MS)
    assert [m.t_ns for m in out] == sorted(m.t_ns for m in arrival)
    assert len(out) == len(arrival)


def test_each_bad_kind_is_counted_never_raised():
    q = MeasurementQueue(QueueParams(horizon_s=0.05, capacity=16, future_tolerance_s=0.005))
    now = 10_000 * MS
    assert q.push(gyro(now - 10 * MS), now) is None
    assert q.push(gyro(now - 10 * MS), now) == "duplicate"
    assert q.push(gyro(now - 20 * MS), now) == "backwards"
    assert q.push(gyro(now - 5 * MS, math.nan), now) == "nonfinite"
    assert q.push(pose(now - 1 * MS, math.inf), now) == "nonfinite"
    assert q.push(gyro(now + 50 * MS), now) == "future"
    q.pop_due(now + 100 * MS)  # releases up to now + 50 ms
    assert q.push(pose(now - 30 * MS), now + 100 * MS) == "late"
    for i in range(20):
        q.push(fix(now + 60 * MS + i * MS), now + 100 * MS)
    c = q.counters()
    assert c["duplicate"] == {"gyro": 1}
    assert c["backwards"] == {"gyro": 1}
    assert c["nonfinite"] == {"gyro": 1, "zed": 1}
    assert c["future"] == {"gyro": 1}
    assert c["late"] == {"zed": 1}
    assert c["overflow"] == {"d435i": 4}
    assert len(q) == 16


def test_released_in_order_at_the_horizon_and_late_ones_dropped():
    q = MeasurementQueue(QueueParams(horizon_s=0.08))
    t0 = 5_000 * MS
    q.push(pose(t0 + 10 * MS), t0 + 30 * MS)
    q.push(fix(t0), t0 + 40 * MS)  # 40 ms late: still inside the horizon
    assert q.next_due_ns() == t0 + 80 * MS
    assert q.pop_due(t0 + 79 * MS) == []
    out = q.pop_due(t0 + 80 * MS)
    assert [type(m).__name__ for m in out] == ["AnchorFix"]
    out = q.pop_due(t0 + 90 * MS)
    assert [type(m).__name__ for m in out] == ["PoseSample"]
    assert q.push(fix(t0 + 5 * MS), t0 + 95 * MS) == "late"


def test_the_fixes_of_one_frame_share_its_time_but_a_repeated_fix_is_a_duplicate():
    from hal.samples import AnchorFix

    q = MeasurementQueue()
    now = 10 * 10**9
    t = now - 40 * MS
    a = AnchorFix(t, now, -1, 1.0, 0.10, 1e-4, 1e-5)
    b = AnchorFix(t, now, -1, 2.5, -0.30, 1e-4, 1e-5)
    assert q.push(a, now) is None and q.push(b, now) is None
    assert q.push(a, now) == "duplicate"
    assert q.push(AnchorFix(t + MS, now, -1, 1.0, 0.10, 1e-4, 1e-5), now) is None  # the next frame: a new set
    assert q.push(b, now) == "backwards"
