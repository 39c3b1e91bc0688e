"""Reading a flight recording back: every message in file order, tolerant of a file cut by a crash.

``read_recording(path)`` returns a :class:`Recording`: the ``driftd`` metadata (format, seed, t0, the effective
configuration), the messages per driftd topic (decoded JSON, in file order = hand-off order; the Foxglove view's
channels, for viewers only, are skipped) and ``damage``: None for a complete file, else one sentence saying where
reading stopped and why (a file cut by a kill ends inside its last chunk; a corrupted chunk fails its CRC).
Messages up to the damage are kept; nothing after it is trusted.

Raises :class:`RecordingError` (a ValueError) with a one-line reason when the file cannot be used at all: not
readable, not MCAP, not a driftd recording (no metadata), an unknown format version, a message that is not JSON.
Any exception of the mcap library on damaged bytes is turned into ``damage``, never let through.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from driftd.recording import schema as rs

_MAX_EXPANSION = 200  # a chunk claiming more than this x its compressed size (+1 MiB) is corrupt


class RecordingError(ValueError):
    """The file is not a usable driftd recording (the message names the file and the reason)."""


@dataclass
class Recording:
    path: Path
    meta: dict[str, str]
    end: dict[str, str] | None
    messages: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    damage: str | None = None

    @property
    def complete(self) -> bool:
        return self.damage is None and self.end is not None

    @property
    def t0_ns(self) -> int:
        return self._meta_int("t0_ns")

    @property
    def seed(self) -> int:
        return self._meta_int("seed")

    def _meta_int(self, key: str) -> int:
        raw = self.meta.get(key, "0")
        try:
            return int(raw)
        except ValueError:  # int() said only "invalid literal": name the file and the field
            raise RecordingError(f"{self.path}: the driftd metadata's {key} {raw!r:.40} is not an integer") from None

    def config_table(self) -> dict[str, Any]:
        try:
            table = json.loads(self.meta["config"])
        except (KeyError, ValueError, RecursionError) as exc:
            raise RecordingError(f"{self.path}: the driftd metadata has no readable config ({exc})") from exc
        if not isinstance(table, dict):
            raise RecordingError(f"{self.path}: the recorded config is not a table")
        return table

    def config(self, *, with_devices: bool = False) -> Any:
        """The recorded effective configuration (devices dropped by default: replay opens none)."""
        from driftd.config import ConfigError, from_table

        table = self.config_table()
        if not with_devices:
            table.pop("devices", None)
        try:
            return from_table(table, f"{self.path}:config")
        except ConfigError as exc:
            raise RecordingError(f"{self.path}: the recorded config does not load here: {exc.problems[0]}") from exc

    def topic(self, name: str) -> list[dict[str, Any]]:
        return self.messages.get(name, [])

    def counts(self) -> dict[str, int]:
        return {t: len(v) for t, v in self.messages.items()}


def _chunk_records(chunk: Any) -> list[Any]:
    from mcap.stream_reader import breakup_chunk

    if chunk.uncompressed_size > _MAX_EXPANSION * len(chunk.data) + (1 << 20):
        raise ValueError(f"chunk claims {chunk.uncompressed_size} bytes from {len(chunk.data)}")
    return breakup_chunk(chunk, validate_crc=True)


def read_recording(path: str | Path) -> Recording:
    from mcap.records import Channel, Chunk, Footer, Message, Metadata

    path = Path(path)
    try:
        size = os.path.getsize(path)
        stream = open(path, "rb")  # noqa: SIM115 - closed below
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    from mcap.stream_reader import StreamReader

    channels: dict[int, str] = {}
    meta: dict[str, str] | None = None
    end: dict[str, str] | None = None
    messages: dict[str, list[dict[str, Any]]] = {}
    damage: str | None = None
    footer = False
    n_records = 0
    try:
        reader = StreamReader(stream, emit_chunks=True, validate_crcs=True, record_size_limit=max(size, 64))
        records = reader.records
        while True:
            try:
                record = next(records)
            except StopIteration:
                break
            except Exception as exc:
                if n_records == 0:
                    raise RecordingError(f"{path}: not an MCAP file ({type(exc).__name__}: {exc})") from exc
                damage = f"reading stopped after {n_records} records: {type(exc).__name__}: {exc}".rstrip(": ")
                break
            n_records += 1
            inner = [record]
            if isinstance(record, Chunk):
                try:
                    inner = _chunk_records(record)
                except Exception as exc:
                    damage = f"chunk {n_records} unreadable: {type(exc).__name__}: {exc}"
                    break
            for r in inner:
                if isinstance(r, Channel):
                    channels[r.id] = r.topic
                elif isinstance(r, Message):
                    topic = channels.get(r.channel_id)
                    if topic is None:
                        raise RecordingError(f"{path}: message on unknown channel {r.channel_id}")
                    if topic not in rs.ALL_TOPICS:  # the Foxglove view's channels: for the viewer, not replay
                        continue
                    try:
                        body = json.loads(r.data)
                    except (ValueError, RecursionError) as exc:  # RecursionError: arrays nested ~1000 deep
                        raise RecordingError(f"{path}: a {topic} message is not JSON "
                                             f"({type(exc).__name__}: {str(exc)[:120]})") from exc
                    if not isinstance(body, dict) or not isinstance(body.get("seq"), int):
                        raise RecordingError(f"{path}: a {topic} message has no integer seq")
                    messages.setdefault(topic, []).append(body)
                elif isinstance(r, Metadata):
                    if r.name == "driftd":
                        meta = dict(r.metadata)
                    elif r.name == "driftd.end":
                        end = dict(r.metadata)
                elif isinstance(r, Footer):
                    footer = True
    finally:
        stream.close()
    if meta is None:
        raise RecordingError(f"{path}: not a driftd recording (no 'driftd' metadata record)"
                             + (f"; {damage}" if damage else ""))
    if meta.get("format") not in {str(v) for v in rs.READABLE_VERSIONS}:
        raise RecordingError(f"{path}: recording format {meta.get('format')!r}, this driftd reads "
                             f"{', '.join(map(str, rs.READABLE_VERSIONS))}")
    if damage is None and not footer:
        damage = "the file ends without an MCAP footer (cut short)"
    return Recording(path, meta, end, messages, damage)


__all__ = ["Recording", "RecordingError", "read_recording"]
