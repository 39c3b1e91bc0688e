"""What the flight recorder and telemetry cost the control tick: p99 of the tick's compute, on vs off.

    /work/venv/bin/python bench/bench_recording.py                  # 30 s virtual-time runs, 2 rounds
    /work/venv/bin/python bench/bench_recording.py --realtime 10    # plus 10 s real-time runs (period error)

Setup (the same for both): the default simulated car, seed 1, in virtual time. "off": telemetry off, no recording.
"on": telemetry on (Zenoh on a free loopback port) and ``--record``. The figure is the control task's whole tick
work: from the ticker's wake-up to the task's next wait (Pipeline.control, the actuator send, the summary
collector, the telemetry taps, the recorder hand-off: the observers), measured with perf_counter_ns in the process (the
CPU time is real even when the clock is virtual). The recorder's encoding and writing run in their own task, after
the tick: its cost shows in the wall time and, in real time, in the period error. Target: ratio on/off <= 1.2.
"""

from __future__ import annotations

import argparse
import socket
import tempfile
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

import driftd.runtime as runtime
from driftd.config import load
from driftd.timing import Ticker
from hal.clock import MonotonicClock, VirtualClock, perf_ns, run


class _TimedTicker(Ticker):
    """Records the time between one ``next()`` returning and the next call: the control task's tick work."""

    work_ns: ClassVar[list[int]] = []

    def __init__(self, *a: Any, **kw: Any) -> None:
        super().__init__(*a, **kw)
        self._returned: int | None = None

    async def next(self) -> Any:
        if self._returned is not None:
            _TimedTicker.work_ns.append(perf_ns() - self._returned)
        tick = await super().next()
        self._returned = perf_ns()
        return tick


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def one(on: bool, duration_s: float, realtime: bool, tmp: Path) -> dict[str, Any]:
    over: dict[str, Any] = {"telemetry": {"enabled": on, "listen": [f"tcp/127.0.0.1:{_free_port()}"]}}
    cfg = load(None, over)
    clock = MonotonicClock(spin_ns=int(cfg.loop.spin_s * 1e9)) if realtime else VirtualClock()
    record = str(tmp / f"bench-{'rt' if realtime else 'vt'}.mcap") if on else None
    _TimedTicker.work_ns = []
    saved = runtime.Ticker
    runtime.Ticker = _TimedTicker
    try:
        daemon = runtime.Daemon(cfg, clock, seed=1, duration_s=duration_s, record=record)
        summary = run(daemon.run(), clock)
    finally:
        runtime.Ticker = saved
    w = np.array(_TimedTicker.work_ns[50:], dtype=float) / 1e6  # skip the start-up ticks
    out = {"p50_ms": float(np.percentile(w, 50)), "p99_ms": float(np.percentile(w, 99)),
           "control_p99_ms": summary["control"]["tick_compute_p99_ms"], "wall_s": summary["wall_s"],
           "period_error_p99_ms": summary["control"]["period_error_p99_ms"],
           "misses": summary["control"]["deadline_misses"]}
    if daemon.recorder is not None:
        out["recorder"] = daemon.recorder.counters()
        out["file_mb"] = Path(record).stat().st_size / 1e6
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=30.0, help="virtual seconds per run")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--realtime", type=float, default=0.0, metavar="SECONDS", help="also real-time runs this long")
    args = ap.parse_args(argv)
    import logging

    import structlog

    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))
    tmp = Path(tempfile.mkdtemp(prefix="bench-rec-"))
    modes = [("virtual", False, args.duration)] + ([("real time", True, args.realtime)] if args.realtime else [])
    for name, realtime, dur in modes:
        res: dict[bool, list[dict[str, Any]]] = {False: [], True: []}
        for _ in range(args.rounds if not realtime else 1):
            for on in (False, True):
                res[on].append(one(on, dur, realtime, tmp))
        print(f"\n## {name}, {dur:g} s per run, {len(res[True])} round(s)\n")
        print("| setup | tick work p50 ms | tick work p99 ms | Pipeline.control p99 ms | period error p99 ms |"
              " misses | wall s |")
        print("|---|---|---|---|---|---|---|")
        for on in (False, True):
            for r in res[on]:
                print(f"| {'telemetry + recording' if on else 'off'} | {r['p50_ms']:.4f} | {r['p99_ms']:.4f} | "
                      f"{r['control_p99_ms']} | {r['period_error_p99_ms']} | {r['misses']} | {r['wall_s']} |")
        p_off = float(np.median([r["p99_ms"] for r in res[False]]))
        p_on = float(np.median([r["p99_ms"] for r in res[True]]))
        last = res[True][-1]
        print(f"\ntick work p99 ratio on/off: {p_on / p_off:.3f} (target <= 1.2); recorder {last['recorder']}, "
              f"file {last['file_mb']:.1f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
