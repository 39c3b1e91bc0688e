"""Foxglove protobuf messages back to the JSON form of Foxglove's JSON schemas (for the tests only).

The SDK encodes its well-known messages as protobuf with a FileDescriptorSet schema; this decodes them with the
``protobuf`` package and writes every field, set or not (the JSON schemas list every field as required), times as
``{"sec", "nsec"}``, enums as their numbers and bytes as base64, as Foxglove's JSON encoding does.
"""

from __future__ import annotations

import base64
from functools import cache
from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.descriptor import FieldDescriptor

_TIMES = ("google.protobuf.Timestamp", "google.protobuf.Duration")


@cache
def message_class(schema_name: str, schema_data: bytes) -> Any:
    fds = descriptor_pb2.FileDescriptorSet.FromString(schema_data)
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


def decode(schema_name: str, schema_data: bytes, data: bytes) -> dict[str, Any]:
    msg = message_class(schema_name, bytes(schema_data)).FromString(data)
    return to_json(msg)


def _is_repeated(f: FieldDescriptor) -> bool:
    return getattr(f, "is_repeated", None) if hasattr(f, "is_repeated") else f.label == FieldDescriptor.LABEL_REPEATED


def to_json(msg: Any) -> dict[str, Any]:
    if msg.DESCRIPTOR.full_name in _TIMES:
        return {"sec": msg.seconds, "nsec": msg.nanos}
    out: dict[str, Any] = {}
    for f in msg.DESCRIPTOR.fields:
        v = getattr(msg, f.name)
        out[f.name] = [_value(f, x) for x in v] if _is_repeated(f) else _value(f, v)
    return out


def _value(f: FieldDescriptor, v: Any) -> Any:
    if f.type == FieldDescriptor.TYPE_MESSAGE:
        return to_json(v)
    if f.type == FieldDescriptor.TYPE_BYTES:
        return base64.b64encode(v).decode()
    return v
