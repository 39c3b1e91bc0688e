"""The flight recorder: everything the pipeline saw and did, to an MCAP file (``driftd run --record FILE.mcap``).

Contract:

- The recorder is one of the daemon's observers (driftd/observers.py). Its hooks (``on_push``, ``on_fuse``,
  ``on_step``, ``on_command``, ``on_diag``) see the pipeline's inputs in hand-off order; each only appends a
  reference to a bounded deque (O(1), no encoding, no I/O; samples and ControlSteps are frozen). When the deque is
  full the oldest hand-off is dropped and counted (``dropped``); the gap shows in ``seq`` and replay refuses such a
  file.
- :meth:`run` (a daemon task) encodes and writes. The control task wakes it right after a tick, so its work falls
  in the tick's slack; it works for at most ``slice_ms`` per wake and yields. It never sleeps on a timer (a timer
  would change the order of equal-time callbacks in virtual time, and so the run).
- Crash safety: the MCAP writer is chunked; the chunk in progress is closed and the file flushed once per second of
  recorded time (``flush_s``) and at stop, so a killed process loses at most the last second. The file starts with
  a ``driftd`` metadata record (format version, the effective configuration as a TOML-shaped table in JSON, seed,
  the pipeline's t0) flushed before any message: a cut file still says how to replay it.
- :meth:`close` drains what is left, writes ``driftd.end`` metadata (counters, stop reason) and the MCAP summary.
- Besides the driftd channels (what replay reads), the writer adds the Foxglove view of the run: the channels of
  ``driftd foxglove`` (``/<car>/scene``, ``tf``, ``log`` in Foxglove's well-known schemas, protobuf-encoded by the
  SDK; ``state``, ``errors``, ``diag`` as JSON), mapped by :mod:`driftd.bus.foxglove_view` from the same telemetry
  maps the bus carries, so a recording opens in Foxglove with the live layout. Off the tick like the rest.
- A write error (ENOSPC, EIO, the file gone) stops the recording, never the car: ``failure`` says why (once in the
  log as ``recording_failed``), every hand-off from then on counts as ``dropped`` (diag's ``recorder``, the run
  summary's ``recording`` block, and ``driftd run`` exits 4). The file ends at its last flushed chunk, without a
  footer: the reader calls it cut and replay says so.

Channels and fields: :mod:`driftd.recording.schema` and docs/recording.md.
"""

from __future__ import annotations

import asyncio
import dataclasses
import errno
import json
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any, BinaryIO

from driftd import __version__, logs
from driftd.bus.telemetry import event_message, state_message, truth_message
from driftd.observers import Observer
from driftd.recording import schema as rs
from hal.clock import perf_ns
from hal.units import NS_PER_S

# Hand-off kinds (first element of a deque entry).
_PUSH, _FUSE, _TICK, _CMD, _DIAG = range(5)


def config_table(cfg: Any) -> dict[str, Any]:
    """The effective configuration as the TOML-shaped table ``driftd.config.from_table`` takes back."""

    def value(v: Any) -> Any:
        if dataclasses.is_dataclass(v):
            return {f.name: value(getattr(v, f.name)) for f in dataclasses.fields(v)
                    if f.init and getattr(v, f.name) is not None}
        if isinstance(v, list | tuple):
            return [value(x) for x in v]
        return v

    table: dict[str, Any] = {k: value(getattr(cfg, k)) for k in ("car", "run", "loop", "telemetry", "commands",
                                                                  "vehicle", "anchors")}
    for name, params in cfg.components.items():
        if params is not None:
            table[name] = value(params)
    table["devices"] = {role: {"driver": d.driver, **({"options": value(d.params)} if d.params is not None else {})}
                        for role, d in cfg.devices.items()}
    if cfg.faults:
        table["faults"] = value(cfg.faults)
    return table


class Recorder(Observer):
    """One recording. ``open()`` before the tasks start, ``run()`` as a task, ``close()`` at the very end."""

    def __init__(self, path: str | Path, *, capacity: int = 200_000, flush_s: float = 1.0, slice_ms: float = 2.0,
                 wake_every: int = 32) -> None:
        self.path = Path(path)
        self.capacity = capacity
        self.flush_ns = int(flush_s * NS_PER_S)
        self.slice_ns = int(slice_ms * 1e6)
        self.wake_every = wake_every
        self.log = logs.get("recorder")
        self._q: deque[tuple[Any, ...]] = deque(maxlen=capacity)
        self._wake = asyncio.Event()
        self._seq = 0
        self._stream: BinaryIO | None = None
        self._writer: Any = None
        self._channels: dict[str, int] = {}
        self._last_flush_ns: int | None = None
        self._truth: Callable[[int], Any] | None = None
        self._view: Any = None  # the Foxglove view (driftd.bus.foxglove_view.CarView) of the recorded car
        self._view_channels: dict[str, int] = {}
        self.dropped = 0
        self.written = 0
        self.view_written = 0  # messages of the Foxglove view (not in ``written``: replay does not read them)
        self.flushes = 0
        self.failure: str | None = None  # why the recording stopped early (None: it did not)

    # -------------------------------------------------------------------------------------------- lifecycle

    def open(self, cfg: Any, *, seed: int, t0_ns: int, virtual_time: bool, truth: Callable[[int], Any] | None) -> None:
        """Create the file, write the header, schemas, channels and the ``driftd`` metadata; raises OSError."""
        from mcap.writer import CompressionType, Writer

        self._truth = truth
        self._stream = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        # chunk_size far above a second of data: chunks end at our per-second flush, never in the middle of a tick.
        self._writer = w = Writer(self._stream, chunk_size=1 << 30, compression=CompressionType.ZSTD)
        w.start(profile=rs.PROFILE, library=f"driftd {__version__}")
        for topic in rs.ALL_TOPICS:
            if topic == rs.TRUTH and truth is None:
                continue
            sid = w.register_schema(name=rs.SCHEMAS[topic]["title"], encoding="jsonschema",
                                    data=json.dumps(rs.SCHEMAS[topic]).encode())
            self._channels[topic] = w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        self._open_view(w, cfg)
        w.add_metadata("driftd", {
            "format": str(rs.SCHEMA_VERSION), "driftd_version": __version__, "seed": str(seed), "t0_ns": str(t0_ns),
            "virtual_time": json.dumps(bool(virtual_time)), "config_source": str(cfg.source),
            "config": json.dumps(config_table(cfg), allow_nan=True),
        })
        self._stream.flush()
        self.log.info("recording_open", path=str(self.path), virtual_time=virtual_time)

    def _open_view(self, w: Any, cfg: Any) -> None:
        """The Foxglove view's channels: the SDK's schemas for the well-known kinds, ours for the JSON ones."""
        from driftd.bus import foxglove_view as fv
        from driftd.bus.telemetry import anchors_message

        self._view = fv.CarView(cfg.car.id, anchors=anchors_message(cfg.anchors))
        for kind in fv.KINDS:
            if kind in fv.SDK_TYPES:
                schema = fv.SDK_TYPES[kind].get_schema()
                sid = w.register_schema(name=schema.name, encoding=schema.encoding, data=bytes(schema.data))
                encoding = schema.encoding
            else:
                sid = w.register_schema(name=fv.JSON_SCHEMAS[kind]["title"], encoding="jsonschema",
                                        data=json.dumps(fv.JSON_SCHEMAS[kind]).encode())
                encoding = "json"
            self._view_channels[kind] = w.register_channel(topic=fv.topic(cfg.car.id, kind), message_encoding=encoding,
                                                           schema_id=sid)

    def close(self, reason: str = "") -> None:
        """Write what is queued, the end metadata and the summary; close the file. Never raises."""
        if self._writer is None:
            if self._stream is not None:
                self._stream.close()
                self._stream = None
            return
        try:
            self._drain(budget_ns=None)
            self._writer.add_metadata("driftd.end", {
                "reason": reason, "handoffs": str(self._seq), "dropped": str(self.dropped),
                "messages": str(self.written)})
            self._writer.finish()
        except (OSError, ValueError) as exc:
            self.failure = self.failure or _why(exc)
            self.log.error("recording_close_failed", path=str(self.path), error=str(exc))
        finally:
            self._writer = None
            if self._stream is not None:
                self._stream.close()
                self._stream = None
        self.log.info("recording_closed", path=str(self.path), messages=self.written, dropped=self.dropped,
                      failed=self.failure)

    # -------------------------------------------------------------------------------------------- hand-offs

    def _put(self, item: tuple[Any, ...]) -> None:
        self._seq += 1
        if self.failure is not None:  # nothing will write it
            self.dropped += 1
            return
        q = self._q
        if len(q) == self.capacity:
            self.dropped += 1
        q.append(item)

    def on_push(self, sample: Any, now_ns: int) -> None:
        """A measurement handed to ``Pipeline.push`` at ``now_ns`` (accepted or not)."""
        self._put((_PUSH, self._seq, now_ns, sample))

    def on_fuse(self, now_ns: int, samples: Any) -> None:
        """``Pipeline.fuse_due(now_ns)`` popped and fused ``samples`` (replay checks their number)."""
        self._put((_FUSE, self._seq, now_ns, len(samples)))

    def on_step(self, step: Any, missed: int, link_ok: bool) -> None:
        """Pipeline.control(t_ns, missed=, link_ok=) returned ``step``; wakes the writer every few ticks."""
        t_ns = step.t_ns
        truth = self._truth(t_ns) if self._truth is not None else None
        self._put((_TICK, self._seq, step, missed, link_ok, truth))
        if len(self._q) >= self.wake_every:
            self._wake.set()

    def on_command(self, verb: str, args: dict[str, Any], result: Any, now_ns: int) -> None:
        """``Pipeline.command(verb, now_ns, args)`` returned ``result``."""
        self._put((_CMD, self._seq, now_ns, verb, dict(args or {}), result))

    def on_diag(self, now_ns: int, diag: dict[str, Any]) -> None:
        self._put((_DIAG, self._seq, now_ns, diag))

    def diag_fields(self) -> dict[str, Any]:
        return {"recorder": self.counters()}

    # -------------------------------------------------------------------------------------------- writer

    async def run(self) -> None:
        while True:
            await self._wake.wait()
            self._wake.clear()
            if not self._drain(budget_ns=self.slice_ns):
                self._wake.set()  # more left: continue on the next loop iteration, after whatever is ready

    def _drain(self, budget_ns: int | None) -> bool:
        """Encode and write queued hand-offs; True when the queue is empty."""
        if self._writer is None:
            self._q.clear()
            return True
        q = self._q
        t_end = None if budget_ns is None else perf_ns() + budget_ns
        n = 0
        try:
            while q:
                self._write(q.popleft())
                n += 1
                if t_end is not None and n % 16 == 0 and perf_ns() > t_end:
                    return not q
        except OSError as exc:  # disk full, file gone: the car drives on, the recording stops (and says so)
            self.failure = _why(exc)
            self.dropped += len(q) + 1  # the hand-off whose write failed and every one still queued
            self.log.error("recording_failed", path=str(self.path), error=self.failure, messages=self.written,
                           dropped=self.dropped)
            self._writer = None
            q.clear()
        return True

    def _msg(self, topic: str, log_ns: int, body: dict[str, Any], publish_ns: int | None = None) -> None:
        self._writer.add_message(self._channels[topic], log_time=log_ns, data=rs.dumps(body),
                                 publish_time=log_ns if publish_ns is None else publish_ns,
                                 sequence=body["seq"] & 0xFFFFFFFF)
        self.written += 1

    def _view_msgs(self, seq: int, log_ns: int, out: list[tuple[str, Any]]) -> None:
        """The Foxglove view's messages: SDK messages encode themselves, the JSON kinds are JSON."""
        for kind, message in out:
            data = rs.dumps(message) if isinstance(message, dict) else message.encode()
            self._writer.add_message(self._view_channels[kind], log_time=log_ns, data=data, publish_time=log_ns,
                                     sequence=seq & 0xFFFFFFFF)
            self.view_written += 1

    def _write(self, item: tuple[Any, ...]) -> None:
        kind, seq = item[0], item[1]
        if kind == _PUSH:
            _, _, now, sample = item
            topic = rs.TOPIC_OF.get(type(sample))
            if topic is None:
                return
            self._msg(topic, now, {"seq": seq, "t_push_ns": now, **rs.sample_body(sample)}, sample.t_ns)
            t = now
        elif kind == _FUSE:
            _, _, now, n = item
            self._msg(rs.FUSE, now, {"seq": seq, "t_ns": now, "n": n})
            t = now
        elif kind == _TICK:
            _, _, step, missed, link_ok, truth = item
            t = step.t_ns
            self._msg(rs.TICK, t, {"seq": seq, "t_ns": t, "missed": int(missed), "link_ok": bool(link_ok)})
            for topic, body in rs.step_messages(step, seq):
                self._msg(topic, t, body)
            if truth is not None:
                self._msg(rs.TRUTH, t, {"seq": seq, "tick_ns": t, **rs.sample_body(truth)}, truth.t_ns)
                self._view_msgs(seq, t, self._view.on_truth(t, truth_message(truth)))
            self._view_msgs(seq, t, self._view.on_state(t, state_message(step)))
            for ev in step.output.events:
                self._view_msgs(seq, ev.t_ns, self._view.on_event(ev.t_ns, event_message(ev)))
        elif kind == _CMD:
            _, _, now, verb, args, res = item
            self._msg(rs.OPERATOR, now, {"seq": seq, "t_ns": now, "verb": verb, "args": rs.plain(args),
                                         "ok": bool(res.ok), "mode": str(res.mode), "reason": str(res.reason)})
            t = now
        else:
            _, _, now, diag = item
            self._msg(rs.DIAG, now, {"seq": seq, "t_ns": now, "diag": rs.plain(diag)})
            self._view_msgs(seq, now, self._view.on_diag(now, rs.plain(diag)))
            t = now
        if self._last_flush_ns is None:
            self._last_flush_ns = t
        elif t - self._last_flush_ns >= self.flush_ns:
            self._writer.flush()  # closes the chunk and flushes the file: a kill loses at most this second
            self._last_flush_ns = t
            self.flushes += 1

    def counters(self) -> dict[str, Any]:
        return {"handoffs": self._seq, "queued": len(self._q), "dropped": self.dropped, "messages": self.written,
                "flushes": self.flushes, "failed": self.failure}

    def summary_block(self) -> dict[str, Any]:
        """The run summary's ``recording`` block."""
        return {"path": str(self.path), "messages": self.written, "dropped": self.dropped, "failed": self.failure}


def _why(exc: OSError | ValueError) -> str:
    """A write error in one line, errno name first: ``ENOSPC: No space left on device``."""
    code = getattr(exc, "errno", None)
    name = errno.errorcode.get(code, "") if code else ""
    text = getattr(exc, "strerror", None) or str(exc) or type(exc).__name__
    return f"{name}: {text}" if name else text


__all__ = ["Recorder", "config_table"]
