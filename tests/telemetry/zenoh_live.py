"""Helpers for the live Zenoh tests: free loopback ports, a daemon on virtual time in a thread, client sessions.

Everything is tcp/127.0.0.1 with multicast scouting off. Synchronisation is by events and queues with time-outs.
"""

from __future__ import annotations

import asyncio
import json
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from driftd.config import load
from driftd.observers import TickHook
from driftd.runtime import Daemon
from hal.clock import VirtualClock, run


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def client_session(endpoint: str) -> Any:
    """A plain zenoh client session, configured from the zenoh docs only (not the project's helpers)."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


class DaemonThread:
    """``Daemon`` on a VirtualClock in a thread, until :meth:`stop`. ``steps`` records every ControlStep;
    ``ticking`` is set at the first one (the zenoh session and the command queryable are open by then)."""

    def __init__(self, overrides: dict[str, Any], seed: int = 0, cfg: Any = None) -> None:
        self.cfg = load(None, overrides) if cfg is None else cfg  # a DaemonConfig given as is (overrides unused)
        self.clock = VirtualClock()
        self.daemon = Daemon(self.cfg, self.clock, seed=seed)
        self.steps: list[Any] = []
        self.ticking = threading.Event()
        self.daemon.observers.append(TickHook(self._hook))
        self.loop: asyncio.AbstractEventLoop | None = None
        self.summary: dict[str, Any] | None = None
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._main, name="daemon", daemon=True)

    def _hook(self, step: Any) -> None:
        self.steps.append(step)
        self.ticking.set()

    def _main(self) -> None:
        async def main() -> dict[str, Any]:
            self.loop = asyncio.get_running_loop()
            return await self.daemon.run()

        try:
            self.summary = run(main(), self.clock)
        except BaseException as exc:
            self.error = exc
            self.ticking.set()

    def start(self, timeout_s: float = 20.0) -> DaemonThread:
        self._thread.start()
        if not self.ticking.wait(timeout_s) or self.error is not None:
            raise AssertionError(f"daemon did not start ticking: {self.error!r}")
        return self

    def call(self, fn: Any, *args: Any) -> None:
        assert self.loop is not None
        self.loop.call_soon_threadsafe(fn, *args)

    def stop(self, timeout_s: float = 20.0) -> dict[str, Any] | None:
        if self.loop is not None and self._thread.is_alive():
            self.call(self.daemon.request_stop, "test")
        self._thread.join(timeout_s)
        assert not self._thread.is_alive(), "daemon thread did not stop"
        return self.summary


def fold_until(feed: Any, fleet: Any, done: Callable[[], bool], timeout_s: float = 30.0) -> bool:
    """Fold a watch Feed's samples into ``fleet`` until ``done()``; False after ``timeout_s`` without it."""
    end = time.monotonic() + timeout_s  # a time-out only: the wait itself is on the feed's event
    while not done():
        if not feed.arrived.wait(max(end - time.monotonic(), 0)):
            return False
        feed.arrived.clear()
        feed.drain(fleet)
    return True
