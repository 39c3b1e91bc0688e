"""``driftd foxglove``: a live bridge from the Zenoh bus to Foxglove (docs/foxglove.md).

Two layers:

- :class:`Bridge` (pure but for the SDK channels it logs to): ``fold(key, payload, wall_ns)`` decodes one telemetry
  message (``driftd/<car>/state|truth|event|diag``), hands it to the car's :class:`~driftd.bus.foxglove_view.CarView`
  and logs what comes out on that car's channels (created at its first message). The bus is not trusted: a message
  that is not a msgpack map of the current schema, a car id that is not a plain name, or a field of the wrong type is
  counted in ``malformed`` and ignored; at most :data:`MAX_CARS` cars get channels.
- :func:`main` subscribes (zenoh callbacks only append to a bounded deque), runs the foxglove-sdk WebSocket server
  (loopback by default) and folds whatever arrived until SIGINT/SIGTERM.

Times: every car's clock (monotonic, or virtual in simulation) is mapped onto the bridge's wall clock by an offset
fixed at its first message (:class:`TimeBase`, re-fixed when they drift more than :data:`RESYNC_S` apart: a
restarted car, virtual time), so cars on different hosts share one timeline and Foxglove shows real dates.
"""

from __future__ import annotations

import re
import signal
import sys
import threading
import time
from collections import deque
from typing import Any

import msgpack

from driftd.bus import foxglove_view as fv
from driftd.bus.telemetry import SCHEMA

TOPICS = ("state", "truth", "event", "diag")
MAX_CARS = 64
RESYNC_S = 1.0
CAR_ID = re.compile(r"[A-Za-z0-9_.-]{1,64}")


class TimeBase:
    """A car's clock onto the bridge's wall clock: ``t_ns + offset``, the offset fixed at the first message and
    re-fixed when the mapped time is more than ``resync_s`` from the wall clock (either way)."""

    def __init__(self, resync_s: float = RESYNC_S) -> None:
        self.resync_ns = int(resync_s * 1e9)
        self.offset_ns: int | None = None
        self.resyncs = 0

    def wall(self, t_ns: int, wall_ns: int) -> int:
        if self.offset_ns is None or abs(t_ns + self.offset_ns - wall_ns) > self.resync_ns:
            self.resyncs += self.offset_ns is not None
            self.offset_ns = wall_ns - t_ns
        return t_ns + self.offset_ns


class CarChannels:
    """One car's Foxglove channels (``/<car>/<kind>``) on an SDK context: the well-known kinds with the SDK's
    typed channels (protobuf), the JSON kinds with their JSON schemas."""

    def __init__(self, car: str, context: Any = None) -> None:
        import foxglove
        from foxglove.channels import FrameTransformsChannel, LogChannel, SceneUpdateChannel

        typed = {fv.SCENE: SceneUpdateChannel, fv.TF: FrameTransformsChannel, fv.LOG: LogChannel}
        self.channels: dict[str, Any] = {k: cls(fv.topic(car, k), context=context) for k, cls in typed.items()}
        for kind, schema in fv.JSON_SCHEMAS.items():
            self.channels[kind] = foxglove.Channel(fv.topic(car, kind), schema=schema, message_encoding="json",
                                                   context=context)

    def log(self, kind: str, message: Any, log_ns: int) -> None:
        self.channels[kind].log(message, log_time=log_ns)

    def close(self) -> None:
        for ch in self.channels.values():
            ch.close()


class Bridge:
    """Telemetry messages in, Foxglove messages out, per car. ``car_filter``: one car id or ``*``."""

    def __init__(self, car_filter: str = "*", context: Any = None, scene_hz: float = fv.SCENE_HZ) -> None:
        self.car_filter = car_filter
        self.context = context
        self.scene_hz = scene_hz
        self.cars: dict[str, tuple[fv.CarView, CarChannels, TimeBase]] = {}
        self.messages = 0
        self.malformed = 0
        self.refused_cars = 0  # messages of cars past MAX_CARS
        self.published: dict[str, int] = dict.fromkeys(fv.KINDS, 0)

    def fold(self, key: str, payload: bytes, wall_ns: int) -> bool:
        """One bus message; False (counted in ``malformed``) when it was ignored as malformed."""
        self.messages += 1
        try:
            ok = self._fold(key, payload, wall_ns)
        except (TypeError, ValueError, KeyError, AttributeError, OverflowError):
            ok = False
        if not ok:
            self.malformed += 1
        return ok

    def _fold(self, key: str, payload: bytes, wall_ns: int) -> bool:
        parts = key.split("/")
        if len(parts) != 3 or parts[0] != "driftd" or parts[2] not in TOPICS or not CAR_ID.fullmatch(parts[1]):
            return False
        car, kind = parts[1], parts[2]
        if self.car_filter not in ("*", car):
            return True
        msg = msgpack.unpackb(payload, raw=False)
        if not isinstance(msg, dict) or msg.get("schema") != SCHEMA or msg.get("topic", kind) != kind:
            return False
        t_ns = msg.get("t_ns")
        if type(t_ns) is not int:
            return False
        entry = self._car(car)
        if entry is None:
            return True
        view, channels, base = entry
        log_ns = base.wall(t_ns, wall_ns)
        fold = {"state": view.on_state, "truth": view.on_truth, "event": view.on_event, "diag": view.on_diag}[kind]
        for out_kind, message in fold(log_ns, msg):
            channels.log(out_kind, message, log_ns)
            self.published[out_kind] += 1
        return True

    def _car(self, car: str) -> tuple[fv.CarView, CarChannels, TimeBase] | None:
        entry = self.cars.get(car)
        if entry is None:
            if len(self.cars) >= MAX_CARS:
                self.refused_cars += 1
                return None
            entry = self.cars[car] = (fv.CarView(car, scene_hz=self.scene_hz), CarChannels(car, self.context),
                                      TimeBase())
        return entry

    def close(self) -> None:
        for _, channels, _ in self.cars.values():
            channels.close()


class Inbox:
    """Zenoh subscriptions appending ``(key, payload, wall_ns)`` to a bounded deque (drop-oldest, counted): zenoh's
    threads never wait for the bridge. ``arrived`` is set on each message."""

    def __init__(self, session: Any, car: str = "*", maxlen: int = 20_000) -> None:
        self.queue: deque[tuple[str, bytes, int]] = deque(maxlen=maxlen)
        self.arrived = threading.Event()
        self.dropped = 0
        self._subs = [session.declare_subscriber(f"driftd/{car}/{t}", self._on_sample) for t in TOPICS]

    def _on_sample(self, sample: Any) -> None:
        if len(self.queue) == self.queue.maxlen:
            self.dropped += 1
        self.queue.append((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))
        self.arrived.set()

    def drain(self, bridge: Bridge) -> int:
        n = 0
        while self.queue:
            bridge.fold(*self.queue.popleft())
            n += 1
        return n

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self._subs.clear()


def _plot(title: str, car: str, paths: list[tuple[str, str]]) -> dict[str, Any]:
    return {"title": title, "paths": [{"value": fv.topic(car, kind), "label": label, "enabled": True,
                                       "timestampMethod": "receiveTime"} for kind, label in paths],
            "showLegend": True, "legendDisplay": "floating", "showXAxisLabels": True, "showYAxisLabels": True,
            "isSynced": True, "xAxisVal": "timestamp", "followingViewWidth": 20}


def layout(car: str = "sim") -> dict[str, Any]:
    """The Foxglove layout for one car's channels (docs/foxglove-layout.json is ``layout("sim")``): the 3D scene
    in the ground frame, the tracking errors, beta and speed, the mode log and the 1 Hz diag."""
    three_d = {"followTf": fv.WORLD, "followMode": "follow-none",
               "cameraState": {"distance": 5.0, "perspective": True, "phi": 35.0, "thetaOffset": 0.0,
                               "targetOffset": [0.0, 0.0, 0.0], "target": [0.0, 0.0, 0.0],
                               "targetOrientation": [0.0, 0.0, 0.0, 1.0], "fovy": 45.0, "near": 0.01, "far": 1000.0},
               "topics": {fv.topic(car, fv.SCENE): {"visible": True}},
               "layers": {"grid": {"layerId": "foxglove.Grid", "visible": True, "frameId": fv.WORLD, "size": 6,
                                   "divisions": 12, "lineWidth": 1, "color": "#248eff66", "position": [0, 0, 0],
                                   "rotation": [0, 0, 0], "order": 1}},
               "scene": {"transforms": {"showLabel": True}}}
    errors = _plot("tracking errors", car, [(f"{fv.ERRORS}.e_distance_m", "distance - r_ref (m)"),
                                            (f"{fv.ERRORS}.e_radius_m", "fitted radius - r_ref (m)"),
                                            (f"{fv.ERRORS}.truth_e_distance_m", "truth distance - r_ref (m)"),
                                            (f"{fv.ERRORS}.e_beta_rad", "beta - beta_ref (rad)")])
    motion = _plot("sideslip, yaw rate, speed", car, [(f"{fv.STATE}.beta_rad", "beta (rad)"),
                                                      (f"{fv.STATE}.beta_ref_rad", "beta_ref (rad)"),
                                                      (f"{fv.STATE}.yaw_rate_rad_s", "yaw rate (rad/s)"),
                                                      (f"{fv.STATE}.speed_m_s", "speed (m/s)")])
    return {
        "configById": {
            "3D!scene": three_d,
            "Plot!errors": errors,
            "Plot!motion": motion,
            "RosOut!log": {"searchTerms": [], "minLogLevel": 1, "topicToRender": fv.topic(car, fv.LOG)},
            "RawMessages!diag": {"topicPath": fv.topic(car, fv.DIAG), "diffEnabled": False, "expansion": "auto"},
        },
        "globalVariables": {}, "userNodes": {}, "playbackConfig": {"speed": 1},
        "layout": {"direction": "row", "splitPercentage": 55, "first": "3D!scene",
                   "second": {"direction": "column", "first": "Plot!errors",
                              "second": {"direction": "column", "first": "Plot!motion",
                                         "second": {"direction": "row", "first": "RosOut!log",
                                                    "second": "RawMessages!diag"}}}},
    }


def _parser() -> Any:
    import argparse

    p = argparse.ArgumentParser(prog="driftd foxglove",
                                description="Bridge the cars on the Zenoh bus to Foxglove (ws://HOST:PORT).")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="zenoh endpoint: a router or a daemon (default tcp/127.0.0.1:7447); repeatable")
    p.add_argument("--car", default="*", help="one car id, or * for every car (default)")
    p.add_argument("--host", default="127.0.0.1", help="address the WebSocket server binds (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8765, help="WebSocket port (default 8765; 0 picks a free one)")
    p.add_argument("--scene-hz", type=float, default=fv.SCENE_HZ, metavar="HZ",
                   help=f"3D scene updates per second of the car's clock (default {fv.SCENE_HZ:g})")
    p.add_argument("--layout", action="store_true",
                   help="print the Foxglove layout for --car (default sim) as JSON and exit (Import from file)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if not 0 <= args.port <= 65535 or not 0.1 <= args.scene_hz <= 100:
        print("driftd foxglove: --port must be 0-65535 and --scene-hz 0.1-100", file=sys.stderr)
        return 2
    if args.layout:
        import json

        print(json.dumps(layout("sim" if args.car == "*" else args.car), indent=2))
        return 0
    if args.car != "*" and not CAR_ID.fullmatch(args.car):
        print(f"driftd foxglove: --car {args.car!r}: a car id is 1-64 of A-Z a-z 0-9 _ . -", file=sys.stderr)
        return 2
    connect = args.connect or ["tcp/127.0.0.1:7447"]
    import foxglove
    import zenoh

    from driftd.bus.watch import client_config

    try:
        session = zenoh.open(client_config(connect))
    except Exception as exc:  # zenoh's own ZError
        print(f"driftd foxglove: no zenoh session to {connect} ({exc}): is driftd or a router running there?",
              file=sys.stderr)
        return 1
    try:
        server = foxglove.start_server(name="driftd", host=args.host, port=args.port)
    except Exception as exc:  # the SDK's own error: a port in use, an address not on this host
        session.close()
        print(f"driftd foxglove: no WebSocket server on {args.host}:{args.port} ({exc}): pick another --port",
              file=sys.stderr)
        return 1
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda signum, frame: stop.set())
    bridge = Bridge(args.car, scene_hz=args.scene_hz)
    inbox = Inbox(session, args.car)
    try:
        print(f"driftd foxglove: ws://{args.host}:{server.port} <- zenoh {' '.join(connect)} (car {args.car}); "
              "in Foxglove: Open connection -> Foxglove WebSocket", file=sys.stderr, flush=True)
        while not stop.is_set():
            if inbox.arrived.wait(0.5):
                inbox.arrived.clear()
                inbox.drain(bridge)
    finally:
        inbox.close()
        bridge.close()
        server.stop()
        session.close()
    print(f"driftd foxglove: {bridge.messages} bus messages, {bridge.malformed} malformed, "
          f"{inbox.dropped} dropped", file=sys.stderr)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
