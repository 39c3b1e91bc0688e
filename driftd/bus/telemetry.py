"""Telemetry on Zenoh: msgpack maps on ``driftd/<car>/<topic>``, never blocking the control path.

The control task hands messages to :meth:`TelemetryBus.tap` (a bounded deque: when the publisher falls behind the
oldest message is dropped and counted); the publisher task encodes and puts them, with DROP congestion control so
a slow subscriber never blocks the daemon. Every message carries ``schema`` (the telemetry schema version) and
``t_ns``. Topics and fields: docs/telemetry.md.

Sessions are opened from :class:`driftd.config.TelemetryParams`: explicit listen/connect endpoints, multicast
scouting off unless the config turns it on. A connect endpoint that goes away (a router restarted) is retried every
0.25 s, doubling up to :data:`RECONNECT_MAX_MS`: with zenoh's default back-off (1 s doubling to 4 s) on both ends, a
car and its watchers stayed dark for 1.4-2.7 s after their router was back, with it on both ends for ~10-300 ms
(tests/faults/test_bus_faults.py).
"""

from __future__ import annotations

import asyncio
import json
import resource
import secrets
from collections import deque
from typing import Any

import msgpack

from driftd import logs
from driftd.bus.zenoh_errors import explain
from driftd.config import TelemetryParams
from driftd.observers import Observer

SCHEMA = 1
TOPICS = ("state", "diag", "event", "anchor", "truth")
WANTED_ONLY = ("truth",)
"""Topics published only while a subscriber matches them (zenoh's matching status): no cost without a viewer."""
RECONNECT_INIT_MS = 250
RECONNECT_MAX_MS = 1000
RECONNECT_RETRY = json.dumps({"period_init_ms": RECONNECT_INIT_MS, "period_max_ms": RECONNECT_MAX_MS,
                              "period_increase_factor": 2})
"""zenoh's ``connect/retry`` for every long-lived session (car, router, dashboards): both ends of a link retry, so
both need it for a quick resume."""


def zenoh_config(params: TelemetryParams, mode: str | None = None, listen: tuple[str, ...] | None = None,
                 connect: tuple[str, ...] | None = None) -> Any:
    """A ``zenoh.Config`` with every network choice explicit (no default 'all interfaces' listener)."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode or params.mode))
    conf.insert_json5("listen/endpoints", json.dumps(list(params.listen if listen is None else listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(params.connect if connect is None else connect)))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(params.multicast_scouting))
    conf.insert_json5("connect/retry", RECONNECT_RETRY)
    insert_accept_limits(conf, params.accept_pending, params.accept_timeout_s, params.max_sessions)
    return conf


def insert_accept_limits(conf: Any, accept_pending: int, accept_timeout_s: float, max_sessions: int) -> None:
    """zenoh's ``transport/unicast`` limits on incoming connections (key names: zenoh's DEFAULT_CONFIG.json5, checked
    against eclipse-zenoh 1.10). Zenoh counts the connections still in their handshake per session runtime (every
    listener of it together) and closes a new one at once past ``accept_pending``; an idle TCP connection holds its
    slot until ``accept_timeout``."""
    conf.insert_json5("transport/unicast/accept_pending", json.dumps(accept_pending))
    conf.insert_json5("transport/unicast/accept_timeout", json.dumps(round(accept_timeout_s * 1000)))
    conf.insert_json5("transport/unicast/max_sessions", json.dumps(max_sessions))


FD_MARGIN = 128
"""File descriptors the daemon keeps for itself (devices, recorder, logs, zenoh's own) beyond its sessions' limits."""


def fd_budget_problem(params: TelemetryParams, sessions: int, soft_limit: int) -> str:
    """Why ``sessions`` zenoh sessions with these limits could exhaust the process's file descriptors (each pending
    connection and each session link holds one), or "" when they fit under ``soft_limit`` (RLIMIT_NOFILE)."""
    need = sessions * (params.accept_pending + params.max_sessions) + FD_MARGIN
    if need <= soft_limit:
        return ""
    return (f"telemetry.accept_pending {params.accept_pending} + telemetry.max_sessions {params.max_sessions} per "
            f"zenoh session x {sessions} + {FD_MARGIN} = {need} file descriptors, over this process's limit "
            f"{soft_limit}: lower them or raise the limit (systemd LimitNOFILE=, ulimit -n)")


def new_run_id() -> str:
    """A fresh id for one run of the daemon (16 hex digits, random): a watcher tells a restarted car by it, which
    neither ``t_ns`` (monotonic, it keeps growing across a restart in real time) nor the car id shows."""
    return secrets.token_hex(8)


def encode(topic: str, t_ns: int, body: dict[str, Any], run_id: str = "") -> bytes:
    """The msgpack map of one message: ``schema``, ``topic``, ``t_ns``, ``run_id`` (when given), then ``body``."""
    head: dict[str, Any] = {"schema": SCHEMA, "topic": topic, "t_ns": t_ns}
    if run_id:
        head["run_id"] = run_id
    return msgpack.packb({**head, **body}, use_bin_type=True)


class TelemetryBus:
    """``open()`` declares one publisher per topic; ``tap()`` is what the 100 Hz path calls (O(1), no I/O)."""

    def __init__(self, params: TelemetryParams, car_id: str) -> None:
        self.params = params
        self.car_id = car_id
        self.prefix = f"driftd/{car_id}"
        self.run_id = new_run_id()
        self.session: Any = None
        self._pubs: dict[str, Any] = {}
        self._out: deque[tuple[str, int, dict[str, Any]]] = deque(maxlen=params.queue_max)
        self._wake = asyncio.Event()
        self.published = 0
        self.dropped = 0
        self.errors = 0
        self.wanted: dict[str, bool] = dict.fromkeys(WANTED_ONLY, False)
        self._listeners: list[Any] = []
        self.log = logs.get("telemetry")

    def open(self) -> None:
        """Synchronous on purpose: it runs before any task, so virtual time cannot run ahead while it waits."""
        import zenoh

        problem = fd_budget_problem(self.params, 1, resource.getrlimit(resource.RLIMIT_NOFILE)[0])
        if problem:
            raise OSError(problem)
        try:
            self.session = zenoh.open(zenoh_config(self.params))
        except Exception as exc:  # zenoh raises its own ZError
            raise OSError(explain(exc, "[telemetry] listen", "[telemetry] connect")) from exc
        for topic in TOPICS:
            self._pubs[topic] = self.session.declare_publisher(
                f"{self.prefix}/{topic}", congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.REAL_TIME if topic == "state" else zenoh.Priority.DATA, express=True)
        for topic in WANTED_ONLY:
            self._listeners.append(self._pubs[topic].declare_matching_listener(self._matching(topic)))
        self.log.info("telemetry_open", prefix=self.prefix, run_id=self.run_id, listen=list(self.params.listen),
                      connect=list(self.params.connect))

    def _matching(self, topic: str) -> Any:
        """zenoh's matching-status callback for ``topic`` (on a zenoh thread: one bool store)."""

        def changed(status: Any) -> None:
            self.wanted[topic] = bool(status.matching)

        return changed

    def close(self) -> None:
        self.flush()
        for listener in self._listeners:
            listener.undeclare()
        self._listeners.clear()
        for pub in self._pubs.values():
            try:
                pub.undeclare()
            except Exception as exc:
                self.log.warning("telemetry_undeclare_failed", error=str(exc))
        self._pubs.clear()
        if self.session is not None:
            self.session.close()
            self.session = None

    def tap(self, topic: str, t_ns: int, body: dict[str, Any]) -> None:
        if len(self._out) == self._out.maxlen:
            self.dropped += 1
        self._out.append((topic, t_ns, body))
        self._wake.set()

    def flush(self) -> None:
        while self._out:
            topic, t_ns, body = self._out.popleft()
            pub = self._pubs.get(topic)
            if pub is None:
                continue
            try:
                pub.put(encode(topic, t_ns, body, self.run_id))
                self.published += 1
            except Exception as exc:
                self.errors += 1
                if self.errors == 1 or self.errors % 1000 == 0:
                    self.log.warning("telemetry_put_failed", error=str(exc), errors=self.errors)

    async def run(self) -> None:
        while True:
            await self._wake.wait()
            self._wake.clear()
            self.flush()


class TelemetryTap(Observer):
    """The daemon's observer that feeds a :class:`TelemetryBus`: ``state`` and ``event`` per tick, ``anchor`` per
    frame, ``diag`` at 1 Hz (with the configured anchors). In simulation, ``truth`` per tick, only while someone
    subscribes to it (``bus.wanted``: a live Foxglove bridge). ``commands`` (the cmd queryable on the bus's session,
    or None) adds its counters to ``diag``."""

    def __init__(self, bus: TelemetryBus, commands: Any = None) -> None:
        self.bus = bus
        self.commands = commands
        self._truth: Any = None  # the simulated world's truth_at, when there is one
        self._anchors: list[dict[str, float]] = []

    def on_start(self, daemon: Any) -> None:
        self._truth = daemon.world.truth_at if daemon.world is not None else None
        self._anchors = anchors_message(daemon.cfg.anchors)

    async def run(self) -> None:
        await self.bus.run()

    def on_frame(self, frame: Any, fixes: Any) -> None:
        self.bus.tap("anchor", frame.t_ns, anchor_message(frame, fixes))

    def on_tick(self, step: Any, missed: int) -> None:
        tap = self.bus.tap
        if self._truth is not None and self.bus.wanted["truth"]:  # first: a viewer pairs a state with its truth
            tap("truth", step.t_ns, truth_message(self._truth(step.t_ns)))
        tap("state", step.t_ns, state_message(step))
        for ev in step.output.events:
            tap("event", ev.t_ns, event_message(ev))

    def on_diag(self, now_ns: int, diag: dict[str, Any]) -> None:
        self.bus.tap("diag", now_ns, diag)

    def diag_fields(self) -> dict[str, Any]:
        return {"telemetry_dropped": self.bus.dropped,
                "commands": self.commands.counters() if self.commands is not None else None,
                "anchors": self._anchors}


def state_message(step: Any) -> dict[str, Any]:
    """``driftd/<car>/state``, every control tick. Units in the names; NaN where not computed this tick."""
    est, cmd, diag = step.estimate, step.command, step.output.diagnostics
    valid = est is not None and est.valid
    nan = float("nan")
    return {
        "mode": step.mode, "reason": step.reason, "estimate_valid": bool(valid),
        "x_m": est.x_m if valid else nan, "y_m": est.y_m if valid else nan,
        "vx_m_s": est.vx_m_s if valid else nan, "vy_m_s": est.vy_m_s if valid else nan,
        "speed_m_s": est.speed_m_s if valid else nan, "psi_rad": est.psi_rad if valid else nan,
        "yaw_rate_rad_s": est.yaw_rate_rad_s if valid else nan,
        "beta_rad": est.beta_rad if valid else nan, "beta_ref_rad": diag.beta_ref_rad, "e_beta_rad": diag.e_beta_rad,
        "radius_m": est.radius_m if valid else nan, "radius_ready": bool(valid and est.radius_ready),
        "r_ref_m": diag.r_ref_m, "distance_m": diag.distance_m,
        "centre_x_m": diag.centre_x_m, "centre_y_m": diag.centre_y_m,
        "steering_rad": cmd.steering_rad, "wheel_speed_rad_s": cmd.wheel_speed_rad_s, "brake": bool(cmd.brake),
        "estimate_age_s": diag.estimate_age_s, "position_age_s": diag.position_age_s,
    }


def truth_message(truth: Any) -> dict[str, Any]:
    """``driftd/<car>/truth`` (simulation, while subscribed): the simulator's ground truth at the tick (a
    TruthSample's fields: CG, ground frame, SI units)."""
    return {f: getattr(truth, f) for f in truth.__slots__ if f != "t_ns"}


def anchors_message(anchors: Any) -> list[dict[str, float]]:
    """``diag.anchors``: the configured anchors (``[[anchors]]``) a viewer draws, ground frame."""
    return [{"x_m": a.x_m, "y_m": a.y_m, "bottom_height_m": a.bottom_height_m, "height_m": a.height_m,
             "diameter_m": a.diameter_m} for a in anchors]


def event_message(ev: Any) -> dict[str, Any]:
    """``driftd/<car>/event``: a mode change or a failsafe, with its reason."""
    d = dict(ev.to_dict())
    d["kind"] = "mode_change"
    return d


def anchor_message(frame: Any, fixes: list[Any]) -> dict[str, Any]:
    """``driftd/<car>/anchor``: every D435i frame's detections (empty when the anchor is not in view).

    Range and bearing are horizontal, from the colour camera, bearing positive to the right; the box is in colour
    pixels. ``anchor_id`` is -1: association with a configured anchor happens in the estimator.
    """
    return {
        "frame_number": frame.frame_number,
        "latency_s": (frame.t_recv_ns - frame.t_ns) / 1e9,
        "detections": [
            {"range_m": f.range_m, "bearing_rad": f.bearing_rad, "range_std_m": f.range_var_m2 ** 0.5,
             "bearing_std_rad": f.bearing_var_rad2 ** 0.5, "box_u_px": f.box_u_px, "box_v_px": f.box_v_px,
             "box_w_px": f.box_w_px, "box_h_px": f.box_h_px, "anchor_id": f.anchor_id}
            for f in fixes
        ],
    }
