"""sd_notify over real datagram sockets (path and abstract), and the watchdog gate on pure numbers."""

from __future__ import annotations

import itertools
import os
import socket
import uuid

import pytest

from driftd.sdnotify import Notifier, WatchdogGate

MS = 1_000_000


def _receiver_path(tmp_path):
    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    return sock, path


def _receiver_abstract():
    name = f"driftd-test-{uuid.uuid4().hex}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    return sock, "@" + name


def _recv(sock) -> str:
    sock.settimeout(2.0)  # a bound on a datagram already queued: the sends are synchronous
    return sock.recv(4096).decode()


@pytest.mark.parametrize("kind", ["path", "abstract"])
def test_messages_arrive_as_sent(tmp_path, kind):
    sock, env_value = _receiver_path(tmp_path) if kind == "path" else _receiver_abstract()
    with sock:
        n = Notifier.from_env({"NOTIFY_SOCKET": env_value, "WATCHDOG_USEC": "2000000"})
        assert n.enabled
        assert n.ready()
        assert _recv(sock) == "READY=1"
        assert n.status("drift: circle 3 of 11")
        assert _recv(sock) == "STATUS=drift: circle 3 of 11"
        assert n.watchdog()
        assert _recv(sock) == "WATCHDOG=1"
        assert n.stopping()
        assert _recv(sock) == "STOPPING=1"
        assert n.ready(status="armed")
        assert _recv(sock) == "READY=1\nSTATUS=armed"
        assert n.extend_timeout(1.5)
        assert _recv(sock) == "EXTEND_TIMEOUT_USEC=1500000"
        assert n.sent == 6 and n.send_failures == 0
        n.close()


def test_status_is_one_line(tmp_path):
    sock, env_value = _receiver_path(tmp_path)
    with sock:
        n = Notifier.from_env({"NOTIFY_SOCKET": env_value})
        n.status("fault:\nstale estimate\r\n")
        assert _recv(sock) == "STATUS=fault: stale estimate"


def test_noop_without_socket():
    n = Notifier.from_env({})
    assert not n.enabled
    assert n.watchdog_interval_ns is None
    assert not n.ready() and not n.status("x") and not n.watchdog() and not n.stopping()
    assert n.sent == 0 and n.send_failures == 0


def test_watchdog_interval_is_half_of_usec_and_only_for_our_pid():
    base = {"NOTIFY_SOCKET": "@x", "WATCHDOG_USEC": "2000000"}
    assert Notifier.from_env(base).watchdog_interval_ns == 1_000_000_000
    assert Notifier.from_env({**base, "WATCHDOG_PID": str(os.getpid())}).watchdog_interval_ns == 1_000_000_000
    other = Notifier.from_env({**base, "WATCHDOG_PID": str(os.getpid() + 1)})
    assert other.watchdog_interval_ns is None
    assert not other.watchdog()  # not ours: no ping is sent
    assert Notifier.from_env({"NOTIFY_SOCKET": "@x"}).watchdog_interval_ns is None
    assert Notifier.from_env({"WATCHDOG_USEC": "2000000"}).watchdog_interval_ns is None  # no socket


@pytest.mark.parametrize(
    "env",
    [
        {"NOTIFY_SOCKET": "relative/path"},
        {"NOTIFY_SOCKET": "vsock:2:1234"},
        {"NOTIFY_SOCKET": "@"},
    ],
)
def test_unusable_socket_value_disables(env):
    assert not Notifier.from_env(env).enabled


@pytest.mark.parametrize("usec", ["abc", "-5", "0", "1.5"])
def test_malformed_watchdog_usec_means_no_watchdog(usec):
    assert Notifier.from_env({"NOTIFY_SOCKET": "@x", "WATCHDOG_USEC": usec}).watchdog_interval_ns is None


def test_send_failure_is_counted_not_raised(tmp_path):
    n = Notifier.from_env({"NOTIFY_SOCKET": str(tmp_path / "nobody-listens.sock"), "WATCHDOG_USEC": "1000000"})
    assert not n.ready()
    assert not n.watchdog()
    assert n.send_failures == 2 and n.sent == 0
    # the socket appears (systemd came back): sends succeed again
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(tmp_path / "nobody-listens.sock"))
    with sock:
        assert n.watchdog()
        assert _recv(sock) == "WATCHDOG=1"
    assert n.sent == 1 and n.send_failures == 2


def test_full_socket_buffer_does_not_block(tmp_path):
    sock, env_value = _receiver_path(tmp_path)
    with sock:
        n = Notifier.from_env({"NOTIFY_SOCKET": env_value})
        results = [n.status("x" * 1000) for _ in range(5000)]  # nobody reads: the queue fills
        assert results[0] is True
        assert n.send_failures > 0  # non-blocking: failures counted instead of hanging
        assert n.sent + n.send_failures == 5000


def test_extend_timeout_rejects_nonpositive():
    with pytest.raises(ValueError, match="timeout_s"):
        Notifier(None).extend_timeout(0)


# ---------------------------------------------------------------- WatchdogGate (virtual time: plain integers)

PERIOD = 10 * MS  # 100 Hz control loop
INTERVAL = 500 * MS  # WatchdogSec=1s -> ping every 0.5 s


def _run(gate, t0, t1, *, good=lambda t: True, misses=lambda t: 0, state=None):
    """Call gate.update every control tick in [t0, t1); return ping times. ``good(t)``: the tick at t was on time."""
    state = state if state is not None else {"last_good": None}
    pings = []
    for t in range(t0, t1, PERIOD):
        if good(t):
            state["last_good"] = t
        if gate.update(t, state["last_good"], misses(t)):
            pings.append(t)
    return pings, state


def test_gate_pings_at_interval_while_healthy():
    gate = WatchdogGate(INTERVAL, max_stall_ns=50 * MS)
    pings, _ = _run(gate, 0, 3_000 * MS)
    assert pings == [0, 500 * MS, 1_000 * MS, 1_500 * MS, 2_000 * MS, 2_500 * MS]
    assert gate.pings == 6 and gate.withheld == 0


def test_gate_stops_while_missing_deadlines_and_resumes():
    gate = WatchdogGate(INTERVAL, max_stall_ns=50 * MS)
    bad = range(600 * MS, 1_800 * MS)  # 1.2 s of consecutive misses: longer than WatchdogSec=1s
    pings, _ = _run(
        gate, 0, 3_000 * MS, misses=lambda t: (t - 590 * MS) // PERIOD if t in bad else 0, good=lambda t: t not in bad
    )
    assert pings == [0, 500 * MS, 1_800 * MS, 2_300 * MS, 2_800 * MS]
    assert max(b - a for a, b in itertools.pairwise(pings)) > 2 * INTERVAL  # systemd would have restarted us
    assert gate.withheld > 0


def test_gate_stops_when_loop_stalls_seen_from_a_supervisor_task():
    """Gate driven by another task: the control loop stops ticking at 1.0 s; misses are not even counted."""
    gate = WatchdogGate(INTERVAL, max_stall_ns=50 * MS)
    pings, _ = _run(gate, 0, 3_000 * MS, good=lambda t: t < 1_000 * MS)
    assert pings == [0, 500 * MS, 1_000 * MS]  # nothing after the stall
    # due again from 1.5 s on, and withheld at every update from then (the last on-time tick is 0.99 s)
    assert gate.withheld == len(range(1_500 * MS, 3_000 * MS, PERIOD))


def test_gate_tolerates_single_miss_within_budget():
    gate = WatchdogGate(INTERVAL, max_stall_ns=50 * MS, max_misses_in_a_row=2)
    # one missed tick exactly when the ping is due: within budget, ping goes out
    assert gate.update(0, 0, 0)
    assert gate.update(500 * MS, 490 * MS, 1)
    assert not gate.update(1_000 * MS, 970 * MS, 3)  # three in a row: withheld
    assert gate.update(1_010 * MS, 1_010 * MS, 0)  # healthy again: ping at once


def test_gate_needs_a_first_good_tick():
    gate = WatchdogGate(INTERVAL, max_stall_ns=50 * MS)
    assert not gate.update(0, None, 0)
    assert gate.update(10 * MS, 10 * MS, 0)


def test_gate_disabled_without_interval():
    gate = WatchdogGate(None, max_stall_ns=50 * MS)
    assert not gate.enabled
    assert not gate.update(0, 0, 0)


@pytest.mark.parametrize(
    ("args", "match"),
    [((0, 1), "interval_ns"), ((-1, 1), "interval_ns"), ((1, 0), "max_stall_ns"), ((1, 1, -1), "max_misses")],
)
def test_gate_rejects_bad_parameters(args, match):
    with pytest.raises(ValueError, match=match):
        WatchdogGate(*args)
