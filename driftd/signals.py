"""The stop signals of ``driftd run``: every signal that would end the process ends it through the daemon's stop.

Caught (issue 19 item 2: a SIGHUP from a closed SSH terminal killed the daemon with the ESC still at SET_RPM until
the firmware's own time-out): SIGHUP, SIGINT, SIGQUIT, SIGTERM, SIGUSR1, SIGUSR2, SIGALRM, SIGVTALRM, SIGPROF,
SIGXCPU (an RLIMIT_CPU/RLIMIT_RTTIME soft limit), SIGIO, SIGPWR, SIGSTKFLT. Each means **stop**: the same path as
SIGTERM (stop event, tasks cancelled, the final neutral/brake command, devices closed), exit 0. SIGHUP is not
"reload": driftd has no reload; a changed config takes a restart.

Not caught: SIGKILL and SIGSTOP (cannot be), SIGABRT (systemd's watchdog abort: the core dump is wanted), the
synchronous faults (SIGSEGV, SIGBUS, SIGFPE, SIGILL, SIGTRAP, SIGSYS), SIGPIPE and SIGXFSZ (Python ignores them: the
write fails instead), the real-time signals (libraries may use them). For those the ESC's command time-out stops the
motor.

:meth:`StopSignals.install` is the first thing ``driftd run`` does, before its slow imports, so a signal in the start-up
is only recorded; once the daemon's loop runs, :meth:`attach` hands it (and every later one) to ``request_stop``, which
acts on the first and ignores the rest: a second signal never interrupts the shutdown. After the loop the handler
stays installed, so a signal while the summary is printed changes nothing either; then the process ignores them until
it exits. The handler itself only records and schedules: it runs between two bytecodes of whatever the main thread
was doing, so it must not log or raise.
"""

from __future__ import annotations

import contextlib
import signal
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # not imported at run time: this module must load fast (see above)
    import asyncio
    from collections.abc import Callable

STOP_SIGNAL_NAMES = ("SIGHUP", "SIGINT", "SIGQUIT", "SIGTERM", "SIGUSR1", "SIGUSR2", "SIGALRM", "SIGVTALRM", "SIGPROF",
                     "SIGXCPU", "SIGIO", "SIGPWR", "SIGSTKFLT")


def stop_signals() -> list[signal.Signals]:
    """The stop signals this platform has (SIGPWR and SIGSTKFLT are Linux's)."""
    return [getattr(signal, n) for n in STOP_SIGNAL_NAMES if hasattr(signal, n)]


class StopSignals:
    """Records stop signals (``first``: the first one's name, ``count``) and forwards each to an attached stop."""

    def __init__(self) -> None:
        self.first: str | None = None
        self.count = 0
        self._target: tuple[asyncio.AbstractEventLoop, Callable[[str], None]] | None = None
        self._previous: dict[signal.Signals, Any] = {}

    def install(self) -> StopSignals:
        for sig in stop_signals():
            self._previous[sig] = signal.signal(sig, self._on_signal)
        return self

    def ignore(self) -> None:
        """The run is over: ignore the stop signals until the process exits (SIG_IGN survives the interpreter's
        finalisation, which resets Python-level handlers to the default action)."""
        for sig in self._previous:
            signal.signal(sig, signal.SIG_IGN)

    def restore(self) -> None:
        """The handlers from before :meth:`install` (driftd's main called from a test or another program)."""
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)

    def attach(self, loop: asyncio.AbstractEventLoop, request_stop: Callable[[str], None]) -> None:
        """From now on a signal calls ``request_stop(name)`` on ``loop``; one that came earlier does so at once."""
        self._target = (loop, request_stop)
        if self.first is not None:
            loop.call_soon(request_stop, self.first)

    def detach(self) -> None:
        """Back to recording only (the loop is about to close)."""
        self._target = None

    def _on_signal(self, signum: int, frame: object) -> None:
        name = signal.Signals(signum).name
        self.count += 1
        if self.first is None:
            self.first = name
        target = self._target
        if target is not None:
            with contextlib.suppress(RuntimeError):  # the loop closed meanwhile: the run is over, nothing to stop
                target[0].call_soon_threadsafe(target[1], name)


__all__ = ["STOP_SIGNAL_NAMES", "StopSignals", "stop_signals"]
