"""Configuration: TOML into frozen dataclasses, every problem named by file and key path.

Each component owns its parameter dataclass (fields made with :func:`hal.params.param`, which carry bounds); this
module maps the TOML tables onto them. Unknown keys, wrong types and out-of-range values are errors naming the key
path; all problems of a file are collected before raising (``driftd check-config`` lists them all). Cross-field
checks run after the sections are built.

Layout of a file (every table optional; defaults are the simulated car's)::

    [car]          id
    [run]          auto_start, settle_s, status_interval_s, [[run.commands]] (driftd/script.py)
    [loop]         period_s, spin_s, realtime_priority, cpu, mlockall
    [queue]        horizon_s, capacity, future_tolerance_s
    [vehicle]      the car the daemon believes: see hal.vehicle.description.VehicleDescription
    [[anchors]]    the anchors: see hal.anchors.AnchorSpec
    [estimator]    see driftd.estimation.core.EstimatorParams
    [detector]     see driftd.perception.anchor.DetectorParams
    [controller]   see driftd.control.controller.ControllerParams
    [telemetry]    enabled, mode, listen, connect, multicast_scouting
    [commands]     allow_unauthenticated, key_file
    [devices.<role>]  driver = "<registry name>", plus [devices.<role>.options] for the driver's Params
    [sim]          see hal.sim.world.WorldParams (used when any device is a mock)
    [identify]     see driftd.identify.excitation.IdentifyParams (the identification manoeuvre, off by default)
    [[faults]]     see hal.sim.faults.FaultSpec

**One description of the car and of the anchors.** ``[vehicle]`` and ``[[anchors]]`` are built first. A component's
dataclass keeps its own fields for what it needs of them (the estimator's ``vehicle`` and levers, the detector's
``mount``, ``rig`` and barrel size, the mock camera's ``mount`` and ``rig``, the world's ``vehicle`` and
``anchors``), each marked ``filled_from`` the shared value it is (:data:`SHARED_KEYS`); its section is then built
over an instance with those fields set from the shared tables. So each concern is set in one place, the components
stay usable without a config (their defaults are the shared tables' defaults), and none of them imports another's
parameters. Two kinds of filled field:

- ``overrides``: ``[sim.vehicle]`` and ``sim.anchors`` are the *simulated* car's true parameters and the world's
  true anchors; they default to ``[vehicle]`` / ``[[anchors]]`` and a key set there overrides field by field, so
  the simulated car can differ from the one the daemon believes;
- otherwise the section key has moved (``estimator.vehicle``, ``detector.mount``, ...): it is still accepted, with
  its old meaning (it applies to that component only, over the shared value), and a one-line deprecation warning
  naming the new key lands in :attr:`DaemonConfig.warnings` (the CLI prints them; ``docs/config.md`` lists them).
"""

from __future__ import annotations

import colorsys
import dataclasses
import difflib
import importlib
import math
import re
import sys
import types
import typing
from collections.abc import Iterable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from driftd.files import read_regular
from driftd.script import ScriptedCommand
from hal import registry
from hal.anchors import AnchorSpec
from hal.errors import RegistryError
from hal.params import check_value, clip, excerpt, param, widen
from hal.sim.faults import FaultSpec
from hal.vehicle.description import VehicleDescription

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on 3.10 only
    import tomli as tomllib

ROLES = ("pose", "rgbd", "imu", "actuator")


class ConfigError(ValueError):
    """One or more problems in a config file; ``problems`` lists them, each naming the file and key path."""

    def __init__(self, problems: list[str]) -> None:
        self.problems = problems
        super().__init__("invalid configuration:\n  " + "\n  ".join(problems))


@dataclass(frozen=True, slots=True)
class CarParams:
    id: str = param("sim", doc="car id: the <car> chunk of every Zenoh key (letters, digits, '-', '_')")


@dataclass(frozen=True, slots=True)
class RunParams:
    auto_start: bool = param(True, doc="arm and start the drift as soon as the estimate is ready (simulation)")
    settle_s: float = param(10.0, ge=0.0, le=600.0, doc="the summary counts from this long after the drift began")
    status_interval_s: float = param(0.5, gt=0.0, le=60.0, doc="live status line / sd_notify STATUS period")
    commands: tuple[ScriptedCommand, ...] = param((), doc="operator commands the daemon gives itself during the "
                                                  "run, e.g. a mid-run set_reference (driftd/script.py)")


@dataclass(frozen=True, slots=True)
class LoopParams:
    period_s: float = param(0.01, ge=0.001, le=0.1, doc="control period (100 Hz)")
    spin_s: float = param(0.0003, ge=0.0, le=0.005,
                          doc="real time: wake (timerfd) this long before each deadline and spin the rest, so a "
                              "callback still running then delays the tick by less")
    realtime_priority: int = param(0, ge=0, le=99, doc="SCHED_FIFO priority for the event loop's thread; 0 = leave "
                                   "as is")
    cpu: int = param(-1, ge=-1, le=1023, doc="pin the event loop's thread to this core (-1 = leave); frame "
                     "detection runs on the others")
    mlockall: bool = param(False, doc="mlockall(MCL_CURRENT|MCL_FUTURE) once the devices are open (no page faults "
                           "in the loop)")
    tick_guard_s: float = param(0.001, ge=0.0, le=0.005,
                                doc="real time: a fusion step (each up to ~1 ms here) does not start this close "
                                    "before a tick's deadline: it waits for the tick (0 = off)")
    fuse_budget_s: float = param(0.0002, ge=0.0, le=0.01,
                                 doc="real time: a fusion batch stops before its fuses (at their mean cost so far) "
                                     "would take longer than this, and goes on at the loop's next turn, so no "
                                     "callback holds the loop for long; a backlog older than a control period is "
                                     "fused at once (0 = no budget)")


@dataclass(frozen=True, slots=True)
class TelemetryParams:
    enabled: bool = param(True, doc="publish on Zenoh")
    mode: str = param("peer", choices=("peer", "client"), doc="zenoh session mode")
    listen: tuple[str, ...] = param(("tcp/127.0.0.1:7447",),
                                    doc="zenoh listen endpoints (explicit: never all interfaces)")
    connect: tuple[str, ...] = param((), doc="zenoh endpoints to connect to (a router)")
    multicast_scouting: bool = param(False, doc="zenoh multicast scouting (off: explicit endpoints only)")
    queue_max: int = param(1024, ge=8, le=100_000, doc="bounded hand-off to the publisher; the oldest is dropped")
    accept_pending: int = param(256, ge=8, le=10_000, doc="zenoh transport/unicast/accept_pending: connections "
                                "still in their handshake; past it a new one is closed at once (zenoh's 100 let 110 "
                                "idle TCP connections lock every new session out)")
    accept_timeout_s: float = param(2.0, ge=0.1, le=60.0, doc="zenoh transport/unicast/accept_timeout: a connection "
                                    "that has not finished its handshake by then is closed (zenoh's default: 10 s)")
    max_sessions: int = param(64, ge=1, le=10_000, doc="zenoh transport/unicast/max_sessions: established sessions "
                              "(zenoh's default 1000 would let sessions exhaust the car's file descriptors)")


@dataclass(frozen=True, slots=True)
class CommandParams:
    allow_unauthenticated: bool = param(False, doc="accept commands without HMAC (loopback simulation only)")
    key_file: str = param("", doc="HMAC-SHA256 key file (mode 0600); required unless allow_unauthenticated")
    max_payload_bytes: int = param(4096, ge=64, le=1_000_000, doc="larger command payloads are refused")
    listen: tuple[str, ...] = param((), doc="endpoints of a second zenoh session that serves only commands (its own "
                                    "accept limits: a flood on telemetry.listen cannot lock the operator out); "
                                    "none by default")
    max_age_s: float = param(30.0, ge=0.0, le=86_400.0, doc="a signed command whose t_ns (the sender's wall clock) "
                             "is further than this from the car's, or before the daemon started, is refused "
                             "'stale'; 0 turns the check off (then a captured command replays after a restart)")
    max_pending: int = param(16, ge=1, le=10_000, doc="accepted commands (e-stops aside) waiting for the control "
                             "loop; more are refused 'overloaded' (an e-stop is always taken and goes first)")


@dataclass(frozen=True)
class DeviceConfig:
    """``params`` is an instance of the driver class's ``Params``."""

    role: str
    driver: str
    params: Any


# Sections whose dataclass lives with its component (imported lazily: each belongs to another module).
COMPONENT_SECTIONS: dict[str, str] = {
    "queue": "driftd.queue:QueueParams",
    "estimator": "driftd.estimation.core:EstimatorParams",
    "detector": "driftd.perception.anchor:DetectorParams",
    "controller": "driftd.control.controller:ControllerParams",
    "sim": "hal.sim.world:WorldParams",
    "identify": "driftd.identify.excitation:IdentifyParams",
}


@dataclass(frozen=True)
class DaemonConfig:
    source: str = "<defaults>"
    car: CarParams = field(default_factory=CarParams)
    run: RunParams = field(default_factory=RunParams)
    loop: LoopParams = field(default_factory=LoopParams)
    telemetry: TelemetryParams = field(default_factory=TelemetryParams)
    commands: CommandParams = field(default_factory=CommandParams)
    vehicle: VehicleDescription = field(default_factory=VehicleDescription)
    anchors: tuple[AnchorSpec, ...] = (AnchorSpec(),)
    devices: dict[str, DeviceConfig] = field(default_factory=dict)
    components: dict[str, Any] = field(default_factory=dict)
    faults: tuple[FaultSpec, ...] = ()
    warnings: tuple[str, ...] = ()  # deprecated keys that were still applied, each naming its new key

    def component(self, name: str) -> Any:
        """The parameters of a component section (defaults when the file did not set it)."""
        return self.components[name]

    @property
    def simulated(self) -> bool:
        return any(d.driver == "mock" for d in self.devices.values())

    def replace(self, **changes: Any) -> DaemonConfig:
        return dataclasses.replace(self, **changes)


def _import(target: str) -> Any:
    module, _, name = target.partition(":")
    return getattr(importlib.import_module(module), name)


# ---------------------------------------------------------------------------------------------------- shared tables

# What a field's ``filled_from`` may name, and the key a file sets it by.
SHARED_KEYS: dict[str, str] = {
    "vehicle": "[vehicle]",
    "vehicle.zed_lever_m": "vehicle.zed_lever_m",
    "vehicle.d435_lever_m": "vehicle.d435_mount.right_m, fwd_m",
    "vehicle.d435_mount": "vehicle.d435_mount",
    "vehicle.d435_rig": "vehicle.d435_rig",
    "anchors": "[[anchors]]",
    "anchors.xy_m": "[[anchors]] x_m, y_m",
    "anchors.diameter_m": "[[anchors]] diameter_m",
    "anchors.bottom_height_m": "[[anchors]] bottom_height_m",
    "anchors.height_m": "[[anchors]] height_m",
}


def shared_values(vehicle: VehicleDescription, anchors: tuple[AnchorSpec, ...]) -> dict[str, Any]:
    """The value of every :data:`SHARED_KEYS` name for this car and these anchors. The detector knows one barrel
    size: the first anchor's (:func:`_anchor_problems` requires them all alike)."""
    first = anchors[0] if anchors else AnchorSpec()
    return {
        "vehicle": vehicle.physics(),
        "vehicle.zed_lever_m": vehicle.zed_lever_m,
        "vehicle.d435_lever_m": vehicle.d435_lever_m(),
        "vehicle.d435_mount": vehicle.d435_mount,
        "vehicle.d435_rig": vehicle.d435_rig,
        "anchors": anchors,
        "anchors.xy_m": tuple((a.x_m, a.y_m) for a in anchors),
        "anchors.diameter_m": first.diameter_m,
        "anchors.bottom_height_m": first.bottom_height_m,
        "anchors.height_m": first.height_m,
    }


def filled_fields(cls: Any) -> list[Any]:
    """The fields of dataclass ``cls`` that a shared table fills."""
    return [f for f in dataclasses.fields(cls) if f.init and f.metadata.get("filled_from")]


def _filled_base(cls: Any, shared: dict[str, Any], path: str, problems: list[str]) -> Any:
    """``cls`` with its filled fields set from ``shared`` (None when it has none); a filled value outside the
    field's own bounds is a problem naming both keys."""
    values = {}
    hints = typing.get_type_hints(cls)
    for f in filled_fields(cls):
        source = f.metadata["filled_from"]
        value, tp = shared[source], hints.get(f.name)
        if isinstance(tp, type) and dataclasses.is_dataclass(value) and issubclass(tp, type(value)):
            value = widen(value, tp)  # [sim.vehicle] extends [vehicle]'s parameters with the simulated car's own
        problem = check_value(f"{path}.{f.name} (from {SHARED_KEYS[source]})", value, f.metadata)
        if problem:
            problems.append(problem)
            continue
        values[f.name] = value
    return cls(**values) if values else None


def _moved_keys(cls: Any, table: dict[str, Any], path: str) -> list[str]:
    """A deprecation warning for each key of ``table`` that a shared table now sets (``overrides`` fields are
    meant to be set: no warning)."""
    out = []
    for f in filled_fields(cls):
        if f.name in table and not f.metadata.get("overrides"):
            new = SHARED_KEYS[f.metadata["filled_from"]]
            out.append(f"{path}.{f.name}: deprecated, set {new} instead (still applied, to {path} only)")
    return out


# ---------------------------------------------------------------------------------------------------- conversion


def _convert(value: Any, tp: Any, path: str, problems: list[str]) -> Any:
    """``value`` from TOML as type ``tp``, or record a problem and return a sentinel."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return _convert(value, args[0], path, problems)
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list | tuple):
            problems.append(f"{path}: expected an array, got {type(value).__name__}")
            return _BAD
        if not args or (len(args) == 2 and args[1] is Ellipsis):
            inners = [args[0] if args else Any] * len(value)
        elif len(value) != len(args):
            problems.append(f"{path}: expected an array of {len(args)} items, got {len(value)}")
            return _BAD
        else:
            inners = list(args)
        out = [_convert(v, tp_i, f"{path}[{i}]", problems) for i, (v, tp_i) in enumerate(zip(value, inners,
                                                                                                strict=True))]
        return _BAD if any(v is _BAD for v in out) else tuple(out)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            problems.append(f"{path}: expected a table, got {type(value).__name__}")
            return _BAD
        return build(tp, value, path, problems)
    if tp is Any:
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            problems.append(f"{path}: expected a number, got {excerpt(value)}")
            return _BAD
        try:
            number = float(value)
        except OverflowError:  # an integer beyond any float
            number = math.inf
        if not math.isfinite(number) and path.endswith("]"):
            # Scalars are checked against their bounds (which refuse non-finite values); array items have none.
            problems.append(f"{path}: {excerpt(value)} is not a finite number")
            return _BAD
        return number
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            problems.append(f"{path}: expected an integer, got {excerpt(value)}")
            return _BAD
        return value
    if tp is bool:
        if not isinstance(value, bool):
            problems.append(f"{path}: expected true or false, got {excerpt(value)}")
            return _BAD
        return value
    if tp is str:
        if not isinstance(value, str):
            problems.append(f"{path}: expected a string, got {excerpt(value)}")
            return _BAD
        return value
    return value


_BAD = object()


def unknown(prefix: str, key: Any, what: str, known: Iterable[str]) -> str:
    """The problem "``prefix + key``: unknown ``what``", with the nearest of the ``known`` names suggested when one
    is close (difflib: a typo such as ``enabeld``) and all of them listed."""
    name = clip(str(key))
    names = sorted(known)
    near = difflib.get_close_matches(name, names, n=1, cutoff=0.6)
    hint = f", did you mean {prefix}{near[0]}?" if near else ""
    return f"{prefix}{name}: unknown {what}{hint} (known: {', '.join(names)})"


def _field_default(f: Any) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def build(cls: Any, table: dict[str, Any], path: str, problems: list[str], base: Any = None) -> Any:
    """An instance of dataclass ``cls`` from a TOML table (over ``base`` when given); problems are appended."""
    hints = typing.get_type_hints(cls)
    known = {f.name: f for f in dataclasses.fields(cls) if f.init}
    prefix = f"{path}." if path else ""
    for key in table:
        if key not in known:
            problems.append(unknown(prefix, key, "key", known))
    kwargs: dict[str, Any] = {}
    ok = True
    for name, f in known.items():
        if name not in table:
            continue
        tp = hints.get(name, Any)
        if dataclasses.is_dataclass(tp) and isinstance(table[name], dict):
            # A nested table overrides the fields of the base's value (e.g. [sim.vehicle] over [vehicle]) or of the
            # field's own default (e.g. the tuned steering gains), not of its class's bare defaults.
            nested_base = getattr(base, name) if base is not None else _field_default(f)
            value = build(tp, table[name], f"{prefix}{name}", problems, base=nested_base)
        else:
            value = _convert(table[name], tp, f"{prefix}{name}", problems)
        if value is _BAD:
            ok = False
            continue
        problem = check_value(f"{prefix}{name}", value, f.metadata)
        if problem:
            problems.append(problem)
            ok = False
            continue
        kwargs[name] = value
    if not ok:
        return _BAD
    try:
        obj = dataclasses.replace(base, **kwargs) if base is not None else cls(**kwargs)
    except (ValueError, TypeError, OverflowError, ArithmeticError) as exc:
        problems.append(f"{path or cls.__name__}: {exc}")
        return _BAD
    # The component's own cross-field rules (e.g. PidParams.problems, EstimatorParams.problems): without this,
    # check-config passed a file whose daemon then refused to start.
    check = getattr(obj, "problems", None)
    if callable(check):
        found = check()
        problems.extend(f"{prefix}{p}" for p in found)
        if found:
            return _BAD
    return obj


# ---------------------------------------------------------------------------------------------------- loading


def default_config_path() -> Path:
    """The packaged simulation config (available outside a checkout)."""
    return Path(str(resources.files("driftd") / "config" / "sim.toml"))


def load(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> DaemonConfig:
    """Load and validate ``path`` (default: the packaged ``sim.toml``), merging ``overrides`` (a nested dict)."""
    path = Path(path) if path is not None else default_config_path()
    table = _read_toml(path, f"{path}: ")
    table = _resolve_extends(table, path, seen=(_resolved(path, f"{path}: "),))
    if overrides:
        table = _merge(table, overrides)
    return from_table(table, str(path))


def _resolve_extends(table: dict[str, Any], path: Path, seen: tuple[Path, ...]) -> dict[str, Any]:
    """``extends = "FILE"`` (relative to this file; "builtin:sim" = the packaged sim.toml): this file's tables
    are merged over the base's, key by key, so a variant states only what differs."""
    base_name = table.pop("extends", None)
    if base_name is None:
        return table
    if not isinstance(base_name, str):
        raise ConfigError([f"{path}: extends: expected a file name, got {excerpt(base_name)}"])
    base = default_config_path() if base_name == "builtin:sim" else (path.parent / base_name)
    where = f"{path}: extends: "
    resolved = _resolved(base, where)
    if resolved in seen:
        raise ConfigError([f"{where}{excerpt(base_name)} includes itself"])
    if len(seen) >= MAX_EXTENDS:
        raise ConfigError([f"{where}more than {MAX_EXTENDS} files deep"])
    base_table = _read_toml(base, where, base)
    base_table = _resolve_extends(base_table, base, (*seen, resolved))
    return _merge(base_table, table)


MAX_EXTENDS = 16
PATH_EXCERPT_CHARS = 256  # a file name in an error is cut here (a value at 60 characters: hal.params.excerpt)
MAX_CONFIG_BYTES = 1 << 20  # a config file (or one it extends) larger than this is refused: no config needs 20 kB
MAX_DEPTH = 32  # tables and arrays nested deeper than this are refused (no config needs more than ~5)


def _resolved(path: Path, where: str) -> Path:
    try:
        return path.resolve()
    except (OSError, ValueError, RuntimeError) as exc:  # NUL byte, symlink loop, name too long
        raise ConfigError([f"{where}bad file name {excerpt(str(path), PATH_EXCERPT_CHARS)}: {clip(str(exc))}"]) from exc


def _read_toml(path: Path, where: str, name: Path | None = None) -> dict[str, Any]:
    """The TOML table of ``path``; a ConfigError starting with ``where`` for anything unreadable."""
    label = f"{clip(str(name), PATH_EXCERPT_CHARS)} " if name is not None else ""
    try:
        text = read_regular(path, MAX_CONFIG_BYTES).decode("utf-8")
    except OSError as exc:
        raise ConfigError([f"{where}cannot read {label}: {exc.strerror or exc}".replace(" : ", ": ")]) from exc
    except UnicodeDecodeError as exc:
        raise ConfigError([f"{where}{label}is not UTF-8 text (byte {exc.start})"]) from exc
    except ValueError as exc:  # an embedded NUL in the name
        raise ConfigError([f"{where}cannot read {label}: {exc}".replace(" : ", ": ")]) from exc
    try:
        table = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError([f"{where}{label}not valid TOML: {exc}".replace("} not", "} is not")]) from exc
    except RecursionError as exc:  # tomllib recurses into nested arrays and inline tables
        raise ConfigError([f"{where}{label}not valid TOML: nested too deep"]) from exc
    deep = _too_deep(table, MAX_DEPTH)
    if deep:
        raise ConfigError([f"{where}{label}{deep}: nested more than {MAX_DEPTH} levels"])
    return table


def _too_deep(value: Any, depth: int, path: str = "") -> str:
    """The key path where ``value`` nests deeper than ``depth`` levels, or "" (iterative: never recurses)."""
    stack = [(value, path, 0)]
    while stack:
        v, p, d = stack.pop()
        if d > depth:
            return p or "<top>"
        if isinstance(v, dict):
            stack.extend((x, f"{p}.{k}" if p else str(k), d + 1) for k, x in v.items())
        elif isinstance(v, list):
            stack.extend((x, f"{p}[{i}]", d + 1) for i, x in enumerate(v))
    return ""


def _merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in extra.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def from_table(table: dict[str, Any], source: str = "<table>") -> DaemonConfig:
    problems: list[str] = []
    warnings: list[str] = []
    known_top = {"car", "run", "loop", "telemetry", "commands", "devices", "faults", "vehicle", "anchors",
                 *COMPONENT_SECTIONS}
    for key in table:
        if key not in known_top:
            problems.append(unknown("", key, "section", known_top))

    def section(name: str, cls: Any, shared: dict[str, Any] | None = None) -> Any:
        base = _filled_base(cls, shared, name, problems) if shared is not None else None
        fallback = base if base is not None else cls()
        raw = table.get(name, {})
        if not isinstance(raw, dict):
            problems.append(f"{name}: expected a table, got {type(raw).__name__}")
            return fallback
        warnings.extend(_moved_keys(cls, raw, name))
        value = build(cls, raw, name, problems, base=base)
        return fallback if value is _BAD else value

    car = section("car", CarParams)
    run = section("run", RunParams)
    loop = section("loop", LoopParams)
    telemetry = section("telemetry", TelemetryParams)
    commands = section("commands", CommandParams)
    vehicle = section("vehicle", VehicleDescription)
    anchors = _anchors(table, problems)
    shared = shared_values(vehicle, anchors)
    components = {}
    for name, target in COMPONENT_SECTIONS.items():
        try:
            cls = _import(target)
        except (ImportError, AttributeError):
            # A component not built yet: its section must then be absent.
            if name in table:
                problems.append(f"{name}: this build has no {target}")
            components[name] = None
            continue
        components[name] = section(name, cls, shared)

    devices: dict[str, DeviceConfig] = {}
    raw_devices = table.get("devices", {})
    if not isinstance(raw_devices, dict):
        problems.append("devices: expected a table")
        raw_devices = {}
    for role in raw_devices:
        if role not in ROLES:
            problems.append(unknown("devices.", role, "role", ROLES))
    for role in ROLES:
        raw = raw_devices.get(role, {"driver": "mock"})
        devices[role] = _device(role, raw, problems, shared, warnings)

    faults: tuple[FaultSpec, ...] = ()
    raw_faults = table.get("faults", [])
    if raw_faults:
        value = _convert(raw_faults, tuple[FaultSpec, ...], "faults", problems)
        faults = () if value is _BAD else value

    cfg = DaemonConfig(source=source, car=car, run=run, loop=loop, telemetry=telemetry, commands=commands,
                       vehicle=vehicle, anchors=anchors, devices=devices, components=components, faults=faults,
                       warnings=tuple(f"{source}: {w}" for w in warnings))
    problems.extend(cross_checks(cfg))
    if problems:
        raise ConfigError([f"{source}: {p}" for p in problems])
    return cfg


def _anchors(table: dict[str, Any], problems: list[str]) -> tuple[AnchorSpec, ...]:
    """The ``[[anchors]]`` list (one barrel at the origin when absent)."""
    if "anchors" not in table:
        return (AnchorSpec(),)
    value = _convert(table["anchors"], tuple[AnchorSpec, ...], "anchors", problems)
    if value is _BAD:
        return (AnchorSpec(),)
    found = _anchor_problems(value)
    problems.extend(found)
    # Invalid anchors fill the components with the defaults: each problem is reported once, not once per component.
    return (AnchorSpec(),) if found else value


def _anchor_problems(anchors: tuple[AnchorSpec, ...]) -> list[str]:
    if not anchors:
        return ["anchors: at least one [[anchors]] entry is needed (the estimator initialises from an anchor fix)"]
    first = anchors[0]
    shape = ("diameter_m", "bottom_height_m", "height_m")
    out = []
    for i, a in enumerate(anchors[1:], start=1):
        for name in shape:
            if getattr(a, name) != getattr(first, name):
                out.append(f"anchors[{i}].{name}: {getattr(a, name)} differs from anchors[0]'s {getattr(first, name)}"
                           " (the detector knows one barrel size: give every anchor the same)")
    return out


def _device(role: str, raw: Any, problems: list[str], shared: dict[str, Any], warnings: list[str]) -> DeviceConfig:
    path = f"devices.{role}"
    if not isinstance(raw, dict):
        problems.append(f"{path}: expected a table")
        return DeviceConfig(role, "mock", None)
    extra = set(raw) - {"driver", "options"}
    for key in sorted(extra):
        problems.append(unknown(f"{path}.", key, "key", ("driver", "options")))
    driver = raw.get("driver", "mock")
    if not isinstance(driver, str):
        problems.append(f"{path}.driver: expected a string, got {excerpt(driver)}")
        return DeviceConfig(role, "mock", None)
    try:
        cls = registry.resolve(role, driver)
    except RegistryError as exc:
        problems.append(f"{path}.driver: {exc}")
        return DeviceConfig(role, driver, None)
    params_cls = getattr(cls, "Params", None)
    options = raw.get("options", {})
    if params_cls is None:
        if options:
            problems.append(f"{path}.options: driver {excerpt(driver)} takes no options")
        return DeviceConfig(role, driver, None)
    base = _filled_base(params_cls, shared, f"{path}.options", problems)
    fallback = base if base is not None else params_cls()
    if not isinstance(options, dict):
        problems.append(f"{path}.options: expected a table")
        return DeviceConfig(role, driver, fallback)
    warnings.extend(_moved_keys(params_cls, options, f"{path}.options"))
    value = build(params_cls, options, f"{path}.options", problems, base=base)
    return DeviceConfig(role, driver, fallback if value is _BAD else value)


PATH_MAX = 4096  # Linux's limit on a path name
_CAR_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


def cross_checks(cfg: DaemonConfig) -> list[str]:
    """Checks between fields and sections."""
    problems = []
    if not _CAR_ID.match(cfg.car.id):
        problems.append(f"car.id: {excerpt(cfg.car.id)} must be 1-64 letters, digits, '-' or '_' (it is a Zenoh key "
                        "chunk)")
    if cfg.loop.spin_s >= cfg.loop.period_s:
        problems.append(f"loop.spin_s: {cfg.loop.spin_s} must be shorter than loop.period_s ({cfg.loop.period_s})")
    queue = cfg.components.get("queue")
    if queue is not None and queue.horizon_s < cfg.loop.period_s:
        problems.append(f"queue.horizon_s: {queue.horizon_s} is shorter than one control period ({cfg.loop.period_s})")
    controller = cfg.components.get("controller")
    stale = getattr(controller, "stale_estimate_s", None) if controller is not None else None
    if stale is not None and stale <= cfg.loop.period_s:
        problems.append(f"controller.stale_estimate_s: {stale} must be longer than loop.period_s ({cfg.loop.period_s})")
    if cfg.telemetry.enabled and not cfg.telemetry.listen and not cfg.telemetry.connect:
        problems.append("telemetry: enabled but neither listen nor connect has an endpoint")
    for key in ("listen", "connect"):
        for i, ep in enumerate(getattr(cfg.telemetry, key)):
            problem = _endpoint_problem(ep)
            if problem:
                problems.append(f"telemetry.{key}[{i}]: {excerpt(ep)} {problem}")
    if not cfg.commands.allow_unauthenticated and not cfg.commands.key_file:
        problems.append("commands.key_file: required unless commands.allow_unauthenticated = true")
    if len(cfg.commands.key_file) > PATH_MAX:
        problems.append(f"commands.key_file: {excerpt(cfg.commands.key_file)} is longer than {PATH_MAX} characters")
    problems.extend(_exposure_problems(cfg))
    if cfg.simulated and cfg.components.get("sim") is None and "hal.sim.world" in sys.modules:
        problems.append("sim: mock devices need the [sim] section's world")
    detector = cfg.components.get("detector")
    if detector is not None and hasattr(detector, "hue_lo"):
        problems.extend(_colour_problems(cfg.anchors, detector))
    return problems


def _endpoint_problem(ep: str) -> str:
    """What is wrong with a zenoh endpoint (``tcp/127.0.0.1:7447``, ``unixsock-stream/PATH``), or "": the port is
    checked here too, so check-config refuses what the session would refuse at start-up."""
    m = re.match(r"^(tcp|udp|tls|quic|unixsock-stream)/([^?#]+)", ep)
    if not m:
        return 'is not a zenoh endpoint like "tcp/127.0.0.1:7447"'
    if m.group(1) == "unixsock-stream":
        return ""
    host, sep, port = m.group(2).rpartition(":")
    if not sep or not host or not re.fullmatch(r"[0-9]{1,5}", port) or not 1 <= int(port) <= 65535:
        return 'needs HOST:PORT with a port of 1-65535, like "tcp/127.0.0.1:7447"'
    return ""


def _exposure_problems(cfg: DaemonConfig) -> list[str]:
    from driftd.bus.exposure import exposure_problems  # the bus's own rule (imported here: it is not config's)

    return exposure_problems(cfg.telemetry, cfg.commands)


def _colour_problems(anchors: tuple[AnchorSpec, ...], detector: Any) -> list[str]:
    """Each anchor whose colour the detector's HSV thresholds (OpenCV scales: hue 0-180, the rest 0-255) refuse."""
    out = []
    for i, a in enumerate(anchors):
        b, g, r = (min(max(c, 0), 255) / 255.0 for c in a.color_bgr)
        h, s, v = colorsys.rgb_to_hsv(r, g, b)
        hue, sat, val = round(h * 180.0), round(s * 255.0), round(v * 255.0)
        if not (detector.hue_lo <= hue <= detector.hue_hi and sat >= detector.sat_min and val >= detector.val_min):
            out.append(f"anchors[{i}].color_bgr: {a.color_bgr} is hue {hue}, saturation {sat}, value {val}: outside "
                       f"the detector's hue_lo..hue_hi {detector.hue_lo}..{detector.hue_hi}, sat_min "
                       f"{detector.sat_min}, val_min {detector.val_min} (it would never be detected)")
    return out
