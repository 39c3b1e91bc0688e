"""One daemon on virtual time with telemetry on a free loopback port and authenticated commands; plain zenoh
sessions (written against docs/telemetry.md, not the project's code) subscribe and query it."""

from __future__ import annotations

import itertools
import math
import os
import queue
import re
from pathlib import Path

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from zenoh_live import DaemonThread, client_session, free_port

from driftd.bus import cmdclient
from driftd.bus.commands import encode_request

DOCS = Path(__file__).resolve().parents[2] / "docs" / "telemetry.md"
KEY = b"a-test-key-of-32-bytes-exactly!!"
PERIOD_NS = 10_000_000


def documented_fields(topic: str) -> list[str]:
    """Field names of the docs' table for ``topic`` (rows like ``| `name` | ...``) under '### <topic>'."""
    text = DOCS.read_text(encoding="utf-8")
    section = re.split(r"^### ", text, flags=re.M)
    body = next(s for s in section if s.startswith(f"`{topic}`") or s.startswith(topic))
    return re.findall(r"^\| `([a-z_0-9]+)` \|", body, flags=re.M)


@pytest.fixture(scope="module")
def car(tmp_path_factory):
    key_file = tmp_path_factory.mktemp("key") / "cmd.key"
    key_file.write_bytes(KEY + b"\n")
    os.chmod(key_file, 0o600)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    d = DaemonThread({"car": {"id": "t1"}, "run": {"auto_start": False},
                      "telemetry": {"listen": [endpoint], "connect": [], "multicast_scouting": False},
                      "commands": {"allow_unauthenticated": False, "key_file": str(key_file)}}).start()
    session = client_session(endpoint)
    d.endpoint, d.session, d.key_file = endpoint, session, str(key_file)
    yield d
    session.close()
    d.stop()
    assert d.error is None, d.error


def query(session, key: str, payload: bytes, timeout_s: float = 5.0) -> dict:
    replies = [r for r in session.get(key, payload=payload, timeout=timeout_s) if r.ok is not None]
    assert len(replies) == 1, f"{len(replies)} replies to {key}"
    return msgpack.unpackb(replies[0].ok.payload.to_bytes(), raw=False)


def next_messages(session, key: str, n: int, timeout_s: float = 20.0) -> list[dict]:
    q: queue.Queue = queue.Queue()
    sub = session.declare_subscriber(key, lambda s: q.put(s.payload.to_bytes()))
    try:
        return [msgpack.unpackb(q.get(timeout=timeout_s), raw=False) for _ in range(n)]
    finally:
        sub.undeclare()


def test_plain_subscriber_receives_every_documented_state_field(car):
    fields = documented_fields("state")
    assert len(fields) >= 20, fields
    msgs = next_messages(car.session, "driftd/t1/state", 50)
    for m in msgs:
        missing = [f for f in fields if f not in m]
        assert not missing, missing
        assert m["schema"] == 1 and m["topic"] == "state" and isinstance(m["t_ns"], int)
        assert m["mode"] in ("disarmed", "armed", "entry", "drift", "stopping", "fault", "estop")
        for f in ("beta_rad", "psi_rad", "beta_ref_rad", "e_beta_rad"):
            assert math.isnan(m[f]) or -math.pi <= m[f] <= math.pi, (f, m[f])
        for f in ("x_m", "y_m"):
            assert math.isnan(m[f]) or abs(m[f]) < 50, (f, m[f])
        assert math.isnan(m["speed_m_s"]) or 0 <= m["speed_m_s"] < 20
        assert abs(m["steering_rad"]) < 1.0 and abs(m["wheel_speed_rad_s"]) < 2000
        assert isinstance(m["brake"], bool) and isinstance(m["estimate_valid"], bool)
    ts = [m["t_ns"] for m in msgs]
    assert ts == sorted(ts) and len(set(ts)) == len(ts)
    steps = [b - a for a, b in itertools.pairwise(ts)]
    assert min(steps) >= PERIOD_NS * 0.9  # one per control tick (some may be dropped, never doubled)
    assert any(m["estimate_valid"] for m in msgs)


def test_diag_carries_every_documented_field_and_the_command_counters(car):
    fields = documented_fields("diag")
    m = next_messages(car.session, "driftd/t1/diag", 1)[0]
    assert not [f for f in fields if f not in m]
    assert set(m["commands"]) >= {"received", "accepted", "refused", "executed_ok", "executed_refused"}
    assert m["queue"]["accepted"].get("zed", 0) > 0


def test_unauthenticated_arm_refused_signed_arm_executed_and_its_replay_refused(car):
    unsigned = query(car.session, "driftd/t1/cmd/arm", encode_request("t1", "arm", nonce=1))
    assert unsigned["ok"] is False and unsigned["reason"].startswith("unauthenticated")
    assert unsigned["schema"] == 1 and unsigned["car"] == "t1" and unsigned["t_ns"] is None
    nonce = cmdclient.next_nonce()
    signed = encode_request("t1", "set_reference", {"radius_m": 1.2}, nonce=nonce, key=KEY)
    first = query(car.session, "driftd/t1/cmd/set_reference", signed)
    assert first["ok"] is True and isinstance(first["t_ns"], int), first
    replay = query(car.session, "driftd/t1/cmd/set_reference", signed)
    assert replay["ok"] is False and replay["reason"].startswith("replayed")
    counters = car.daemon.commands.counters()
    assert counters["refused"]["unauthenticated"] >= 1 and counters["refused"]["replayed"] >= 1


def test_estop_unauthenticated_is_acted_on_at_the_next_tick(car):
    marks: list[int] = []
    server = car.daemon.commands
    apply = server._apply

    def marked(verb, now_ns, args):  # runs on the loop: how many ticks had run when the command applied
        marks.append(len(car.steps))
        return apply(verb, now_ns, args)

    server._apply = marked
    try:
        reply = query(car.session, "driftd/t1/cmd/estop", b"")
    finally:
        server._apply = apply
    assert reply["ok"] is True and reply["mode"] == "estop"
    # wait for the next tick on the daemon's own event
    next_messages(car.session, "driftd/t1/state", 2)
    nxt = car.steps[marks[0]]
    assert nxt.mode == "estop" and nxt.command.brake
    assert 0 <= nxt.t_ns - reply["t_ns"] <= PERIOD_NS
    # latched: a signed reset reaches the controller, which refuses it while the (simulated) car still rolls
    reset = query(car.session, "driftd/t1/cmd/reset",
                  encode_request("t1", "reset", nonce=cmdclient.next_nonce(), key=KEY))
    assert reset["mode"] == "estop" and isinstance(reset["t_ns"], int)


FUZZ = (st.binary(max_size=600)
        | st.dictionaries(st.sampled_from(["verb", "args", "nonce", "mac", "t_ns", "x"]),
                          st.none() | st.integers(min_value=-2**63, max_value=2**64 - 1) | st.text(max_size=70)
                          | st.floats() | st.dictionaries(st.text(max_size=12), st.floats() | st.text(max_size=5),
                                                          max_size=3), max_size=6).map(msgpack.packb))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(verb=st.sampled_from(["arm", "start", "reset", "set_reference", "nope"]), payload=FUZZ)
def test_fuzzed_payloads_are_refused_over_zenoh(car, verb, payload):
    reply = query(car.session, f"driftd/t1/cmd/{verb}", payload)
    assert reply["ok"] is False and reply["t_ns"] is None


def test_oversized_refused_and_the_server_keeps_working(car):
    big = query(car.session, "driftd/t1/cmd/arm", b"\x00" * 5000)
    assert big["ok"] is False and big["reason"].startswith("oversized")
    ok = query(car.session, "driftd/t1/cmd/disarm",
               encode_request("t1", "disarm", nonce=cmdclient.next_nonce(), key=KEY))
    assert isinstance(ok["t_ns"], int)  # reached the controller
    assert car.error is None and car.daemon.commands.counters()["refused"]["oversized"] >= 1


def test_cmd_client_exit_codes(car, capsys):
    base = ["--connect", car.endpoint, "--car", "t1", "--timeout", "3"]
    assert cmdclient.main(["set_reference", "--arg", "radius_m=1.1", *base, "--key", car.key_file]) == 0
    assert '"ok": true' in capsys.readouterr().out
    assert cmdclient.main(["start", *base]) == 1  # unsigned
    assert "unauthenticated" in capsys.readouterr().out
    assert cmdclient.main(["arm", "--connect", car.endpoint, "--car", "nobody", "--timeout", "0.3"]) == 2
    assert "no reply" in capsys.readouterr().err


def test_every_topic_carries_the_daemons_run_id(car):
    run_id = car.daemon.telemetry.run_id
    assert re.fullmatch(r"[0-9a-f]{16}", run_id)
    for topic in ("state", "diag"):
        assert {m["run_id"] for m in next_messages(car.session, f"driftd/t1/{topic}", 3)} == {run_id}
