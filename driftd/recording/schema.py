"""The flight recording's channels: topic names, JSON Schemas and the encoders/decoders of their messages.

One JSON object per MCAP message (``message_encoding = "json"``, schema encoding ``jsonschema``: Foxglove opens
the file as is). Every message carries ``seq``: the recorder's hand-off index, one per hand-off in the order the
daemon made them (a tick's outputs share the tick's ``seq``). Replay orders the inputs by it; a gap means the
recorder dropped hand-offs (its queue was full) and the file cannot be replayed exactly.

Numbers are exact: floats are written with ``repr`` precision (JSON round-trips them bit for bit). JSON has no NaN
or infinity, so a non-finite float is written ``null`` and read back as NaN (the queue and the estimator treat every
non-finite value alike). Times are integer nanoseconds of the host monotonic clock (virtual in simulation).
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any

from hal.samples import (
    AccelSample,
    ActuatorCommand,
    ActuatorFeedback,
    AnchorFix,
    GyroSample,
    HeadingSample,
    PoseSample,
    TruthSample,
)

# 2: the config table holds [vehicle] and [[anchors]], and the pipeline wraps angles with hal.units.wrap_angle (the
# controller's beta error differs from a schema-1 recording's in the last digit). Schema-1 files still read (report,
# reader); replay, which compares bit for bit, refuses them (driftd/recording/replay.py).
SCHEMA_VERSION = 2
READABLE_VERSIONS = (1, 2)
PROFILE = "driftd"

# Input channels (what replay feeds the pipeline). Measurements: the sample's own fields plus ``t_push_ns`` (host
# time the daemon queued it, the ``now`` of MeasurementQueue.push).
MEASUREMENTS: dict[str, type] = {
    "/zed/pose": PoseSample,
    "/d435i/anchor_fix": AnchorFix,
    "/imu/gyro": GyroSample,
    "/imu/heading": HeadingSample,
    "/imu/accel": AccelSample,
    "/actuator/feedback": ActuatorFeedback,
}
TOPIC_OF = {cls: topic for topic, cls in MEASUREMENTS.items()}
FUSE = "/estimator/fuse"  # the estimator popped n due samples at host time t_ns and fused them in order
TICK = "/control/tick"  # Pipeline.control(t_ns, missed=, link_ok=)
OPERATOR = "/operator/command"  # Pipeline.command(verb, t_ns, args) and its result
INPUTS = (*MEASUREMENTS, FUSE, TICK, OPERATOR)

# Output channels (what replay compares).
ESTIMATE = "/estimate"
COMMAND = "/command"
CONTROL = "/control/diagnostics"
EVENTS = "/events"
OUTPUTS = (ESTIMATE, COMMAND, CONTROL, EVENTS)

# Context channels (not replayed).
DIAG = "/diag"
TRUTH = "/truth"
ALL_TOPICS = (*INPUTS, *OUTPUTS, DIAG, TRUTH)

_NUMBER = {"type": ["number", "null"]}
_INT = {"type": "integer"}


def _field_schema(tp: Any) -> dict[str, Any]:
    tp = str(tp)
    if tp in ("int",):
        return dict(_INT)
    if tp in ("bool",):
        return {"type": "boolean"}
    if tp in ("str",):
        return {"type": "string"}
    return dict(_NUMBER)


def _object(title: str, props: dict[str, Any], description: str, extra: bool = False) -> dict[str, Any]:
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title, "description": description,
            "type": "object", "properties": props, "required": list(props), "additionalProperties": extra}


def _dc_props(cls: type, **head: Any) -> dict[str, Any]:
    props = dict(head)
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        props.setdefault(f.name, _field_schema(f.type))
    return props


def _schemas() -> dict[str, dict[str, Any]]:
    from driftd.control.controller import ControlDiagnostics
    from driftd.estimation.estimate import Estimate

    seq = {"seq": _INT}
    out: dict[str, dict[str, Any]] = {}
    for topic, cls in MEASUREMENTS.items():
        out[topic] = _object(f"driftd.{cls.__name__}", _dc_props(cls, **seq, t_push_ns=_INT),
                             f"{cls.__name__} as queued (hal/samples.py); t_push_ns: host time it was pushed")
    out[FUSE] = _object("driftd.Fuse", {**seq, "t_ns": _INT, "n": _INT},
                        "the estimator popped n due samples at host time t_ns and fused them in t_ns order")
    out[TICK] = _object("driftd.Tick", {**seq, "t_ns": _INT, "missed": _INT, "link_ok": {"type": "boolean"}},
                        "one control tick: Pipeline.control(t_ns, missed=missed, link_ok=link_ok)")
    out[OPERATOR] = _object("driftd.OperatorCommand",
                            {**seq, "t_ns": _INT, "verb": {"type": "string"}, "args": {"type": "object"},
                             "ok": {"type": "boolean"}, "mode": {"type": "string"}, "reason": {"type": "string"}},
                            "an operator command (Zenoh cmd/<verb>) applied to the pipeline, and its result")
    out[ESTIMATE] = _object("driftd.Estimate", _dc_props(Estimate, **seq, tick_ns=_INT, present={"type": "boolean"}),
                            "the estimate the controller used at tick tick_ns (ground frame, car centre, SI units)")
    out[COMMAND] = _object("driftd.ActuatorCommand", _dc_props(ActuatorCommand, **seq, tick_ns=_INT),
                           "the actuator command of tick tick_ns (steering rad, positive left; wheel speed rad/s)")
    out[CONTROL] = _object("driftd.ControlDiagnostics",
                           _dc_props(ControlDiagnostics, **seq, tick_ns=_INT, mode={"type": "string"},
                                     reason={"type": "string"}),
                           "mode, reason and the controller's per-tick figures (driftd/control/controller.py)")
    out[EVENTS] = _object("driftd.ModeEvent",
                          {**seq, "tick_ns": _INT, "t_ns": _INT, "from": {"type": "string"}, "to": {"type": "string"},
                           "trigger": {"type": "string"}, "reason": {"type": "string"},
                           "detail": {"type": "string"}}, "a mode change, refused command or failsafe, with its reason")
    out[DIAG] = _object("driftd.Diag", {**seq, "t_ns": _INT, "diag": {"type": "object"}},
                        "1 Hz health (the telemetry diag map: docs/telemetry.md)")
    out[TRUTH] = _object("driftd.TruthSample", _dc_props(TruthSample, **seq, tick_ns=_INT),
                         "simulator ground truth at the tick (CG, ground frame)")
    return out


SCHEMAS = _schemas()


# ------------------------------------------------------------------------------------------------ encoding

def num(v: Any) -> Any:
    """A JSON-safe scalar: non-finite floats become None."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def plain(v: Any) -> Any:
    """Enums to their value, tuples to lists, non-finite floats to None (recursively)."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, bool | int | str) or v is None:
        return v
    if isinstance(v, dict):
        return {str(k): plain(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [plain(x) for x in v]
    if dataclasses.is_dataclass(v):
        return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
    value = getattr(v, "value", None)
    if isinstance(value, str | int | float):
        return value
    return str(v)


def sample_body(sample: Any) -> dict[str, Any]:
    return {f: num(getattr(sample, f)) for f in sample.__slots__}


def dumps(body: dict[str, Any]) -> bytes:
    return json.dumps(body, separators=(",", ":"), allow_nan=False).encode()


def estimate_body(est: Any) -> dict[str, Any]:
    from driftd.estimation.estimate import Estimate

    if est is None:
        return {"present": False, **{f.name: None for f in dataclasses.fields(Estimate)}}
    return {"present": True, **sample_body(est)}


def step_messages(step: Any, seq: int) -> list[tuple[str, dict[str, Any]]]:
    """The output messages of one ControlStep (what replay compares, in this order)."""
    head = {"seq": seq, "tick_ns": step.t_ns}
    out = [(ESTIMATE, {**head, **estimate_body(step.estimate)}),
           (COMMAND, {**head, **sample_body(step.command)}),
           (CONTROL, {**head, "mode": step.mode, "reason": step.reason,
                      **{k: num(v) for k, v in step.output.diagnostics.to_dict().items()}})]
    for ev in step.output.events:
        out.append((EVENTS, {**head, **plain(ev.to_dict())}))
    return out


# ------------------------------------------------------------------------------------------------ decoding

class FieldError(ValueError):
    """A message that does not fit its channel's schema (names the field)."""


def decode_sample(topic: str, body: dict[str, Any]) -> tuple[int, Any]:
    """``(t_push_ns, sample)`` from a measurement message; FieldError naming what was wrong."""
    cls = MEASUREMENTS[topic]
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        if f.name not in body:
            raise FieldError(f"{topic}: field {f.name!r} missing")
        v = body[f.name]
        kind = str(f.type)
        if kind == "int":
            if not isinstance(v, int) or isinstance(v, bool):
                raise FieldError(f"{topic}: field {f.name!r} must be an integer, got {v!r:.40}")
        elif kind == "bool":
            if not isinstance(v, bool):
                raise FieldError(f"{topic}: field {f.name!r} must be true or false, got {v!r:.40}")
        else:
            if v is None:
                v = math.nan
            elif isinstance(v, int | float) and not isinstance(v, bool):
                try:
                    v = float(v)
                except OverflowError:
                    v = math.inf
                if not math.isfinite(v):  # the recorder writes null for non-finite: Infinity/1e999 is not ours
                    raise FieldError(f"{topic}: field {f.name!r} must be a finite number or null, got {v!r:.40}")
            else:
                raise FieldError(f"{topic}: field {f.name!r} must be a number or null, got {v!r:.40}")
        kwargs[f.name] = v
    t_push = body.get("t_push_ns")
    if not isinstance(t_push, int) or isinstance(t_push, bool):
        raise FieldError(f"{topic}: field 't_push_ns' must be an integer, got {t_push!r:.40}")
    return t_push, cls(**kwargs)


def normalised(body: dict[str, Any]) -> dict[str, Any]:
    """``body`` as it reads back from the file (for comparing a recomputed output with a recorded one)."""
    return json.loads(dumps(body))


__all__ = [
    "ALL_TOPICS",
    "COMMAND",
    "CONTROL",
    "DIAG",
    "ESTIMATE",
    "EVENTS",
    "FUSE",
    "INPUTS",
    "MEASUREMENTS",
    "OPERATOR",
    "OUTPUTS",
    "PROFILE",
    "READABLE_VERSIONS",
    "SCHEMAS",
    "SCHEMA_VERSION",
    "TICK",
    "TOPIC_OF",
    "TRUTH",
    "FieldError",
    "decode_sample",
    "dumps",
    "estimate_body",
    "normalised",
    "num",
    "plain",
    "sample_body",
    "step_messages",
]
