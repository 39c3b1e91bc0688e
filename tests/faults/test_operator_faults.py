"""Fault rows, group "bus": the operator must always hear back from the car's e-stop.

Daemons on virtual time in threads (tests/telemetry/zenoh_live.py's DaemonThread), telemetry on free loopback ports
(tcp/127.0.0.1, multicast scouting off), reached through ``driftd cmd``'s own ``main`` or plain zenoh sessions.
"""

from __future__ import annotations

import contextlib
import json
import re
import socket
import sys
import time
from pathlib import Path

import pytest
import zenoh
from fault_matrix import Row

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "telemetry"))  # the live-bus helpers of tests/telemetry
from zenoh_live import DaemonThread, client_session, fold_until, free_port

from driftd.bus import cmdclient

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
    assert all(0 <= lat <= PERIOD_NS + 1_000 for lat in latencies_ns), latencies_ns  # asyncio's float timers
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
    # Rows ever made = evicted + kept (the bus may drop some spoofed puts: DROP congestion control).
    assert len(fleet.cars) == MAX_CARS and "real" in fleet.cars and fleet.evicted >= MAX_CARS
    real_row = next(line for line in frame.splitlines() if line.startswith("real "))
    assert "?" not in real_row.split("  ")[0]
    assert "e+" not in frame and "-18000" not in frame
    assert "\\x1b[2J" in frame  # the spoofed mode is shown, escaped
    fault_row(Row("bus", f"{N_SPOOFED} spoofed car ids on driftd/*/state (ESC and CR in the ids, a screen-clearing "
                         "mode, an OSC/bidi reason, speed -1.8e28, beta 1e300) and a diag counter that jumps back "
                         "2^63, next to a real car (`driftd watch` used to print them raw and keep every row)",
                  f"every non-printable character shown as an escape, values outside their range as '?'; the table "
                  f"holds at most {MAX_CARS} cars (the least recently heard evicted: {fleet.evicted} of the "
                  f"{fleet.evicted + len(fleet.cars) - 1} spoofed ids that arrived were), the "
                  "real car (100 Hz) stays in it", "- (on each redraw)", True, True))


# ------------------------------------------------------------------------------------------------ security posture

EXPOSED = [
    ("lan_listen", '[telemetry]\nlisten = ["tcp/192.0.2.10:7447"]\n', "telemetry.listen[0]"),
    ("all_interfaces", '[telemetry]\nlisten = ["tcp/0.0.0.0:7447"]\n', "telemetry.listen[0]"),
    ("lan_router", '[telemetry]\nlisten = []\nconnect = ["tcp/192.0.2.1:7448"]\n', "telemetry.connect[0]"),
    ("operator_lan", '[commands]\nlisten = ["tcp/[2001:db8::1]:7450"]\n', "commands.listen[0]"),
    ("multicast", "[telemetry]\nmulticast_scouting = true\n", "telemetry.multicast_scouting"),
]


@pytest.fixture
def no_daemon(monkeypatch):
    """Fails the test if ``driftd run`` gets as far as building the daemon."""
    from driftd import runtime

    def refuse(*args: object, **kwargs: object) -> None:
        raise AssertionError("driftd run built the daemon from a refused config")

    monkeypatch.setattr(runtime, "Daemon", refuse)


@pytest.mark.parametrize("case", EXPOSED, ids=[c[0] for c in EXPOSED])
def test_unauthenticated_commands_beyond_loopback_are_refused(tmp_path, capsys, no_daemon, fault_row, case):
    from driftd.cli import main

    name, body, key = case
    path = tmp_path / "exposed.toml"
    path.write_text('extends = "builtin:sim"\n' + body)  # allow_unauthenticated = true, inherited
    assert main(["check-config", str(path)]) == 2
    err = capsys.readouterr().err
    assert key in err and "allow_unauthenticated" in err and "builtin:sim" in err, err
    assert main(["run", "--config", str(path), "--virtual-time", "--duration", "1"]) == 2
    assert key in capsys.readouterr().err
    # The same endpoints with authenticated commands are a valid car; without telemetry nothing is exposed.
    key_file = tmp_path / "cmd.key"
    key_file.write_text("0123456789abcdef0123456789abcdef")
    key_file.chmod(0o600)
    auth = tmp_path / "auth.toml"
    auth.write_text(f'extends = "exposed.toml"\n[commands]\nallow_unauthenticated = false\nkey_file = "{key_file}"\n')
    assert main(["check-config", str(auth)]) == 0, capsys.readouterr().err
    if name == "lan_listen":
        fault_row(Row("config", "a config listening beyond loopback (LAN address, 0.0.0.0, a LAN router, an "
                                "operator listener, multicast scouting) while commands.allow_unauthenticated = true "
                                "inherited from builtin:sim (accepted without a word before)",
                      "check-config and run exit 2 naming the endpoint and the fix (authenticated commands or "
                      "127.0.0.1); the same file with a key file is valid", "0 ticks (refused at load)", True, True))


@pytest.mark.parametrize("endpoint, local", [
    ("tcp/127.0.0.1:7447", True), ("tcp/127.1.2.3:1", True), ("tcp/[::1]:7447", True), ("tcp/localhost:7447", True),
    ("udp/127.0.0.1:7447#iface=lo", True), ("unixsock-stream//tmp/z.sock", True), ("tcp/0.0.0.0:7447", False),
    ("tcp/[::]:7447", False), ("tcp/192.168.1.4:7447", False), ("tcp/car.local:7447", False), ("tcp", False)])
def test_what_counts_as_loopback(endpoint, local):
    from driftd.bus.exposure import is_local

    assert is_local(endpoint) is local


KEY = b"operator-faults-key-of-32-bytes!"


def test_a_signed_command_captured_before_a_restart_or_a_day_old_is_refused_stale(tmp_path, fault_row):

    from driftd.bus.commands import encode_request
    from hal.clock import wall_ns

    key_file = tmp_path / "cmd.key"
    key_file.write_bytes(KEY)
    key_file.chmod(0o600)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    over = {"run": {"auto_start": False}, "telemetry": {"listen": [endpoint]},
            "commands": {"allow_unauthenticated": False, "key_file": str(key_file)}}
    day_ns = 86_400 * 10**9
    captured = encode_request("sim", "arm", nonce=cmdclient.next_nonce(), key=KEY)  # signed now, before the boots
    day_old = encode_request("sim", "arm", nonce=cmdclient.next_nonce(), key=KEY, t_ns=wall_ns() - day_ns)
    replies = {}
    for boot in (1, 2):
        d = DaemonThread(over).start()
        session = client_session(endpoint)
        try:
            if boot == 1:  # the command as sent before the restart; the car obeys it once
                fresh = encode_request("sim", "disarm", nonce=cmdclient.next_nonce(), key=KEY)
                replies["fresh"] = query(session, "driftd/sim/cmd/disarm", fresh)
            else:
                replies["captured"] = query(session, "driftd/sim/cmd/arm", captured)
                replies["day_old"] = query(session, "driftd/sim/cmd/arm", day_old)
                replies["after"] = query(session, "driftd/sim/cmd/disarm",
                                         encode_request("sim", "disarm", nonce=cmdclient.next_nonce(), key=KEY))
                replies["counters"] = d.daemon.commands.counters()
        finally:
            session.close()
            d.stop()
        assert d.error is None, d.error
    assert isinstance(replies["fresh"]["t_ns"], int)  # reached the controller
    assert replies["captured"]["ok"] is False and replies["captured"]["reason"].startswith("stale: signed")
    assert "before this daemon started" in replies["captured"]["reason"]
    # signed a day before the test began: a day and the two boots' seconds old (under load: 86401.4 s)
    age = re.match(r"stale: signed ([0-9.]+)", replies["day_old"]["reason"])
    assert age is not None and 86_400 <= float(age.group(1)) < 86_400 + 120 and replies["day_old"]["t_ns"] is None
    assert isinstance(replies["after"]["t_ns"], int)  # a fresh one still works
    assert replies["counters"]["refused"]["stale"] == 2
    fault_row(Row("bus", "signed commands replayed after a daemon restart: one captured (signed) before the restart, "
                         "one signed a day earlier (the nonce memory starts from 0 at boot: both used to be obeyed)",
                  "both refused 'stale' (t_ns is the sender's wall clock, covered by the MAC: signed before this "
                  "daemon started / outside commands.max_age_s 30 s); a fresh signed command is executed",
                  "- (refused by the gate; 0 ticks affected)", True, True))


def query(session: object, key: str, payload: bytes) -> dict:
    import msgpack

    replies = [r for r in session.get(key, payload=payload, timeout=5) if r.ok is not None]
    assert len(replies) == 1, f"{len(replies)} replies to {key}"
    return msgpack.unpackb(replies[0].ok.payload.to_bytes(), raw=False)
