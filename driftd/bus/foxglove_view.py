"""driftd's telemetry as Foxglove messages: the one mapping the live bridge (``driftd foxglove``) and the flight
recorder (``driftd run --record``) both use. Pure: no I/O, no clock; every ``on_*`` returns what to publish.

Input: telemetry-shaped maps (docs/telemetry.md) of one car: ``state`` (every tick), ``truth`` (simulation only),
``event`` (mode changes), ``diag`` (1 Hz; its ``anchors`` list places the anchors). The bridge decodes them from
the bus; the recorder builds them with the same functions the telemetry uses (:func:`driftd.bus.telemetry.
state_message` ...), so a live view and a recorded one show the same thing.

Output: ``(kind, message)`` pairs, ``kind`` one of :data:`KINDS`, published on :func:`topic` ``/<car>/<kind>``:

- ``scene`` (``foxglove.SceneUpdate``, every ``1/scene_hz`` s of the car's clock): the reference circle and its
  desired centre, the anchors as cylinders, the car's body (a box turned to its heading psi) with a velocity arrow
  (the angle between box and arrow is the sideslip) and a trail of the last ``trail_s``, for the estimate and, in
  simulation, the truth;
- ``tf`` (``foxglove.FrameTransforms``, every state and truth message): ``world`` -> ``<car>`` (the estimate) and
  ``world`` -> ``<car>/truth``;
- ``log`` (``foxglove.Log``): one line per mode event;
- ``state``, ``errors``, ``diag``: JSON maps for the Plot panel (schemas in :data:`JSON_SCHEMAS`), at their full
  rates. ``errors``: ``e_distance_m`` (distance to the centre - r_ref), ``e_radius_m`` (fitted radius - r_ref),
  ``e_beta_rad`` (the controller's beta - beta_ref, in the circle's sense) and ``truth_e_distance_m``.

Frames: ``world`` is the ground frame (X east, Y north, Z up, metres). Times: the maps' ``t_ns``, in whatever time
base the caller chose (the bridge aligns each car's clock to its own wall clock; the recorder keeps the daemon's).
Values from the bus are not trusted: a map whose fields have the wrong type raises TypeError/ValueError/KeyError,
which the caller counts as malformed; non-finite positions draw nothing.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

from foxglove.messages import (
    ArrowPrimitive,
    Color,
    CubePrimitive,
    CylinderPrimitive,
    Duration,
    FrameTransform,
    FrameTransforms,
    LinePrimitive,
    LinePrimitiveLineType,
    Log,
    LogLevel,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    TextPrimitive,
    Timestamp,
    Vector3,
)

from hal.units import NS_PER_S

SCENE, TF, LOG, STATE, ERRORS, DIAG = "scene", "tf", "log", "state", "errors", "diag"
KINDS = (SCENE, TF, LOG, STATE, ERRORS, DIAG)
SDK_TYPES: dict[str, Any] = {SCENE: SceneUpdate, TF: FrameTransforms, LOG: Log}
"""The kinds in Foxglove's well-known schemas (the SDK's protobuf ones); the other kinds are JSON."""
BUS_FIELDS = ("schema", "topic", "t_ns")  # the telemetry envelope: not copied into the JSON channels
WORLD = "world"
SCENE_HZ = 10.0
TRAIL_S = 3.0
TRAIL_HZ = 25.0
TRUTH_MAX_AGE_S = 0.5  # a truth older than this (the car's clock) is not drawn
BODY_LENGTH_M, BODY_WIDTH_M, BODY_HEIGHT_M = 0.40, 0.19, 0.10  # a 1/10-scale body, for the picture only
ARROW_S = 0.15  # the velocity arrow is this many seconds of travel long
CIRCLE_POINTS = 96
CAR_LIFETIME_S = 1.0  # a car drawing vanishes when no newer one came for this long

_ESTIMATE = Color(r=1.0, g=0.55, b=0.0, a=0.9)
_TRUTH = Color(r=0.75, g=0.75, b=0.8, a=0.7)
_REFERENCE = Color(r=0.1, g=0.8, b=0.2, a=1.0)
_ANCHOR = Color(r=0.1, g=0.3, b=0.95, a=0.8)
_VELOCITY = Color(r=0.95, g=0.1, b=0.1, a=1.0)
_TEXT = Color(r=1.0, g=1.0, b=1.0, a=1.0)


def topic(car: str, kind: str) -> str:
    """The Foxglove topic of one car's ``kind`` (``/sim/scene``): one set per car, so several cars share a bus."""
    return f"/{car}/{kind}"


def truth_frame(car: str) -> str:
    return f"{car}/truth"


# ------------------------------------------------------------------------------------------------ JSON channels

def _props(kind: str, names: tuple[str, ...]) -> dict[str, Any]:
    return {n: {"type": kind} if kind != "number" else {"type": ["number", "null"]} for n in names}


_STATE_NUMBERS = ("x_m", "y_m", "vx_m_s", "vy_m_s", "speed_m_s", "psi_rad", "yaw_rate_rad_s", "beta_rad",
                  "beta_ref_rad", "e_beta_rad", "radius_m", "r_ref_m", "distance_m", "centre_x_m", "centre_y_m",
                  "steering_rad", "wheel_speed_rad_s", "estimate_age_s", "position_age_s")
STATE_FIELDS = ("mode", "reason", "estimate_valid", "radius_ready", "brake", *_STATE_NUMBERS)
"""The telemetry ``state`` map's fields (a test checks them against :func:`driftd.bus.telemetry.state_message`)."""
ERROR_FIELDS = ("e_distance_m", "e_radius_m", "e_beta_rad", "truth_e_distance_m")

JSON_SCHEMAS: dict[str, dict[str, Any]] = {
    STATE: {"title": "driftd.State", "type": "object",
            "description": "the car's state every control tick (docs/telemetry.md, driftd/<car>/state); null: not "
                           "computed this tick",
            "properties": {"t_ns": {"type": "integer"}, **_props("string", ("mode", "reason")),
                           **_props("boolean", ("estimate_valid", "radius_ready", "brake")),
                           **_props("number", _STATE_NUMBERS)}},
    ERRORS: {"title": "driftd.TrackingErrors", "type": "object",
             "description": "tracking errors every control tick: distance to the centre and fitted radius minus "
                            "r_ref (m), the controller's beta - beta_ref (rad), the truth's distance error (m, "
                            "simulation)",
             "properties": {"t_ns": {"type": "integer"}, **_props("number", ERROR_FIELDS)}},
    DIAG: {"title": "driftd.Diag", "type": "object",
           "description": "1 Hz health: per-source counters, loop timing, queue, CPU (docs/telemetry.md)",
           "properties": {"t_ns": {"type": "integer"}}},
}


def json_safe(v: Any) -> Any:
    """``v`` with non-finite floats as None, recursively (JSON has no NaN)."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {str(k): json_safe(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [json_safe(x) for x in v]
    return v


# ------------------------------------------------------------------------------------------------ geometry

def stamp(t_ns: int) -> Timestamp:
    """A Foxglove time; a negative one (a clock before its epoch) is clamped to 0, which the schema requires."""
    t_ns = max(int(t_ns), 0)
    return Timestamp(t_ns // NS_PER_S, t_ns % NS_PER_S)


def yaw(angle_rad: float) -> Quaternion:
    """The rotation by ``angle_rad`` about Z."""
    return Quaternion(x=0.0, y=0.0, z=math.sin(angle_rad / 2), w=math.cos(angle_rad / 2))


def pose(x_m: float, y_m: float, z_m: float = 0.0, angle_rad: float = 0.0) -> Pose:
    return Pose(position=Vector3(x=x_m, y=y_m, z=z_m), orientation=yaw(angle_rad))


def circle_points(cx_m: float, cy_m: float, r_m: float, n: int = CIRCLE_POINTS) -> list[Point3]:
    return [Point3(x=cx_m + r_m * math.cos(2 * math.pi * k / n), y=cy_m + r_m * math.sin(2 * math.pi * k / n),
                   z=0.005) for k in range(n)]


def check_state(state: dict[str, Any]) -> None:
    """TypeError (KeyError for a missing one) unless every :data:`STATE_FIELDS` field has its schema's type."""
    for k in _STATE_NUMBERS:
        if not _number(state[k]):
            raise TypeError(f"state.{k} must be a number, got {type(state[k]).__name__}")
    for k in ("mode", "reason"):
        if not isinstance(state[k], str):
            raise TypeError(f"state.{k} must be a string")
    for k in ("estimate_valid", "radius_ready", "brake"):
        if not isinstance(state[k], bool):
            raise TypeError(f"state.{k} must be true or false")


def _number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _finite(*values: Any) -> bool:
    return all(_number(v) and math.isfinite(v) for v in values)


def car_entity(entity_id: str, t_ns: int, x_m: float, y_m: float, psi_rad: float, vx_m_s: float, vy_m_s: float,
               trail: list[tuple[float, float]], color: Color, label: str) -> SceneEntity:
    """A car: its body box turned to the heading, a velocity arrow from its centre (box vs arrow = sideslip), its
    trail and a label above it."""
    speed = math.hypot(vx_m_s, vy_m_s)
    arrows = []
    if speed > 0.05:
        length = max(speed * ARROW_S, 0.1)
        arrows.append(ArrowPrimitive(pose=pose(x_m, y_m, BODY_HEIGHT_M + 0.02, math.atan2(vy_m_s, vx_m_s)),
                                     shaft_length=length * 0.75, shaft_diameter=0.02, head_length=length * 0.25,
                                     head_diameter=0.05, color=_VELOCITY))
    lines = []
    if len(trail) >= 2:
        lines.append(LinePrimitive(type=LinePrimitiveLineType.LineStrip, pose=pose(0.0, 0.0), thickness=0.015,
                                   points=[Point3(x=x, y=y, z=0.01) for x, y in trail], color=color))
    return SceneEntity(
        timestamp=stamp(t_ns), frame_id=WORLD, id=entity_id, lifetime=Duration.from_secs(CAR_LIFETIME_S),
        cubes=[CubePrimitive(pose=pose(x_m, y_m, BODY_HEIGHT_M / 2, psi_rad),
                             size=Vector3(x=BODY_LENGTH_M, y=BODY_WIDTH_M, z=BODY_HEIGHT_M), color=color)],
        arrows=arrows, lines=lines,
        texts=[TextPrimitive(pose=pose(x_m, y_m, 0.45), billboard=True, font_size=14.0, scale_invariant=True,
                             color=_TEXT, text=label)] if label else [])


def reference_entity(t_ns: int, cx_m: float, cy_m: float, r_ref_m: float) -> SceneEntity:
    """The reference circle (where the car should drift) and its desired centre."""
    lines = []
    if r_ref_m > 0:
        lines.append(LinePrimitive(type=LinePrimitiveLineType.LineLoop, pose=pose(0.0, 0.0), thickness=0.02,
                                   points=circle_points(cx_m, cy_m, r_ref_m), color=_REFERENCE))
    return SceneEntity(timestamp=stamp(t_ns), frame_id=WORLD, id="reference", lines=lines,
                       spheres=[SpherePrimitive(pose=pose(cx_m, cy_m, 0.03), size=Vector3(x=0.06, y=0.06, z=0.06),
                                                color=_REFERENCE)])


def anchors_entity(t_ns: int, anchors: list[dict[str, float]]) -> SceneEntity:
    """The anchors (hanging barrels) as vertical cylinders between their bottom and top heights."""
    cylinders = [CylinderPrimitive(pose=pose(a["x_m"], a["y_m"], a["bottom_height_m"] + a["height_m"] / 2),
                                   size=Vector3(x=a["diameter_m"], y=a["diameter_m"], z=a["height_m"]),
                                   bottom_scale=1.0, top_scale=1.0, color=_ANCHOR) for a in anchors]
    return SceneEntity(timestamp=stamp(t_ns), frame_id=WORLD, id="anchors", cylinders=cylinders)


def anchor_list(raw: Any) -> list[dict[str, float]]:
    """``diag.anchors`` checked: each a map of finite ``x_m, y_m, bottom_height_m, height_m, diameter_m``
    (heights and diameter positive); ValueError otherwise."""
    keys = ("x_m", "y_m", "bottom_height_m", "height_m", "diameter_m")
    if not isinstance(raw, list) or len(raw) > 64:
        raise ValueError("diag.anchors must be a list of at most 64 anchors")
    out = []
    for a in raw:
        if not isinstance(a, dict) or not _finite(*(a.get(k) for k in keys)):
            raise ValueError(f"diag.anchors: each needs finite {', '.join(keys)}")
        if min(a["height_m"], a["diameter_m"]) <= 0 or a["bottom_height_m"] < 0:
            raise ValueError("diag.anchors: height_m and diameter_m must be positive, bottom_height_m >= 0")
        out.append({k: float(a[k]) for k in keys})
    return out


def transform(t_ns: int, child: str, x_m: float, y_m: float, psi_rad: float) -> FrameTransforms:
    return FrameTransforms(transforms=[FrameTransform(
        timestamp=stamp(t_ns), parent_frame_id=WORLD, child_frame_id=child,
        translation=Vector3(x=x_m, y=y_m, z=0.0), rotation=yaw(psi_rad))])


def log_level(event: dict[str, Any]) -> LogLevel:
    """Error for a fault or an e-stop, warning for a failsafe or a refusal, info for the rest."""
    if event.get("to") in ("fault", "estop"):
        return LogLevel.Error
    if str(event.get("trigger", "")).startswith("failsafe") or event.get("from") == event.get("to"):
        return LogLevel.Warning
    return LogLevel.Info


def log_message(car: str, t_ns: int, event: dict[str, Any]) -> Log:
    """One mode event as a log line: ``drift -> stopping (cmd_stop): detail``."""
    text = f"{event['from']} -> {event['to']} ({event.get('reason', '')})"
    detail = event.get("detail") or ""
    if not all(isinstance(s, str) for s in (event["from"], event["to"], event.get("reason", ""), detail)):
        raise TypeError("event fields from, to, reason, detail must be strings")
    return Log(timestamp=stamp(t_ns), level=log_level(event), message=f"{text}: {detail}" if detail else text,
               name=car, file=str(event.get("trigger", ""))[:64], line=0)


# ------------------------------------------------------------------------------------------------ one car

class CarView:
    """One car's Foxglove messages from its telemetry, in arrival order. Keeps the trails, the last truth and the
    anchors between calls; nothing else."""

    def __init__(self, car: str, scene_hz: float = SCENE_HZ, trail_s: float = TRAIL_S, trail_hz: float = TRAIL_HZ,
                 anchors: list[dict[str, float]] | None = None) -> None:
        self.car = car
        self.scene_period_ns = int(NS_PER_S / scene_hz)
        self.trail_period_ns = int(NS_PER_S / trail_hz)
        maxlen = max(2, int(trail_s * trail_hz))
        self.trail: deque[tuple[float, float]] = deque(maxlen=maxlen)
        self.truth_trail: deque[tuple[float, float]] = deque(maxlen=maxlen)
        self.anchors = anchors or []
        self.truth: dict[str, Any] | None = None
        self._truth_ns = 0
        self._next_scene_ns: int | None = None
        self._trail_ns = self._truth_trail_ns = -(1 << 62)

    def on_state(self, t_ns: int, state: dict[str, Any]) -> list[tuple[str, Any]]:
        """The state map's JSON copy and errors; its transform when the estimate is valid; the scene when due."""
        check_state(state)
        out: list[tuple[str, Any]] = [(STATE, {"t_ns": t_ns, **{k: json_safe(state[k]) for k in STATE_FIELDS}}),
                                      (ERRORS, self._errors(t_ns, state))]
        x, y, psi = state["x_m"], state["y_m"], state["psi_rad"]
        if _finite(x, y, psi):
            out.append((TF, transform(t_ns, self.car, x, y, psi)))
            if t_ns - self._trail_ns >= self.trail_period_ns:
                self.trail.append((float(x), float(y)))
                self._trail_ns = t_ns
        if self._next_scene_ns is None or t_ns >= self._next_scene_ns or t_ns < self._next_scene_ns - NS_PER_S:
            self._next_scene_ns = t_ns + self.scene_period_ns
            out.append((SCENE, self.scene(t_ns, state)))
        return out

    def on_truth(self, t_ns: int, truth: dict[str, Any]) -> list[tuple[str, Any]]:
        """Kept for the next scene and errors; its transform (``world`` -> ``<car>/truth``)."""
        x, y, psi = truth["x_m"], truth["y_m"], truth["psi_rad"]
        if not _finite(x, y, psi, truth["vx_m_s"], truth["vy_m_s"]):
            return []
        self.truth, self._truth_ns = truth, t_ns
        if t_ns - self._truth_trail_ns >= self.trail_period_ns:
            self.truth_trail.append((float(x), float(y)))
            self._truth_trail_ns = t_ns
        return [(TF, transform(t_ns, truth_frame(self.car), x, y, psi))]

    def on_event(self, t_ns: int, event: dict[str, Any]) -> list[tuple[str, Any]]:
        return [(LOG, log_message(self.car, t_ns, event))]

    def on_diag(self, t_ns: int, diag: dict[str, Any]) -> list[tuple[str, Any]]:
        """The diag map as JSON; its ``anchors`` (when present) replace the drawn anchors."""
        if "anchors" in diag:
            self.anchors = anchor_list(diag["anchors"])
        return [(DIAG, {**json_safe({k: v for k, v in diag.items() if k not in BUS_FIELDS}), "t_ns": t_ns})]

    def _fresh_truth(self, t_ns: int) -> dict[str, Any] | None:
        if self.truth is None or abs(t_ns - self._truth_ns) > TRUTH_MAX_AGE_S * NS_PER_S:
            return None
        return self.truth

    def _errors(self, t_ns: int, state: dict[str, Any]) -> dict[str, Any]:
        r_ref, cx, cy = state["r_ref_m"], state["centre_x_m"], state["centre_y_m"]
        truth = self._fresh_truth(t_ns)
        e_truth = math.nan
        if truth is not None and _finite(r_ref, cx, cy):
            e_truth = math.hypot(truth["x_m"] - cx, truth["y_m"] - cy) - r_ref
        return json_safe({"t_ns": t_ns, "e_distance_m": state["distance_m"] - r_ref,
                          "e_radius_m": state["radius_m"] - r_ref, "e_beta_rad": state["e_beta_rad"],
                          "truth_e_distance_m": e_truth})

    def scene(self, t_ns: int, state: dict[str, Any]) -> SceneUpdate:
        """The whole picture at ``t_ns``: what is not known (a NaN reference, no truth) is left out."""
        entities = []
        cx, cy, r_ref = state["centre_x_m"], state["centre_y_m"], state["r_ref_m"]
        if _finite(cx, cy, r_ref):
            entities.append(reference_entity(t_ns, cx, cy, r_ref))
        if self.anchors:
            entities.append(anchors_entity(t_ns, self.anchors))
        est = (state["x_m"], state["y_m"], state["psi_rad"], state["vx_m_s"], state["vy_m_s"])
        if _finite(*est):
            beta = state["beta_rad"]
            label = f"{self.car} {state['mode']!s}" + (f" beta {beta:+.2f}" if _finite(beta) else "")
            entities.append(car_entity("estimate", t_ns, *est, list(self.trail), _ESTIMATE, label[:80]))
        truth = self._fresh_truth(t_ns)
        if truth is not None:
            entities.append(car_entity("truth", t_ns, truth["x_m"], truth["y_m"], truth["psi_rad"], truth["vx_m_s"],
                                       truth["vy_m_s"], list(self.truth_trail), _TRUTH, ""))
        return SceneUpdate(entities=entities)


__all__ = ["DIAG", "ERRORS", "JSON_SCHEMAS", "KINDS", "LOG", "SCENE", "SDK_TYPES", "STATE", "STATE_FIELDS", "TF",
           "CarView", "anchor_list", "json_safe", "topic", "truth_frame"]
