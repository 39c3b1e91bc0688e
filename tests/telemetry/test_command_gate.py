"""The command gate on data: HMAC and nonce rules, e-stop always, malformed and oversized refused, key files."""

from __future__ import annotations

import os

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from driftd.bus.commands import CommandGate, KeyFileError, canonical, encode_request, load_key, sign
from driftd.config import CommandParams
from hal.clock import wall_ns

KEY = b"0123456789abcdef0123456789abcdef"
AUTH = CommandParams(allow_unauthenticated=False, key_file="unused", max_payload_bytes=4096)
OPEN = CommandParams(allow_unauthenticated=True)


def gate(params: CommandParams = AUTH, key: bytes | None = KEY) -> CommandGate:
    return CommandGate(params, "a", key)


def test_signed_command_accepted_once_and_its_replay_refused():
    g = gate()
    payload = encode_request("a", "arm", nonce=10, key=KEY)
    assert g.check("arm", payload).accepted
    again = g.check("arm", payload)
    assert not again.accepted and again.refusal == "replayed"
    older = g.check("arm", encode_request("a", "arm", nonce=9, key=KEY))
    assert older.refusal == "replayed"
    assert g.check("arm", encode_request("a", "arm", nonce=11, key=KEY)).accepted
    assert g.counters()["refused"]["replayed"] == 2 and g.last_nonce == 11


def test_unsigned_wrong_key_wrong_car_and_tampered_requests_are_unauthenticated():
    g = gate()
    assert g.check("arm", encode_request("a", "arm", nonce=1)).refusal == "unauthenticated"
    assert g.check("arm", encode_request("a", "arm", nonce=2, key=b"x" * 32)).refusal == "unauthenticated"
    assert g.check("arm", encode_request("b", "arm", nonce=3, key=KEY)).refusal == "unauthenticated"
    msg = msgpack.unpackb(encode_request("a", "set_reference", {"radius_m": 1.2}, nonce=4, key=KEY))
    msg["args"]["radius_m"] = 2.0
    assert g.check("set_reference", msgpack.packb(msg)).refusal == "unauthenticated"
    # A signed "stop" sent to the "start" key: the verb field does not match the key.
    assert g.check("start", encode_request("a", "stop", nonce=5, key=KEY)).refusal == "malformed"
    assert g.last_nonce == 0  # nothing was accepted


def test_estop_is_accepted_without_authentication_and_even_replayed():
    g = gate()
    for payload in (b"", msgpack.packb({}), msgpack.packb({"verb": "estop"}), encode_request("a", "estop", nonce=1)):
        d = g.check("estop", payload)
        assert d.accepted and d.verb == "estop"
    signed = encode_request("a", "estop", nonce=50, key=KEY)
    assert g.check("estop", signed).accepted and g.last_nonce == 50
    assert g.check("estop", signed).accepted  # replayed, still obeyed
    # malformed e-stops are still refused: arguments, another verb, not a map
    assert g.check("estop", msgpack.packb({"args": {"x": 1}})).refusal == "malformed"
    assert g.check("estop", msgpack.packb({"verb": "arm"})).refusal == "malformed"
    assert g.check("estop", msgpack.packb([1, 2])).refusal == "malformed"
    assert g.check("estop", b"x" * 5000).refusal == "oversized"


def test_allow_unauthenticated_accepts_unsigned_but_still_checks_the_shape():
    g = gate(OPEN, None)
    assert g.check("start", encode_request("a", "start", nonce=1)).accepted
    assert g.check("start", msgpack.packb({"verb": "start"})).accepted  # no nonce needed either
    assert g.check("start", msgpack.packb({"verb": "start", "extra": 1})).refusal == "malformed"
    assert g.check("fly", msgpack.packb({"verb": "fly"})).refusal == "unknown_verb"


@pytest.mark.parametrize("msg, why", [
    ({"verb": "set_reference", "args": {"radius_m": "big"}, "nonce": 1}, "finite number"),
    ({"verb": "set_reference", "args": {"radius_m": float("nan")}, "nonce": 1}, "finite number"),
    ({"verb": "set_reference", "args": {"radius_m": True}, "nonce": 1}, "finite number"),
    ({"verb": "set_reference", "args": {"colour": 1}, "nonce": 1}, "unknown set_reference argument"),
    ({"verb": "set_reference", "args": {"direction": 1}, "nonce": 1}, "string"),
    ({"verb": "set_reference", "args": [1], "nonce": 1}, "args must be a map"),
    ({"verb": "arm", "args": {"radius_m": 1.0}, "nonce": 1}, "takes no arguments"),
    ({"verb": "arm", "nonce": -1}, "nonce"),
    ({"verb": "arm", "nonce": "1"}, "nonce"),
    ({"verb": "arm", "nonce": 1, "mac": "zz"}, "64 hex"),
    ({"verb": "arm", "nonce": 1, "t_ns": 1.5}, "t_ns"),
])
def test_malformed_fields_are_named(msg, why):
    d = gate(OPEN, None).check(msg["verb"], msgpack.packb(msg))
    assert not d.accepted and d.refusal == "malformed" and why in d.reason


def test_set_reference_numbers_arrive_as_floats():
    d = gate().check("set_reference", encode_request("a", "set_reference", {"radius_m": 2, "direction": "cw"},
                                                     nonce=1, key=KEY))
    assert d.accepted and d.args == {"radius_m": 2.0, "direction": "cw"} and isinstance(d.args["radius_m"], float)


def test_canonical_form_is_independent_of_argument_order_and_covers_t_ns():
    a = canonical("a", "set_reference", {"radius_m": 1.0, "centre_x_m": 0.5}, 7, None)
    b = canonical("a", "set_reference", {"centre_x_m": 0.5, "radius_m": 1.0}, 7, None)
    assert a == b == msgpack.packb(["driftd-cmd-v1", "a", "set_reference", 7, None,
                                    [["centre_x_m", 0.5], ["radius_m", 1.0]]])
    assert sign(KEY, "a", "arm", {}, 7, 1) != sign(KEY, "a", "arm", {}, 7, 2)
    g = gate()
    assert g.check("arm", encode_request("a", "arm", nonce=7, t_ns=wall_ns(), key=KEY)).accepted


VERB = st.sampled_from(["arm", "disarm", "start", "stop", "reset", "set_reference", "x", "", "cmd"])
JUNK = st.recursive(st.none() | st.booleans() | st.integers(min_value=-2**63, max_value=2**64 - 1)
                    | st.floats() | st.text(max_size=20) | st.binary(max_size=20),
                    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=8), kids, max_size=4),
                    max_leaves=20)


@settings(max_examples=300, deadline=None)
@given(verb=VERB, payload=st.binary(max_size=300) | JUNK.map(lambda v: msgpack.packb(v, use_bin_type=True)))
def test_fuzzed_payloads_never_raise_and_never_pass_authentication(verb, payload):
    g = gate()
    d = g.check(verb, payload)
    assert not d.accepted and d.refusal in ("malformed", "unknown_verb", "unauthenticated", "oversized")
    assert g.check("arm", encode_request("a", "arm", nonce=1, key=KEY)).accepted  # the gate still works


@settings(max_examples=100, deadline=None)
@given(payload=st.binary(max_size=300) | JUNK.map(lambda v: msgpack.packb(v, use_bin_type=True)))
def test_fuzzed_estops_never_raise(payload):
    gate().check("estop", payload)  # accepted or refused, never an exception


# ------------------------------------------------------------------------------------------------ key files

def test_key_file_permissions_and_presence(tmp_path):
    path = tmp_path / "cmd.key"
    with pytest.raises(KeyFileError, match=r"cmd\.key: missing"):
        load_key(path)
    path.write_text(KEY.decode() + "\n")
    os.chmod(path, 0o644)
    with pytest.raises(KeyFileError, match=r"cmd\.key: mode 0644 lets group/others"):
        load_key(path)
    os.chmod(path, 0o640)
    with pytest.raises(KeyFileError, match="mode 0640"):
        load_key(path)
    os.chmod(path, 0o600)
    assert load_key(path) == KEY  # surrounding whitespace stripped
    path.write_text("short")
    os.chmod(path, 0o600)
    with pytest.raises(KeyFileError, match="at least 16"):
        load_key(path)
    with pytest.raises(KeyFileError, match="not a regular file"):
        os.chmod(tmp_path, 0o700)
        load_key(tmp_path)


# ------------------------------------------------------------------------------------------------ the server's inbox

class _Query:
    def __init__(self, verb: str, payload: bytes) -> None:
        import threading

        self.key_expr, self.payload = f"driftd/a/cmd/{verb}", _Bytes(payload)
        self.replies: list[dict] = []
        self.replied = threading.Event()

    def reply(self, key: str, data: bytes) -> None:
        self.replies.append(msgpack.unpackb(data, raw=False))
        self.replied.set()

    def drop(self) -> None:
        pass


class _Bytes:
    def __init__(self, data: bytes) -> None:
        self.data = data

    def to_bytes(self) -> bytes:
        return self.data


def _idle_server(max_pending: int = 2, timeout_s: float = 30.0):
    """A server on a loop that never runs: nothing accepted is ever executed."""
    import asyncio

    from driftd.bus.commands import CommandServer

    server = CommandServer(CommandParams(allow_unauthenticated=True, max_pending=max_pending), "a", lambda: 0,
                           lambda *a: None, lambda: "disarmed", reply_timeout_s=timeout_s)
    loop = asyncio.new_event_loop()
    server.attach(loop)
    return server, loop


def test_accepted_commands_past_max_pending_are_overloaded_and_estops_always_taken():
    server, loop = _idle_server(max_pending=2)
    try:
        qs = [_Query("arm", msgpack.packb({"verb": "arm"})) for _ in range(4)] + [_Query("estop", b"")]
        for q in qs:
            server._on_query(q)  # returns at once: the loop is not even running
        assert [len(q.replies) for q in qs] == [0, 0, 1, 1, 0]
        assert qs[2].replies[0]["reason"].startswith("overloaded")
        assert server.counters()["refused"]["overloaded"] == 2
        server.close()
        assert all(q.replies[-1]["reason"] == "daemon stopping" for q in (qs[0], qs[1], qs[4]))
    finally:
        loop.close()


def test_a_command_the_loop_never_executes_is_answered_no_answer():
    server, loop = _idle_server(timeout_s=0.05)
    try:
        q = _Query("disarm", msgpack.packb({"verb": "disarm"}))
        server._on_query(q)
        assert q.replied.wait(10)  # the replier's deadline, real time
        assert q.replies[0]["reason"].startswith("no_answer") and server.counters()["refused"]["no_answer"] == 1
        server.close()
        assert len(q.replies) == 1  # answered once
    finally:
        loop.close()


def test_signed_commands_must_be_fresh_by_the_cars_wall_clock():
    now = [10**18]
    g = CommandGate(AUTH, "a", KEY, wall_ns=lambda: now[0])  # booted at 10**18 ns

    def arm(nonce, t_ns):
        return g.check("arm", encode_request("a", "arm", nonce=nonce, key=KEY, t_ns=t_ns))

    now[0] += 10**9
    assert arm(1, 10**18 - 10**6).reason.startswith("signed 0.001 s before this daemon started")
    now[0] += 60 * 10**9
    assert arm(1, now[0] - 10**9).accepted  # 1 s old
    assert arm(2, now[0] + 10**9).accepted  # 1 s ahead (clock skew)
    old = arm(3, now[0] - 31 * 10**9)
    assert old.refusal == "stale" and "signed 31.0 s ago" in old.reason
    assert arm(4, now[0] + 31 * 10**9).refusal == "stale"
    assert g.check("arm", encode_request("a", "arm", nonce=6)).refusal == "unauthenticated"
    assert g.last_nonce == 2  # a stale command consumes no nonce
    missing = msgpack.unpackb(encode_request("a", "arm", nonce=7, key=KEY, t_ns=now[0]))
    del missing["t_ns"]
    missing["mac"] = sign(KEY, "a", "arm", {}, 7, None)
    assert "t_ns (the sender's wall clock" in g.check("arm", msgpack.packb(missing)).reason
    off = CommandGate(CommandParams(allow_unauthenticated=False, key_file="k", max_age_s=0.0), "a", KEY)
    assert off.check("arm", encode_request("a", "arm", nonce=1, key=KEY, t_ns=1)).accepted  # the check turned off
