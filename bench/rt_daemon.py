"""Benchmark worker: one real-time daemon run on the simulated car, with every event-loop callback timed.

Runs the shipped sim config (telemetry off) in this process on :class:`hal.clock.MonotonicClock`, with
``loop.realtime_priority`` / ``loop.cpu`` from the command line, and prints one JSON line: the run summary's
``control`` and ``process`` blocks and accuracy, plus what held the loop's thread:

- every asyncio callback on the loop's thread while the daemon ticks (from its first tick to the stop request: the
  start-up and the shutdown apart) is timed (``asyncio.events.Handle._run`` wrapped: ~1 us each); the figures are
  their count, p99 and max, and the ones longer than ``--slow-us`` by name (the task's name for a task step). The
  tick (the control task's step that wakes on the deadline: estimate, controller, send) is reported apart, as its
  whole step (the spin before the deadline in it) and as its work from the deadline on (``tick_work``: what a
  callback due then waits for); the control task's other steps (the observers after the send) are callbacks
  like any other. Fusion batches (``Pipeline.fuse_due`` wrapped): their sizes; the queue's depth at each tick; a slow
  callback of the estimator's task is named with what it ran: "fusion", "radius tap" (``Pipeline.run_taps``),
  "prepare" (``Pipeline.prepare_estimate``: the tick's output predictor ahead of it);
- every tick's deadline and wake-up (``driftd.timing.Ticker.next`` wrapped), and for each tick later than
  ``--late-us`` what overlapped its wait: a slow callback of another task, a garbage collection (``gc.callbacks``),
  a frame's detection on its own thread (``Pipeline.detect_fixes`` wrapped: the one other thread of the daemon that
  runs Python, so the one that can hold the GIL when the loop wakes), or nothing the daemon did (the kernel, the
  host);
- the garbage collector's passes while the daemon ticks: count and duration per generation, on the loop's thread or
  not.

It imports ``driftd`` from the path it is given (``PYTHONPATH``), so the same worker measures another tree (the
``--compare`` baseline of bench/bench_realtime.py); ``driftd_file`` in its output says which tree ran.

    python bench/rt_daemon.py --seconds 600 --fifo 50 --cpu 0
"""

from __future__ import annotations

import argparse
import asyncio
import asyncio.events
import gc
import json
import threading
import time
from array import array
from collections import defaultdict
from typing import Any

import numpy as np

CONTROL_TASK = "control"
AFTER_SEND = "control (after the send)"  # the control task's step after a tick: the observers, the collector


class LoopMeter:
    """Times every callback the loop's thread runs and keeps the slow ones and every tick's timing."""

    def __init__(self, slow_ns: int) -> None:
        self.slow_ns = slow_ns
        self.thread_id = threading.get_ident()
        # Arrays, not lists: a list of millions of ints is walked by every full collection of the collector (its
        # cost would be the meter's, charged to the daemon's late ticks).
        self.durations = array("q")          # every callback but the ticks, ns
        self.control = array("q")            # the ticks' steps (the control task's steps that woke on a deadline)
        self.tick_work = array("q")          # the same from the wake-up (the spin's end) on, ns
        self.batch_sizes = array("q")        # samples per fusion batch (Pipeline.fuse_due), empty ones too
        self.queue_depth = array("q")        # the measurement queue's depth at each tick
        self.daemon: Any = None              # set once it exists: the queue is read through it
        # (start, end, name, thread CPU ns) longer than slow_ns, control included: the CPU time says how much of it
        # the callback computed, the rest it waited (the GIL held by another thread, the kernel, the host)
        self.slow: list[tuple[int, int, str, int]] = []
        self.ticks: list[tuple[int, int]] = []      # (deadline, woke) per tick
        self.gcs: list[tuple[int, int, int, bool]] = []  # (start, end, generation, on the loop's thread)
        self._gc_start: dict[int, int] = {}
        self.ticking = False  # from the first tick to the stop request
        self.detections: list[tuple[int, int]] = []  # (start, end) of each frame's detection off the loop's thread
        self.parts: list[str] = []  # what the callback running now did of the estimator's work (the wrappers below)

    def install(self) -> None:
        meter = self
        run = asyncio.events.Handle._run

        def timed(handle: asyncio.events.Handle) -> None:
            if not meter.ticking or threading.get_ident() != meter.thread_id:
                run(handle)
                return
            c0 = time.thread_time_ns()
            ticks = len(meter.ticks)
            meter.parts.clear()
            t0 = time.monotonic_ns()
            run(handle)
            t1 = time.monotonic_ns()
            name = _name(handle)
            if meter.parts and name != CONTROL_TASK:
                name += " (" + " + ".join(dict.fromkeys(meter.parts)) + ")"
            d = t1 - t0
            if name == CONTROL_TASK and len(meter.ticks) > ticks:  # this step woke on a deadline: the tick
                meter.control.append(d)
                meter.tick_work.append(t1 - max(t0, meter.ticks[-1][1]))
            else:
                if name == CONTROL_TASK:
                    name = AFTER_SEND
                meter.durations.append(d)
            if d > meter.slow_ns:
                meter.slow.append((t0, t1, name, time.thread_time_ns() - c0))

        asyncio.events.Handle._run = timed  # type: ignore[method-assign,assignment]
        from driftd.timing import Ticker

        nxt = Ticker.next

        async def next_tick(ticker: Ticker) -> Any:
            tick = await nxt(ticker)
            meter.ticks.append((tick.deadline_ns - tick.missed_before * ticker.period_ns, tick.woke_ns))
            meter.ticking = meter.ticking or len(meter.ticks) == 1
            if meter.daemon is not None and meter.daemon.pipeline is not None:
                meter.queue_depth.append(len(meter.daemon.pipeline.queue))
            return tick

        Ticker.next = next_tick  # type: ignore[method-assign,assignment]
        from driftd.runtime import Daemon

        request_stop = Daemon.request_stop

        def stop(daemon: Daemon, reason: str) -> None:
            meter.ticking = False
            request_stop(daemon, reason)

        Daemon.request_stop = stop  # type: ignore[method-assign]
        from driftd.pipeline import Pipeline

        detect = Pipeline.detect_fixes

        def timed_detect(pipeline: Pipeline, frame: Any) -> Any:
            t0 = time.monotonic_ns()
            try:
                return detect(pipeline, frame)
            finally:
                if threading.get_ident() != meter.thread_id:
                    meter.detections.append((t0, time.monotonic_ns()))

        Pipeline.detect_fixes = timed_detect  # type: ignore[method-assign]
        fuse_due = Pipeline.fuse_due

        def counted_fuse_due(pipeline: Pipeline, now_ns: int, more: Any = None) -> Any:
            fused = fuse_due(pipeline, now_ns, more)
            if meter.ticking:
                meter.batch_sizes.append(len(fused))
            if fused:
                meter.parts.append("fusion")
            return fused

        Pipeline.fuse_due = counted_fuse_due  # type: ignore[method-assign]
        for method, part in (("run_taps", "radius tap"), ("prepare_estimate", "prepare")):
            if hasattr(Pipeline, method):  # a tree without them (the --compare baseline) does that work elsewhere
                setattr(Pipeline, method, self._labelled(getattr(Pipeline, method), part))
        gc.callbacks.append(self._on_gc)

    def _labelled(self, method: Any, part: str) -> Any:
        """``method`` noting ``part`` in the callback it runs in (slow callbacks are listed by task and parts)."""
        parts = self.parts

        def labelled(*args: Any) -> Any:
            parts.append(part)
            return method(*args)

        return labelled

    def _on_gc(self, phase: str, info: dict[str, Any]) -> None:
        if not self.ticking:  # the start-up's collection before the freeze, the shutdown's after it
            return
        tid = threading.get_ident()
        if phase == "start":
            self._gc_start[tid] = time.monotonic_ns()
        else:
            t0 = self._gc_start.pop(tid, None)
            if t0 is not None:
                self.gcs.append((t0, time.monotonic_ns(), int(info["generation"]), tid == self.thread_id))

    def report(self, period_ns: int, late_ns: int, spin_ns: int) -> dict[str, Any]:
        d = np.asarray(self.durations or [0], dtype=np.int64)
        c = np.asarray(self.control or [0], dtype=np.int64)
        w = np.asarray(self.tick_work or [0], dtype=np.int64)
        b = np.asarray(self.batch_sizes or [0], dtype=np.int64)
        b = b[b > 0] if (b > 0).any() else b
        q = np.asarray(self.queue_depth or [0], dtype=np.int64)
        by_name: dict[str, list[tuple[int, int]]] = defaultdict(list)
        for t0, t1, name, cpu in self.slow:
            by_name[name].append((t1 - t0, cpu))
        slow = {k: {"n": len(v), "max_ms": _ms(max(w for w, _ in v)),
                    "cpu_over_slow": sum(c > self.slow_ns for _, c in v), "cpu_max_ms": _ms(max(c for _, c in v))}
                for k, v in sorted(by_name.items(), key=lambda kv: -len(kv[1]))}
        return {"callbacks": {"n": len(self.durations), "p99_ms": _ms(np.percentile(d, 99)),
                              "p999_ms": _ms(np.percentile(d, 99.9)), "max_ms": _ms(d.max()),
                              "over_slow": int((d > self.slow_ns).sum())},
                "control_step": {"n": len(self.control), "p99_ms": _ms(np.percentile(c, 99)), "max_ms": _ms(c.max())},
                "tick_work": {"p50_ms": _ms(np.percentile(w, 50)), "p99_ms": _ms(np.percentile(w, 99)),
                              "max_ms": _ms(w.max()), "over_slow": int((w > self.slow_ns).sum())},
                "fusion_batches": {"n": len(b), "size_p50": float(np.percentile(b, 50)),
                                   "size_p99": float(np.percentile(b, 99)), "size_max": int(b.max())},
                "queue_depth_at_tick": {"p50": float(np.percentile(q, 50)), "p99": float(np.percentile(q, 99)),
                                        "max": int(q.max())},
                "slow_by_name": slow, "late_ticks": self._attribute(period_ns, late_ns, spin_ns),
                "gc": self._gc_report()}

    def _attribute(self, period_ns: int, late_ns: int, spin_ns: int) -> dict[str, Any]:
        """Each late tick's cause: what the loop's thread ran while the tick waited (from its wake-up's
        ``spin_ns`` lead up to when it ran), else a detection on its thread then (the GIL's other holder), else
        'outside' (nothing of the daemon's: kernel, host)."""
        ticks = np.asarray(self.ticks or [(0, 0)], dtype=np.int64)
        late = ticks[:, 1] - ticks[:, 0]
        err = np.where(late >= period_ns, late % period_ns, late)
        slow = sorted((t0, t1, n) for t0, t1, n, _ in self.slow if n != CONTROL_TASK)
        gcs = [g for g in self.gcs if g[3]]
        causes: dict[str, int] = defaultdict(int)
        first_s = None
        for (due, woke), e in zip(ticks, err, strict=True):
            if e <= late_ns and woke - due < period_ns:
                continue
            lo = due - spin_ns
            hit = next((n for t0, t1, n in slow if t0 < woke and t1 > lo), None)
            if hit is None and any(g0 < woke and g1 > lo for g0, g1, _, _ in gcs):
                hit = "gc"
            if hit is None and any(d0 < woke and d1 > lo for d0, d1 in self.detections):
                hit = "detection thread"
            causes[hit or "outside"] += 1
            if first_s is None:
                first_s = round((due - ticks[0, 0]) / 1e9, 2)
        return {"n": int(sum(causes.values())), "by_cause": dict(causes), "first_at_s": first_s,
                "n_first_second": int(((err > late_ns) & (ticks[:, 0] - ticks[0, 0] < 1_000_000_000)).sum())}

    def _gc_report(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for gen in (0, 1, 2):
            for on_loop in (True, False):
                ds = [t1 - t0 for t0, t1, g, lp in self.gcs if g == gen and lp == on_loop]
                if ds:
                    out[f"gen{gen}_{'loop' if on_loop else 'other'}"] = {"n": len(ds), "max_ms": _ms(max(ds))}
        return out


def _name(handle: asyncio.events.Handle) -> str:
    cb = handle._callback  # type: ignore[attr-defined]
    owner = getattr(cb, "__self__", None)
    if isinstance(owner, asyncio.Task):
        return owner.get_name()
    return getattr(cb, "__qualname__", type(cb).__name__)


def _ms(v: float) -> float:
    return round(float(v) / 1e6, 4)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--fifo", type=int, default=50, help="loop.realtime_priority (0: SCHED_OTHER)")
    ap.add_argument("--cpu", type=int, default=0, help="loop.cpu (-1: not pinned)")
    ap.add_argument("--slow-us", type=float, default=300.0, help="a callback longer than this is listed")
    ap.add_argument("--late-us", type=float, default=1000.0, help="a tick later than this is attributed")
    ap.add_argument("--spin-us", type=float, help="loop.spin_s (default: the config's)")
    ap.add_argument("--no-meter", action="store_true", help="time nothing (the CPU share without the meter's cost)")
    ap.add_argument("--switch-us", type=float, help="sys.setswitchinterval (default: the daemon's own choice)")
    args = ap.parse_args()
    if args.switch_us is not None:
        import sys

        sys.setswitchinterval(args.switch_us / 1e6)

    import driftd
    from driftd.config import load
    from driftd.runtime import Daemon
    from hal.clock import MonotonicClock, run

    loop_keys: dict[str, Any] = {"realtime_priority": args.fifo, "cpu": args.cpu}
    if args.spin_us is not None:
        loop_keys["spin_s"] = args.spin_us / 1e6
    cfg = load(None, {"telemetry": {"enabled": False}, "loop": loop_keys})
    spin_ns = int(cfg.loop.spin_s * 1e9)
    meter = LoopMeter(int(args.slow_us * 1e3))
    if not args.no_meter:
        meter.install()
    daemon = Daemon(cfg, MonotonicClock(spin_ns=spin_ns), seed=args.seed, duration_s=args.seconds)
    meter.daemon = daemon
    summary = run(daemon.run(), MonotonicClock(spin_ns=spin_ns))
    out = {"driftd_file": driftd.__file__, "seconds": args.seconds, "fifo": args.fifo, "cpu": args.cpu,
           "spin_us": spin_ns / 1e3, "control": summary.get("control"), "process": summary.get("process"),
           "circles": summary.get("circles"), "truth": summary.get("truth"), "mode_final": summary.get("mode_final"),
           "faults": summary.get("faults"), "late_fixes": (summary.get("estimator") or {}).get("late"),
           "queue_max_depth": daemon.pipeline.queue.max_depth if daemon.pipeline is not None else None,
           **meter.report(int(cfg.loop.period_s * 1e9), int(args.late_us * 1e3), spin_ns)}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
