"""Telemetry decoding (driftd/bus/watch.py ``Fleet.fold`` and ``render``) under hostile messages.

Beyond tests/telemetry/test_watch_fleet.py (a few hand-made malformed messages): valid state/diag/event/anchor
messages with any field replaced, dropped or added (wrong types, NaN, infinities, huge and negative numbers, nested
junk), raw bytes and odd key expressions. ``fold`` never raises and returns False exactly when it counts the
message malformed; every number a row holds is finite or NaN ("not seen"), never infinite; ``render`` never raises.
Budget: tests/fuzz/fuzzkit.py.
"""

from __future__ import annotations

import math

import msgpack
from fuzzkit import HOSTILE_NUMBERS, VALUES, fuzz
from hypothesis import given
from hypothesis import strategies as st

from driftd.bus.telemetry import SCHEMA
from driftd.bus.watch import STATE_NUMBERS, Fleet, render

T0 = 5_000_000_000


def _state(t_ns: int) -> dict:
    msg = {k: 0.5 for k in STATE_NUMBERS}
    msg.update(schema=SCHEMA, topic="state", t_ns=t_ns, mode="drift", reason="", estimate_valid=True)
    return msg


def _diag(t_ns: int) -> dict:
    return {"schema": SCHEMA, "topic": "diag", "t_ns": t_ns, "mode": "drift", "deadline_misses": 0,
            "telemetry_dropped": 0, "queue": {"accepted": {"zed": 100, "gyro": 200}},
            "commands": {"refused": {"malformed": 1}}}


def _event(t_ns: int) -> dict:
    return {"schema": SCHEMA, "topic": "event", "t_ns": t_ns, "from": "drift", "to": "fault", "reason": "spin_out"}


def _anchor(t_ns: int) -> dict:
    return {"schema": SCHEMA, "topic": "anchor", "t_ns": t_ns, "frame_number": 3, "latency_s": 0.02,
            "detections": [{"range_m": 2.0, "bearing_rad": 0.1, "anchor_id": -1}]}


BUILD = {"state": _state, "diag": _diag, "event": _event, "anchor": _anchor}
FIELD = st.sampled_from(sorted({k for b in BUILD.values() for k in b(0)} | {"accepted", "refused", "x"}))
MUTATION = st.tuples(st.sampled_from(["set", "drop", "nest"]), FIELD, VALUES | HOSTILE_NUMBERS)


def _mutate(msg: dict, mutations: list) -> dict:
    for op, key, value in mutations:
        if op == "set":
            msg[key] = value
        elif op == "drop":
            msg.pop(key, None)
        elif isinstance(msg.get("queue"), dict):  # inside the nested maps
            msg["queue"]["accepted"] = {key: value}
    return msg


def _pack(msg) -> bytes | None:
    try:
        return msgpack.packb(msg, use_bin_type=True)
    except (OverflowError, TypeError, ValueError):
        return None


def _row_numbers_ok(fleet: Fleet) -> bool:
    for r in fleet.rows():
        nums = [r.beta_rad, r.beta_ref_rad, r.e_beta_rad, r.radius_m, r.r_ref_m, r.speed_m_s, r.circles,
                r.state_rate_hz, *r.rates_hz.values()]
        if any(math.isinf(v) for v in nums) or not math.isfinite(r.circles):
            return False
    return True


@fuzz(80)
@given(st.lists(st.tuples(st.sampled_from(sorted(BUILD)), st.integers(-(2**63), 2**63 - 1) | st.just(T0),
                          st.lists(MUTATION, max_size=3)), min_size=1, max_size=8),
       st.sampled_from(["car1", "", "*", "a/b"]))
def test_mutated_messages_never_raise_and_rows_stay_finite(messages, car):
    fleet = Fleet()
    for i, (topic, t_ns, mutations) in enumerate(messages):
        payload = _pack(_mutate(BUILD[topic](t_ns), mutations))
        if payload is None:
            continue
        before = fleet.malformed
        ok = fleet.fold(f"driftd/{car}/{topic}", payload, T0 + i)
        assert ok is (fleet.malformed == before)
        if topic == "anchor" or "/" in car:
            assert not ok  # watch does not read anchors; a car id with '/' is no key chunk
    assert _row_numbers_ok(fleet)
    text = render(fleet, T0 + 10**9, "tcp/127.0.0.1:7447")
    assert "malformed" in text


@fuzz(200)
@given(st.text(max_size=30), st.binary(max_size=200) | VALUES.map(lambda v: msgpack.packb(v, use_bin_type=True)))
def test_any_key_and_any_bytes_are_folded_or_counted(key, payload):
    fleet = Fleet()
    ok = fleet.fold(key, payload, T0)
    assert fleet.messages == 1 and fleet.malformed == (0 if ok else 1)
    render(fleet, T0)


@fuzz(150)
@given(st.lists(st.sampled_from(STATE_NUMBERS), min_size=1, max_size=4, unique=True),
       st.sampled_from([math.inf, -math.inf, 1e308, -1e308, 2**63, -(2**63)]))
def test_state_infinities_are_refused_and_huge_finite_numbers_kept_finite(keys, value):
    fleet = Fleet()
    fleet.fold("driftd/c/state", msgpack.packb(_state(T0)), T0)
    msg = _state(T0 + 10**7)
    for k in keys:
        msg[k] = value
    ok = fleet.fold("driftd/c/state", msgpack.packb(msg), T0 + 1)
    assert ok is math.isfinite(value)
    assert _row_numbers_ok(fleet)
    render(fleet, T0 + 2)
