"""The shipped deployment (docs/deploy.md, 8): the router unit's settings and config/car.toml's [telemetry] agree on
one endpoint, bind no port twice, and a car on them (simulated devices swapped in, a free loopback port for the
shipped one) is seen on the bus through the router."""

from __future__ import annotations

import queue
import signal
import sys
from pathlib import Path

import msgpack
from test_fleet_router import spawn, wait_for_line
from zenoh_live import DaemonThread, client_session, free_port

from driftd.bus.router import DEFAULT_LISTEN
from driftd.config import from_table

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[2]
ROLES = ("pose", "rgbd", "imu", "actuator")


def router_unit_argv() -> list[str]:
    """``driftd router ...`` as driftd-router.service starts it with install.sh's router.env (its defaults)."""
    env: dict[str, str] = {}
    exec_start = ""
    for line in (ROOT / "systemd" / "driftd-router.service").read_text(encoding="utf-8").splitlines():
        if line.startswith("Environment="):
            key, _, value = line.removeprefix("Environment=").partition("=")
            env[key] = value
        elif line.startswith("ExecStart="):
            exec_start = line.removeprefix("ExecStart=")
    words = exec_start.split()[1:]
    assert words[0] == "router", exec_start
    argv: list[str] = []
    for word in words:  # systemd: ${X} is one word, $X splits on white space (and an empty one vanishes)
        if word.startswith("${"):
            argv.append(env[word[2:-1]])
        elif word.startswith("$"):
            argv.extend(env[word[1:]].split())
        else:
            argv.append(word)
    return argv


def car_table() -> dict:
    return tomllib.loads((ROOT / "config" / "car.toml").read_text(encoding="utf-8"))


def test_router_unit_and_car_config_meet_on_one_endpoint():
    argv = router_unit_argv()
    listen = argv[argv.index("--listen") + 1]
    telemetry = car_table()["telemetry"]
    assert listen == DEFAULT_LISTEN  # `driftd router`'s default, docs/telemetry.md's and the unit's: one port
    assert telemetry["connect"] == [listen]
    assert telemetry["listen"] == []  # nothing the daemon binds can clash with the router ("Address already in use")


def test_car_config_behind_the_shipped_router_is_seen_on_the_bus(tmp_path):
    port = free_port()
    argv = [w.replace(":7448", f":{port}") for w in router_unit_argv()]
    endpoint = argv[argv.index("--listen") + 1]
    table = car_table()
    table["telemetry"]["connect"] = [ep.replace(":7448", f":{port}") for ep in table["telemetry"]["connect"]]
    table["devices"] = {role: {"driver": "mock"} for role in ROLES}
    key = tmp_path / "cmd.key"
    key.write_text("ab" * 32 + "\n")
    key.chmod(0o600)
    table["commands"]["key_file"] = str(key)
    cfg = from_table(table, "car.toml (simulated devices)")
    router = spawn(argv)
    daemon = None
    session = None
    try:
        wait_for_line(router, "router_started")
        daemon = DaemonThread({}, cfg=cfg).start()
        session = client_session(endpoint)
        got: queue.Queue = queue.Queue()
        sub = session.declare_subscriber(f"driftd/{cfg.car.id}/state", lambda s: got.put(s.payload.to_bytes()))
        msg = msgpack.unpackb(got.get(timeout=20.0), raw=False)
        sub.undeclare()
        assert msg["topic"] == "state" and msg["mode"] == "disarmed"  # car.toml never drives on its own
    finally:
        if session is not None:
            session.close()
        if daemon is not None:
            assert daemon.stop() is not None and daemon.error is None, daemon.error
        router.send_signal(signal.SIGTERM)
        assert router.wait(30) == 0
