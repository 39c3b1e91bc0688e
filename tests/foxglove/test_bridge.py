"""The bridge on data: bus messages of several cars in, each car's Foxglove channels out; anything malformed counted."""

from __future__ import annotations

import json
import math

import foxglove
import msgpack
import pytest

from driftd.bus import foxglove_view as fv
from driftd.bus.foxglove import MAX_CARS, Bridge, TimeBase

S = 1_000_000_000


def packed(topic: str, t_ns: int, **body: object) -> bytes:
    return msgpack.packb({"schema": 1, "topic": topic, "t_ns": t_ns, **body})


def state(**over: object) -> dict:
    s = {k: math.nan for k in fv.STATE_FIELDS}
    s.update(mode="drift", reason="", estimate_valid=True, radius_ready=True, brake=False, x_m=1.0, y_m=0.0,
             psi_rad=0.0, vx_m_s=0.0, vy_m_s=2.0, r_ref_m=1.0, centre_x_m=0.0, centre_y_m=0.0, distance_m=1.0,
             radius_m=1.0, e_beta_rad=0.0)
    s.update(over)
    return s


@pytest.fixture
def bridge():
    b = Bridge(context=foxglove.Context())
    yield b
    b.close()


def test_two_cars_get_their_own_channels_at_full_state_rate(bridge):
    for k in range(100):  # 1 s of 100 Hz state from two cars
        for car in ("a", "b"):
            assert bridge.fold(f"driftd/{car}/state", packed("state", k * 10_000_000, **state()), 5 * S + k)
    assert set(bridge.cars) == {"a", "b"}
    assert {ch.topic() for ch in bridge.cars["a"][1].channels.values()} == {f"/a/{k}" for k in fv.KINDS}
    assert bridge.published[fv.STATE] == 200 and bridge.published[fv.TF] == 200
    assert bridge.published[fv.SCENE] == 20  # 10 Hz each
    assert bridge.malformed == 0


def test_events_truth_and_diag_reach_their_channels(bridge):
    bridge.fold("driftd/a/truth", packed("truth", 0, x_m=1.0, y_m=0.0, psi_rad=0.0, vx_m_s=0.0, vy_m_s=2.0), S)
    bridge.fold("driftd/a/event", packed("event", 0, **{"from": "armed", "to": "entry", "trigger": "command",
                                                        "reason": "cmd_start", "detail": ""}), S)
    bridge.fold("driftd/a/diag", packed("diag", 0, anchors=[{"x_m": 0.0, "y_m": 0.0, "bottom_height_m": 0.3,
                                                             "height_m": 0.4, "diameter_m": 0.3}]), S)
    assert (bridge.published[fv.TF], bridge.published[fv.LOG], bridge.published[fv.DIAG]) == (1, 1, 1)
    assert len(bridge.cars["a"][0].anchors) == 1 and bridge.malformed == 0


@pytest.mark.parametrize(("key", "payload"), [
    ("driftd/a/state", b"\xc1"),  # not msgpack
    ("driftd/a/state", msgpack.packb([1, 2])),  # not a map
    ("driftd/a/state", msgpack.packb({"schema": 2, "t_ns": 0, **state()})),  # another schema version
    ("driftd/a/state", msgpack.packb({"schema": 1, "t_ns": 1.5, **state()})),  # t_ns not an integer
    ("driftd/a/state", packed("diag", 0, **state())),  # topic differs from the key's
    ("driftd/a/state", packed("state", 0, **{**state(), "x_m": "1"})),  # a number that is a string
    ("driftd/a/state", packed("state", 0, mode="drift")),  # fields missing
    ("driftd/a\x1b[2J/state", packed("state", 0, **state())),  # a car id that is no plain name
    ("driftd/a/anchor", packed("anchor", 0)),  # not a topic the bridge reads
    ("driftd/a/diag", packed("diag", 0, anchors=[{"x_m": math.inf}])),
    ("driftd/a/event", packed("event", 0, **{"from": 1, "to": "x"})),
])
def test_malformed_messages_are_counted_and_publish_nothing(bridge, key, payload):
    assert not bridge.fold(key, payload, S)
    assert bridge.malformed == 1 and sum(bridge.published.values()) == 0


def test_the_number_of_cars_is_bounded_and_a_filter_keeps_one():
    b = Bridge(context=foxglove.Context())
    for n in range(MAX_CARS + 5):
        b.fold(f"driftd/c{n}/state", packed("state", 0, **state()), S)
    assert len(b.cars) == MAX_CARS and b.refused_cars == 5 and b.malformed == 0
    b.close()
    only = Bridge("b", context=foxglove.Context())
    only.fold("driftd/a/state", packed("state", 0, **state()), S)
    only.fold("driftd/b/state", packed("state", 0, **state()), S)
    assert set(only.cars) == {"b"}
    only.close()


def test_a_car_clock_maps_onto_the_wall_clock_and_resyncs_after_a_jump():
    base = TimeBase(resync_s=1.0)
    assert base.wall(10 * S, 1000 * S) == 1000 * S
    assert base.wall(10 * S + 5, 1000 * S + 999) == 1000 * S + 5  # the car's cadence, not the arrival jitter
    assert base.wall(3 * S, 1001 * S) == 1001 * S and base.resyncs == 1  # the car restarted: clock went back


def test_the_docs_layout_is_current_and_names_only_real_fields():
    from pathlib import Path

    from driftd.bus.foxglove import layout

    doc = Path(__file__).parents[2] / "docs" / "foxglove-layout.json"
    assert json.loads(doc.read_text()) == layout("sim"), "run: driftd foxglove --layout > docs/foxglove-layout.json"
    for panel in layout("car7")["configById"].values():
        for path in panel.get("paths", []):
            topic, _, field = path["value"].partition(".")
            kind = topic.removeprefix("/car7/")
            assert field in fv.JSON_SCHEMAS[kind]["properties"], path["value"]
