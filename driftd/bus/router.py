"""``driftd router``: a Zenoh router where cars, dashboards and recorders on several machines meet.

The router is plain Zenoh (a Python session in ``router`` mode): nothing home-made routes data. Defaults: listen on
``tcp/127.0.0.1:7448`` only (the simulated daemon itself listens on 7447 as a peer, so both run on one host), multicast
scouting off. Give ``--listen tcp/0.0.0.0:7448`` (or a LAN address) for other machines, and point each car's
``telemetry.connect`` and each dashboard's ``--connect`` at it. Runs until SIGTERM or SIGINT, then exits 0.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from typing import Any

from driftd import logs
from driftd.bus.telemetry import RECONNECT_RETRY, insert_accept_limits
from driftd.bus.zenoh_errors import explain

DEFAULT_LISTEN = "tcp/127.0.0.1:7448"
# As the car's (docs/telemetry.md, "Network"): zenoh's 100 pending / 10 s let ~100 idle TCP connections lock every
# new session out; more sessions than a car's (cars, dashboards, recorders), within a 1024-descriptor limit.
ACCEPT_PENDING, ACCEPT_TIMEOUT_S, MAX_SESSIONS = 256, 2.0, 512


def router_config(listen: list[str], connect: list[str]) -> Any:
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("router"))
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/retry", RECONNECT_RETRY)  # a peer router that restarts is found again within ~1 s
    insert_accept_limits(conf, ACCEPT_PENDING, ACCEPT_TIMEOUT_S, MAX_SESSIONS)
    return conf


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="driftd router", description="A Zenoh router for cars and dashboards.")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help=f"listen endpoint, repeatable (default {DEFAULT_LISTEN})")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="another router to connect to, repeatable")
    args = p.parse_args(argv)
    logs.configure()  # driftd's global --log-level / --log-format
    log = logs.get("router")
    listen = args.listen or [DEFAULT_LISTEN]
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda signum, frame: stop.set())
    import zenoh

    try:
        session = zenoh.open(router_config(listen, args.connect))
    except Exception as exc:
        print(f"driftd router: did not start: {explain(exc, '--listen', '--connect')}", file=sys.stderr)
        return 1
    log.info("router_started", listen=listen, connect=args.connect, zid=str(session.zid()))
    try:
        while not stop.wait(0.5):  # wait() returns at once on the signal; the period only bounds the check
            pass
    finally:
        session.close()
        log.info("router_stopped")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
