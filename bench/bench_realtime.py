"""Benchmark: the 100 Hz loop's punctuality per loop design, with every late tick attributed to its cause.

Each variant runs in its own process pinned to core 0 (so SCHED_FIFO and mlockall never leak into the next one);
``--hog`` runs a busy process pinned to core 1 meanwhile. Variants (``--variants``, comma-separated,
``name=SECONDS`` overrides ``--seconds`` for one of them)::

    busy      a loop that only reads the clock: every gap is time the process did not run (the floor)
    naive     await asyncio.sleep(period) per tick (relative sleep: drifts, never skips)
    ticker    driftd.timing.Ticker on hal.clock.MonotonicClock (absolute deadlines, spin before each one)
    thread    a dedicated thread: time.sleep to (deadline - spin), then spin (no event loop, no GIL contention)
    +fifo     SCHED_FIFO priority 50 for the loop (the process, or the loop thread)
    +mlock    mlockall(MCL_CURRENT | MCL_FUTURE) first (no page fault on the loop's path)

    taskset -c 0 python bench/bench_realtime.py --seconds 600 --hog \\
        --variants busy=120,naive=120,ticker=120,ticker+fifo=120,ticker+fifo+mlock,thread+fifo+mlock=120 --json

Figures per variant: period error (wake-up - deadline; for ``naive``: - the time it asked for) p50/p99/max,
missed deadlines (slots of the absolute 100 Hz grid with no tick), the rate, and the late ticks (> 1 ms)
*attributed*: around every late tick the loop's own ``/proc/thread-self/schedstat`` run-delay (ns: time it was
runnable while another task of this VM held core 0: "our scheduling") and the ``steal`` column of ``/proc/stat``'s
``cpu0`` line (the host ran something else on this vCPU; 10 ms units, accounted at the next scheduler tick, so the
window reaches 8 ms past the wake-up). A late tick is "runqueue" when the run-delay covers half its lateness, else
"steal" when the window holds steal, else "unattributed". ``steal_base_share`` is how often the same window holds
steal around an on-time tick: the chance coincidence to compare with.

Every tick reads both files once (~10 us, in every variant alike), after the wake-up time is taken.

``--compare`` (issue 17: the daemon against its machine's floor, in one session): in rounds, interleaved, the C
floor (``cyclictest -t1 -a0 -p80 -m -i10000``, Debian's rt-tests), the bare Ticker + SCHED_FIFO (this tree's, and
the baseline tree's with its own spin), and the daemon on the simulated car (bench/rt_daemon.py: loop on core 0,
SCHED_FIFO 50, telemetry off) for ``--minutes`` each, the baseline tree's daemon first, then this tree's::

    python bench/bench_realtime.py --compare --minutes 10            # ~30 min: 2 daemons + 3 rounds of floors
    python bench/bench_realtime.py --compare --minutes 10 --base main --floor-s 60 --json
    python bench/bench_realtime.py --compare --minutes 2 --no-meter   # the CPU shares without the meter's cost

The baseline is ``git archive`` of ``--base`` (default: the merge-base with main) into a temporary directory,
imported through ``PYTHONPATH``. Printed: one row per run, then the ratios the issue asks for: the daemon's p99
period error against the bare Ticker's (median of the rounds), its misses against the bare Ticker's over the same
time, and the daemon's CPU share (all its threads; with the simulated world in its own process, that process's
share is its own column: on the car there is no simulator) against the baseline's.
"""

from __future__ import annotations

import argparse
import asyncio
import ctypes
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

PERIOD_NS = 10_000_000
LATE_NS = 1_000_000          # the target: p99 period error <= 1 ms
AFTER_NS = 8_000_000         # steal is accounted at the next scheduler tick (HZ 250: 4 ms): look 2 ticks further
LOOP_CPU = 0
WITNESS_GAP_NS = 500_000
HOG_CPU = 1
FIFO_PRIORITY = 50
MCL_CURRENT, MCL_FUTURE = 1, 2
PR_SET_TIMERSLACK = 29
CLK_TCK = os.sysconf("SC_CLK_TCK")
BASES = ("busy", "naive", "ticker", "thread")
DEFAULT_VARIANTS = "busy,naive,naive+fifo,ticker,ticker+fifo,ticker+fifo+mlock,thread,thread+fifo,thread+fifo+mlock"


# ---------------------------------------------------------------------------------------------------- sampling


class Trace:
    """Per-tick records and counter samples of one loop. Open in the thread that runs the loop."""

    def __init__(self) -> None:
        self._stat = os.open("/proc/stat", os.O_RDONLY)
        self._sched = os.open("/proc/thread-self/schedstat", os.O_RDONLY)
        self.deadline: list[int] = []   # when the tick was due (before any skip)
        self.woke: list[int] = []
        self.s_t: list[int] = []        # sample time
        self.s_steal: list[int] = []    # cpu0 steal, USER_HZ ticks
        self.s_irq: list[int] = []      # cpu0 irq + softirq, USER_HZ ticks
        self.s_exec: list[int] = []     # this thread's run time, ns
        self.s_rd: list[int] = []       # this thread's run-queue wait, ns

    def sample(self) -> None:
        t = time.monotonic_ns()
        cpu0 = os.pread(self._stat, 256, 0).split(b"\n", 2)[1].split()
        ex, rd, _ = os.pread(self._sched, 64, 0).split()
        self.s_t.append(t)
        self.s_steal.append(int(cpu0[8]))
        self.s_irq.append(int(cpu0[6]) + int(cpu0[7]))
        self.s_exec.append(int(ex))
        self.s_rd.append(int(rd))

    def tick(self, deadline_ns: int, woke_ns: int) -> None:
        self.deadline.append(deadline_ns)
        self.woke.append(woke_ns)
        self.sample()

    def close(self) -> None:
        os.close(self._stat)
        os.close(self._sched)


# ---------------------------------------------------------------------------------------------------- loops


def loop_busy(seconds: float, tr: Trace) -> None:
    """Reads the clock as fast as it can; a gap > 1 ms is a 'tick' due at the gap's start, woken at its end."""
    end = time.monotonic_ns() + int(seconds * 1e9)
    last = time.monotonic_ns()
    next_sample = last
    tr.sample()
    while last < end:
        now = time.monotonic_ns()
        if now - last > LATE_NS:
            tr.tick(last, now)
        elif now >= next_sample:
            tr.sample()
            next_sample = now + PERIOD_NS
        last = now


async def _naive(seconds: float, tr: Trace) -> None:
    end = time.monotonic_ns() + int(seconds * 1e9)
    while True:
        asked = time.monotonic_ns()
        if asked >= end:
            return
        await asyncio.sleep(PERIOD_NS / 1e9)
        tr.tick(asked + PERIOD_NS, time.monotonic_ns())


async def _ticker(seconds: float, tr: Trace, spin_ns: int) -> None:
    from driftd.timing import Ticker
    from hal.clock import MonotonicClock

    clock = MonotonicClock(spin_ns=spin_ns)
    t = Ticker(clock, PERIOD_NS)
    end = clock.now_ns() + int(seconds * 1e9)
    while clock.now_ns() < end:
        tick = await t.next()
        tr.tick(tick.deadline_ns - tick.missed_before * PERIOD_NS, tick.woke_ns)


def loop_thread(seconds: float, tr_box: list[Trace], spin_ns: int, fifo: bool, errors: list[str]) -> None:
    """The dedicated loop thread: its own SCHED_FIFO (per thread on Linux), no timer slack, sleep then spin."""
    try:
        if fifo:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(FIFO_PRIORITY))
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_TIMERSLACK, 1, 0, 0, 0)
        tr = Trace()
        tr_box.append(tr)
        t0 = time.monotonic_ns()
        end = t0 + int(seconds * 1e9)
        k = 0
        while True:
            deadline = t0 + k * PERIOD_NS
            if deadline >= end:
                return
            rest = deadline - spin_ns - time.monotonic_ns()
            if rest > 0:
                time.sleep(rest / 1e9)
            now = time.monotonic_ns()
            while now < deadline:
                now = time.monotonic_ns()
            tr.tick(deadline, now)
            k = max(k + 1, (now - t0) // PERIOD_NS + 1)  # skip the slots already past: never burst
    except OSError as exc:
        errors.append(str(exc))


def run_worker(variant: str, seconds: float, spin_ns: int, thread_spin_ns: int) -> dict[str, Any]:
    base, *mods = variant.split("+")
    os.sched_setaffinity(0, {LOOP_CPU})
    setup: list[str] = []
    if "mlock" in mods:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
            raise OSError(ctypes.get_errno(), "mlockall refused")
        setup.append("mlockall")
    if "fifo" in mods and base != "thread":
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(FIFO_PRIORITY))
        setup.append(f"SCHED_FIFO {FIFO_PRIORITY}")
    t_start = time.monotonic_ns()
    if base == "busy":
        tr = Trace()
        loop_busy(seconds, tr)
    elif base == "naive":
        tr = Trace()
        asyncio.run(_naive(seconds, tr))
    elif base == "ticker":
        tr = Trace()
        asyncio.run(_ticker(seconds, tr, spin_ns))
    elif base == "thread":
        box: list[Trace] = []
        errors: list[str] = []
        th = threading.Thread(target=loop_thread, args=(seconds, box, thread_spin_ns, "fifo" in mods, errors),
                              name="loop", daemon=True)
        th.start()
        th.join()
        if errors or not box:
            raise OSError(f"thread loop failed: {errors}")
        tr = box[0]
        if "fifo" in mods:
            setup.append(f"SCHED_FIFO {FIFO_PRIORITY} (thread)")
    else:
        raise ValueError(f"unknown variant {variant!r}: base must be one of {BASES}")
    wall_ns = time.monotonic_ns() - t_start
    tr.close()
    out = analyse(base, tr, wall_ns)
    out.update(variant=variant, seconds=seconds, setup=setup,
               spin_us=(thread_spin_ns if base == "thread" else spin_ns if base == "ticker" else 0) / 1e3)
    return out


# ---------------------------------------------------------------------------------------------------- analysis


@dataclass
class Attribution:
    runqueue: int = 0
    steal: int = 0
    unattributed: int = 0
    late_ms: float = 0.0
    rd_ms: float = 0.0
    steal_ms: float = 0.0
    misses: dict[str, int] = field(default_factory=lambda: {"runqueue": 0, "steal": 0, "unattributed": 0})


def analyse(base: str, tr: Trace, wall_ns: int) -> dict[str, Any]:
    st = np.asarray(tr.s_t, dtype=np.int64)
    steal = np.asarray(tr.s_steal, dtype=np.int64)
    rd = np.asarray(tr.s_rd, dtype=np.int64)
    woke = np.asarray(tr.woke, dtype=np.int64)
    due = np.asarray(tr.deadline, dtype=np.int64)
    jiffy_ns = 1e9 / CLK_TCK
    run = {"wall_s": round(wall_ns / 1e9, 3),
           "steal_ms": round(float(steal[-1] - steal[0]) * jiffy_ns / 1e6, 1) if len(steal) else None,
           "steal_share": round(float(steal[-1] - steal[0]) * jiffy_ns / wall_ns, 4) if len(steal) else None,
           "irq_ms": round(float(tr.s_irq[-1] - tr.s_irq[0]) * jiffy_ns / 1e6, 1) if tr.s_irq else None,
           "run_delay_ms": round(float(rd[-1] - rd[0]) / 1e6, 1) if len(rd) else None,
           "cpu_ms": round((tr.s_exec[-1] - tr.s_exec[0]) / 1e6, 1) if tr.s_exec else None}
    if len(woke) == 0:
        return {**run, "ticks": 0}
    late = woke - due
    # Each tick's sample comes right after its wake-up; the window opens at the sample before the deadline.
    i_before = np.clip(np.searchsorted(st, due, side="right") - 1, 0, len(st) - 1)
    i_at = np.clip(np.searchsorted(st, woke, side="left"), 0, len(st) - 1)
    i_after = np.clip(np.searchsorted(st, woke + AFTER_NS, side="left"), 0, len(st) - 1)
    rd_d = rd[i_at] - rd[i_before]
    steal_d = steal[i_after] - steal[i_before]
    missed = np.maximum(late // PERIOD_NS, 0) if base != "busy" else np.zeros_like(late)
    a = Attribution()
    is_late = late > LATE_NS
    events = []
    for j in np.flatnonzero(is_late):
        cause = "runqueue" if rd_d[j] >= late[j] // 2 else "steal" if steal_d[j] > 0 else "unattributed"
        events.append([int(due[j]), int(woke[j]), cause, int(missed[j])])
        setattr(a, cause, getattr(a, cause) + 1)
        a.late_ms += late[j] / 1e6
        a.rd_ms += rd_d[j] / 1e6
        a.steal_ms += steal_d[j] * jiffy_ns / 1e6
        if missed[j] > 0:
            a.misses[cause] += int(missed[j])
    on_time = ~is_late
    base_share = float(np.mean(steal_d[on_time] > 0)) if on_time.any() else None
    late_share = float(np.mean(steal_d[is_late] > 0)) if is_late.any() else None
    out: dict[str, Any] = {**run, "late_ticks": int(is_late.sum()),
                           "late_cause": {"runqueue": a.runqueue, "steal": a.steal, "unattributed": a.unattributed},
                           "late_total_ms": round(a.late_ms, 1), "late_run_delay_ms": round(a.rd_ms, 1),
                           "late_steal_ms": round(a.steal_ms, 1),
                           "late_with_steal_share": None if late_share is None else round(late_share, 3),
                           "steal_base_share": None if base_share is None else round(base_share, 3),
                           "longest_ms": round(float(late.max()) / 1e6, 2), "events": events,
                           "span_ns": [int(st[0]), int(st[-1])]}
    if base == "busy":
        out.update(gaps_over_1ms=len(late), gaps_over_2ms=int((late > 2_000_000).sum()),
                   lost_ms=round(float(late.sum()) / 1e6, 1), lost_share=round(float(late.sum()) / wall_ns, 4))
        return out
    n = len(woke)
    span = int(woke[-1] - woke[0])
    if base == "naive":
        grid_misses = max(int((woke[-1] - (due[0] - PERIOD_NS)) // PERIOD_NS) - n, 0)  # slots with no tick
    else:
        grid_misses = int(missed.sum())
    err = np.where(missed > 0, late - missed * PERIOD_NS, late)  # against the re-gridded deadline (as the daemon)
    out.update(ticks=n, rate_hz=round((n - 1) / (span / 1e9), 3) if span > 0 else None,
               p50_ms=round(float(np.percentile(err, 50)) / 1e6, 4),
               p99_ms=round(float(np.percentile(err, 99)) / 1e6, 4),
               max_ms=round(float(err.max()) / 1e6, 3), misses=grid_misses, miss_cause=a.misses)
    if base == "naive":
        out["behind_grid_ms"] = round(float(woke[-1] - (due[0] - PERIOD_NS) - (n) * PERIOD_NS) / 1e6, 1)
    return out


# ---------------------------------------------------------------------------------------------------- driver


HOG_CODE = """
import os, sys, time
os.sched_setaffinity(0, {%d})
out = open(sys.argv[1], "w", buffering=1)
sched = os.open("/proc/thread-self/schedstat", os.O_RDONLY)
def rd():
    return int(os.pread(sched, 64, 0).split()[1])
last = time.monotonic_ns()
last_rd = rd()
while True:
    now = time.monotonic_ns()
    if now - last > %d:
        r = rd()
        out.write(f"{last} {now} {r - last_rd}\\n")
        last_rd = r
        now = time.monotonic_ns()
    last = now
"""


def start_hog(gap_file: str) -> subprocess.Popen[bytes]:
    """The hog on core 1 is also the witness: it writes every gap > 0.5 ms it sees, with its own run-queue wait."""
    return subprocess.Popen([sys.executable, "-c", HOG_CODE % (HOG_CPU, WITNESS_GAP_NS), gap_file])


def hog_gaps(gap_file: str) -> np.ndarray:
    """(start_ns, end_ns, explained) of every witness gap; explained = 1 when its own run-queue wait covers half
    (another task of this VM ran on core 1)."""
    rows = []
    with open(gap_file) as f:
        for line in f:
            parts = line.split()
            if len(parts) == 3:
                a, b, r = map(int, parts)
                rows.append((a, b, int(r >= (b - a) // 2)))
    return np.asarray(rows, dtype=np.int64).reshape(-1, 3)


def vm_wide(result: dict[str, Any], all_gaps: np.ndarray) -> None:
    """Reclassify the variant's unexplained late ticks that overlap (>= half) a witness gap on the other vCPU:
    both vCPUs stopped at once, which no guest task can do: the host. ``witness_ran_share``: how much of the
    variant's run the witness actually ran (other tasks on core 1 take the rest; the class is only as good as it)."""
    events = result.pop("events", None)
    span = result.pop("span_ns", None)
    if not events or "late_cause" not in result or span is None:
        return
    t_a, t_b = span
    inside = all_gaps[(all_gaps[:, 1] > t_a) & (all_gaps[:, 0] < t_b)]
    lost = np.minimum(inside[:, 1], t_b) - np.maximum(inside[:, 0], t_a)
    result["witness_ran_share"] = round(1.0 - float(lost.sum()) / (t_b - t_a), 3)
    gaps = inside[inside[:, 2] == 0][:, :2]
    n_vm = 0
    n_vm_miss = 0
    for due, woke, cause, missed in events:
        if cause == "runqueue" or len(gaps) == 0:
            continue
        i = int(np.searchsorted(gaps[:, 1], due))
        overlap = 0
        while i < len(gaps) and gaps[i, 0] < woke:
            overlap += max(0, min(woke, gaps[i, 1]) - max(due, gaps[i, 0]))
            i += 1
        if overlap * 2 >= woke - due:
            n_vm += 1
            result["late_cause"][cause] -= 1
            if missed:
                result["miss_cause"][cause] -= missed
                n_vm_miss += missed
    result["late_cause"]["host_both_vcpus"] = n_vm
    if "miss_cause" in result:
        result["miss_cause"]["host_both_vcpus"] = n_vm_miss
    result["witness_gaps"] = len(gaps)


def parse_variants(spec: str, seconds: float) -> list[tuple[str, float]]:
    out = []
    for item in filter(None, (s.strip() for s in spec.split(","))):
        name, _, secs = item.partition("=")
        base, *mods = name.split("+")
        if base not in BASES or any(m not in ("fifo", "mlock") for m in mods):
            raise SystemExit(f"bad variant {name!r}: <{'|'.join(BASES)}>[+fifo][+mlock]")
        out.append((name, float(secs) if secs else seconds))
    return out


def fmt_row(r: dict[str, Any]) -> str:
    if "error" in r:
        return f"| {r['variant']} | {r['seconds']:.0f} | error: {r['error']} |"
    c = r.get("late_cause", {})
    causes = " / ".join(str(c.get(k, "-")) for k in ("runqueue", "host_both_vcpus", "steal", "unattributed"))
    share = f"{r.get('late_with_steal_share')} vs {r.get('steal_base_share')}"
    if r["variant"].startswith("busy"):
        return (f"| {r['variant']} | {r['seconds']:.0f} | - | gaps>2ms {r['gaps_over_2ms']}, lost "
                f"{r['lost_ms']} ms ({100 * r['lost_share']:.2f} %), longest {r['longest_ms']} ms | - | "
                f"{r['late_ticks']} | {causes} | {share} | {r['steal_ms']} ({100 * r['steal_share']:.2f} %) | "
                f"{r['run_delay_ms']} |")
    mc = "/".join(str(r["miss_cause"].get(k, "-")) for k in ("runqueue", "host_both_vcpus", "steal", "unattributed"))
    return (f"| {r['variant']} | {r['seconds']:.0f} | {r['rate_hz']} | {r['p50_ms']} / {r['p99_ms']} / {r['max_ms']} |"
            f" {r['misses']} ({mc}) | {r['late_ticks']} | {causes} |"
            f" {share} | {r['steal_ms']} ({100 * r['steal_share']:.2f} %) | {r['run_delay_ms']} |")


# ---------------------------------------------------------------------------------------------------- --compare


HERE = os.path.dirname(os.path.abspath(__file__))
TREE = os.path.dirname(HERE)


def export_tree(rev: str, into: str) -> str:
    """``git archive`` of ``rev`` (of this repository) into ``into``; returns the commit."""
    commit = subprocess.run(["git", "-C", TREE, "rev-parse", rev], check=True, capture_output=True,
                            text=True).stdout.strip()
    archive = subprocess.Popen(["git", "-C", TREE, "archive", commit], stdout=subprocess.PIPE)
    subprocess.run(["tar", "-x", "-C", into], stdin=archive.stdout, check=True)
    archive.wait()
    return commit


def _env(tree: str) -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": tree}


def run_cyclictest(seconds: float) -> dict[str, Any]:
    """cyclictest on core 0 at 100 Hz, SCHED_FIFO 80, mlockall; its histogram (1 us bins to 10 ms) read back."""
    cmd = ["cyclictest", "-t1", "-a0", "-p80", "-m", "-i10000", "-q", "-h", "10000", "-D", f"{int(seconds)}"]
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        return {"what": "cyclictest", "seconds": seconds, "error": p.stderr.strip()[-200:]}
    counts = np.zeros(10001, dtype=np.int64)
    overflows = 0
    for line in p.stdout.splitlines():
        parts = line.split()
        if len(parts) == 2 and parts[0].isdigit():
            counts[int(parts[0])] = int(parts[1])
        elif line.startswith("# Histogram Overflows"):
            overflows = int(line.split()[-1])
    counts[-1] += overflows
    n = int(counts.sum())
    cum = np.cumsum(counts)
    us = lambda q: int(np.searchsorted(cum, max(1, int(np.ceil(q * n))))) if n else None  # noqa: E731
    mx = int(np.flatnonzero(counts)[-1]) if n else None
    return {"what": "cyclictest", "seconds": seconds, "ticks": n, "p50_ms": us(0.5) / 1e3, "p99_ms": us(0.99) / 1e3,
            "max_ms": mx / 1e3, "misses": overflows}


def run_bare_ticker(tree: str, label: str, seconds: float, spin_us: float) -> dict[str, Any]:
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", "ticker+fifo", "--seconds", str(seconds),
           "--spin-us", str(spin_us)]
    p = subprocess.run(cmd, capture_output=True, text=True, env=_env(tree))
    if p.returncode != 0:
        return {"what": label, "seconds": seconds, "error": p.stderr.strip()[-300:]}
    r = json.loads(p.stdout.strip().splitlines()[-1])
    return {"what": label, "seconds": seconds, "ticks": r.get("ticks"), "p50_ms": r.get("p50_ms"),
            "p99_ms": r.get("p99_ms"), "max_ms": r.get("max_ms"), "misses": r.get("misses"),
            "spin_us": spin_us, "cpu_share": round(r["cpu_ms"] / 1e3 / r["wall_s"], 4) if r.get("cpu_ms") else None}


def run_daemon(tree: str, label: str, seconds: float, meter: bool = True) -> dict[str, Any]:
    cmd = [sys.executable, os.path.join(HERE, "rt_daemon.py"), "--seconds", str(seconds), "--fifo",
           str(FIFO_PRIORITY), "--cpu", str(LOOP_CPU), *(() if meter else ("--no-meter",))]
    p = subprocess.run(cmd, capture_output=True, text=True, env=_env(tree))
    if p.returncode != 0:
        return {"what": label, "seconds": seconds, "error": p.stderr.strip()[-300:]}
    r = json.loads(p.stdout.strip().splitlines()[-1])
    c = r["control"] or {}
    return {"what": label, "seconds": seconds, "ticks": r["control_step"]["n"], "p50_ms": None,
            "p99_ms": c.get("period_error_p99_ms"), "max_ms": None, "misses": c.get("deadline_misses"),
            "cpu_share": r["process"]["cpu_share"], "sim_cpu_share": r["process"].get("sim_cpu_share"),
            "spin_us": r["spin_us"], "detail": r}


def compare_row(r: dict[str, Any]) -> str:
    if "error" in r:
        return f"| {r['what']} | {r['seconds']:.0f} | error: {r['error']} |"
    extra = ""
    if "detail" in r and "callbacks" in r["detail"]:
        d = r["detail"]
        extra = (f" callbacks > 0.3 ms (not the tick): {d['callbacks']['over_slow']} of {d['callbacks']['n']}, "
                 f"max {d['callbacks']['max_ms']} ms, by name {_slow_counts(d)}; late ticks by cause "
                 f"{d['late_ticks']['by_cause']}; circles {d['circles']}; mode {d['mode_final']}")
        if "tick_work" in d:  # this tree's meter: the tick's work from its deadline on, the fusion batches
            extra += (f"; tick work p50 {d['tick_work']['p50_ms']} / p99 {d['tick_work']['p99_ms']} ms; fusion "
                      f"batch size p99 {d['fusion_batches']['size_p99']}, queue depth at a tick p99 "
                      f"{d['queue_depth_at_tick']['p99']}")
    return (f"| {r['what']} | {r['seconds']:.0f} | {r.get('p50_ms')} | {r['p99_ms']} | {r.get('max_ms')} | "
            f"{r['misses']} | {r.get('cpu_share')} | {r.get('sim_cpu_share', '-')} |{extra}")


def _slow_counts(detail: dict[str, Any]) -> dict[str, int]:
    """The callbacks over the bar by name, the tick apart (it is reported as its own work)."""
    return {name: v["n"] for name, v in detail["slow_by_name"].items() if name != "control"}


def compare(minutes: float, floor_s: float, base_rev: str, spin_us: float, base_spin_us: float,
            as_json: bool, meter: bool, with_base: bool = True) -> None:
    rows: list[dict[str, Any]] = []

    def add(r: dict[str, Any]) -> None:
        r["utc"] = time.strftime("%H:%M:%S", time.gmtime())
        rows.append(r)
        print(compare_row(r), flush=True)

    def floors() -> None:
        add(run_cyclictest(floor_s))
        add(run_bare_ticker(TREE, "ticker+fifo", floor_s, spin_us))
        add(run_bare_ticker(base, "ticker+fifo (base)", floor_s, base_spin_us))

    t0 = time.time()
    with tempfile.TemporaryDirectory(prefix="driftd-base-") as base:
        commit = export_tree(base_rev, base)
        print(f"baseline {base_rev} = {commit[:12]} in {base}; this tree {TREE}", flush=True)
        print("| what | s | p50 ms | p99 ms | max ms | misses | cpu share | simulator's process |", flush=True)
        floors()
        if with_base:
            add(run_daemon(base, "daemon (base)", minutes * 60, meter))
            floors()
        add(run_daemon(TREE, "daemon", minutes * 60, meter))
        floors()
    tick = [r for r in rows if r["what"] == "ticker+fifo" and "error" not in r]
    mine = next((r for r in rows if r["what"] == "daemon" and "error" not in r), None)
    old = next((r for r in rows if r["what"] == "daemon (base)" and "error" not in r), None)
    cyc = [r for r in rows if r["what"] == "cyclictest" and "error" not in r]
    out: dict[str, Any] = {"utc": t0, "minutes": minutes, "floor_s": floor_s, "base": commit, "rows": rows}
    if tick and mine:
        p99_tick = float(np.median([r["p99_ms"] for r in tick]))
        miss_tick = sum(r["misses"] for r in tick) * (minutes * 60) / sum(r["seconds"] for r in tick)
        out["ratios"] = {
            "daemon_p99_ms": mine["p99_ms"], "ticker_p99_ms_median": p99_tick,
            "cyclictest_p99_ms_median": float(np.median([r["p99_ms"] for r in cyc])) if cyc else None,
            "daemon_p99_over_ticker": round(mine["p99_ms"] / p99_tick, 2) if p99_tick else None,
            "daemon_misses": mine["misses"], "ticker_misses_same_time": round(miss_tick, 1),
            "daemon_cpu_share": mine["cpu_share"], "daemon_sim_cpu_share": mine.get("sim_cpu_share"),
            "base_daemon_cpu_share": old["cpu_share"] if old else None,
            "base_daemon_p99_ms": old["p99_ms"] if old else None, "base_daemon_misses": old["misses"] if old else None}
        print("\n" + "\n".join(f"{k}: {v}" for k, v in out["ratios"].items()))
    print(f"{time.strftime('%Y-%m-%d %H:%M', time.gmtime(t0))} UTC, loop on core {LOOP_CPU}, SCHED_FIFO; "
          f"load average now {os.getloadavg()[0]:.2f} (a shared machine: compare rows of the same run only)")
    if as_json:
        print(json.dumps(out))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--compare", action="store_true", help="the daemon against the floor, interleaved (see above)")
    ap.add_argument("--minutes", type=float, default=10.0, help="--compare: each daemon run")
    ap.add_argument("--floor-s", type=float, default=60.0, help="--compare: each floor run (3 rounds)")
    ap.add_argument("--base", default="", help="--compare: the baseline revision (default: merge-base with main)")
    ap.add_argument("--base-spin-us", type=float, default=300.0, help="--compare: the baseline Ticker's spin")
    ap.add_argument("--no-base-daemon", action="store_true",
                    help="--compare: this tree's daemon only (the floors around it; the baseline's Ticker stays)")
    ap.add_argument("--no-meter", action="store_true",
                    help="--compare: the daemons without rt_daemon's callback meter (its cost is in the CPU share)")
    ap.add_argument("--seconds", type=float, default=10.0, help="per variant unless name=SECONDS")
    ap.add_argument("--hog", action="store_true", help=f"a busy process pinned to core {HOG_CPU} meanwhile")
    ap.add_argument("--variants", default=DEFAULT_VARIANTS)
    ap.add_argument("--spin-us", type=float, default=300.0, help="the Ticker's spin (the daemon's loop.spin_s)")
    ap.add_argument("--thread-spin-us", type=float, default=500.0, help="the loop thread's spin")
    ap.add_argument("--json", action="store_true", help="also print one JSON line with every figure")
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.compare:
        base = args.base or subprocess.run(["git", "-C", TREE, "merge-base", "HEAD", "main"], check=True,
                                           capture_output=True, text=True).stdout.strip()
        compare(args.minutes, args.floor_s, base, args.spin_us, args.base_spin_us, args.json, not args.no_meter,
                not args.no_base_daemon)
        return
    if args.worker:
        try:
            res = run_worker(args.worker, args.seconds, int(args.spin_us * 1e3), int(args.thread_spin_us * 1e3))
        except OSError as exc:
            res = {"variant": args.worker, "seconds": args.seconds, "error": str(exc)}
        print(json.dumps(res))
        return
    variants = parse_variants(args.variants, args.seconds)
    fd, gap_file = tempfile.mkstemp(prefix="driftd-witness-", suffix=".txt")
    os.close(fd)
    hog = start_hog(gap_file) if args.hog else None
    results = []
    t0 = time.time()
    try:
        for name, secs in variants:
            cmd = [sys.executable, os.path.abspath(__file__), "--worker", name, "--seconds", str(secs),
                   "--spin-us", str(args.spin_us), "--thread-spin-us", str(args.thread_spin_us)]
            p = subprocess.run(cmd, capture_output=True, text=True)
            if p.returncode != 0:
                res = {"variant": name, "seconds": secs, "error": p.stderr.strip().splitlines()[-1:]}
            else:
                res = json.loads(p.stdout.strip().splitlines()[-1])
                if hog is not None:
                    vm_wide(res, hog_gaps(gap_file))
                res.pop("events", None)
                res.pop("span_ns", None)
            results.append(res)
            print(fmt_row(res) if "error" not in res else res, flush=True)
    finally:
        if hog is not None:
            hog.kill()
            hog.wait()
        os.unlink(gap_file)
    print(f"\n{time.strftime('%Y-%m-%d %H:%M', time.gmtime(t0))} UTC, loop on core {LOOP_CPU}, "
          f"{'hog on core ' + str(HOG_CPU) if args.hog else 'no hog'}; Ticker spin {args.spin_us:.0f} us, "
          f"thread spin {args.thread_spin_us:.0f} us")
    print("| variant | s | rate Hz | period error p50 / p99 / max ms | misses (runq/host/steal/unattr.) "
          "| late > 1 ms | late: runqueue / host, both vCPUs / steal / unattr. | late ticks with steal vs on-time "
          "| cpu0 steal ms (share) | run delay ms |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in results:
        print(fmt_row(r))
    if hog is not None:
        print("witness (the hog) ran this share of each variant: "
              + ", ".join(f"{r['variant']} {r.get('witness_ran_share')}" for r in results))
    if args.json:
        print(json.dumps({"bench": "realtime", "hog": args.hog, "loop_cpu": LOOP_CPU, "spin_us": args.spin_us,
                          "thread_spin_us": args.thread_spin_us, "utc": t0, "variants": results}))


if __name__ == "__main__":
    main()
