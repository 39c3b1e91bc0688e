"""The daemon under a fake systemd: READY after the first estimate, watchdog pings, STOPPING on SIGTERM."""

from __future__ import annotations

import os
import select
import signal
import socket
import subprocess
import sys

import pytest


def _recv_until(sock: socket.socket, want: str, limit_s: float, log: list[str]) -> bool:
    """Collect datagrams until one holds ``want`` (an event-driven wait with an upper bound, not a sleep)."""
    while True:
        ready, _, _ = select.select([sock], [], [], limit_s)
        if not ready:
            return False
        msg = sock.recv(4096).decode()
        log.append(msg)
        if any(line == want or (want.endswith("=") and line.startswith(want)) for line in msg.splitlines()):
            return True


@pytest.mark.parametrize("abstract", [False, True])
def test_ready_watchdog_and_stopping(tmp_path, abstract):
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    if abstract:
        name = f"driftd-test-{os.getpid()}-{id(sock)}"
        sock.bind("\0" + name)
        addr = "@" + name
    else:
        addr = str(tmp_path / "notify.sock")
        sock.bind(addr)
    env = {**os.environ, "NOTIFY_SOCKET": addr, "WATCHDOG_USEC": "200000"}
    err = open(tmp_path / "stderr.log", "w")  # noqa: SIM115 - a file, not a pipe nobody reads (it would block the logs)
    proc = subprocess.Popen([sys.executable, "-m", "driftd.cli", "run", "--no-telemetry"], env=env,
                            stdout=subprocess.DEVNULL, stderr=err, text=True)
    log: list[str] = []
    try:
        assert _recv_until(sock, "READY=1", 60, log), log
        pings = 0
        while pings < 3:  # pinged at half of WATCHDOG_USEC while the loop meets its deadlines
            assert _recv_until(sock, "WATCHDOG=1", 5, log), log
            pings += 1
        assert _recv_until(sock, "STATUS=", 5, log), log  # the periodic one-line status
        proc.send_signal(signal.SIGTERM)
        assert _recv_until(sock, "STOPPING=1", 30, log), log
        proc.wait(timeout=30)
        assert proc.returncode == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=30)
        err.close()
        sock.close()
