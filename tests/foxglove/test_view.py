"""The Foxglove view on data: telemetry maps in, Foxglove messages (decoded back from the SDK's protobuf) out."""

from __future__ import annotations

import math

import pytest
from protodecode import decode

from driftd.bus import foxglove_view as fv

ANCHOR = {"x_m": 0.5, "y_m": -0.2, "bottom_height_m": 0.3, "height_m": 0.4, "diameter_m": 0.3}
MS = 1_000_000


def state(**over: object) -> dict:
    s = {k: math.nan for k in fv.STATE_FIELDS}
    s.update(mode="drift", reason="entry_done", estimate_valid=True, radius_ready=True, brake=False, x_m=1.0, y_m=0.0,
             psi_rad=0.3, vx_m_s=0.0, vy_m_s=2.0, speed_m_s=2.0, beta_rad=-1.27, beta_ref_rad=-1.4, e_beta_rad=0.13,
             radius_m=1.02, r_ref_m=1.0, distance_m=1.05, centre_x_m=0.2, centre_y_m=0.1)
    s.update(over)
    return s


def truth(**over: object) -> dict:
    t = {"x_m": 1.01, "y_m": 0.02, "psi_rad": 0.31, "vx_m_s": 0.1, "vy_m_s": 2.1, "beta_rad": -1.3}
    t.update(over)
    return t


def as_json(message: object) -> dict:
    schema = type(message).get_schema()
    return decode(schema.name, bytes(schema.data), message.encode())


def of_kind(out: list, kind: str) -> list:
    return [m for k, m in out if k == kind]


def yaw_of(q: dict) -> float:
    return 2 * math.atan2(q["z"], q["w"])


def entities(scene: object) -> dict[str, dict]:
    return {e["id"]: e for e in as_json(scene)["entities"]}


def test_state_fields_are_the_telemetry_state_map():
    from types import SimpleNamespace

    from driftd.bus.telemetry import state_message
    from driftd.control.controller import ControlDiagnostics
    from hal.samples import ActuatorCommand

    step = SimpleNamespace(estimate=None, command=ActuatorCommand(0, 0.0, 0.0, False), mode="disarmed", reason="",
                           output=SimpleNamespace(diagnostics=ControlDiagnostics(), events=()))
    assert set(state_message(step)) == set(fv.STATE_FIELDS)
    assert set(fv.JSON_SCHEMAS[fv.STATE]["properties"]) == {"t_ns", *fv.STATE_FIELDS}


def test_the_scene_draws_reference_anchors_car_heading_velocity_and_truth():
    view = fv.CarView("a", anchors=[ANCHOR])
    view.on_truth(0, truth())
    out = view.on_state(0, state())
    assert [k for k, _ in out] == [fv.STATE, fv.ERRORS, fv.TF, fv.SCENE]
    ents = entities(of_kind(out, fv.SCENE)[0])
    assert set(ents) == {"reference", "anchors", "estimate", "truth"}
    assert all(e["frame_id"] == "world" and e["timestamp"] == {"sec": 0, "nsec": 0} for e in ents.values())
    # The reference circle: every point r_ref from the desired centre, and a sphere on the centre.
    loop = ents["reference"]["lines"][0]
    assert loop["type"] == 1 and len(loop["points"]) == fv.CIRCLE_POINTS  # LINE_LOOP (0 strip, 1 loop, 2 list)
    assert all(abs(math.hypot(p["x"] - 0.2, p["y"] - 0.1) - 1.0) < 1e-9 for p in loop["points"])
    assert ents["reference"]["spheres"][0]["pose"]["position"] == pytest.approx({"x": 0.2, "y": 0.1, "z": 0.03})
    # The anchor: a vertical cylinder from 0.3 to 0.7 m.
    cyl = ents["anchors"]["cylinders"][0]
    assert cyl["pose"]["position"] == pytest.approx({"x": 0.5, "y": -0.2, "z": 0.5})
    assert cyl["size"] == pytest.approx({"x": 0.3, "y": 0.3, "z": 0.4})
    # The car: the box turned to psi, the arrow along the velocity: their angle is the sideslip.
    est = ents["estimate"]
    box_yaw = yaw_of(est["cubes"][0]["pose"]["orientation"])
    arrow = est["arrows"][0]
    arrow_yaw = yaw_of(arrow["pose"]["orientation"])
    assert box_yaw == pytest.approx(0.3)
    assert arrow_yaw - box_yaw == pytest.approx(math.pi / 2 - 0.3)  # atan2(2, 0) - psi
    assert arrow["shaft_length"] + arrow["head_length"] == pytest.approx(2.0 * fv.ARROW_S)
    assert "drift" in est["texts"][0]["text"] and est["lifetime"] == {"sec": 1, "nsec": 0}
    assert yaw_of(ents["truth"]["cubes"][0]["pose"]["orientation"]) == pytest.approx(0.31)


def test_transforms_errors_and_json_copies():
    view = fv.CarView("a")
    tf_truth = view.on_truth(5 * MS, truth())
    out = view.on_state(5 * MS, state())
    (tf,) = of_kind(out, fv.TF)
    t = as_json(tf)["transforms"][0]
    assert (t["parent_frame_id"], t["child_frame_id"]) == ("world", "a")
    assert t["translation"] == pytest.approx({"x": 1.0, "y": 0.0, "z": 0.0}) and t["timestamp"]["nsec"] == 5 * MS
    assert as_json(tf_truth[0][1])["transforms"][0]["child_frame_id"] == "a/truth"
    (err,) = of_kind(out, fv.ERRORS)
    assert err["e_distance_m"] == pytest.approx(0.05) and err["e_radius_m"] == pytest.approx(0.02)
    assert err["e_beta_rad"] == 0.13
    assert err["truth_e_distance_m"] == pytest.approx(math.hypot(1.01 - 0.2, 0.02 - 0.1) - 1.0)
    (st,) = of_kind(out, fv.STATE)
    assert st["t_ns"] == 5 * MS and st["x_m"] == 1.0 and st["yaw_rate_rad_s"] is None  # NaN -> null (JSON)


def test_scene_at_its_rate_and_a_bounded_decimated_trail():
    view = fv.CarView("a", scene_hz=10.0, trail_s=1.0, trail_hz=20.0)
    scenes = []
    for k in range(300):  # 3 s of 100 Hz state along a circle
        a = 0.02 * k
        out = view.on_state(k * 10 * MS, state(x_m=math.cos(a), y_m=math.sin(a)))
        scenes += of_kind(out, fv.SCENE)
    assert len(scenes) == 30  # 10 Hz of the car's clock
    trail = entities(scenes[-1])["estimate"]["lines"][0]["points"]
    assert len(trail) == 20  # 1 s at 20 Hz, not 300 points
    assert trail[-1]["x"] == pytest.approx(math.cos(0.02 * 290))
    assert "truth" not in entities(scenes[-1])  # never received


def test_unknown_values_draw_nothing_and_a_stale_truth_is_dropped():
    view = fv.CarView("a")
    view.on_truth(0, truth())
    out = view.on_state(int(0.6e9), state(x_m=math.nan, centre_x_m=math.nan))
    assert of_kind(out, fv.TF) == []
    assert set(entities(of_kind(out, fv.SCENE)[0])) == set()  # no estimate, no reference, truth 0.6 s old
    assert of_kind(out, fv.ERRORS)[0]["truth_e_distance_m"] is None
    assert view.on_truth(0, truth(x_m=math.inf)) == []


def test_anchors_come_from_diag_and_are_checked():
    view = fv.CarView("a")
    (diag,) = view.on_diag(7, {"schema": 1, "topic": "diag", "t_ns": 3, "anchors": [ANCHOR], "deadline_misses": 2})
    assert diag == (fv.DIAG, {"anchors": [ANCHOR], "deadline_misses": 2, "t_ns": 7})
    assert view.anchors == [ANCHOR]
    for bad in ([{**ANCHOR, "height_m": -1.0}], [{**ANCHOR, "x_m": "0"}], "x", [ANCHOR] * 65):
        with pytest.raises(ValueError):
            view.on_diag(8, {"anchors": bad})


@pytest.mark.parametrize(("event", "level"), [
    ({"from": "armed", "to": "entry", "trigger": "command", "reason": "cmd_start"}, 2),
    ({"from": "drift", "to": "stopping", "trigger": "failsafe_stop", "reason": "position_lost"}, 3),
    ({"from": "drift", "to": "estop", "trigger": "command", "reason": "cmd_estop"}, 4),
])
def test_mode_events_are_log_lines(event, level):
    (kind, log), = fv.CarView("b").on_event(9, {**event, "detail": "why"})
    d = as_json(log)
    assert kind == fv.LOG and d["level"] == level and d["name"] == "b"
    assert d["message"] == f"{event['from']} -> {event['to']} ({event['reason']}): why"


def test_negative_times_clamp_to_the_schema_minimum():
    assert fv.stamp(-5).sec == 0 and fv.stamp(3_000_000_007).nsec == 7
