"""Fault rows, group "bus": the operator must always hear back from the car's e-stop.

Daemons on virtual time in threads (tests/telemetry/zenoh_live.py's DaemonThread), telemetry on free loopback ports
(tcp/127.0.0.1, multicast scouting off), reached through ``driftd cmd``'s own ``main`` or plain zenoh sessions.
"""

from __future__ import annotations

import contextlib
import json
import socket
import sys
import time
from pathlib import Path

import pytest
import zenoh
from fault_matrix import Row

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "telemetry"))
from zenoh_live import DaemonThread, client_session, free_port  # noqa: E402  (the live-bus helpers, shared with tests/telemetry)

from driftd.bus import cmdclient  # noqa: E402

PERIOD_NS = 10_000_000


def router_session(endpoint: str) -> zenoh.Session:
    """A plain zenoh router in this process, listening on one loopback endpoint."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    conf.insert_json5("connect/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def car(car_id: str, router: str) -> DaemonThread:
    return DaemonThread({"car": {"id": car_id}, "telemetry": {"listen": [], "connect": [router]}})


def first_estop_tick(d: DaemonThread) -> object:
    return next(s for s in d.steps if s.mode == "estop")


def idle_connections(endpoint: str, n: int) -> list[socket.socket]:
    """``n`` TCP connections to a zenoh listener that never send a byte (each holds a pending-handshake slot)."""
    host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)
    return [socket.create_connection((host, int(port)), timeout=5) for _ in range(n)]


def timed_estop(endpoint: str, timeout_s: float = 1.0) -> tuple[int, float]:
    """``driftd cmd estop`` against ``endpoint``: its exit code and the real time it took (session open included)."""
    t0 = time.monotonic()
    rc = cmdclient.main(["estop", "--connect", endpoint, "--timeout", str(timeout_s)])
    return rc, time.monotonic() - t0


def test_estop_to_a_wildcard_car_is_answered_by_every_car(fault_row, capsys):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = router_session(endpoint)
    cars = {c: car(c, endpoint) for c in ("w1", "w2")}
    try:
        for d in cars.values():
            d.start()
        rc = cmdclient.main(["estop", "--connect", endpoint, "--car", "*", "--timeout", "5"])
        out = capsys.readouterr()
        replies = [json.loads(line) for line in out.out.splitlines() if line.startswith("{")]  # logs share stdout
        for d in cars.values():  # the next ticks, on the daemons' own events
            d.ticking.clear()
            assert d.ticking.wait(10)
    finally:
        stopped = [d.stop() for d in cars.values()]
        router.close()
    assert rc == 0, (out.out, out.err)
    assert sorted(r["car"] for r in replies) == ["w1", "w2"]
    assert all(r["ok"] is True and r["verb"] == "estop" and r["mode"] == "estop" for r in replies)
    assert all(s is not None for s in stopped)
    latencies_ns = []
    for r in replies:
        tick = first_estop_tick(cars[r["car"]])
        assert tick.command.brake
        latencies_ns.append(tick.t_ns - r["t_ns"])
    assert all(0 <= lat <= PERIOD_NS for lat in latencies_ns), latencies_ns
    fault_row(Row("bus", "`driftd cmd estop --car '*'` through a router to two cars (the reply used to go to "
                         "driftd/<car>/cmd/unknown, which zenoh drops: 'no reply', exit 2)",
                  "each car replies on driftd/<its id>/cmd/estop (intersects the wildcard query); the client "
                  "collects every reply (target ALL, no consolidation), prints one line per car, exit 0",
                  f"{max(latencies_ns) / 1e6:.1f} ms from the command to the first braking tick", True, True))


@pytest.mark.parametrize("verb, key", [("estop", "driftd/a/cmd/estop"), ("arm", "driftd/a/cmd/arm"),
                                       ("*", "driftd/a/cmd/unknown"), ("$*", "driftd/a/cmd/unknown"),
                                       ("**", "driftd/a/cmd/unknown"), ("", "driftd/a/cmd/unknown"),
                                       ("a/b", "driftd/a/cmd/unknown")])
def test_the_reply_key_is_this_car_and_the_plain_verb(verb, key):
    from driftd.bus.commands import CommandServer
    from driftd.config import CommandParams

    server = CommandServer(CommandParams(allow_unauthenticated=True), "a", lambda: 0, lambda *a: None,
                           lambda: "disarmed")
    assert server.reply_key(verb) == key


def test_a_signed_command_to_a_wildcard_car_is_refused_by_the_client(tmp_path, capsys):
    key = tmp_path / "k"
    key.write_text("0123456789abcdef0123456789abcdef")
    key.chmod(0o600)
    assert cmdclient.main(["arm", "--car", "*", "--key", str(key), "--connect", "tcp/127.0.0.1:1"]) == 2
    assert "wildcard" in capsys.readouterr().err


def test_idle_tcp_connections_do_not_lock_the_operator_out(fault_row, capsys):
    bus, operator = (f"tcp/127.0.0.1:{free_port()}" for _ in range(2))
    d = DaemonThread({"telemetry": {"listen": [bus]}, "commands": {"listen": [operator]}}).start()
    accept_pending = d.cfg.telemetry.accept_pending
    socks: list[socket.socket] = []
    try:
        socks += idle_connections(bus, 200)
        rc_bus, took_bus_s = timed_estop(bus)  # 200 < accept_pending: the car's own port still takes a session
        socks += idle_connections(bus, accept_pending + 100 - len(socks))
        rc_op, took_op_s = timed_estop(operator)  # past accept_pending on the bus port: the operator's session
        rc_bus_full, _ = timed_estop(bus, 0.5)  # informational: zenoh closes the connection at once
        d.ticking.clear()
        assert d.ticking.wait(10)
    finally:
        for sock in socks:
            with contextlib.suppress(OSError):
                sock.close()
        d.stop()
    assert d.error is None, d.error
    assert rc_bus == 0 and took_bus_s <= 1.0, (rc_bus, took_bus_s, capsys.readouterr().err)
    assert rc_op == 0 and took_op_s <= 1.0, (rc_op, took_op_s, capsys.readouterr().err)
    assert d.steps[-1].mode == "estop" and d.steps[-1].command.brake
    fault_row(Row("bus", "200 idle TCP connections (connect, send nothing) to the car's zenoh port, then "
                         f"{accept_pending + 100} (zenoh's defaults, 100 pending for 10 s, locked every new session "
                         "out from ~100)",
                  f"telemetry.accept_pending {accept_pending}, accept_timeout 2 s: `driftd cmd estop` on the car's "
                  f"port still gets in with 200 idle; past accept_pending it is closed at once (exit {rc_bus_full}) "
                  "but commands.listen, a second zenoh session with its own pending count, still takes the e-stop",
                  f"e-stop answered {took_bus_s:.2f} s (200 idle, car's port) and {took_op_s:.2f} s "
                  f"({accept_pending + 100} idle, operator port), session open included (real)", True, True))


def test_every_long_lived_session_sets_zenohs_accept_limits():
    from driftd.bus.router import router_config
    from driftd.bus.telemetry import zenoh_config
    from driftd.config import load

    params = load(None, {"telemetry": {"accept_pending": 300, "accept_timeout_s": 1.5, "max_sessions": 40}}).telemetry
    car = json.loads(zenoh_config(params).get_json("transport/unicast"))
    assert (car["accept_pending"], car["accept_timeout"], car["max_sessions"]) == (300, 1500, 40)
    router = json.loads(router_config(["tcp/127.0.0.1:7448"], []).get_json("transport/unicast"))
    assert router["accept_pending"] > 200 and router["accept_timeout"] <= 2000 and router["max_sessions"] < 1000


def test_limits_that_could_exhaust_the_file_descriptors_are_refused():
    from driftd.bus.telemetry import fd_budget_problem
    from driftd.config import load

    params = load(None, {"telemetry": {"accept_pending": 900, "max_sessions": 64}}).telemetry
    assert fd_budget_problem(params, 1, 4096) == ""
    problem = fd_budget_problem(params, 1, 1024)
    assert "1092 file descriptors" in problem and "LimitNOFILE" in problem
    assert fd_budget_problem(load(None, {}).telemetry, 2, 1024) == ""  # the defaults fit twice in 1024


def fold_until(feed: object, fleet: object, done: object, timeout_s: float = 30.0) -> bool:
    end = time.monotonic() + timeout_s  # a time-out only: the wait itself is on the feed's event
    while not done():
        if not feed.arrived.wait(max(end - time.monotonic(), 0)):
            return False
        feed.arrived.clear()
        feed.drain(fleet)
    return True


N_SPOOFED = 3000
EVIL_MODE, EVIL_REASON = "\x1b[2J\x1b[H", "\x1b]0;owned\x07\u202eesrever"


def test_watch_shows_spoofed_telemetry_as_text_in_a_bounded_table(fault_row):
    import msgpack

    from driftd.bus.watch import MAX_CARS, Feed, Fleet, render

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = router_session(endpoint)
    d = car("real", endpoint).start()
    watcher = client_session(endpoint)
    spoofer = client_session(endpoint)
    try:
        fleet = Fleet()
        feed = Feed(watcher)
        assert fold_until(feed, fleet, lambda: "real" in fleet.cars and fleet.cars["real"].state_count > 0)
        evil = {"schema": 1, "t_ns": 1, "mode": EVIL_MODE, "reason": EVIL_REASON, "x_m": 0.0, "y_m": 0.0,
                "speed_m_s": -1.8e28, "beta_rad": 1e300, "beta_ref_rad": 0.0, "e_beta_rad": 0.0, "radius_m": 0.0,
                "r_ref_m": 0.0, "centre_x_m": 0.0, "centre_y_m": 0.0}
        ids = [f"\x1b[31mcar{k}" if k % 2 else f"c{k}\r" for k in range(N_SPOOFED)]
        for car_id in ids:
            spoofer.put(f"driftd/{car_id}/state", msgpack.packb({**evil, "topic": "state"}))
        for t_s, count in ((1, 0), (2, -(2**63))):  # a counter that jumps back: -9.2e18 Hz
            spoofer.put("driftd/c0\r/diag", msgpack.packb({"schema": 1, "topic": "diag", "t_ns": t_s * 10**9,
                                                            "queue": {"accepted": {"zed": count}}}))
        seen0 = fleet.cars["real"].state_count
        assert fold_until(feed, fleet, lambda: fleet.messages >= N_SPOOFED and "real" in fleet.cars
                          and fleet.cars["real"].state_count > seen0 + 50)
        frame = render(fleet, max(r.recv_ns for r in fleet.rows()), endpoint)
    finally:
        spoofer.close()
        watcher.close()
        d.stop()
        router.close()
    controls = [ch for ch in frame if not ch.isprintable() and ch != "\n"]
    assert controls == []
    assert len(fleet.cars) <= MAX_CARS and "real" in fleet.cars and fleet.evicted >= N_SPOOFED - MAX_CARS
    real_row = next(line for line in frame.splitlines() if line.startswith("real "))
    assert "?" not in real_row.split("  ")[0]
    assert "e+" not in frame and "-18000" not in frame
    assert "\\x1b[2J" in frame  # the spoofed mode is shown, escaped
    fault_row(Row("bus", f"{N_SPOOFED} spoofed car ids on driftd/*/state (ESC and CR in the ids, a screen-clearing "
                         "mode, an OSC/bidi reason, speed -1.8e28, beta 1e300) and a diag counter that jumps back "
                         "2^63, next to a real car (`driftd watch` used to print them raw and keep every row)",
                  f"every non-printable character shown as an escape, values outside their range as '?'; the table "
                  f"holds at most {MAX_CARS} cars (the least recently heard evicted: {fleet.evicted} were), the "
                  "real car (100 Hz) stays in it", "- (on each redraw)", True, True))
