"""Exact replay: a recorded 20 s virtual-time run through a fresh pipeline gives the recorded outputs bit for bit."""

from __future__ import annotations

import json

from driftd.recording import replay as rp
from driftd.recording import schema as rs
from driftd.recording.reader import read_recording


def test_replay_of_a_20_s_run_is_exactly_equal(rec20, tmp_path, capsys):
    out = tmp_path / "replay.json"
    assert rp.main([str(rec20), "--summary", str(out)]) == 0
    s = json.loads(out.read_text())
    assert s["equal"] and s["complete"]
    assert s["ticks"] == 2001
    assert s["outputs_compared"] >= 3 * 2001  # estimate, command, control diagnostics per tick (+ events)
    assert s["fused"] > 10_000
    assert "replay equal" in capsys.readouterr().out


def test_a_changed_parameter_is_caught_at_the_first_differing_output(rec20):
    rec = read_recording(rec20)
    table = rec.config_table()
    table["estimator"]["gyro_std_rad_s"] *= 1.0001
    rec.meta["config"] = json.dumps(table)
    mismatch = rp.Replayer(rec).run()
    assert mismatch is not None
    assert mismatch.topic == rs.ESTIMATE  # the estimate differs before any command does
    assert "recorded" in str(mismatch) and "replayed" in str(mismatch)


def test_a_tampered_output_is_reported_with_seq_field_and_values(rec20):
    rec = read_recording(rec20)
    victim = rec.topic(rs.COMMAND)[1234]
    victim["steering_rad"] += 1e-12
    mismatch = rp.Replayer(rec).run()
    assert mismatch is not None and mismatch.seq == victim["seq"] and mismatch.topic == rs.COMMAND
    assert mismatch.detail.startswith("steering_rad:")


def test_a_dropped_hand_off_makes_replay_refuse(rec20, capsys):
    rec = read_recording(rec20)
    del rec.messages["/imu/gyro"][10]
    try:
        rp.Replayer(rec).inputs()
    except ValueError as exc:
        assert "hand-offs missing" in str(exc)
    else:  # pragma: no cover
        raise AssertionError("a gap in seq must refuse an exact replay")


def test_cli_exit_codes(rec20, tmp_path, capsys):
    bad = tmp_path / "not.mcap"
    bad.write_bytes(b"hello")
    assert rp.main([str(bad)]) == 2
    assert "not an MCAP file" in capsys.readouterr().err


def test_a_recording_of_an_older_schema_is_refused_by_replay_in_one_line_but_still_read(rec20, monkeypatch, capsys):
    # rec20 is written at the current schema: make the current one newer, so rec20 is "a recording made before".
    monkeypatch.setattr(rs, "SCHEMA_VERSION", rs.SCHEMA_VERSION + 1)
    monkeypatch.setattr(rs, "READABLE_VERSIONS", (*rs.READABLE_VERSIONS, rs.SCHEMA_VERSION))
    assert rp.main([str(rec20)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"recorded with schema {rs.SCHEMA_VERSION - 1}" in err
    assert "record it again" in err
    assert read_recording(rec20).counts()  # the reader (and so driftd report) still takes it
