"""Real-time setup of the daemon's process (real time only, once the devices are open).

``loop.mlockall``, ``loop.cpu`` and ``loop.realtime_priority`` for the event loop's thread, the policy of the
daemon's helpers (frame detection's thread, the simulator's process), and the garbage collector's
(:class:`GcPolicy`).

Affinity and SCHED_FIFO are per thread on Linux: they are set on the event loop's thread *after* the devices and
Zenoh started theirs, so those keep the default policy and every core. The helper threads run Python, so they share
the GIL with the loop: a helper at the default policy on another (busy) core can be descheduled *while it holds the
GIL*, and the woken loop then waits for it however high its own priority (a priority inversion: measured, it was
most of the daemon's late ticks, docs/realtime.md). So every helper runs on the loop's core at SCHED_FIFO just
below the loop (:func:`helper_thread_setup`): it runs only while the loop waits, nothing else on the core preempts
it, and when the loop wakes it preempts the helper and gets the GIL at the helper's next release (OpenCV and numpy
release it for their work). The simulated world's process (hal/sim/process.py) shares no GIL with the loop: it runs
at SCHED_FIFO below the loop on the *other* cores (:func:`sim_process_setup`), like a car's sensors. A refusal (no
CAP_SYS_NICE, CAP_IPC_LOCK, a CPU not in the cpuset) is logged and the daemon runs on without it.
(bench/bench_realtime.py and docs/realtime.md measure each choice.)
"""

from __future__ import annotations

import concurrent.futures
import ctypes
import gc
import os
from collections.abc import Sequence
from typing import Any

MCL_CURRENT, MCL_FUTURE = 1, 2  # <sys/mman.h>
SIM_BELOW = 1     # the simulator's process (on the other cores): its deliveries stamp the samples' arrival
DETECT_BELOW = 2  # frame detection: a frame waits its turn (the fusion horizon covers its latency)
# Generation 0's threshold while the daemon ticks (CPython's is 700). A collection's cost is its objects': at 700 a
# young collection took 0.2-0.26 ms of the loop here (with the tick's observers, over the 0.3 ms bar: 15 a minute,
# docs/realtime.md), at 250 none was over 0.3 ms in a minute: the same work, nearly three times as often, in shorter
# pieces. (The daemon's steady state makes almost no cyclic garbage: 5 objects in 30 s, measured.)
YOUNG_THRESHOLD = 250


def setup(loop_cfg: Any, log: Any) -> concurrent.futures.ThreadPoolExecutor:
    """Apply ``loop_cfg`` (``mlockall``, ``cpu``, ``realtime_priority``) to the calling thread (the event loop's);
    returns the detection worker's executor (the caller shuts it down)."""
    if loop_cfg.mlockall:
        _lock_memory(log)
    cpu = _pin(int(loop_cfg.cpu), log)
    _set_priority(int(loop_cfg.realtime_priority), log)
    detect_priority = helper_priority(int(loop_cfg.realtime_priority), DETECT_BELOW)
    return concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="driftd-detect",
                                                 initializer=helper_thread_setup, initargs=(cpu, detect_priority))


def helper_priority(loop_priority: int, below: int) -> int:
    """A helper thread's SCHED_FIFO priority, ``below`` the loop's; 0 (the default policy) when the loop has none
    or no priority is left under it."""
    return max(loop_priority - below, 0) if loop_priority > 0 else 0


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


class GcPolicy:
    """The garbage collector kept off the tick (real time only).

    :meth:`start` (once start-up is done, before the first tick): a full collection, then ``gc.freeze()`` moves
    every object alive to the permanent generation (the config, the model, the imported code: never scanned again)
    and the automatic collector is disabled, so no collection can start inside a tick's allocations; generation 0's
    threshold becomes :data:`YOUNG_THRESHOLD`, so that each collection is short.
    :meth:`after_tick` (the control task, once a tick's command is sent: ~10 ms to the next deadline) runs the
    collection the automatic collector would have run by then (:func:`due_generation`), so garbage cycles are still
    reclaimed at the same pace. :meth:`stop` gives the collector back, with its thresholds.
    """

    def __init__(self) -> None:
        self.collections = [0, 0, 0]
        self._thresholds = gc.get_threshold()

    def start(self) -> None:
        gc.collect()
        gc.freeze()
        gc.disable()
        self._thresholds = gc.get_threshold()
        gc.set_threshold(YOUNG_THRESHOLD, *self._thresholds[1:])

    def after_tick(self) -> None:
        generation = due_generation(gc.get_count(), gc.get_threshold())
        if generation is not None:
            gc.collect(generation)
            self.collections[generation] += 1

    def stop(self) -> None:
        gc.set_threshold(*self._thresholds)
        gc.unfreeze()
        gc.enable()


def due_generation(counts: Sequence[int], thresholds: Sequence[int]) -> int | None:
    """The generation CPython's automatic collector would collect now: the oldest whose count (``gc.get_count()``:
    allocations less deallocations for 0, collections of the younger one for 1 and 2) exceeds its threshold
    (``gc.get_threshold()``), once generation 0's does; None before that (a threshold of 0 disables it)."""
    if not thresholds or thresholds[0] == 0 or counts[0] <= thresholds[0]:
        return None
    pairs = enumerate(zip(counts, thresholds, strict=False))
    return max(g for g, (count, threshold) in pairs if count > threshold or g == 0)


def helper_thread_setup(loop_cpu: int, priority: int) -> None:
    """A helper thread of a real-time daemon (run in the thread): pinned to ``loop_cpu`` (< 0: left), SCHED_FIFO at
    ``priority`` (0: the default policy, also undoing a SCHED_FIFO inherited from the loop's thread)."""
    try:
        if loop_cpu >= 0:
            os.sched_setaffinity(0, {loop_cpu})
        if priority > 0:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        elif os.sched_getscheduler(0) in (os.SCHED_FIFO, os.SCHED_RR):
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):  # not permitted or not Linux: the helper runs as it was started
        pass


def sim_process_setup(loop_cpu: int, priority: int, pid: int) -> None:
    """The simulated world's process ``pid`` (its main thread; later threads inherit): on every core but
    ``loop_cpu`` (all of them when there is no other), SCHED_FIFO at ``priority``. Not on the loop's core: the loop,
    woken while the detection thread (below it there) holds the GIL, waits for that thread, and a simulator above
    the detection thread on that core would run first (measured: 97 late ticks in 10 minutes, docs/realtime.md)."""
    try:
        others = os.sched_getaffinity(pid) - {loop_cpu}
        if loop_cpu >= 0 and others:
            os.sched_setaffinity(pid, others)
        if priority > 0:
            os.sched_setscheduler(pid, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError):  # not permitted or not Linux: it runs as it was started
        pass


__all__ = ["GcPolicy", "due_generation", "helper_priority", "helper_thread_setup", "setup", "sim_process_setup"]
