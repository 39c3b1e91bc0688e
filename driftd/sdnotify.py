"""systemd readiness, status and watchdog notifications (sd_notify), and the gate that decides when to ping.

Protocol (systemd 252, ``man sd_notify``): one datagram of newline-separated ``VAR=value`` lines sent to the
``AF_UNIX``/``SOCK_DGRAM`` socket named by ``$NOTIFY_SOCKET``; a leading ``@`` names an abstract socket (the ``@``
stands for a NUL byte). That is a few lines of stdlib code, so there is no dependency on libsystemd.

:class:`Notifier` is a no-op when ``$NOTIFY_SOCKET`` is unset (tests, simulation, a shell), so the daemon calls it
unconditionally. It never raises on a failed send: the control loop must not die because systemd is restarting or
the socket buffer is full. Failures are counted (``send_failures``) and logged once per run of failures.

The watchdog (``WatchdogSec=`` in the unit) starts counting after ``READY=1``; a missing ``WATCHDOG=1`` for that long
makes systemd abort and restart the service. :class:`WatchdogGate` is the pure rule for *when* to ping: at half of
``$WATCHDOG_USEC`` and only while the control loop meets its deadlines, so that a wedged or late loop gets the
process restarted instead of being kept alive by a ping from some unrelated task.

How the runtime uses it (one notifier and one gate per process)::

    notifier = Notifier.from_env()                  # reads NOTIFY_SOCKET, WATCHDOG_USEC, WATCHDOG_PID
    gate = WatchdogGate(notifier.watchdog_interval_ns, max_stall_ns=50_000_000)   # None interval -> never pings
    notifier.status("opening devices")
    ...                                             # open every device (AsyncExitStack)
    notifier.ready()                                # only after every device opened; the watchdog starts now
    # in the control task, once per tick, after the command was handed to the actuator:
    if tick_was_on_time:
        last_good_tick_ns = now_ns
    if gate.update(clock.now_ns(), last_good_tick_ns, misses_in_a_row):
        notifier.watchdog()
    # on SIGTERM/SIGINT, before sending neutral and closing devices:
    notifier.stopping()

``misses_in_a_row`` is the number of consecutive control deadlines missed up to now (0 after an on-time tick).
Calling ``update`` every tick is cheap (a few integer comparisons) and it returns True at most once per interval.
The gate can equally be driven from a separate supervisor task; ``max_stall_ns`` then catches a control task that
is alive but no longer ticking (e.g. awaiting an estimate that never comes).
"""

from __future__ import annotations

import os
import socket
from collections.abc import Mapping
from typing import Any

import structlog

from driftd.observers import Observer
from hal.units import NS_PER_US

log = structlog.get_logger(__name__)



def _socket_address(raw: str) -> str | None:
    """The ``sendto`` address for a ``$NOTIFY_SOCKET`` value, or None when it is not one we can use.

    ``/run/systemd/notify`` -> filesystem path; ``@name`` -> abstract name (leading NUL). Relative paths and other
    transports (``vsock:`` in systemd >= 254) are not supported: systemd 252 on the car never hands them out.
    """
    if raw.startswith("@") and len(raw) > 1:
        return "\0" + raw[1:]
    if raw.startswith("/"):
        return raw
    return None


class Notifier:
    """Sends sd_notify datagrams. Build with :meth:`from_env`; every method returns True if a datagram was sent.

    ``address``: a filesystem path or an abstract name starting with NUL, or None (disabled, every call is a no-op).
    ``watchdog_usec``: the service's watchdog time-out in microseconds, None or 0 when there is none.
    ``watchdog_pid``: the pid the watchdog is meant for (``$WATCHDOG_PID``), None when unset (= meant for us).
    ``pid``: our own pid (injectable for tests).
    """

    def __init__(
        self,
        address: str | None,
        watchdog_usec: int | None = None,
        watchdog_pid: int | None = None,
        pid: int | None = None,
    ) -> None:
        self.address = address
        self.watchdog_usec = watchdog_usec if watchdog_usec and watchdog_usec > 0 else None
        own_pid = os.getpid() if pid is None else pid
        # systemd sets WATCHDOG_PID so that children which inherited the environment do not ping for the main process.
        self._watchdog_is_ours = watchdog_pid is None or watchdog_pid == own_pid
        self.sent = 0
        self.send_failures = 0
        self._failing = False
        self._sock: socket.socket | None = None

    @classmethod
    def from_env(cls, environ: Mapping[str, str] = os.environ) -> Notifier:
        """A notifier from ``NOTIFY_SOCKET``, ``WATCHDOG_USEC`` and ``WATCHDOG_PID``; malformed values are logged and
        treated as absent (the daemon runs without notifications rather than not at all)."""
        raw_socket = environ.get("NOTIFY_SOCKET", "")
        address = _socket_address(raw_socket) if raw_socket else None
        if raw_socket and address is None:
            log.warning("sd_notify_socket_unsupported", notify_socket=raw_socket)
        watchdog_usec = _parse_positive_int(environ, "WATCHDOG_USEC")
        watchdog_pid = _parse_positive_int(environ, "WATCHDOG_PID")
        return cls(address, watchdog_usec=watchdog_usec, watchdog_pid=watchdog_pid)

    @property
    def enabled(self) -> bool:
        """True when there is a socket to notify (we run under systemd with Type=notify)."""
        return self.address is not None

    @property
    def watchdog_interval_ns(self) -> int | None:
        """How often to send WATCHDOG=1: half of ``$WATCHDOG_USEC``, in ns (as ``sd_watchdog_enabled`` advises).
        None when there is no socket, no watchdog, or ``$WATCHDOG_PID`` names another process."""
        if not self.enabled or self.watchdog_usec is None or not self._watchdog_is_ours:
            return None
        return self.watchdog_usec * NS_PER_US // 2

    def ready(self, status: str | None = None) -> bool:
        """READY=1 (optionally with a STATUS= line): start-up is complete; systemd starts the watchdog now."""
        return self.send("READY=1", *(() if status is None else (_status_line(status),)))

    def status(self, text: str) -> bool:
        """STATUS=<text> shown by ``systemctl status driftd``; newlines are replaced (the value is one line)."""
        return self.send(_status_line(text))

    def watchdog(self) -> bool:
        """WATCHDOG=1, only when the watchdog is enabled for this process (else no-op, False)."""
        if self.watchdog_interval_ns is None:
            return False
        return self.send("WATCHDOG=1")

    def watchdog_trigger(self) -> bool:
        """WATCHDOG=trigger: ask systemd to act as if the watchdog expired (restart now)."""
        return self.send("WATCHDOG=trigger")

    def extend_timeout(self, timeout_s: float) -> bool:
        """EXTEND_TIMEOUT_USEC: the start (or stop) needs ``timeout_s`` more seconds, e.g. a slow camera probe."""
        if not timeout_s > 0:
            raise ValueError(f"extend_timeout: timeout_s must be > 0, got {timeout_s!r}")
        return self.send(f"EXTEND_TIMEOUT_USEC={round(timeout_s * 1e6)}")

    def stopping(self) -> bool:
        """STOPPING=1: shutdown has begun (the unit shows 'deactivating'; no more watchdog expected)."""
        return self.send("STOPPING=1")

    def send(self, *lines: str) -> bool:
        """Send one datagram of ``lines`` joined by newlines. Never raises on a failed send: counts and logs it."""
        if self.address is None or not lines:
            return False
        payload = "\n".join(lines).encode("utf-8", "replace")
        try:
            if self._sock is None:
                sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                # Non-blocking: a full socket buffer costs one notification, never a control deadline.
                sock.setblocking(False)
                self._sock = sock
            if lines[0] in ("READY=1", "STOPPING=1"):
                # Sent once each, outside the control tick: worth waiting a little for a busy receiver's queue.
                self._sock.settimeout(2.0)
                try:
                    self._sock.sendto(payload, self.address)
                finally:
                    self._sock.setblocking(False)
            else:
                self._sock.sendto(payload, self.address)
        except OSError as exc:
            self.send_failures += 1
            if not self._failing:
                # Log the first failure of a run only: a dead socket would otherwise log at the watchdog rate.
                log.warning("sd_notify_send_failed", error=repr(exc), first_line=lines[0], failures=self.send_failures)
                self._failing = True
            return False
        self.sent += 1
        if self._failing:
            log.info("sd_notify_send_recovered", failures=self.send_failures)
            self._failing = False
        return True

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


class WatchdogGate:
    """Decides when to send WATCHDOG=1: every ``interval_ns`` and only while the control loop is healthy.

    ``interval_ns``: the ping period (``Notifier.watchdog_interval_ns``, half of ``$WATCHDOG_USEC``); None disables
    the gate (``update`` always returns False), so the caller needs no branch for "not under systemd".
    ``max_stall_ns``: the loop counts as stalled when its last on-time tick is older than this.
    ``max_misses_in_a_row``: the loop counts as late when more consecutive deadlines than this were missed (default 0:
    any current miss withholds the ping; one on-time tick afterwards resumes it).

    Pure and synchronous: times are integer ns of the same monotonic clock, passed in; nothing is read or sent here.
    While the loop is unhealthy no ping is due; when it is healthy again the ping is sent at once (the interval
    since the last ping has elapsed), so a short hiccup costs nothing and a stall longer than WatchdogSec restarts.
    """

    def __init__(self, interval_ns: int | None, max_stall_ns: int, max_misses_in_a_row: int = 0) -> None:
        if interval_ns is not None and interval_ns <= 0:
            raise ValueError(f"WatchdogGate: interval_ns must be > 0 or None, got {interval_ns}")
        if max_stall_ns <= 0:
            raise ValueError(f"WatchdogGate: max_stall_ns must be > 0, got {max_stall_ns}")
        if max_misses_in_a_row < 0:
            raise ValueError(f"WatchdogGate: max_misses_in_a_row must be >= 0, got {max_misses_in_a_row}")
        self.interval_ns = interval_ns
        self.max_stall_ns = max_stall_ns
        self.max_misses_in_a_row = max_misses_in_a_row
        self.last_ping_ns: int | None = None
        self.pings = 0
        self.withheld = 0  # updates at which a ping was due but the loop was unhealthy

    @property
    def enabled(self) -> bool:
        return self.interval_ns is not None

    def healthy(self, now_ns: int, last_good_tick_ns: int | None, misses_in_a_row: int) -> bool:
        """The loop has had an on-time tick within ``max_stall_ns`` and is not missing deadlines right now."""
        if last_good_tick_ns is None:
            return False
        return now_ns - last_good_tick_ns <= self.max_stall_ns and misses_in_a_row <= self.max_misses_in_a_row

    def update(self, now_ns: int, last_good_tick_ns: int | None, misses_in_a_row: int) -> bool:
        """True when a WATCHDOG=1 should be sent now (ping due and loop healthy); the caller then sends it.

        ``last_good_tick_ns``: when the control loop last completed a tick on time (None: not yet).
        ``misses_in_a_row``: consecutive control deadlines missed up to ``now_ns``.
        """
        if self.interval_ns is None:
            return False
        due = self.last_ping_ns is None or now_ns - self.last_ping_ns >= self.interval_ns
        if not due:
            return False
        if not self.healthy(now_ns, last_good_tick_ns, misses_in_a_row):
            self.withheld += 1
            return False
        self.last_ping_ns = now_ns
        self.pings += 1
        return True


class SystemdTap(Observer):
    """The daemon's observer that talks to systemd: READY=1 at the first valid estimate (devices open, the car can
    be driven; logged as ``ready`` with or without systemd), WATCHDOG=1 through a :class:`WatchdogGate` after each
    tick, STATUS= with each status line, STOPPING=1 when the run ends. ``max_stall_ns``: see WatchdogGate."""

    def __init__(self, notifier: Notifier, *, t_start_ns: int, max_stall_ns: int, log: Any) -> None:
        self.notifier = notifier
        self.t_start_ns = t_start_ns
        self.log = log
        interval_ns = notifier.watchdog_interval_ns
        self.gate = WatchdogGate(interval_ns, max_stall_ns) if interval_ns else None
        self.ready = False
        self._last_good_tick_ns: int | None = None

    def on_tick(self, step: Any, missed: int) -> None:
        t_ns = step.t_ns
        if missed == 0:
            self._last_good_tick_ns = t_ns
        if not self.ready:
            if not step.estimate.valid:
                return  # nothing to watch before READY: systemd starts the watchdog with it
            self.ready = True
            self.log.info("ready", t_s=round((t_ns - self.t_start_ns) / 1e9, 3))
            self.notifier.ready()
        if self.gate is not None and self.gate.update(t_ns, self._last_good_tick_ns, missed):
            self.notifier.watchdog()

    def on_status(self, line: str) -> None:
        self.notifier.status(line)

    def on_stop(self, reason: str) -> None:
        self.notifier.stopping()


def _status_line(text: str) -> str:
    return "STATUS=" + " ".join(str(text).splitlines())


def _parse_positive_int(environ: Mapping[str, str], name: str) -> int | None:
    raw = environ.get(name)
    if raw is None or raw == "":
        return None
    try:
        value = int(raw)
    except ValueError:
        log.warning("sd_notify_env_malformed", variable=name, value=raw)
        return None
    if value <= 0:
        log.warning("sd_notify_env_malformed", variable=name, value=raw)
        return None
    return value
