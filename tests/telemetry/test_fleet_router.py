"""Three daemons (cars a, b, c, virtual time, separate processes) and one `driftd router` on loopback; the watch's
data layer connected to the router sees all three; an e-stop through the router reaches only its car."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from zenoh_live import client_session, fold_until, free_port

from driftd.bus import cmdclient
from driftd.bus.watch import Feed, Fleet
from driftd.config import default_config_path

CARS = ("a", "b", "c")


def spawn(args: list[str], log: Path | None = None) -> subprocess.Popen:
    """stderr to a pipe (read by :func:`wait_for_line`) or to ``log``: a pipe nobody reads would fill and block."""
    err = subprocess.PIPE if log is None else log.open("w")
    return subprocess.Popen([sys.executable, "-m", "driftd.cli", *args], stdout=subprocess.DEVNULL,
                            stderr=err, text=True)


def wait_for_line(proc: subprocess.Popen, needle: str, timeout_s: float = 30.0) -> None:
    assert proc.stderr is not None
    for line in proc.stderr:  # blocks on the process's own output, not on a guessed delay
        if needle in line:
            return
    pytest.fail(f"{needle!r} never printed (exit {proc.wait(timeout_s)})")


def car_config(tmp: Path, car: str, router: str) -> Path:
    text = default_config_path().read_text(encoding="utf-8")
    text = re.sub(r'(?m)^id = "sim"$', f'id = "{car}"', text)
    text = re.sub(r"(?m)^listen = \[.*\]$", "listen = []", text)
    text = re.sub(r"(?m)^connect = \[\]$", f'connect = ["{router}"]', text)
    path = tmp / f"{car}.toml"
    path.write_text(text, encoding="utf-8")
    return path


def test_three_cars_through_one_router(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = spawn(["router", "--listen", endpoint])
    daemons: list[subprocess.Popen] = []
    session = None
    try:
        wait_for_line(router, "router_started")
        for car in CARS:
            daemons.append(spawn(["run", "--virtual-time", "--config", str(car_config(tmp_path, car, endpoint))],
                                 log=tmp_path / f"{car}.log"))
        session = client_session(endpoint)
        fleet = Fleet()
        feed = Feed(session)
        seen = fold_until(feed, fleet, lambda: all(fleet.cars.get(c) and fleet.cars[c].state_count > 0
                                                   for c in CARS))
        assert seen, f"cars seen: {sorted(fleet.cars)}"
        assert fleet.malformed == 0
        # e-stop car b through the router (the sim configs allow unsigned commands; e-stop needs none anyway)
        assert cmdclient.main(["estop", "--connect", endpoint, "--car", "b", "--timeout", "5"]) == 0
        assert fold_until(feed, fleet, lambda: fleet.cars["b"].mode == "estop")
        n = {c: fleet.cars[c].state_count for c in CARS}
        assert fold_until(feed, fleet, lambda: all(fleet.cars[c].state_count > n[c] + 10 for c in CARS))
        assert fleet.cars["b"].mode == "estop" and "cmd_estop" in fleet.cars["b"].faults
        assert fleet.cars["a"].mode != "estop" and fleet.cars["c"].mode != "estop"
        feed.close()
    finally:
        if session is not None:
            session.close()
        for p in daemons:
            p.send_signal(signal.SIGTERM)
        codes = [p.wait(60) for p in daemons]
        router.send_signal(signal.SIGTERM)
        router_code = router.wait(30)
    assert codes == [0, 0, 0], [(tmp_path / f"{c}.log").read_text()[-2000:] for c in CARS]
    assert router_code == 0
