"""zenoh's errors as one line naming the fix (no Rust source paths), and ``driftd watch`` waiting for a car or
router instead of failing: the messages of the installed zenoh, provoked on loopback."""

from __future__ import annotations

import socket
import threading

import pytest
from zenoh_live import free_port

from driftd.bus import watch
from driftd.bus.router import router_config
from driftd.bus.zenoh_errors import explain, strip, unreachable
from driftd.cli import main

# eclipse-zenoh 1.10.2's messages, verbatim
IN_USE = ("Can not create a new TCP listener bound to tcp/127.0.0.1:17471: [127.0.0.1:17471: Address already in use "
          "(os error 98) at /root/.cargo/git/checkouts/zenoh-9c599d5ef3e0480e/cc83980/io/zenoh-link-commons/src/"
          "tcp.rs:61.] at /root/.cargo/git/checkouts/zenoh-9c599d5ef3e0480e/cc83980/io/zenoh-links/zenoh-link-tcp/"
          "src/unicast.rs:338.")
NOT_HERE = IN_USE.replace("127.0.0.1", "10.99.99.99").replace("Address already in use (os error 98)",
                                                               "Cannot assign requested address (os error 99)")
NO_ANSWER = ("Unable to connect to any of [Single(tcp/127.0.0.1:17473), Single(tcp/127.0.0.1:17474)]!  at "
             "/root/.cargo/git/checkouts/zenoh-9c599d5ef3e0480e/cc83980/zenoh/src/net/runtime/orchestrator.rs:447.")
BAD_ENDPOINT = ('Json5Err(Message { msg: "Endpoints must be of the form <protocol>/<address>[?<metadata>][#<config>]: '
                'foo at /root/.cargo/git/checkouts/zenoh-9c599d5ef3e0480e/cc83980/commons/zenoh-protocol/src/core/'
                'endpoint.rs:615.", location: Some(Location { line: 1, column: 2 }) }) at /root/.cargo/git/checkouts/'
                'zenoh-9c599d5ef3e0480e/cc83980/zenoh/src/api/config.rs:86.')


def test_each_known_failure_names_its_setting():
    assert explain(IN_USE, "[telemetry] listen") == (
        "tcp/127.0.0.1:17471 is already in use (another driftd or router on this machine?): stop it, or choose "
        "another port in [telemetry] listen")
    assert explain(NOT_HERE, "--listen").startswith("tcp/10.99.99.99:17471 is not an address of this machine: fix "
                                                    "--listen")
    assert explain(NO_ANSWER, connect_key="--connect") == (
        "nothing answers on tcp/127.0.0.1:17473, tcp/127.0.0.1:17474: is driftd running on tcp/127.0.0.1:17473? "
        "(start it, or point --connect at a running car or router)")
    assert explain(BAD_ENDPOINT, "--listen", "--listen").startswith("'foo' is not an endpoint: expected PROTOCOL/"
                                                                    "ADDRESS:PORT, e.g. tcp/127.0.0.1:7447 (check "
                                                                    "--listen)")
    assert unreachable(NO_ANSWER) and not unreachable(IN_USE)
    assert explain("Something new at /x/y/src/z.rs:12.") == "zenoh: Something new"
    assert ".rs:" not in strip(IN_USE) and strip(IN_USE).endswith("(os error 98)]")


@pytest.fixture
def taken_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        yield s.getsockname()[1]


def test_daemon_with_its_port_in_use_says_telemetry_listen_in_one_line(taken_port, tmp_path, capsys):
    cfg = tmp_path / "car.toml"
    cfg.write_text(f'extends = "builtin:sim"\n[telemetry]\nlisten = ["tcp/127.0.0.1:{taken_port}"]\n')
    assert main(["run", "--virtual-time", "--duration", "1", "--config", str(cfg)]) == 1
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("driftd:")]
    assert err == [f"driftd: start-up failed: tcp/127.0.0.1:{taken_port} is already in use (another driftd or router "
                   "on this machine?): stop it, or choose another port in [telemetry] listen"]


def test_router_with_its_port_in_use_says_listen(taken_port, capsys):
    assert main(["router", "--listen", f"tcp/127.0.0.1:{taken_port}"]) == 1
    err = capsys.readouterr().err
    assert "is already in use" in err and "--listen" in err and ".rs:" not in err


def test_cmd_with_no_daemon_asks_whether_driftd_runs_there(capsys):
    ep = f"tcp/127.0.0.1:{free_port()}"
    assert main(["cmd", "estop", "--connect", ep]) == 2
    assert capsys.readouterr().err == (f"driftd cmd: nothing answers on {ep}: is driftd running on {ep}? (start it, "
                                       "or point --connect at a running car or router)\n")


def test_watch_waits_until_a_router_appears():
    import zenoh

    ep = f"tcp/127.0.0.1:{free_port()}"
    stop = threading.Event()
    waits: list[str] = []
    router: list = []

    def on_wait(why: str) -> None:  # the first failed attempt starts the router the next one finds
        waits.append(why)
        if not router:
            router.append(zenoh.open(router_config([ep], [])))

    session = watch.open_session([ep], stop, on_wait)
    try:
        assert session is not None and len(waits) == 1 and f"is driftd running on {ep}?" in waits[0]
    finally:
        session.close()
        router[0].close()


def test_watch_stops_waiting_when_told_and_once_exits_2(capsys):
    ep = f"tcp/127.0.0.1:{free_port()}"
    stop = threading.Event()
    waits: list[str] = []

    def on_wait(why: str) -> None:
        waits.append(why)
        if len(waits) == 3:
            stop.set()

    assert watch.open_session([ep], stop, on_wait) is None and len(waits) == 3
    assert main(["watch", "--connect", ep, "--once", "0"]) == 2
    assert capsys.readouterr().out.splitlines()[-1].startswith(f"(waiting: nothing answers on {ep}: is driftd")


def test_watch_with_a_malformed_endpoint_fails_at_once(capsys):
    assert main(["watch", "--connect", "foo", "--once", "5"]) == 2
    assert capsys.readouterr().err.startswith("driftd watch: 'foo' is not an endpoint")


def test_cmd_through_a_router_without_that_car_says_how_to_list_the_cars(capsys):
    import zenoh

    ep = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(router_config([ep], []))
    try:
        assert main(["cmd", "estop", "--connect", ep, "--car", "nosuch", "--timeout", "0.2"]) == 2
    finally:
        router.close()
    err = capsys.readouterr().err
    assert err.startswith("driftd cmd: no reply from car 'nosuch'") and f"driftd watch --connect {ep}" in err
