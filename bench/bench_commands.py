"""Benchmark: a real e-stop's latency behind a flood of commands, real time, over Zenoh on loopback.

A real-time daemon (the simulated car, ``MonotonicClock``, authenticated commands) runs in a thread with telemetry on a
free loopback port; once it drifts, one client session fires ``--flood`` unauthenticated ``arm`` and ``--flood``
malformed ``start`` requests (and in the second scenario ``--flood`` unsigned e-stops too) without waiting for their
replies (callback handlers), then a signed e-stop, and times that one from the ``get`` call to its reply and (first
scenario) to the first control tick that brakes (the daemon's clock is ``time.monotonic_ns``). ``--rounds`` rounds
per scenario, each on a fresh car (a latched e-stop resets only at rest); figures are the median and the worst round.
``--flood 0`` is the baseline.

    python bench/bench_commands.py [--flood 2000] [--rounds 5] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from driftd import logs  # noqa: E402
from driftd.bus.commands import decode_reply, encode_request  # noqa: E402
from driftd.config import load  # noqa: E402
from driftd.observers import TickHook  # noqa: E402
from driftd.runtime import Daemon  # noqa: E402
from hal.clock import MonotonicClock, run  # noqa: E402
from hal.units import NS_PER_S  # noqa: E402

KEY = b"bench-commands-key-of-32-bytes!!"


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Car:
    """The real-time daemon in a thread; ``braking`` is set at the first braking tick at or after
    ``watch_from_ns``."""

    def __init__(self, endpoint: str, key_file: str) -> None:
        cfg = load(None, {"telemetry": {"listen": [endpoint]},
                          "commands": {"allow_unauthenticated": False, "key_file": key_file}})
        self.clock = MonotonicClock(spin_ns=int(cfg.loop.spin_s * NS_PER_S))
        self.daemon = Daemon(cfg, self.clock, seed=1)
        self.watch_from_ns = 1 << 62
        self.brake_ns = 0
        self.braking = threading.Event()
        self.drifting = threading.Event()
        self.loop: Any = None
        self.daemon.observers.append(TickHook(self._hook))
        self.thread = threading.Thread(target=self._main, daemon=True)

    def _hook(self, step: Any) -> None:
        if step.mode == "drift":
            self.drifting.set()
        if step.t_ns >= self.watch_from_ns and step.command.brake and not self.braking.is_set():
            self.brake_ns = step.t_ns
            self.braking.set()

    def _main(self) -> None:
        async def main() -> Any:
            self.loop = asyncio.get_running_loop()
            return await self.daemon.run()
        run(main(), self.clock)

    def stop(self) -> None:
        if self.loop is not None:
            self.loop.call_soon_threadsafe(self.daemon.request_stop, "bench")
        self.thread.join(30)


def query(session: Any, key: str, payload: bytes) -> dict[str, Any]:
    for reply in session.get(key, payload=payload, timeout=10):
        if reply.ok is not None:
            return decode_reply(reply.ok.payload.to_bytes())
    raise RuntimeError(f"no reply on {key}")


def client(endpoint: str) -> Any:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def one_round(key_file: str, flood: int, estops: bool, nonce: int) -> dict[str, float]:
    """A fresh car, drifting; the flood, then the signed e-stop, timed (braking: only without e-stops in the
    flood, which brake the car themselves)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    car = Car(endpoint, key_file)
    car.thread.start()
    session = None
    try:
        if not car.drifting.wait(60):
            raise RuntimeError("the car never drifted")
        session = client(endpoint)
        unsigned_arm = encode_request("sim", "arm", nonce=1)
        for _ in range(flood):  # callback handlers: get() returns at once
            if estops:
                session.get("driftd/sim/cmd/estop", lambda _r: None, payload=b"", timeout=10)
            session.get("driftd/sim/cmd/arm", lambda _r: None, payload=unsigned_arm, timeout=10)
            session.get("driftd/sim/cmd/start", lambda _r: None, payload=b"\xc1", timeout=10)
        t0 = time.monotonic_ns()
        car.watch_from_ns = t0
        reply = query(session, "driftd/sim/cmd/estop", encode_request("sim", "estop", nonce=nonce, key=KEY))
        t_reply = time.monotonic_ns()
        if not car.braking.wait(10) or reply.get("ok") is not True:
            raise RuntimeError(f"the e-stop did not act: {reply}")
        return {"reply_ms": (t_reply - t0) / 1e6, "brake_ms": (car.brake_ns - t0) / 1e6}
    finally:
        if session is not None:
            session.close()
        car.stop()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flood", type=int, default=2000, help="unsigned e-stops and unauthenticated arms, each")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--json", metavar="OUT")
    args = ap.parse_args()
    logs.configure("warning")
    with tempfile.TemporaryDirectory() as tmp:
        key_file = os.path.join(tmp, "cmd.key")
        Path(key_file).write_bytes(KEY)
        os.chmod(key_file, 0o600)
        refusals = [one_round(key_file, args.flood, False, time.time_ns()) for _ in range(args.rounds)]
        estops = [one_round(key_file, args.flood, True, time.time_ns()) for _ in range(args.rounds)]
    out = {"flood": args.flood, "rounds": args.rounds,
           "refusals": {"reply_ms": figures(r["reply_ms"] for r in refusals),
                        "brake_ms": figures(r["brake_ms"] for r in refusals)},
           "refusals_and_estops": {"reply_ms": figures(r["reply_ms"] for r in estops)}}
    print(json.dumps(out))
    if args.json:
        Path(args.json).write_text(json.dumps({**out, "per_round": {"refusals": refusals, "estops": estops}},
                                              indent=1))


def figures(values: Any) -> dict[str, float]:
    v = list(values)
    return {"median": round(statistics.median(v), 2), "max": round(max(v), 2)}


if __name__ == "__main__":
    main()
