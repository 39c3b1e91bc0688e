"""The recording reader on truncated and corrupted files: a Recording (with ``damage``) or RecordingError, never
another exception; replay on what was read gives equal, a Mismatch, or a named error."""

from __future__ import annotations

import contextlib
import functools

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from recordings import _DIR, recording

from driftd.recording import schema as rs
from driftd.recording.reader import RecordingError, read_recording
from driftd.recording.replay import Replayer


@functools.cache
def _bytes() -> bytes:
    return recording(1.0).read_bytes()


def _read(data: bytes, name: str):
    path = _DIR / name
    path.write_bytes(data)
    try:
        return read_recording(path)
    except RecordingError as exc:
        assert str(exc).startswith(str(path)), exc  # names the file
        return None


FUZZ = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@FUZZ
@given(st.floats(0.0, 1.0))
def test_truncated_anywhere(frac):
    data = _bytes()
    rec = _read(data[: int(len(data) * frac)], "trunc.mcap")
    if rec is not None and frac < 1.0:
        assert rec.damage is not None


@FUZZ
@given(st.lists(st.tuples(st.floats(0.0, 1.0, exclude_max=True), st.integers(0, 255)), min_size=1, max_size=8))
def test_corrupted_bytes(flips):
    data = bytearray(_bytes())
    for frac, value in flips:
        data[int(len(data) * frac)] = value
    _read(bytes(data), "flip.mcap")


@FUZZ
@given(st.binary(max_size=256))
def test_garbage_and_garbage_after_the_magic(blob):
    _read(blob, "garbage.mcap")
    _read(_bytes()[:8] + blob, "magic.mcap")


@settings(max_examples=15, deadline=None)
@given(st.floats(0.3, 1.0, exclude_max=True), st.integers(0, 255))
def test_replay_on_damaged_files_never_crashes(frac, value):
    data = bytearray(_bytes())
    data[int(len(data) * frac)] = value
    rec = _read(bytes(data), "replay.mcap")
    if rec is None:
        return
    with contextlib.suppress(RecordingError, rs.FieldError):  # anything else fails the test
        Replayer(rec).run()


def test_the_undamaged_file_reads_complete():
    rec = _read(_bytes(), "ok.mcap")
    assert rec is not None and rec.complete and rec.topic(rs.TICK)
