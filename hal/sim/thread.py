"""The simulated world off the daemon's loop (real time only): its own thread, as real sensors have theirs.

In virtual time the mocks run on the daemon's (virtual) event loop, deterministically, and nothing here is used.
In real time the physics, the sensor models and the D435i's rendering would otherwise share the control loop's
thread, and a tick that came due while a frame was being rendered would be late. :class:`SimThread` runs an event
loop of its own in a thread; :meth:`SimThread.relay` runs a mock's sample stream (the same
:class:`hal.mock.delivery.SampleScheduler`, the same absolute deadlines, time stamps and delivery delays) on it and
hands every sample to the daemon's loop with ``call_soon_threadsafe``, the way a driver's reader thread does
(drivers/zed.py). :class:`LockedWorld` is the world both threads then share: the mocks read it on the simulator's
thread, the actuator's ``send`` and the summary's truth on the loop's, each call under one lock.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import threading
from collections.abc import AsyncIterator, Callable
from typing import Any, TypeVar

T = TypeVar("T")


class SimThread:
    """One thread running an event loop for the simulator's tasks. ``setup`` runs first in the thread (the
    real-time setup's worker policy: SCHED_OTHER, off the loop's core). ``stop()`` ends it; idempotent."""

    def __init__(self, setup: Callable[[], None] | None = None, name: str = "driftd-sim") -> None:
        self._setup = setup
        self._loop: asyncio.AbstractEventLoop | None = None
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._main, name=name, daemon=True)

    def start(self) -> None:
        self._thread.start()
        self._ready.wait()

    def _main(self) -> None:
        if self._setup is not None:
            self._setup()
        loop = self._loop = asyncio.new_event_loop()
        asyncio.set_event_loop(loop)
        self._ready.set()
        try:
            loop.run_forever()
        finally:
            loop.run_until_complete(loop.shutdown_asyncgens())
            loop.close()

    def stop(self) -> None:
        """Cancel the simulator's tasks and join the thread."""
        loop = self._loop
        if loop is None or not self._thread.is_alive():
            return
        asyncio.run_coroutine_threadsafe(_cancel_others(), loop).result()
        loop.call_soon_threadsafe(loop.stop)
        self._thread.join()

    def submit(self, coro: Any) -> concurrent.futures.Future[Any]:
        assert self._loop is not None, "SimThread.start() first"
        return asyncio.run_coroutine_threadsafe(coro, self._loop)

    async def relay(self, make_stream: Callable[[], AsyncIterator[T]]) -> AsyncIterator[T]:
        """The stream ``make_stream()`` builds, run on this thread, yielded on the caller's loop in the order and at
        the times it produced them. Its exception (DeviceLostError at close) is raised here; closing this
        generator cancels the stream."""
        loop = asyncio.get_running_loop()
        inbox: asyncio.Queue[tuple[Any, BaseException | None]] = asyncio.Queue()
        post = inbox.put_nowait

        async def pump() -> None:
            try:
                async for item in make_stream():
                    loop.call_soon_threadsafe(post, (item, None))
            except asyncio.CancelledError:
                raise
            except BaseException as exc:  # the stream's end: handed over as it is
                _post_quietly(loop, post, (None, exc))

        future = self.submit(pump())
        try:
            while True:
                item, exc = await inbox.get()
                if exc is not None:
                    raise exc
                yield item
        finally:
            future.cancel()


def _post_quietly(loop: asyncio.AbstractEventLoop, post: Callable[[Any], None], item: Any) -> None:
    with contextlib.suppress(RuntimeError):  # the daemon's loop is closed: nobody is listening any more
        loop.call_soon_threadsafe(post, item)


async def _cancel_others() -> None:
    me = asyncio.current_task()
    tasks = [t for t in asyncio.all_tasks() if t is not me]
    for t in tasks:
        t.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)


class LockedWorld:
    """``world`` (a :class:`hal.sim.world.SimWorld`) with each call that reads or moves it under one lock; every
    other attribute (``params``, ``anchors``, ``time_ns`` ...) is the world's own."""

    def __init__(self, world: Any) -> None:
        self._world = world
        self._lock = threading.Lock()

    def state_at(self, t_ns: int) -> Any:
        with self._lock:
            return self._world.state_at(t_ns)

    def now(self) -> Any:
        with self._lock:
            return self._world.now()

    def truth_at(self, t_ns: int) -> Any:
        with self._lock:
            return self._world.truth_at(t_ns)

    def specific_force_at(self, t_ns: int) -> tuple[float, float]:
        with self._lock:
            return self._world.specific_force_at(t_ns)

    def apply_command(self, t_ns: int, steering_rad: float, wheel_speed_rad_s: float, brake: bool = False) -> None:
        with self._lock:
            self._world.apply_command(t_ns, steering_rad, wheel_speed_rad_s, brake)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._world, name)


__all__ = ["LockedWorld", "SimThread"]
