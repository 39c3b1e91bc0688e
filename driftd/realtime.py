"""Real-time setup of the daemon's process (real time only, once the devices are open).

``loop.mlockall``, ``loop.cpu`` and ``loop.realtime_priority`` for the event loop's thread, and the frame-detection
worker on its own executor. Affinity and SCHED_FIFO are per thread on Linux: they are set on the event loop's thread
*after* the devices and Zenoh started theirs, so those keep the default policy and every core. The detection worker
goes back to SCHED_OTHER and off ``loop.cpu``: OpenCV at the loop's priority on the loop's core would delay its
wake-ups by a frame's detection (~1 ms). A refusal (no CAP_SYS_NICE, CAP_IPC_LOCK, a CPU not in the cpuset) is
logged and the daemon runs on without it. (bench/bench_realtime.py and docs/realtime.md measure each choice.)
"""

from __future__ import annotations

import concurrent.futures
import ctypes
import os
from typing import Any

MCL_CURRENT, MCL_FUTURE = 1, 2  # <sys/mman.h>


def setup(loop_cfg: Any, log: Any) -> concurrent.futures.ThreadPoolExecutor:
    """Apply ``loop_cfg`` (``mlockall``, ``cpu``, ``realtime_priority``) to the calling thread (the event loop's);
    returns the detection worker's executor (the caller shuts it down)."""
    if loop_cfg.mlockall:
        _lock_memory(log)
    cpu = _pin(int(loop_cfg.cpu), log)
    _set_priority(int(loop_cfg.realtime_priority), log)
    others = set(range(os.cpu_count() or 1)) - {cpu} if cpu >= 0 else set()
    return concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="driftd-detect",
                                                 initializer=worker_thread_setup, initargs=(others,))


def _lock_memory(log: Any) -> None:
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
        log.info("memory_locked")
    else:
        log.warning("memory_lock_refused", error=os.strerror(ctypes.get_errno()))


def _pin(cpu: int, log: Any) -> int:
    """Pin the calling thread to ``cpu`` (< 0: leave it); returns the CPU pinned to, -1 when none."""
    if cpu < 0:
        return -1
    try:
        os.sched_setaffinity(0, {cpu})
    except (OSError, AttributeError) as exc:
        log.warning("loop_cpu_refused", cpu=cpu, error=str(exc))
        return -1
    log.info("loop_cpu_set", cpu=cpu)
    return cpu


def _set_priority(priority: int, log: Any) -> None:
    """SCHED_FIFO at ``priority`` for the calling thread (0: leave the default policy)."""
    if priority <= 0:
        return
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        log.info("realtime_priority_set", policy="fifo", priority=priority)
    except (OSError, AttributeError) as exc:  # no CAP_SYS_NICE / RLIMIT_RTPRIO: run on, say so
        log.warning("realtime_priority_refused", priority=priority, error=str(exc))


def worker_thread_setup(cpus: set[int]) -> None:
    """A worker thread of a real-time daemon: the default policy (it inherits the loop thread's SCHED_FIFO), and
    ``cpus`` (every core but the loop's) when the loop is pinned."""
    try:
        if os.sched_getscheduler(0) in (os.SCHED_FIFO, os.SCHED_RR):
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        if cpus:
            os.sched_setaffinity(0, cpus)
    except (OSError, AttributeError):  # not permitted or not Linux: the worker runs as it was started
        pass


__all__ = ["setup", "worker_thread_setup"]
