"""Benchmark: a real-time daemon run on the simulated car: resident memory over time, CPU share, the simulator's part.

The shipped sim config (every sensor a mock, telemetry off: no Zenoh port taken on a shared machine) runs at real
time on :class:`hal.clock.MonotonicClock`, in this process, pinned to ``--cpu`` (default core 0). Meanwhile:

- ``VmRSS`` (``/proc/self/status``) is sampled every ``--interval`` seconds; the figures are the start-up value
  (first sample after ``--warmup-s``), the end, the peak, and the least-squares slope after the warm-up (MB/h);
- the simulator's own CPU time is metered apart: every entry into the world (physics, truth) and the mocks
  (sensor models, the D435i renderer, the actuator model) adds its thread CPU time (outermost call only) to a
  counter, so ``cpu_share`` (the run summary's: every thread's CPU over the wall) splits into simulator and driftd;
- the run summary's sensor-to-command latency, tick compute and loop timing are printed beside them.

    taskset -c 0 python bench/bench_memory.py --seconds 600 [--fifo 50] [--mlock] [--json]
"""

from __future__ import annotations

import argparse
import asyncio
import ctypes
import functools
import json
import os
import time
from typing import Any

import numpy as np

from driftd.config import load
from driftd.runtime import Daemon
from hal.clock import MonotonicClock, run
from hal.units import NS_PER_S

MCL_CURRENT, MCL_FUTURE = 1, 2


class SimMeter:
    """Thread CPU time spent inside the wrapped simulator methods (the outermost call counts, nested ones not)."""

    def __init__(self) -> None:
        self.cpu_ns = 0
        self.calls = 0
        self._depth = 0

    def wrap(self, cls: type, name: str) -> None:
        f = getattr(cls, name)
        meter = self

        @functools.wraps(f)
        def metered(*args: Any, **kwargs: Any) -> Any:
            if meter._depth:
                return f(*args, **kwargs)
            meter._depth = 1
            t = time.thread_time_ns()
            try:
                return f(*args, **kwargs)
            finally:
                meter.cpu_ns += time.thread_time_ns() - t
                meter.calls += 1
                meter._depth = 0

        setattr(cls, name, metered)

    def install(self) -> None:
        from hal.mock.actuator import MockActuator
        from hal.mock.delivery import SampleScheduler
        from hal.mock.imu import MockImuSource
        from hal.mock.pose import MockPoseSource
        from hal.mock.rgbd import MockRgbdSource
        from hal.sim.world import SimWorld

        for cls, names in ((SimWorld, ("state_at", "now", "apply_command", "truth_at")),
                           (SampleScheduler, ("_sample",)),
                           (MockActuator, ("apply", "_feedback")), (MockImuSource, ("_gyro", "_heading")),
                           (MockPoseSource, ("_produce",)), (MockRgbdSource, ("_produce",))):
            for name in names:
                self.wrap(cls, name)


def vm_rss_kb() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return 0


def steal_ticks(cpu: int) -> int:
    """The ``steal`` column (USER_HZ ticks) of ``cpu``'s line in /proc/stat (of all CPUs when cpu < 0)."""
    name = f"cpu{cpu}" if cpu >= 0 else "cpu"
    with open("/proc/stat") as f:
        for line in f:
            parts = line.split()
            if parts and parts[0] == name:
                return int(parts[8])
    return 0


async def measure(daemon: Daemon, interval_s: float, samples: list[tuple[float, int]]) -> dict[str, Any]:
    clock = daemon.clock
    t0 = clock.now_ns()

    async def sampler() -> None:
        k = 0
        while True:
            samples.append(((clock.now_ns() - t0) / NS_PER_S, vm_rss_kb()))
            k += 1
            await clock.sleep_until(t0 + int(k * interval_s * NS_PER_S))

    task = asyncio.get_running_loop().create_task(sampler())
    try:
        summary = await daemon.run()
    finally:
        task.cancel()
    samples.append(((clock.now_ns() - t0) / NS_PER_S, vm_rss_kb()))
    return summary


def rss_figures(samples: list[tuple[float, int]], warmup_s: float) -> dict[str, Any]:
    t = np.array([s[0] for s in samples])
    mb = np.array([s[1] for s in samples]) / 1024.0
    after = t >= warmup_s
    slope = None
    if after.sum() >= 3:
        slope = float(np.polyfit(t[after], mb[after], 1)[0]) * 3600.0
    start = float(mb[after][0]) if after.any() else None
    return {"rss_first_mb": round(float(mb[0]), 1), "rss_startup_mb": None if start is None else round(start, 1),
            "rss_end_mb": round(float(mb[-1]), 1), "rss_peak_mb": round(float(mb.max()), 1),
            "rss_end_minus_startup_mb": None if start is None else round(float(mb[-1]) - start, 1),
            "rss_slope_mb_per_h": None if slope is None else round(slope, 2), "samples": len(samples)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=600.0)
    ap.add_argument("--interval", type=float, default=5.0, help="RSS sample period, s")
    ap.add_argument("--warmup-s", type=float, default=60.0, help="start-up: RSS and slope from here on")
    ap.add_argument("--cpu", type=int, default=0, help="pin the whole process to this core (-1: leave)")
    ap.add_argument("--fifo", type=int, default=0, help="loop.realtime_priority (SCHED_FIFO), 0 = off")
    ap.add_argument("--mlock", action="store_true", help="mlockall(MCL_CURRENT | MCL_FUTURE) before the run")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--no-sim-meter", action="store_true", help="do not meter the simulator (its wrappers cost "
                    "~1 us per call)")
    ap.add_argument("--tolerant", action="store_true", help="supervisor position_lost_s 1.0 and "
                    "max_consecutive_misses 1000: this VM's loop stalls would otherwise stop the drift in seconds")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--rss-series", action="store_true", help="print every RSS sample")
    args = ap.parse_args()
    if args.cpu >= 0:
        os.sched_setaffinity(0, {args.cpu})
    if args.mlock:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
            raise SystemExit(f"mlockall refused: {os.strerror(ctypes.get_errno())}")
    meter = SimMeter()
    if not args.no_sim_meter:
        meter.install()
    over: dict[str, Any] = {"telemetry": {"enabled": False}, "run": {"status_interval_s": 5.0}}
    if args.fifo:
        over["loop"] = {"realtime_priority": args.fifo}
    if args.tolerant:
        over["controller"] = {"supervisor": {"position_lost_s": 1.0, "max_consecutive_misses": 1000}}
    cfg = load(None, over)
    daemon = Daemon(cfg, MonotonicClock(spin_ns=int(cfg.loop.spin_s * NS_PER_S)), seed=args.seed,
                    duration_s=args.seconds)
    samples: list[tuple[float, int]] = []
    steal0, wall0 = steal_ticks(args.cpu), time.monotonic_ns()
    summary = run(measure(daemon, args.interval, samples), daemon.clock)
    wall_s = (time.monotonic_ns() - wall0) / NS_PER_S
    steal_s = (steal_ticks(args.cpu) - steal0) / os.sysconf("SC_CLK_TCK")
    proc, ctl = summary["process"], summary["control"]
    cpu_s = proc["cpu_user_s"] + proc["cpu_system_s"]
    sim_s = meter.cpu_ns / NS_PER_S
    out = {"bench": "memory", "utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()), "seconds": args.seconds,
           "cpu": args.cpu, "fifo": args.fifo, "mlock": args.mlock, "tolerant": args.tolerant,
           **rss_figures(samples, args.warmup_s),
           "cpu_share": proc["cpu_share"], "cpu_s": round(cpu_s, 2),
           "sim_cpu_s": None if args.no_sim_meter else round(sim_s, 2),
           "sim_cpu_share": None if args.no_sim_meter else round(sim_s / summary["wall_s"], 4),
           "driftd_cpu_share": None if args.no_sim_meter else round((cpu_s - sim_s) / summary["wall_s"], 4),
           "sim_calls": meter.calls, "steal_s": round(steal_s, 2), "wall_s": round(wall_s, 1),
           "control": ctl, "mode_final": summary["mode_final"], "faults": summary["faults"],
           "circles": summary["circles"]}
    print(f"real-time daemon run, {args.seconds:.0f} s, core {args.cpu}, fifo {args.fifo}, mlock {args.mlock}, "
          f"tolerant {args.tolerant}, seed {args.seed} ({out['utc']} UTC)")
    print("| figure | value |\n|---|---|")
    for k in ("rss_first_mb", "rss_startup_mb", "rss_end_mb", "rss_peak_mb", "rss_end_minus_startup_mb",
              "rss_slope_mb_per_h", "cpu_share", "sim_cpu_share", "driftd_cpu_share", "steal_s", "mode_final",
              "faults", "circles"):
        print(f"| {k} | {out[k]} |")
    for k, v in ctl.items():
        print(f"| control.{k} | {v} |")
    if args.rss_series:
        print("rss (s, MB): " + ", ".join(f"{t:.0f} {kb / 1024:.1f}" for t, kb in samples))
    if args.json:
        print(json.dumps({**out, "rss_series": [(round(t, 1), kb) for t, kb in samples]}))


if __name__ == "__main__":
    main()
