"""driftd/realtime.py: the loop thread pinned and at SCHED_FIFO, the detection worker back at the default policy."""

from __future__ import annotations

import os
import threading
from types import SimpleNamespace

import pytest

from driftd import logs, realtime


@pytest.mark.skipif(not hasattr(os, "sched_setscheduler") or (os.cpu_count() or 1) < 2, reason="Linux, 2 cores")
def test_realtime_setup_pins_the_loop_thread_and_sends_detection_back_to_normal_policy():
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
    assert w_policy == os.SCHED_OTHER and cpu not in w_cpus and w_cpus
