"""Declaring configurable parameters on frozen dataclasses.

Each component keeps its own parameters in a frozen dataclass beside its code; a field made with :func:`param`
carries its bounds and a one-line doc, which ``driftd.config`` uses to validate TOML (errors name the key path) and
to document the file. Units belong in the field name (``period_s``, ``latency_ms``).

    @dataclass(frozen=True, slots=True)
    class ServoParams:
        tau_s: float = param(0.05, gt=0.0, le=1.0, doc="first-order servo time constant")

A field that describes the car or the anchors names the shared table that fills it (``filled_from``, e.g.
``"vehicle.zed_lever_m"``): ``driftd.config`` sets it from ``[vehicle]`` / ``[[anchors]]``, so each is configured
once; the component keeps its own field (and its default, for use without a config).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable
from typing import Any


def param(
    default: Any,
    *,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
    choices: Iterable[Any] | None = None,
    doc: str = "",
    filled_from: str = "",
) -> Any:
    """A dataclass field with bounds. Mutable defaults are not allowed: use tuples. ``filled_from``: the shared
    config value this field is set from (see the module docstring)."""
    if isinstance(default, list | dict | set):
        raise TypeError("param defaults must be immutable (use a tuple)")
    meta = {"ge": ge, "gt": gt, "le": le, "lt": lt, "doc": doc,
            "choices": tuple(choices) if choices is not None else None}
    if filled_from:
        meta["filled_from"] = filled_from
    return dataclasses.field(default=default, metadata=meta)


def widen(value: Any, cls: type) -> Any:
    """``value`` (a parameter dataclass) as ``cls``: every field of ``cls`` that ``value`` has is copied, the others
    stay at their defaults (``[sim.vehicle]``'s SimVehicleParams from ``[vehicle]``'s VehicleParams). ``value``
    itself when it already is a ``cls``."""
    if isinstance(value, cls):
        return value
    return cls(**{f.name: getattr(value, f.name) for f in dataclasses.fields(cls) if f.init and hasattr(value, f.name)})


EXCERPT_CHARS = 60


def clip(text: str, limit: int = EXCERPT_CHARS) -> str:
    """``text`` cut to ``limit`` characters + "..." : an error message never echoes a huge value whole."""
    return text if len(text) <= limit else text[:limit] + "..."


def excerpt(value: Any, limit: int = EXCERPT_CHARS) -> str:
    """``value`` as TOML writes it (:func:`toml_value`), clipped (a long string or array is cut before it is
    rendered)."""
    if isinstance(value, str | bytes | list | tuple) and len(value) > limit:
        value = value[:limit]
    return clip(toml_value(value), limit)


def toml_value(value: Any) -> str:
    """``value`` as a TOML file spells it: ``true``, ``"text"``, ``[1, 2]``, ``inf``, ``{ k = 1 }``: the messages
    and the reference quote the file's language, not Python's (``True``, ``'text'``, ``(1, 2)``)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, float) and not math.isfinite(value):
        return "nan" if math.isnan(value) else "inf" if value > 0 else "-inf"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(map(toml_value, value)) + "]"
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {toml_value(v)}" for k, v in value.items()) + " }"
    return repr(value)


_TOML_ESCAPES = {"\\": "\\\\", '"': '\\"', "\b": "\\b", "\t": "\\t", "\n": "\\n", "\f": "\\f", "\r": "\\r"}


def _toml_string(text: str) -> str:
    """A TOML basic string; every other non-printable character (ESC, bidi overrides) as a ``\\u`` escape."""
    def esc(ch: str) -> str:
        if ch in _TOML_ESCAPES:
            return _TOML_ESCAPES[ch]
        if ch.isprintable():
            return ch
        return f"\\u{ord(ch):04X}" if ord(ch) < 0x10000 else f"\\U{ord(ch):08X}"

    return '"' + "".join(map(esc, text)) + '"'


def _toml_key(key: Any) -> str:
    text = str(key)
    return text if text and all(c.isascii() and (c.isalnum() or c in "-_") for c in text) else _toml_string(text)


def check_value(name: str, value: Any, meta: Any) -> str | None:
    """The problem with ``value`` against a field's bounds, or None when it is fine."""
    if not meta:
        return None
    choices = meta.get("choices")
    if choices is not None and value not in choices:
        return f"{name}: {excerpt(value)} is not one of {', '.join(map(toml_value, choices))}"
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    if isinstance(value, float) and not math.isfinite(value):
        return f"{name}: {excerpt(value)} is not a finite number"
    bounds = (("ge", "<", lambda v, b: v >= b), ("gt", "<=", lambda v, b: v > b),
              ("le", ">", lambda v, b: v <= b), ("lt", ">=", lambda v, b: v < b))
    for key, word, ok in bounds:
        bound = meta.get(key)
        if bound is not None and not ok(value, bound):
            return f"{name}: {excerpt(value)} is {word} {bound} (must be {_rule(key)} {bound})"
    return None


def _rule(key: str) -> str:
    return {"ge": ">=", "gt": ">", "le": "<=", "lt": "<"}[key]


def validate(obj: Any, prefix: str = "") -> list[str]:
    """Every bound violated by a dataclass instance's fields (recursing into nested dataclasses)."""
    problems: list[str] = []
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        name = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            problems.extend(validate(value, name + "."))
            continue
        problem = check_value(name, value, f.metadata)
        if problem:
            problems.append(problem)
    return problems
