"""Soak: the simulated daemon in real time for N minutes, recording, with a rotating schedule of injected faults.

    python bench/soak.py --minutes 30            # the soak (not in CI); --minutes 3 to validate the script
    python bench/soak.py --minutes 3 --out soak.json --keep soak.mcap

The daemon is the shipped simulation (mock devices, real time, MonotonicClock) with the flight recorder on and its
Zenoh session on loopback (tcp/127.0.0.1, a free port, multicast scouting off), commands **authenticated** (HMAC key
file, unsigned commands refused). Every ``--period`` seconds one fault of :mod:`hal.sim.faults` is injected for
``--fault-s`` seconds, rotating over every kind (the actuator's ``link_loss`` among them); each latching failsafe is
then cleared the way an operator would: ``reset``, ``arm``, ``start`` as signed commands through Zenoh.

Reported (JSON on stdout or ``--out``, then a readable summary on stderr): control deadline misses and period error,
tick compute, RSS at start / end / max and its slope, the queue, estimator, recorder, telemetry and command counters,
each fault with the failsafe it tripped and whether the car drifted again, and the recording read back: ticks recorded
vs ticks run, gaps between consecutive ticks over ``--gap-ms``, dropped hand-offs, and whether the file is complete.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from driftd.bus.commands import decode_reply, encode_request  # noqa: E402
from driftd.bus.telemetry import RECONNECT_RETRY  # noqa: E402
from driftd.config import load  # noqa: E402
from driftd.observers import TickHook  # noqa: E402
from driftd.recording import schema as rs  # noqa: E402
from driftd.runtime import Daemon  # noqa: E402
from hal.clock import MonotonicClock, perf_ns, run  # noqa: E402
from hal.units import NS_PER_S  # noqa: E402

# (source, kind, magnitude): every kind of hal/sim/faults.py once per rotation.
ROTATION = (("zed", "dropout", 0.0), ("d435i", "dropout", 0.0), ("gyro", "nonfinite", 0.0),
            ("wheel", "link_loss", 0.0), ("zed", "tracking_loss", 0.0), ("heading", "stuck", 0.0),
            ("zed", "jump", 0.3), ("d435i", "outliers", 0.3), ("zed", "burst", 0.0), ("d435i", "reorder", 0.0),
            ("gyro", "extra_latency", 0.05), ("zed", "outliers", 0.2))


def rss_mb() -> float:
    with open("/proc/self/status", encoding="ascii") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def schedule(minutes: float, period_s: float, fault_s: float, first_s: float) -> list[dict[str, Any]]:
    out = []
    for k, (src, kind, mag) in zip(itertools.count(), itertools.cycle(ROTATION)):
        start = first_s + k * period_s
        if start + fault_s + 10.0 > minutes * 60.0:
            break
        out.append({"source": src, "kind": kind, "start_s": start, "duration_s": fault_s, "magnitude": mag})
    return out


class Operator(threading.Thread):
    """Keeps the car driving, as an operator would, with signed commands through Zenoh: once a second, outside every
    fault window (+2 s to settle), a latched car gets ``reset`` (retried while it still rolls), ``set_reference``
    through its position when it rests outside the geofence, then ``arm`` and ``start``; an idle armed or disarmed
    car gets ``arm``/``start``."""

    def __init__(self, soak: Soak) -> None:
        super().__init__(name="operator", daemon=True)
        self.soak = soak
        self.done = threading.Event()
        self.replies: list[dict[str, Any]] = []
        self.recoveries: list[dict[str, Any]] = []
        self._nonce = time.time_ns()

    def send(self, session: Any, verb: str, args: dict[str, Any] | None = None) -> dict[str, Any] | None:
        self._nonce += 1
        payload = encode_request("sim", verb, args or {}, nonce=self._nonce, key=self.soak.key)
        for reply in session.get(f"driftd/sim/cmd/{verb}", payload=payload, timeout=3.0):
            if reply.ok is not None:
                r = decode_reply(reply.ok.payload.to_bytes())
                self.replies.append({"verb": verb, "ok": r.get("ok"), "reason": r.get("reason")})
                return r
        self.replies.append({"verb": verb, "ok": None, "reason": "no reply"})
        return None

    def run(self) -> None:
        import zenoh

        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([self.soak.endpoint]))
        conf.insert_json5("listen/endpoints", "[]")
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("connect/retry", RECONNECT_RETRY)
        s = self.soak
        s.started.wait()
        session = zenoh.open(conf)
        try:
            while not self.done.wait(1.0):
                t = time.monotonic() - s.t0_s
                if any(f["start_s"] <= t < f["start_s"] + f["duration_s"] + 2.0 for f in s.faults):
                    continue
                idle = s.mode in ("armed", "disarmed") and t - s.mode_since_s > 3.0
                if s.mode in ("fault", "estop") or idle:
                    self.recover(session, t)
        finally:
            session.close()

    def recover(self, session: Any, t_s: float) -> None:
        s = self.soak
        log: list[str] = []
        self.recoveries.append({"t_s": round(t_s, 1), "from": s.mode, "reason": s.reason, "steps": log})

        def step(verb: str, args: dict[str, Any] | None = None) -> bool:
            r = self.send(session, verb, args)
            ok = bool(r and r.get("ok"))
            log.append(f"{verb}:{'ok' if ok else (r or {}).get('reason', 'no reply')}")
            return ok

        if s.mode in ("fault", "estop"):
            for _ in range(10):  # "car still moving": wait for it to roll to a stop
                if step("reset") or self.done.wait(1.0):
                    break
        if s.mode == "disarmed":
            ref = s.reference_if_outside()
            if ref:
                step("set_reference", ref)
            step("arm")
        if s.mode == "armed":
            step("start")


class Soak:
    def __init__(self, args: argparse.Namespace, workdir: Path) -> None:
        self.args = args
        self.key_path = workdir / "soak.key"
        self.key_path.write_text(os.urandom(32).hex())
        self.key_path.chmod(0o600)
        self.key = self.key_path.read_text().encode()
        self.record = Path(args.keep) if args.keep else workdir / "soak.mcap"
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.faults = schedule(args.minutes, args.period, args.fault_s, args.first)
        cfg = load(None, {"telemetry": {"listen": [self.endpoint]}, "faults": self.faults,
                          "commands": {"allow_unauthenticated": False, "key_file": str(self.key_path)}})
        self.clock = MonotonicClock(spin_ns=int(cfg.loop.spin_s * NS_PER_S))
        self.daemon = Daemon(cfg, self.clock, seed=args.seed, duration_s=args.minutes * 60.0, record=str(self.record))
        self.daemon.observers.append(TickHook(self._hook))
        self.started = threading.Event()
        self.t0_s = 0.0
        self.ticks = 0
        self.mode = ""
        self.reason = ""
        self.mode_since_s = 0.0
        self.modes: list[tuple[float, str, str]] = []  # (t_s, mode, reason): mode changes only, bounded by faults
        self.rss: list[tuple[float, float]] = []
        self._next_rss_ns = 0

    def _hook(self, step: Any) -> None:
        self.ticks += 1
        if not self.started.is_set():
            self.t0_s = self.daemon.t_start_ns / NS_PER_S  # MonotonicClock is time.monotonic_ns
            self.started.set()
        if step.mode != self.mode:
            self.mode, self.reason = step.mode, step.reason
            self.mode_since_s = (step.t_ns - self.daemon.t_start_ns) / NS_PER_S
            self.modes.append((round((step.t_ns - self.daemon.t_start_ns) / NS_PER_S, 3), step.mode, step.reason))
        if step.t_ns >= self._next_rss_ns:
            self.rss.append((round((step.t_ns - self.daemon.t_start_ns) / NS_PER_S, 1), round(rss_mb(), 1)))
            self._next_rss_ns = step.t_ns + 10 * NS_PER_S

    def reference_if_outside(self) -> dict[str, float]:
        """When the car rests more than 2 radii from the centre: a circle of the same radius through the car (to its
        left, anticlockwise), else nothing."""
        import math

        p = self.daemon.pipeline
        est = p.last_estimate if p is not None else None
        if p is None or est is None or not est.valid:
            return {}
        cx, cy, radius, _ = p.reference()
        if math.hypot(est.x_m - cx, est.y_m - cy) <= 2.0 * radius:
            return {}
        return {"centre_x_m": est.x_m - radius * math.sin(est.psi_rad),
                "centre_y_m": est.y_m + radius * math.cos(est.psi_rad)}

    def outcomes(self) -> int:
        """Per fault: the mode when it began, the failsafes in its window (+2 s), seconds from the window's end to
        drift again (0: drift held). Returns the trips outside every window (load or the simulated car itself)."""
        windows = []
        for f in self.faults:
            a, b = f["start_s"], f["start_s"] + f["duration_s"] + 2.0
            windows.append((a, b))
            before = [m for t, m, _ in self.modes if t <= a][-1:]
            f["mode_at_start"] = before[0] if before else ""
            f["tripped"] = sorted({r for t, m, r in self.modes if a <= t <= b and m in ("stopping", "fault", "estop")})
            at_end = [m for t, m, _ in self.modes if t <= b][-1:]
            nxt = [t for t, m, _ in self.modes if t > b and m == "drift"]
            f["drift_again_s"] = 0.0 if at_end == ["drift"] else round(nxt[0] - b + 2.0, 2) if nxt else None
        trips, prev = 0, ""
        for t, m, _ in self.modes:  # stopping -> fault is one trip
            if m in ("stopping", "fault", "estop") and prev != "stopping" and not any(a <= t <= b for a, b in windows):
                trips += 1
            prev = m
        return trips

    def run(self) -> dict[str, Any]:
        op = Operator(self)
        op.start()

        async def main() -> dict[str, Any]:
            return await self.daemon.run()

        wall0 = perf_ns()
        try:
            summary = run(main(), self.clock)
        finally:
            op.done.set()
            op.join(10)
        wall_s = (perf_ns() - wall0) / NS_PER_S
        self.trips_outside = self.outcomes()
        return self.report(summary, wall_s, op)

    def report(self, summary: dict[str, Any], wall_s: float, op: Operator) -> dict[str, Any]:
        d = self.daemon
        diag = d.diag()
        rss = [m for _, m in self.rss]
        warm = [(t, m) for t, m in self.rss if t >= 30.0] or self.rss
        slope = _slope(warm) * 60.0 if len(warm) >= 3 else None
        return {
            "minutes": self.args.minutes, "wall_s": round(wall_s, 1), "seed": self.args.seed,
            "control": summary.get("control"), "ticks_run": self.ticks,
            "deadline_misses": diag["deadline_misses"],
            "rss_mb": {"start": rss[0] if rss else None, "end": round(rss_mb(), 1), "max": max(rss, default=None),
                       "growth": round(rss_mb() - rss[0], 1) if rss else None,
                       "slope_mb_per_min_after_30s": None if slope is None else round(slope, 3), "samples": self.rss},
            "queue": diag["queue"], "queue_max_depth": diag["queue_max_depth"], "estimator": diag["estimator"],
            "estimator_summary": summary.get("estimator"), "telemetry": {
                "published": d.telemetry.published if d.telemetry else 0, "dropped": diag["telemetry_dropped"],
                "errors": d.telemetry.errors if d.telemetry else 0},
            "commands": diag["commands"], "operator_replies": op.replies,
            "recorder": d.recorder.counters() if d.recorder is not None else None,
            # driftd/summary.py keeps one row per drifting tick for the run summary: unbounded by design, so it
            # is one known part of the RSS growth (~100 B a row).
            "summary_collector_rows": len(getattr(d.collector, "rows", ())),
            "faults_injected": self.faults, "failsafes": summary.get("faults"), "mode_changes": self.modes,
            "trips_outside_fault_windows": self.trips_outside, "recoveries": op.recoveries,
            "mode_final": summary.get("mode_final"),
            "recording": check_recording(self.record, self.ticks, self.args.gap_ms),
        }


def _slope(points: list[tuple[float, float]]) -> float:
    n = len(points)
    mx = sum(t for t, _ in points) / n
    my = sum(m for _, m in points) / n
    den = sum((t - mx) ** 2 for t, _ in points)
    return sum((t - mx) * (m - my) for t, m in points) / den if den else 0.0


def check_recording(path: Path, ticks_run: int, gap_ms: float) -> dict[str, Any]:
    """Read the ticks back (indexed, one topic: a 30-minute file is not loaded whole)."""
    from mcap.reader import make_reader

    out: dict[str, Any] = {"path": str(path), "bytes": path.stat().st_size}
    try:
        with path.open("rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            out["complete"] = summary is not None
            end = next((m for m in reader.iter_metadata() if m.name == "driftd.end"), None)
            out["end"] = dict(end.metadata) if end is not None else None
            last = None
            gaps, longest, n, seq_prev, seq_back = 0, 0, 0, -1, 0
            for _, _, msg in reader.iter_messages(topics=[rs.TICK]):
                body = json.loads(msg.data)
                t = body["t_ns"]
                if last is not None:
                    dt = t - last
                    longest = max(longest, dt)
                    gaps += dt > gap_ms * 1e6
                if body["seq"] <= seq_prev:
                    seq_back += 1
                last, seq_prev, n = t, body["seq"], n + 1
    except Exception as exc:  # a damaged file: say where it failed
        out["error"] = f"{type(exc).__name__}: {exc}"
        return out
    out.update({"ticks_recorded": n, "ticks_run": ticks_run, "missing_ticks": ticks_run - n,
                f"gaps_over_{gap_ms:g}_ms": gaps, "longest_gap_ms": round(longest / 1e6, 2),
                "seq_out_of_order": seq_back})
    return out


def readable(r: dict[str, Any]) -> str:
    c, rec, rss = r["control"] or {}, r["recording"], r["rss_mb"]
    lines = [f"soak: {r['minutes']} min real time (wall {r['wall_s']} s), seed {r['seed']}",
             f"  control: {r['ticks_run']} ticks, rate {c.get('rate_hz')} Hz, deadline misses {r['deadline_misses']}, "
             f"period error p99 {c.get('period_error_p99_ms')} ms, tick compute p99 {c.get('tick_compute_p99_ms')} ms",
             f"  RSS: start {rss['start']} MB, end {rss['end']} MB, max {rss['max']} MB, growth {rss['growth']} MB, "
             f"slope after 30 s {rss['slope_mb_per_min_after_30s']} MB/min (summary rows kept: "
             f"{r['summary_collector_rows']})",
             f"  queue max depth {r['queue_max_depth']}; telemetry {r['telemetry']}; recorder {r['recorder']}",
             f"  faults injected: {len(r['faults_injected'])}; failsafes: {r['failsafes']}"]
    for f in r["faults_injected"]:
        lines.append(f"    {f['start_s']:7.1f} s {f['source']:>8} {f['kind']:<13} in {f['mode_at_start']:<8} -> "
                     f"tripped {f['tripped']}, drift again {f['drift_again_s']} s after the window")
    lines.append(f"  failsafe trips outside the fault windows: {r['trips_outside_fault_windows']} "
                 f"(reasons: {sorted({x['reason'] for x in r['recoveries']})}); operator recoveries: "
                 f"{len(r['recoveries'])}")
    bad = [x for x in r["operator_replies"] if not x["ok"]]
    lines.append(f"  operator commands: {len(r['operator_replies'])} signed, {len(bad)} refused/unanswered {bad[:3]}")
    gap_key = next((k for k in rec if k.startswith("gaps_over")), "gaps")
    lines.append(f"  recording: complete {rec.get('complete')}, {rec.get('ticks_recorded')} of {rec.get('ticks_run')} "
                 f"ticks, {gap_key} {rec.get(gap_key)}, longest gap {rec.get('longest_gap_ms')} ms, "
                 f"dropped {(rec.get('end') or {}).get('dropped')}, {rec.get('bytes', 0) / 1e6:.1f} MB"
                 + (f", ERROR {rec['error']}" if "error" in rec else ""))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--minutes", type=float, default=30.0)
    p.add_argument("--period", type=float, default=None, metavar="S", help="one fault every S s (default: 60, "
                   "or minutes*60/12 when shorter, so every kind comes once)")
    p.add_argument("--fault-s", type=float, default=3.0, help="each fault's duration (default 3 s)")
    p.add_argument("--first", type=float, default=10.0, metavar="S", help="first fault at S s (default 10)")
    p.add_argument("--gap-ms", type=float, default=50.0, help="report tick gaps longer than this (default 50 ms)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--out", help="write the JSON report here (default: stdout)")
    p.add_argument("--keep", metavar="FILE.mcap", help="keep the recording here (default: a temporary file)")
    p.add_argument("--log-level", default="warning")
    args = p.parse_args(argv)
    if args.period is None:
        args.period = min(60.0, max(8.0, (args.minutes * 60.0 - args.first - 15.0) / len(ROTATION)))
    from driftd import logs

    logs.configure(args.log_level)
    with tempfile.TemporaryDirectory(prefix="driftd-soak-") as tmp:
        report = Soak(args, Path(tmp)).run()
    text = json.dumps(report, indent=1, default=str)
    if args.out:
        Path(args.out).write_text(text + "\n")
    else:
        print(text)
    print(readable(report), file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
