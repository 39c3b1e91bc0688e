"""The recorder's file: MCAP every reader opens, every channel with its JSON Schema, inputs complete and ordered."""

from __future__ import annotations

import itertools
import json

from mcap.reader import make_reader

from driftd.observers import TickHook
from driftd.recording import schema as rs
from driftd.recording.reader import read_recording


def test_file_opens_with_the_mcap_reader_and_has_every_channel_with_a_schema(rec_short):
    with open(rec_short, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None  # finished cleanly: indexed
        topics = {c.topic: c for c in summary.channels.values() if c.topic in rs.ALL_TOPICS}
        assert set(topics) == set(rs.ALL_TOPICS)  # truth too: this is a simulation
        view = {c.topic for c in summary.channels.values()} - set(topics)
        assert view == {f"/sim/{k}" for k in ("scene", "tf", "log", "state", "errors", "diag")}  # the Foxglove view
        for topic, ch in topics.items():
            assert ch.message_encoding == "json"
            schema = summary.schemas[ch.schema_id]
            assert schema.encoding == "jsonschema"
            doc = json.loads(schema.data)
            assert doc["type"] == "object" and "seq" in doc["properties"], topic
        counts = summary.statistics.channel_message_counts
        for topic in (*rs.MEASUREMENTS, rs.FUSE, rs.TICK, *rs.OUTPUTS[:3], rs.DIAG, rs.TRUTH):
            assert counts.get(topics[topic].id, 0) > 0, f"no messages on {topic}"
        assert summary.chunk_indexes and len(summary.chunk_indexes) >= 3  # one chunk per recorded second
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert meta["driftd"]["format"] == str(rs.SCHEMA_VERSION)
    assert meta["driftd.end"]["dropped"] == "0"
    assert json.loads(meta["driftd"]["config"])["loop"]["period_s"] == 0.01


def test_messages_follow_their_schema_fields(rec_short):
    rec = read_recording(rec_short)
    assert rec.complete
    for topic in rs.ALL_TOPICS:
        props = rs.SCHEMAS[topic]["properties"]
        for m in rec.topic(topic)[:50]:
            assert set(m) == set(props), topic
            for k, v in m.items():
                kind = props[k].get("type")
                if kind == "integer":
                    assert isinstance(v, int), (topic, k)
                elif kind == ["number", "null"]:
                    assert v is None or isinstance(v, int | float), (topic, k)


def test_hand_offs_are_contiguous_and_ticks_are_100_hz(rec_short):
    rec = read_recording(rec_short)
    seqs = sorted({m["seq"] for t in rec.messages for m in rec.topic(t)})
    assert seqs == list(range(len(seqs)))
    ticks = [m["t_ns"] for m in rec.topic(rs.TICK)]
    assert len(ticks) == 301
    assert all(abs(b - a - 10_000_000) <= 2 for a, b in itertools.pairwise(ticks))  # the loop's float time: +-1 ns
    # Every measurement carries both stamps, and was pushed no earlier than it was received.
    for topic in rs.MEASUREMENTS:
        for m in rec.topic(topic):
            assert m["t_ns"] <= m["t_recv_ns"] <= m["t_push_ns"], topic


def test_config_round_trips_exactly(rec_short):
    from driftd.config import load

    cfg = read_recording(rec_short).config(with_devices=True)
    ref = load(None, {"telemetry": {"enabled": False}})
    assert cfg.components == ref.components
    assert (cfg.run, cfg.loop, cfg.devices) == (ref.run, ref.loop, ref.devices)


def test_recording_off_leaves_the_run_unchanged(rec_short):
    """The recorder only reads: the recorded run's outputs equal a run without it (same seed, virtual time)."""
    from driftd.config import load
    from driftd.runtime import Daemon
    from hal.clock import VirtualClock, run

    cfg = load(None, {"telemetry": {"enabled": False}})
    daemon = Daemon(cfg, VirtualClock(), seed=1, duration_s=3.0)
    cmds: list = []
    daemon.observers.append(TickHook(lambda step: cmds.append(step.command)))
    run(daemon.run(), daemon.clock)
    recorded = read_recording(rec_short).topic(rs.COMMAND)
    assert len(recorded) == len(cmds)
    assert all(m["steering_rad"] == c.steering_rad and m["wheel_speed_rad_s"] == c.wheel_speed_rad_s
               for m, c in zip(recorded, cmds, strict=True))
