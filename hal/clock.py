"""The one clock everything reads, real or virtual.

Nothing outside this module reads ``time.monotonic()`` or ``time.time()``. Time is integer nanoseconds of the host
monotonic clock (``t_ns``).

- :class:`MonotonicClock` is the car's: ``now_ns`` is ``time.monotonic_ns()``; ``sleep_until`` sleeps with asyncio.
  asyncio timers on Linux wake up to ~1 ms late (epoll rounds its time-out up to whole milliseconds), so a
  ``precise`` sleep (the control ticker's) waits on a :class:`TimerFd` instead: a kernel timer armed at an absolute
  CLOCK_MONOTONIC time whose descriptor the loop polls, which wakes the loop within the kernel's wake-up latency
  (tens of us). It wakes ``spin_ns`` early and spins the rest, to absorb a callback still running at the deadline.
- :class:`VirtualClock` drives a :class:`VirtualEventLoop`: the loop's time *is* the clock, and whenever every task
  waits on a timer, the loop jumps to the next timer instead of sleeping. The same daemon code then runs many times
  faster than real time and, for a seed, deterministically. Real I/O (a Zenoh thread waking the loop) still works:
  the loop polls file descriptors without blocking before each jump, and blocks on them only when no timer is set.

Run a coroutine on either with :func:`run`.
"""

from __future__ import annotations

import asyncio
import ctypes
import math
import os
import selectors
import time
from collections.abc import Coroutine
from typing import Any, Protocol, TypeVar, runtime_checkable

from hal.units import NS_PER_S

T = TypeVar("T")



@runtime_checkable
class Clock(Protocol):
    virtual: bool

    def now_ns(self) -> int:
        """Host monotonic time, ns."""
        ...

    async def sleep_until(self, t_ns: int, precise: bool = False) -> None:
        """Return at (not before) ``t_ns``; immediately when it has passed. ``precise``: also not much after
        (the control ticker only: a real clock spins the last stretch, holding the event loop meanwhile)."""
        ...


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class _Itimerspec(ctypes.Structure):
    _fields_ = [("it_interval", _Timespec), ("it_value", _Timespec)]


_CLOCK_MONOTONIC = 1
_TFD_TIMER_ABSTIME = 1
_TFD_NONBLOCK = os.O_NONBLOCK
_TFD_CLOEXEC = os.O_CLOEXEC


class TimerFd:
    """A Linux timerfd on CLOCK_MONOTONIC (``time.monotonic_ns()``'s clock): :meth:`wait_until` arms it at an
    absolute time and waits for the running loop to see its descriptor readable. :meth:`create` returns None where
    there is no timerfd (not Linux); Python 3.11 has no ``os.timerfd_*``, hence ctypes."""

    def __init__(self, libc: ctypes.CDLL, fd: int) -> None:
        self._libc = libc
        self.fd = fd
        self._spec = _Itimerspec()

    @classmethod
    def create(cls) -> TimerFd | None:
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            fd = libc.timerfd_create(_CLOCK_MONOTONIC, _TFD_NONBLOCK | _TFD_CLOEXEC)
        except (OSError, AttributeError):
            return None
        return cls(libc, fd) if fd >= 0 else None

    def _arm(self, t_ns: int) -> None:
        value = self._spec.it_value
        value.tv_sec, value.tv_nsec = divmod(t_ns, NS_PER_S)
        if self._libc.timerfd_settime(self.fd, _TFD_TIMER_ABSTIME, ctypes.byref(self._spec), None) != 0:
            err = ctypes.get_errno()
            raise OSError(err, f"timerfd_settime: {os.strerror(err)}")

    async def wait_until(self, t_ns: int) -> None:
        """Return once the monotonic clock reached ``t_ns`` (not before); one waiter at a time."""
        loop = asyncio.get_running_loop()
        fired = loop.create_future()
        self._arm(t_ns)
        loop.add_reader(self.fd, _fire, self.fd, fired)
        try:
            await fired
        finally:
            loop.remove_reader(self.fd)

    def close(self) -> None:
        os.close(self.fd)


def _fire(fd: int, fired: asyncio.Future[None]) -> None:
    try:
        os.read(fd, 8)  # the expiry count: reading it clears the readiness
    except BlockingIOError:  # re-armed before the loop saw it: not expired yet
        return
    if not fired.done():
        fired.set_result(None)


class MonotonicClock:
    """The host monotonic clock. ``spin_ns``: how long before a precise deadline to wake and spin the rest."""

    virtual = False

    def __init__(self, spin_ns: int = 1_500_000) -> None:
        if spin_ns < 0:
            raise ValueError(f"spin_ns must be >= 0, got {spin_ns}")
        self.spin_ns = spin_ns
        self._timer: TimerFd | None = None
        self._timer_tried = False

    def now_ns(self) -> int:
        return time.monotonic_ns()

    async def sleep_until(self, t_ns: int, precise: bool = False) -> None:
        if precise:
            await self._sleep_precise(t_ns)
            return
        remaining = t_ns - time.monotonic_ns()
        if remaining > 0:
            await asyncio.sleep(remaining / NS_PER_S)
        while time.monotonic_ns() < t_ns:
            await asyncio.sleep(0)  # asyncio woke a hair early: yield, do not spin

    async def _sleep_precise(self, t_ns: int) -> None:
        """The control ticker's sleep: the timerfd (asyncio's timer where there is none) to ``t_ns - spin_ns`` (at
        least one loop turn), then a spin that holds the event loop for the rest. Only the ticker asks for it: every
        sensor task spinning too would hold the loop most of the time."""
        wake_ns = t_ns - self.spin_ns
        if wake_ns > time.monotonic_ns():
            timer = self._timerfd()
            if timer is not None:
                await timer.wait_until(wake_ns)
            else:
                await asyncio.sleep((wake_ns - time.monotonic_ns()) / NS_PER_S)
        else:
            # Overdue (a tick ran longer than a period): still one loop turn, or a ticker that stays overdue would
            # never let the other tasks run, and their backlog (an estimate predicted ever further) keeps it so.
            await asyncio.sleep(0)
        while time.monotonic_ns() < t_ns:
            pass

    def _timerfd(self) -> TimerFd | None:
        if not self._timer_tried:
            self._timer_tried = True
            self._timer = TimerFd.create()
        return self._timer


class VirtualClock:
    """Virtual nanoseconds, advanced only by :class:`VirtualEventLoop` (or by hand in pure tests)."""

    virtual = True

    def __init__(self, start_ns: int = NS_PER_S) -> None:
        self._now_ns = int(start_ns)

    def now_ns(self) -> int:
        return self._now_ns

    def advance_to(self, t_ns: int) -> None:
        if t_ns > self._now_ns:
            self._now_ns = t_ns

    def advance(self, dt_ns: int) -> None:
        if dt_ns < 0:
            raise ValueError(f"virtual time cannot go backwards (dt_ns={dt_ns})")
        self._now_ns += dt_ns

    async def sleep_until(self, t_ns: int, precise: bool = False) -> None:
        delay_ns = t_ns - self._now_ns
        await asyncio.sleep(max(delay_ns, 0) / NS_PER_S)
        # Float seconds inside asyncio can leave the jump a nanosecond short; the contract is "not before".
        self.advance_to(t_ns)


class _VirtualSelector(selectors.BaseSelector):
    """Wraps the real selector: polls it without blocking, and turns a wait for a timer into a jump of the clock."""

    def __init__(self, real: selectors.BaseSelector, clock: VirtualClock) -> None:
        self._real = real
        self._clock = clock

    def register(self, fileobj, events, data=None):  # type: ignore[no-untyped-def]
        return self._real.register(fileobj, events, data)

    def unregister(self, fileobj):  # type: ignore[no-untyped-def]
        return self._real.unregister(fileobj)

    def modify(self, fileobj, events, data=None):  # type: ignore[no-untyped-def]
        return self._real.modify(fileobj, events, data)

    def select(self, timeout: float | None = None):  # type: ignore[no-untyped-def]
        ready = self._real.select(0)
        if ready or timeout == 0:
            return ready
        if timeout is None:
            # No timer at all: only real I/O (a thread, a subprocess) can wake us.
            return self._real.select(None)
        self._clock.advance(math.ceil(timeout * NS_PER_S))
        return []

    def close(self) -> None:
        self._real.close()

    def get_map(self):  # type: ignore[no-untyped-def]
        return self._real.get_map()


class VirtualEventLoop(asyncio.SelectorEventLoop):
    """An asyncio loop whose time is a :class:`VirtualClock`."""

    def __init__(self, clock: VirtualClock | None = None) -> None:
        self.clock = clock or VirtualClock()
        super().__init__(_VirtualSelector(selectors.DefaultSelector(), self.clock))
        # Timers due within 1 ns count as due: with the jump rounding up, none is ever left a hair short.
        self._clock_resolution = 1e-9

    def time(self) -> float:
        return self.clock.now_ns() / NS_PER_S


def run(coro: Coroutine[Any, Any, T], clock: Clock) -> T:
    """Run ``coro`` to completion on a loop that matches ``clock`` (a virtual loop for a :class:`VirtualClock`)."""
    if isinstance(clock, VirtualClock):
        loop: asyncio.AbstractEventLoop = VirtualEventLoop(clock)
    else:
        loop = asyncio.new_event_loop()
    try:
        asyncio.set_event_loop(loop)
        return loop.run_until_complete(coro)
    finally:
        try:
            _cancel_all(loop)
            loop.run_until_complete(loop.shutdown_asyncgens())
        finally:
            asyncio.set_event_loop(None)
            loop.close()


def _cancel_all(loop: asyncio.AbstractEventLoop) -> None:
    tasks = [t for t in asyncio.all_tasks(loop) if not t.done()]
    for task in tasks:
        task.cancel()
    if tasks:
        loop.run_until_complete(asyncio.gather(*tasks, return_exceptions=True))


def perf_ns() -> int:
    """A high-resolution wall-clock counter for *measuring compute time* only (never for scheduling)."""
    return time.perf_counter_ns()


def wall_ns() -> int:
    """UTC wall-clock ns since the epoch, *only* for comparing with another host's clock (a signed command's
    freshness, docs/telemetry.md); never for scheduling or durations (it steps)."""
    return time.time_ns()
