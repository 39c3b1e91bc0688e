"""Fault rows, group "bus": the operator must always hear back from the car's e-stop.

Daemons on virtual time in threads (tests/telemetry/zenoh_live.py's DaemonThread), telemetry on free loopback ports
(tcp/127.0.0.1, multicast scouting off), reached through ``driftd cmd``'s own ``main`` or plain zenoh sessions.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import zenoh
from fault_matrix import Row

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "telemetry"))
from zenoh_live import DaemonThread, free_port  # noqa: E402  (the live-bus helpers, shared with tests/telemetry)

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
