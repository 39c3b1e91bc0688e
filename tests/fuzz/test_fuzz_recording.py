"""Recording files (driftd/recording/reader.py, recschema.py, replay.py) that are valid MCAP but carry hostile content.

tests/recording/test_reader_fuzz.py cuts and flips the bytes of a real recording; here the container is sound and
the *messages* lie: bodies that are not JSON, JSON nested thousands deep, wrong types, missing fields, NaN/Infinity,
huge and negative integers, metadata whose t0/seed/config are junk. Property: ``read_recording`` gives a Recording
or RecordingError; ``Replayer(rec).run()`` gives None, a Mismatch, or RecordingError/FieldError, nothing else; every
decoded measurement is finite (or NaN from null) or refused. Found by it: RecursionError out of the reader (deep
JSON in a message or in the config), ValueError "invalid literal" for a junk t0_ns/seed, and Infinity accepted as a
measurement value. Budget: tests/fuzz/fuzzkit.py.
"""

from __future__ import annotations

import dataclasses
import json
import math

import pytest
from fuzzkit import HOSTILE_NUMBERS, VALUES, fuzz, write_recording
from hypothesis import given
from hypothesis import strategies as st

from driftd.recording import schema as rs
from driftd.recording.reader import RecordingError, read_recording
from driftd.recording.replay import Replayer

T = 1_000_000_000


def _pose(seq: int) -> dict:
    from hal.samples import PoseSample

    body = {f.name: 0.0 for f in dataclasses.fields(PoseSample)}
    body.update(seq=seq, t_ns=T + seq * 10**7, t_recv_ns=T + seq * 10**7, t_push_ns=T + seq * 10**7,
                tracking_ok=True)
    return body


def _valid(seq: int, topic: str) -> dict:
    if topic in rs.MEASUREMENTS:
        return _pose(seq) if topic == "/zed/pose" else {"seq": seq, "t_ns": T, "t_push_ns": T}
    if topic == rs.FUSE:
        return {"seq": seq, "t_ns": T + seq * 10**7, "n": 1}
    if topic == rs.TICK:
        return {"seq": seq, "t_ns": T + seq * 10**7, "missed": 0, "link_ok": True}
    if topic == rs.OPERATOR:
        return {"seq": seq, "t_ns": T, "verb": "arm", "args": {}, "ok": True, "mode": "armed", "reason": ""}
    return {"seq": seq, "tick_ns": T}


TOPIC = st.sampled_from([*rs.INPUTS, *rs.OUTPUTS, "/zed/pose", "/zed/pose"])
FIELD = st.sampled_from(["seq", "t_ns", "t_push_ns", "x_m", "yaw_rad", "tracking_ok", "n", "missed", "link_ok",
                         "verb", "args", "t_recv_ns", "var_xy_m2"])
HOSTILE = HOSTILE_NUMBERS | VALUES


def _dumps(body) -> bytes:
    return json.dumps(body, allow_nan=True, default=repr).encode()


@st.composite
def messages(draw):
    out = []
    for seq in range(draw(st.integers(0, 8))):
        topic = draw(TOPIC)
        body = _valid(seq, topic)
        for _ in range(draw(st.integers(0, 2))):
            if draw(st.booleans()):
                body[draw(FIELD)] = draw(HOSTILE)
            else:
                body.pop(draw(FIELD), None)
        data = _dumps(body)
        kind = draw(st.integers(0, 9))
        if kind == 0:
            data = draw(st.binary(max_size=40))
        elif kind == 1:
            data = b'{"seq":%d,"x":' % seq + b"[" * 3000 + b"]" * 3000 + b"}"
        out.append((topic, data))
    return out


def _replay(rec) -> None:
    try:
        Replayer(rec).run()
    except (RecordingError, rs.FieldError) as exc:
        assert str(exc)


@fuzz(40)
@given(messages())
def test_hostile_messages_are_read_or_refused_and_replay_never_crashes(tmp_path_factory, msgs):
    path = write_recording(tmp_path_factory.getbasetemp() / "hostile.mcap", msgs)
    try:
        rec = read_recording(path)
    except RecordingError as exc:
        assert str(exc).startswith(str(path))
        return
    _replay(rec)


META = st.sampled_from(["t0_ns", "seed", "config", "format"])


@fuzz(40)
@given(st.dictionaries(META, st.text(max_size=20) | st.sampled_from(["[" * 3000, "[1]", "{}", "null", "1e999",
                                                                    '{"loop": {"period_s": NaN}}']), max_size=3))
def test_junk_metadata_is_a_recording_error(tmp_path_factory, meta):
    tick = [("/control/tick", _dumps(_valid(0, rs.TICK)))]
    path = write_recording(tmp_path_factory.getbasetemp() / "meta.mcap", tick, meta=meta)
    try:
        rec = read_recording(path)
        _ = rec.t0_ns, rec.seed
    except RecordingError:
        return
    _replay(rec)


@fuzz(150)
@given(st.sampled_from(sorted(rs.MEASUREMENTS)), FIELD, HOSTILE | st.floats())
def test_decoded_measurements_are_finite_or_nan_or_refused(topic, field, value):
    from hal.samples import PoseSample

    cls = rs.MEASUREMENTS[topic]
    body = {f.name: (True if str(f.type) == "bool" else 0 if str(f.type) == "int" else 0.5)
            for f in dataclasses.fields(cls)}
    body["t_push_ns"] = T
    body[field] = value
    body = json.loads(_dumps(body))  # what the reader would hand over (Infinity/NaN parse back as floats)
    try:
        _, sample = rs.decode_sample(topic, body)
    except rs.FieldError as exc:
        assert topic in str(exc)
        return
    for f in dataclasses.fields(cls):
        v = getattr(sample, f.name)
        if isinstance(v, float):
            assert math.isfinite(v) or (math.isnan(v) and body.get(f.name) is None), (f.name, v)
    assert cls is not PoseSample or isinstance(sample.tracking_ok, bool)


@pytest.mark.parametrize("data, needle", [
    (b'{"seq":0,"x":' + b"[" * 5000 + b"]" * 5000 + b"}", "is not JSON (RecursionError"),
])
def test_json_nested_too_deep_is_a_recording_error(tmp_path, data, needle):
    with pytest.raises(RecordingError, match=needle.replace("(", r"\(")):
        read_recording(write_recording(tmp_path / "deep.mcap", [("/control/tick", data)]))


def test_junk_t0_and_a_deep_config_are_recording_errors(tmp_path):
    rec = read_recording(write_recording(tmp_path / "t0.mcap", [], meta={"t0_ns": "soon"}))
    with pytest.raises(RecordingError, match="t0_ns 'soon' is not an integer"):
        _ = rec.t0_ns
    rec = read_recording(write_recording(tmp_path / "cfg.mcap", [], meta={"config": "[" * 5000}))
    with pytest.raises(RecordingError, match="no readable config"):
        rec.config()


def test_an_infinite_measurement_is_refused_naming_the_field():
    body = {**_pose(0), "x_m": math.inf}
    with pytest.raises(rs.FieldError, match="'x_m' must be a finite number or null"):
        rs.decode_sample("/zed/pose", json.loads(_dumps(body)))
