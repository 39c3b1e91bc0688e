"""Command payloads (driftd/bus/commands.py) end to end: gate, nonce, every verb, the controller behind it, the zenoh
callback and the reply decoder.

Beyond tests/telemetry/test_command_gate.py (random payloads never pass authentication): *correctly signed* requests
with hostile fields (every verb, set_reference with values of any type: NaN, infinities, huge, negative, strings,
nested maps) are refused as malformed or reach the controller with finite floats, and the controller then refuses
or sets a reference inside the planner's bounds, never raises; accepted nonces strictly increase whatever order
they come in; ``CommandServer._on_query`` (the zenoh thread's entry) never raises on broken query objects and
counts each failure; ``decode_reply`` raises only ValueError. Budget: tests/fuzz/fuzzkit.py.
"""

from __future__ import annotations

import contextlib
import math

import msgpack
import pytest
from fuzzkit import HOSTILE_NUMBERS, VALUES, fuzz
from hypothesis import event, given
from hypothesis import strategies as st

from driftd.bus.commands import REFERENCE_ARGS, VERBS, CommandGate, CommandServer, decode_reply, encode_request, sign
from driftd.config import CommandParams, load
from driftd.pipeline import Pipeline
from hal.clock import wall_ns

KEY = b"fuzz-key-fuzz-key-fuzz-key-32byt"
AUTH = CommandParams(allow_unauthenticated=False, key_file="unused")
NUMBER = st.floats() | HOSTILE_NUMBERS | st.integers(-(2**63), 2**64 - 1)
ARG_VALUE = NUMBER | VALUES | st.sampled_from(["ccw", "cw", "", "CCW", "sideways"])
ARGS = (st.dictionaries(st.sampled_from(list(REFERENCE_ARGS)), NUMBER | st.sampled_from(["ccw", "cw", "x"]), max_size=5)
        | st.dictionaries(st.sampled_from([*REFERENCE_ARGS, "speed", ""]) | st.text(max_size=6), ARG_VALUE, max_size=6))


@pytest.fixture(scope="module")
def pipeline_factory():
    cfg = load(None, {"telemetry": {"enabled": False}})
    return lambda: Pipeline(cfg, 1_000_000_000)


def _signed(verb: str, args: dict, nonce, t_ns=None, extra: dict | None = None) -> bytes:
    """A request whose MAC verifies over exactly these (possibly hostile) fields."""
    msg = {"verb": verb, "args": args, "nonce": nonce, "mac": sign(KEY, "a", verb, args, nonce, t_ns), **(extra or {})}
    if t_ns is not None:
        msg["t_ns"] = t_ns
    return msgpack.packb(msg, use_bin_type=True)


@fuzz(250)
@given(st.sampled_from(VERBS), ARGS, st.integers(-5, 2**64 + 5), st.none() | st.integers(-(2**63), 2**63 - 1))
def test_signed_hostile_requests_are_refused_or_reach_the_controller_typed(pipeline_factory, verb, args, nonce, t_ns):
    _through_gate_and_controller(pipeline_factory, verb, args, nonce, t_ns)


@fuzz(150)
@given(st.dictionaries(st.sampled_from(list(REFERENCE_ARGS)), NUMBER | st.sampled_from(["ccw", "cw", "x"]),
                       min_size=1, max_size=5))
def test_signed_set_reference_with_hostile_numbers_sets_only_bounded_references(pipeline_factory, args):
    _through_gate_and_controller(pipeline_factory, "set_reference", args, 1, None)


def _through_gate_and_controller(pipeline_factory, verb, args, nonce, t_ns):
    if t_ns is None:  # "no t_ns" stands for a fresh one here: a signed command needs it (the stale test has its own)
        t_ns = wall_ns()
    try:
        payload = _signed(verb, args, nonce, t_ns)
    except (OverflowError, TypeError, ValueError):  # msgpack cannot even carry it
        return
    g = CommandGate(AUTH, "a", KEY)
    d = g.check(verb, payload)
    event(f"accepted={d.accepted}")
    if not d.accepted:
        assert d.refusal in ("malformed", "unauthenticated", "stale", "replayed", "oversized"), d
        return
    assert 1 <= nonce <= 2**64 - 1 or verb == "estop"
    for k, v in d.args.items():
        assert k in REFERENCE_ARGS and verb == "set_reference"
        assert isinstance(v, str) if REFERENCE_ARGS[k] is str else (isinstance(v, float) and math.isfinite(v))
    pipe = pipeline_factory()
    res = pipe.command(d.verb, 2_000_000_000, d.args)  # must not raise
    assert isinstance(res.ok, bool) and isinstance(res.reason, str)
    event(f"{verb} ok={res.ok}")
    if verb == "set_reference" and res.ok:
        target = pipe.controller.planner.target
        pp = pipe.controller.planner.params
        assert pp.radius_min_m <= target.radius_m <= pp.radius_max_m
        assert -1.55 <= target.beta_ref_rad <= 0.0 and target.direction in ("ccw", "cw")
        assert math.isfinite(target.centre_x_m) and math.isfinite(target.centre_y_m)


@fuzz(150)
@given(st.lists(st.tuples(st.sampled_from(VERBS), st.integers(0, 60)), min_size=1, max_size=40))
def test_accepted_nonces_strictly_increase_whatever_order_they_come_in(requests):
    g = CommandGate(AUTH, "a", KEY)
    best = 0
    for verb, nonce in requests:
        d = g.check(verb, encode_request("a", verb, nonce=nonce, key=KEY))
        if verb == "estop":
            assert d.accepted  # always obeyed, signed or not, fresh or replayed
        elif nonce > best:
            assert d.accepted, (verb, nonce, d)
        else:
            assert not d.accepted and d.refusal in ("replayed", "malformed"), (verb, nonce, d)
        if d.authenticated and nonce > best:
            best = nonce
        assert g.last_nonce == best
    c = g.counters()
    assert c["received"] == len(requests) == sum(c["accepted"].values()) + sum(c["refused"].values())


@fuzz(150)
@given(st.dictionaries(st.sampled_from(["verb", "args", "nonce", "mac", "t_ns", "extra", ""]), VALUES, max_size=6),
       st.sampled_from([*VERBS, "nope", "", "*", "$*", "a/b"]))
def test_signed_maps_with_any_fields_never_raise(fields, verb):
    g = CommandGate(AUTH, "a", KEY)
    msg = dict(fields)
    if isinstance(msg.get("args"), dict) and isinstance(msg.get("nonce"), int):
        with contextlib.suppress(OverflowError, TypeError, ValueError):
            msg["mac"] = sign(KEY, "a", str(msg.get("verb")), msg["args"], msg["nonce"], msg.get("t_ns"))
    try:
        payload = msgpack.packb(msg, use_bin_type=True)
    except (OverflowError, TypeError, ValueError):
        return
    d = g.check(verb, payload)
    assert d.accepted or d.refusal, d
    assert g.check("estop", b"").accepted  # the gate still works


class _Payload:
    def __init__(self, data: bytes | None, broken: bool) -> None:
        self.data, self.broken = data, broken

    def to_bytes(self) -> bytes:
        if self.broken:
            raise RuntimeError("payload gone")
        return self.data or b""


class _Query:
    """What zenoh hands ``_on_query``: a key expression, a payload (maybe None), ``reply`` and ``drop``."""

    def __init__(self, key: str, payload: _Payload | None, reply_fails: bool) -> None:
        self.key_expr, self.payload, self.reply_fails = key, payload, reply_fails
        self.replies: list[tuple[str, bytes]] = []
        self.dropped = False

    def reply(self, key: str, data: bytes) -> None:
        if self.reply_fails:
            raise RuntimeError("session closed")
        self.replies.append((key, data))

    def drop(self) -> None:
        self.dropped = True


@fuzz(200)
@given(st.sampled_from(["driftd/a/cmd/", "driftd/a/cmd/*", "driftd/a/cmd/$*", "", "x"]),
       st.sampled_from([v for v in VERBS if v != "estop"]) | st.text(max_size=10),
       st.none() | st.binary(max_size=200) | VALUES.map(lambda v: msgpack.packb(v, use_bin_type=True)),
       st.booleans(), st.booleans(), st.booleans())
def test_on_query_never_raises_replies_or_counts_and_always_drops(prefix, verb, data, no_payload, broken, reply_fails):
    applied = []
    server = CommandServer(AUTH, "a", lambda: 5, lambda *a: applied.append(a), lambda: "disarmed", key=KEY)
    q = _Query(prefix + verb, None if no_payload else _Payload(data, broken), reply_fails)
    before = server.counters()
    server._on_query(q)  # must not raise
    after = server.counters()
    assert q.dropped and not applied  # nothing unsigned reaches the controller
    if q.replies:
        key, body = q.replies[0]
        reply = decode_reply(body)
        assert reply["ok"] is False and "*" not in key and "$" not in key
        assert after["received"] == before["received"] + 1
    else:
        assert after["refused"]["internal"] == before["refused"]["internal"] + 1


@fuzz(200)
@given(st.binary(max_size=200) | VALUES.map(lambda v: msgpack.packb(v, use_bin_type=True)))
def test_decode_reply_raises_only_value_error(data):
    try:
        reply = decode_reply(data)
    except ValueError:
        return
    assert isinstance(reply, dict) and "ok" in reply
