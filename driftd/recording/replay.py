"""Exact replay: a recording's inputs through a fresh Pipeline in virtual time, outputs compared with the record.

``driftd replay FILE [--summary OUT.json]``: exit 0 when every recorded output (estimate, command, control
diagnostics, mode events, operator-command results, the estimator's fuse counts) equals the recomputed one exactly,
1 at the first difference (printed: seq, time, channel, field, recorded vs replayed), 2 when the file cannot be
replayed (not a recording, dropped hand-offs, a malformed message: one line says why), 3 when the file is cut (a
kill, a full disk) and equal up to its last complete tick (printed: where it is cut, and why).

How: the recorded configuration builds the Pipeline (which owns its MeasurementQueue) as the daemon did, with the
daemon's t0. The inputs are applied in hand-off order (``seq``) through the daemon's own calls: a measurement
``push`` at its host time, an estimator wake (``fuse_due``), a control tick with its missed/link_ok (``control``),
an operator ``command``. The pipeline is pure,
so the same inputs give the same outputs bit for bit; JSON keeps floats exact. A file cut by a crash replays up to
its last complete tick. :class:`Replayer` is also the report's engine (shadow estimators fed the same fusions).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from driftd.recording import schema as rs
from driftd.recording.reader import Recording, RecordingError, read_recording
from hal.units import NS_PER_S


@dataclass(frozen=True)
class Mismatch:
    seq: int
    t_s: float
    topic: str
    detail: str

    def __str__(self) -> str:
        return f"first mismatch at seq {self.seq} (t = {self.t_s:.3f} s), {self.topic}: {self.detail}"


def _diff(recorded: dict[str, Any], replayed: dict[str, Any]) -> str | None:
    for key in sorted(set(recorded) | set(replayed)):
        a, b = recorded.get(key, "<absent>"), replayed.get(key, "<absent>")
        if a != b and not (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b)):
            return f"{key}: recorded {a!r}, replayed {b!r}"
    return None


class Replayer:
    """Feeds a Recording's inputs through a fresh Pipeline. ``shadows``: extra EstimatorCores (name -> param
    overrides) fed every fused sample, read at each tick through ``on_tick(step, shadow_estimates)``."""

    def __init__(self, rec: Recording, shadows: dict[str, dict[str, Any]] | None = None) -> None:
        from driftd.estimation.core import EstimatorCore
        from driftd.pipeline import Pipeline

        self.rec = rec
        self.cfg = rec.config()
        self.pipeline = Pipeline(self.cfg, rec.t0_ns)
        base = self.cfg.component("estimator")
        self.shadows = {n: EstimatorCore(replace(base, **over)) for n, over in (shadows or {}).items()}
        self.ticks = 0
        self.fused = 0
        self.compared = 0

    def inputs(self) -> list[tuple[int, str, dict[str, Any]]]:
        """Every input message as (seq, topic, body) in hand-off order; RecordingError when hand-offs are missing."""
        rec = self.rec
        items = [(m["seq"], t, m) for t in rs.INPUTS for m in rec.topic(t)]
        items.sort(key=lambda x: x[0])
        seqs = {m["seq"] for t in rec.messages for m in rec.topic(t)}
        if seqs:
            missing = (max(seqs) - min(seqs) + 1) - len(seqs)
            if missing or min(seqs) != 0:
                raise RecordingError(f"{rec.path}: {missing + min(seqs)} hand-offs missing (the recorder dropped "
                                     "them or the file is damaged): exact replay impossible")
        dropped = (rec.end or {}).get("dropped", "0")
        if dropped not in ("0", ""):
            raise RecordingError(f"{rec.path}: the recorder dropped {dropped} hand-offs: exact replay impossible")
        return items

    def run(self, *, compare: bool = True,
            on_tick: Callable[[Any, dict[str, Any]], None] | None = None) -> Mismatch | None:
        rec = self.rec
        outputs: dict[int, list[tuple[str, dict[str, Any]]]] = {}
        if compare:
            for topic in rs.OUTPUTS:
                for m in rec.topic(topic):
                    outputs.setdefault(m["seq"], []).append((topic, m))
        last_tick_seq = max((m["seq"] for m in rec.topic(rs.ESTIMATE)), default=-1)
        p = self.pipeline
        t0 = rec.t0_ns
        for seq, topic, m in self.inputs():
            if topic in rs.MEASUREMENTS:
                t_push, sample = rs.decode_sample(topic, m)
                p.push(sample, t_push)
            elif topic == rs.FUSE:
                n = m.get("n")
                due = p.fuse_due(_int(m, "t_ns", topic), _batch_of(n) if isinstance(n, int) else None)
                if len(due) != m.get("n") and compare:
                    return Mismatch(seq, (m["t_ns"] - t0) / NS_PER_S, topic, f"n: recorded {m.get('n')!r}, "
                                    f"replayed {len(due)}")
                for core in self.shadows.values():
                    for s in due:
                        core.fuse(s)
                self.fused += len(due)
            elif topic == rs.TICK:
                if seq > last_tick_seq:  # the file was cut before this tick's outputs: stop here
                    break
                t = _int(m, "t_ns", topic)
                step = p.control(t, missed=_int(m, "missed", topic), link_ok=bool(m.get("link_ok")))
                self.ticks += 1
                if on_tick is not None:
                    on_tick(step, {n: c.estimate(t) for n, c in self.shadows.items()})
                if compare:
                    got = [(tp, rs.normalised(b)) for tp, b in rs.step_messages(step, seq)]
                    want = outputs.get(seq, [])
                    if [tp for tp, _ in got] != [tp for tp, _ in want]:
                        return Mismatch(seq, (t - t0) / NS_PER_S, "outputs", f"channels: recorded "
                                        f"{[tp for tp, _ in want]}, replayed {[tp for tp, _ in got]}")
                    for (tp, body), (_, recorded) in zip(got, want, strict=True):
                        d = _diff(recorded, body)
                        if d is not None:
                            return Mismatch(seq, (t - t0) / NS_PER_S, tp, d)
                        self.compared += 1
            elif topic == rs.OPERATOR:
                t = _int(m, "t_ns", topic)
                args = m.get("args") or {}
                if not isinstance(args, dict):
                    raise rs.FieldError(f"{topic}: args must be an object")
                res = p.command(str(m.get("verb")), t, args)
                answer: dict[str, Any] = {"ok": bool(res.ok), "mode": str(res.mode), "reason": str(res.reason)}
                recorded_answer = {k: m.get(k) for k in answer}
                if compare and answer != recorded_answer:
                    return Mismatch(seq, (t - t0) / NS_PER_S, topic, _diff(recorded_answer, answer) or "")
                self.compared += 1
        return None


def _batch_of(n: int) -> Callable[[int], bool]:
    """``Pipeline.fuse_due``'s ``more`` for a recorded batch of ``n``: the daemon's batch, which its time budget
    (real time, ``loop.fuse_budget_s``) may have ended with samples still due for the next."""
    return lambda fused: fused < n


def _int(m: dict[str, Any], key: str, topic: str) -> int:
    v = m.get(key)
    if not isinstance(v, int) or isinstance(v, bool):
        raise rs.FieldError(f"{topic}: field {key!r} must be an integer, got {v!r:.40}")
    return v


def replay(path: str | Path) -> tuple[Mismatch | None, dict[str, Any]]:
    """Replay ``path``: (first mismatch or None, a summary dict). Raises RecordingError/FieldError."""
    rec = read_recording(path)
    if rec.meta.get("format") != str(rs.SCHEMA_VERSION):
        raise RecordingError(f"{path}: recorded with schema {rec.meta.get('format')}, replay compares bit for bit "
                             f"with schema {rs.SCHEMA_VERSION} only (driftd/recording/schema.py says what changed): "
                             "record it again (driftd report still reads it)")
    r = Replayer(rec)
    mismatch = r.run()
    summary = {"file": str(path), "equal": mismatch is None, "ticks": r.ticks, "fused": r.fused,
               "outputs_compared": r.compared, "complete": rec.complete, "damage": rec.damage,
               "cut": None if rec.complete else cut_at(rec),
               "mismatch": None if mismatch is None else str(mismatch), "messages": rec.counts()}
    return mismatch, summary


def cut_at(rec: Recording) -> str:
    """Where an incomplete recording ends, in words: the time and seq of its last complete tick, and why."""
    ticks = rec.topic(rs.ESTIMATE)  # a tick is complete once its outputs are in the file
    why = rec.damage or "no driftd.end record"
    if not ticks:
        return f"cut before its first complete tick: {why}"
    last = max(ticks, key=lambda m: m["seq"])
    tick_ns = last.get("tick_ns")
    t_s = (tick_ns - rec.t0_ns) / NS_PER_S if isinstance(tick_ns, int) else math.nan
    return f"cut at t = {t_s:.2f} s (seq {last['seq']}, the last complete tick of {len(ticks)}): {why}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="driftd replay", description=__doc__.splitlines()[0])
    ap.add_argument("file", type=Path, help="the flight recording (driftd run --record)")
    ap.add_argument("--summary", type=Path, metavar="FILE", help="write the replay summary as JSON")
    args = ap.parse_args(argv)
    from driftd import logs

    logs.configure("warning")
    try:
        mismatch, summary = replay(args.file)
    except (RecordingError, rs.FieldError) as exc:
        print(f"driftd replay: {exc}", file=sys.stderr)
        return 2
    if args.summary:
        args.summary.write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    if mismatch is not None:
        if summary["cut"]:
            print(f"note: {summary['cut']}", file=sys.stderr)
        print(str(mismatch))
        return 1
    figures = (f"{summary['ticks']} ticks, {summary['fused']} samples fused, {summary['outputs_compared']} outputs "
               "compared")
    if summary["cut"]:  # equal, but only as far as the file goes: never "replay equal" for a cut file
        print(f"{args.file}: {summary['cut']}; equal up to there ({figures})")
        return 3
    print(f"{args.file}: replay equal ({figures})")
    return 0


__all__ = ["Mismatch", "Replayer", "main", "replay"]
