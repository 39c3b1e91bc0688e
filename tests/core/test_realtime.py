"""driftd/realtime.py: the loop thread pinned and at SCHED_FIFO, the helpers on its core just below it, the gc."""

from __future__ import annotations

import os
import threading
from types import SimpleNamespace

import pytest

from driftd import logs, realtime


@pytest.mark.skipif(not hasattr(os, "sched_setscheduler") or (os.cpu_count() or 1) < 2, reason="Linux, 2 cores")
def test_realtime_setup_pins_the_loop_thread_and_puts_detection_on_its_core_below_it():
    cpu = sorted(os.sched_getaffinity(0))[-1]
    loop_cfg = SimpleNamespace(realtime_priority=5, cpu=cpu, mlockall=False)
    got: dict = {}

    def loop_thread() -> None:  # policy and affinity are per thread: a throwaway thread stands in for the loop's
        executor = realtime.setup(loop_cfg, logs.get("test"))
        got["loop"] = (os.sched_getscheduler(0), os.sched_getaffinity(0))
        fut = executor.submit(lambda: (os.sched_getscheduler(0), os.sched_getaffinity(0)))
        got["worker"] = fut.result(timeout=10)
        executor.shutdown(wait=False, cancel_futures=True)

    t = threading.Thread(target=loop_thread)
    t.start()
    t.join(timeout=20)
    policy, cpus = got["loop"]
    if policy != os.SCHED_FIFO:
        pytest.skip("SCHED_FIFO not permitted here (needs CAP_SYS_NICE)")
    assert cpus == {cpu}
    w_policy, w_cpus = got["worker"]
    assert w_policy == os.SCHED_FIFO and w_cpus == {cpu}


@pytest.mark.parametrize(("loop", "below", "want"), [(50, 1, 49), (50, 2, 48), (2, 2, 0), (1, 2, 0), (0, 1, 0)])
def test_a_helper_runs_below_the_loop_or_at_the_default_policy(loop, below, want):
    assert realtime.helper_priority(loop, below) == want


@pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="Linux")
def test_a_helper_at_priority_0_drops_the_fifo_it_inherited():
    got: dict = {}

    def helper() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(3))
        except OSError:
            got["skip"] = True
            return
        realtime.helper_thread_setup(-1, 0)
        got["policy"] = os.sched_getscheduler(0)

    t = threading.Thread(target=helper)
    t.start()
    t.join(timeout=20)
    if got.get("skip"):
        pytest.skip("SCHED_FIFO not permitted here (needs CAP_SYS_NICE)")
    assert got["policy"] == os.SCHED_OTHER


# ---------------------------------------------------------------------------------------------- the gc policy


@pytest.mark.parametrize(("counts", "thresholds", "want"), [
    ((700, 0, 0), (700, 10, 10), None),    # generation 0 not past its threshold: nothing yet
    ((701, 3, 0), (700, 10, 10), 0),
    ((701, 11, 2), (700, 10, 10), 1),      # the oldest generation past its threshold
    ((701, 11, 11), (700, 10, 10), 2),
    ((701, 3, 11), (700, 10, 10), 2),      # CPython looks at each generation, oldest first
    ((5000, 50, 50), (0, 10, 10), None),   # threshold 0: the collector is off
])
def test_due_generation_is_the_one_cpython_would_collect(counts, thresholds, want):
    assert realtime.due_generation(counts, thresholds) == want


def test_gc_policy_freezes_start_up_collects_between_ticks_and_gives_the_collector_back():
    import gc

    was_enabled = gc.isenabled()
    policy = realtime.GcPolicy()
    thresholds = gc.get_threshold()
    young = realtime.YOUNG_THRESHOLD
    try:
        policy.start()
        assert not gc.isenabled() and gc.get_freeze_count() > 0
        assert gc.get_threshold() == (young, *thresholds[1:])  # shorter young collections while it ticks
        garbage = [[] for _ in range(young + 10)]  # generation 0 past its threshold, the collector off
        assert gc.get_count()[0] > young
        policy.after_tick()
        assert sum(policy.collections) == 1 and gc.get_count()[0] < young
        del garbage
    finally:
        policy.stop()
    assert gc.get_freeze_count() == 0 and gc.isenabled() and gc.get_threshold() == thresholds
    if not was_enabled:
        gc.disable()
