"""``driftd watch``: a live terminal dashboard of every car on the bus.

Two layers:

- :class:`Fleet` (pure): ``fold(key, payload, recv_ns)`` folds one decoded ``state`` / ``diag`` / ``event`` message
  into the per-car :class:`CarRow`. Anything malformed (not msgpack, not a map, a wrong schema, a field of the wrong
  type or infinite, a key outside ``driftd/<car>/<topic>``) is counted in ``malformed`` and otherwise ignored.
- The table is bounded (:data:`MAX_CARS`: a new car evicts the one heard from least recently; cars silent for
  :data:`EVICT_S` go too) and nothing from the bus reaches the terminal raw: :func:`render` escapes every
  non-printable character of a car id, mode or reason (:func:`printable`) and shows a value outside its
  :data:`PLAUSIBLE` range as ``?``.
- :func:`render` (pure) turns a fleet into text; :func:`main` subscribes (``driftd/<car>/state|diag|event``,
  callbacks append to a bounded deque), folds and redraws several times per second until Ctrl-C.

A car that restarts starts a new row: every message carries its daemon's ``run_id`` (docs/telemetry.md), and a
new one resets what the row knew (circles, faults, rates); a car that sends none is taken as restarted when its
``state`` time goes back more than :data:`RESTART_BACK_S` (virtual time starts again at 1 s).

Circles are counted here from the state stream: the unwrapped angle of the estimated position around the published
circle centre while the car is in ``entry`` or ``drift`` (gaps over 0.5 s are not bridged), so a dashboard started
mid-run counts from when it started. Per-source rates are the differences of the ``diag`` queue counters over the
diag messages' own ``t_ns`` (so they are right in virtual time too).

With nothing answering on the endpoint (no car, no router yet) the dashboard waits and retries
(:func:`open_session`) instead of failing.
"""

from __future__ import annotations

import json
import math
import signal
import sys
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import msgpack

from driftd.bus.telemetry import RECONNECT_INIT_MS, RECONNECT_MAX_MS, RECONNECT_RETRY, SCHEMA
from driftd.bus.zenoh_errors import explain, unreachable
from hal.clock import MonotonicClock
from hal.samples import ActuatorFeedback, AnchorFix, GyroSample, HeadingSample, PoseSample
from hal.units import NS_PER_S

_CLOCK = MonotonicClock(spin_ns=0)  # receipt times of the watcher (staleness only)
STATE_NUMBERS = ("x_m", "y_m", "speed_m_s", "beta_rad", "beta_ref_rad", "e_beta_rad", "radius_m", "r_ref_m",
                 "centre_x_m", "centre_y_m")
STALE_S = 2.0
RESTART_BACK_S = 1.0  # a state t_ns this far behind the last one, without run ids: the car restarted
MAX_RUN_ID = 64  # characters of a run id (the daemon's are 16)
MAX_FAULTS = 4
MAX_CARS = 64  # rows kept; a new car past it evicts the one heard from least recently (spoofed ids churn, real
EVICT_S = 30.0  # cars publishing at 100 Hz stay); a car silent this long is dropped from the table
# What the table shows, each within a range no car sends outside of: anything else is "?" (a spoofed or broken
# counter showed as -1.8e28 Hz). Keyed by CarRow field; rates_hz entries use "rate_hz".
PLAUSIBLE: dict[str, tuple[float, float]] = {
    "beta_rad": (-2 * math.pi, 2 * math.pi), "e_beta_rad": (-4 * math.pi, 4 * math.pi), "radius_m": (0.0, 1e3),
    "r_ref_m": (0.0, 1e3), "centre_m": (-1e4, 1e4), "speed_m_s": (0.0, 1e3), "state_rate_hz": (0.0, 1e5),
    "rate_hz": (0.0, 1e5), "circles": (0.0, 1e7), "deadline_misses": (0, 1e12)}
MODE_CHARS, CAR_CHARS, REASON_CHARS = 9, 24, 40
MAX_TEXT = 200  # characters of a mode or reason kept per row


@dataclass
class CarRow:
    """What the dashboard knows of one car. Floats are NaN until seen."""

    car: str
    run_id: str = ""  # the daemon run the row describes ("" until a message names one)
    mode: str = "?"
    reason: str = ""
    t_ns: int = 0  # the car's clock, last state
    recv_ns: int = 0  # the watcher's clock, last message of any topic
    beta_rad: float = math.nan
    beta_ref_rad: float = math.nan
    e_beta_rad: float = math.nan
    radius_m: float = math.nan
    r_ref_m: float = math.nan
    centre_x_m: float = math.nan
    centre_y_m: float = math.nan
    speed_m_s: float = math.nan
    circles: float = 0.0
    state_count: int = 0
    state_rate_hz: float = math.nan
    rates_hz: dict[str, float] = field(default_factory=dict)
    deadline_misses: int | None = None
    telemetry_dropped: int | None = None
    commands_refused: int | None = None
    faults: list[str] = field(default_factory=list)
    # folding state
    _angle: float | None = None
    _angle_t_ns: int = 0
    _rate_window: tuple[int, int] | None = None  # (t_ns, count) at the start of the rate window
    _last_diag: tuple[int, dict[str, int]] | None = None


class Fleet:
    """Per-car rows from decoded telemetry; ``car_filter`` is a car id or ``*``."""

    def __init__(self, car_filter: str = "*", max_cars: int = MAX_CARS, evict_after_s: float = EVICT_S) -> None:
        self.car_filter = car_filter
        self.cars: dict[str, CarRow] = {}
        self.messages = 0
        self.malformed = 0
        self.evicted = 0
        self.restarts = 0  # rows reset because their car started a new run
        self.max_cars = max_cars
        self.evict_after_ns = int(evict_after_s * NS_PER_S)

    def expire(self, now_ns: int) -> int:
        """Drops the cars silent for ``evict_after_s`` (counted in ``evicted``); how many went."""
        silent = [c for c, r in self.cars.items() if now_ns - r.recv_ns > self.evict_after_ns]
        for c in silent:
            del self.cars[c]
        self.evicted += len(silent)
        return len(silent)

    def fold(self, key: str, payload: bytes, recv_ns: int) -> bool:
        """Fold one message; False (and counted in ``malformed``) when it was ignored as malformed."""
        self.messages += 1
        try:
            ok = self._fold(key, payload, recv_ns)
        except (TypeError, ValueError, KeyError, AttributeError, OverflowError):
            ok = False
        if not ok:
            self.malformed += 1
        return ok

    def rows(self) -> list[CarRow]:
        return [self.cars[c] for c in sorted(self.cars)]

    def _fold(self, key: str, payload: bytes, recv_ns: int) -> bool:
        parts = key.split("/")
        if len(parts) != 3 or parts[0] != "driftd" or parts[2] not in ("state", "diag", "event"):
            return False
        car, topic = parts[1], parts[2]
        if self.car_filter not in ("*", car):
            return True  # not ours: ignored, not malformed
        try:
            msg = msgpack.unpackb(payload, raw=False)
        except Exception:
            return False
        if not isinstance(msg, dict) or msg.get("schema") != SCHEMA or not _int(msg.get("t_ns")):
            return False
        if msg.setdefault("topic", topic) != topic:
            return False
        run_id = msg.get("run_id", "")
        if not isinstance(run_id, str) or len(run_id) > MAX_RUN_ID:
            return False
        if topic == "state":
            return self._state(car, msg, recv_ns)
        if topic == "diag":
            return self._diag(car, msg, recv_ns)
        return self._event(car, msg, recv_ns)

    def _row(self, car: str, msg: dict[str, Any]) -> CarRow:
        """The car's row for a valid message ``msg``; a new car in a full table evicts the one heard from least
        recently, and a message from another run than the row's (:meth:`_another_run`) resets the row: it keeps
        its place in the table (``recv_ns``), not what it had counted (counted in ``restarts``)."""
        row = self.cars.get(car)
        if row is not None and _another_run(row, msg):
            row = self.cars[car] = CarRow(car, recv_ns=row.recv_ns)
            self.restarts += 1
        if row is None:
            if len(self.cars) >= self.max_cars:
                del self.cars[min(self.cars, key=lambda c: self.cars[c].recv_ns)]
                self.evicted += 1
            row = self.cars[car] = CarRow(car)
        row.run_id = row.run_id or msg.get("run_id", "")
        return row

    def _state(self, car: str, msg: dict[str, Any], recv_ns: int) -> bool:
        nums = {}
        for k in STATE_NUMBERS:
            v = msg.get(k, math.nan)
            if not _num(v):
                return False
            nums[k] = float(v)
            if math.isinf(nums[k]):  # NaN means "not computed this tick"; an infinity is no value any car sends
                return False
        if not isinstance(msg.get("mode"), str) or not isinstance(msg.get("reason", ""), str):
            return False
        row = self._row(car, msg)
        t_ns = int(msg["t_ns"])
        # Cut at a bound here (memory), escaped at render (the terminal).
        row.mode, row.reason, row.recv_ns = msg["mode"][:MAX_TEXT], msg.get("reason", "")[:MAX_TEXT], recv_ns
        for k in ("beta_rad", "beta_ref_rad", "e_beta_rad", "radius_m", "r_ref_m", "centre_x_m", "centre_y_m",
                  "speed_m_s"):
            setattr(row, k, nums[k])
        row.state_count += 1
        if row._rate_window is None or t_ns < row._rate_window[0]:
            row._rate_window = (t_ns, row.state_count)
        elif t_ns - row._rate_window[0] >= NS_PER_S:
            t0, n0 = row._rate_window
            row.state_rate_hz = (row.state_count - n0) / ((t_ns - t0) / NS_PER_S)
            row._rate_window = (t_ns, row.state_count)
        self._circles(row, nums, t_ns, msg["mode"])
        row.t_ns = t_ns
        if msg["mode"] in ("fault", "estop") and row.reason:
            self._fault(row, row.reason)
        return True

    @staticmethod
    def _circles(row: CarRow, n: dict[str, float], t_ns: int, mode: str) -> None:
        x, y, cx, cy = n["x_m"], n["y_m"], n["centre_x_m"], n["centre_y_m"]
        if mode not in ("entry", "drift") or not all(math.isfinite(v) for v in (x, y, cx, cy)):
            row._angle = None
            return
        a = math.atan2(y - cy, x - cx)
        if row._angle is not None and 0 < t_ns - row._angle_t_ns <= NS_PER_S // 2:
            d = (a - row._angle + math.pi) % (2 * math.pi) - math.pi
            row.circles += abs(d) / (2 * math.pi)
        row._angle, row._angle_t_ns = a, t_ns

    def _diag(self, car: str, msg: dict[str, Any], recv_ns: int) -> bool:
        queue = msg.get("queue", {})
        accepted = queue.get("accepted", {}) if isinstance(queue, dict) else None
        if not isinstance(accepted, dict) or not all(isinstance(k, str) and _int(v) for k, v in accepted.items()):
            return False
        misses, dropped = msg.get("deadline_misses"), msg.get("telemetry_dropped")
        if (misses is not None and not _int(misses)) or (dropped is not None and not _int(dropped)):
            return False
        row = self._row(car, msg)
        row.recv_ns = recv_ns
        t_ns = int(msg["t_ns"])
        if row._last_diag is not None and t_ns > row._last_diag[0]:
            t0, prev = row._last_diag
            dt = (t_ns - t0) / NS_PER_S
            row.rates_hz = {src: (n - prev.get(src, 0)) / dt for src, n in sorted(accepted.items())}
        row._last_diag = (t_ns, dict(accepted))
        row.deadline_misses, row.telemetry_dropped = misses, dropped
        cmds = msg.get("commands")
        if isinstance(cmds, dict) and isinstance(cmds.get("refused"), dict):
            row.commands_refused = sum(v for v in cmds["refused"].values() if _int(v))
        if isinstance(msg.get("mode"), str) and row.state_count == 0:
            row.mode = msg["mode"][:MAX_TEXT]
        return True

    def _event(self, car: str, msg: dict[str, Any], recv_ns: int) -> bool:
        to, reason = msg.get("to"), msg.get("reason", "")
        if not isinstance(to, str) or not isinstance(reason, str):
            return False
        row = self._row(car, msg)
        row.recv_ns = recv_ns
        if to in ("fault", "estop"):
            self._fault(row, (reason or to)[:MAX_TEXT])
        return True

    @staticmethod
    def _fault(row: CarRow, reason: str) -> None:
        if reason not in row.faults[-1:]:
            row.faults.append(reason)
            del row.faults[:-MAX_FAULTS]


def _another_run(row: CarRow, msg: dict[str, Any]) -> bool:
    """``msg`` comes from another run of the car than ``row``: another ``run_id``, or, from a car that sends none,
    a ``state`` whose time went back more than :data:`RESTART_BACK_S`."""
    run_id = msg.get("run_id", "")
    if run_id or row.run_id:
        return run_id != row.run_id
    return msg.get("topic") == "state" and msg["t_ns"] < row.t_ns - RESTART_BACK_S * NS_PER_S


def _int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _num(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _f(v: float, fmt: str, field: str = "") -> str:
    """``v`` formatted; "-" when not known (NaN, None), "?" when outside ``PLAUSIBLE[field]`` (never a 300-digit
    number or a negative rate on the screen)."""
    if not isinstance(v, int | float) or isinstance(v, bool) or (isinstance(v, float) and math.isnan(v)):
        return "-"
    lo, hi = PLAUSIBLE.get(field, (-math.inf, math.inf))
    if not (math.isfinite(v) and lo <= v <= hi):
        return "?"
    return format(v, fmt)


def printable(text: str, max_chars: int) -> str:
    """``text`` safe to print on a terminal: every character that is not printable (controls such as ESC and CR,
    format characters such as bidi overrides, line separators) becomes a visible ``\\xNN``/``\\uNNNN`` escape,
    and the result is cut to ``max_chars`` ("~" marks the cut). A spoofed mode must not clear the screen."""
    out = "".join(ch if ch.isprintable() else _escape(ch) for ch in str(text)[:max_chars * 2])
    return out if len(out) <= max_chars else out[:max_chars - 1] + "~"


def _escape(ch: str) -> str:
    o = ord(ch)
    return f"\\x{o:02x}" if o < 0x100 else f"\\u{o:04x}" if o < 0x10000 else f"\\U{o:08x}"


# The diag queue counters' sources (hal.samples SOURCE names), in the dashboard's column order.
SOURCE_ORDER = (PoseSample.SOURCE, GyroSample.SOURCE, HeadingSample.SOURCE, AnchorFix.SOURCE, ActuatorFeedback.SOURCE)
_RATE_W = tuple(max(5, len(s)) for s in SOURCE_ORDER)  # column widths: the name or the rate, whichever is wider


LEGEND = ("total: over the car's current run (circles: since this dashboard first saw the run); rates: from diag; "
          "age: since its last message; (mode): stale")


def render(fleet: Fleet, now_ns: int, endpoint: str = "", waiting: str = "") -> str:
    """The dashboard as text (no terminal codes); ``waiting``: why there is no session yet (shown instead of the
    table's emptiness)."""
    head = (f"{'car':<10} {'mode':<9} {'circles':>7} {'beta':>7} {'e_beta':>7} {'r':>6} {'r_ref':>6} "
            f"{'centre':>13} {'speed':>6} {'state':>6}  "
            f"{' '.join(s.rjust(w) for s, w in zip(SOURCE_ORDER, _RATE_W, strict=True))} {'miss':>5} {'age':>5}  "
            "faults")
    units = (f"{'':<10} {'':<9} {'total':>7} {'rad':>7} {'rad':>7} {'m':>6} {'m':>6} {'x,y m':>13} {'m/s':>6} "
             f"{'Hz':>6}  {'rates from diag, Hz':>{sum(_RATE_W) + len(_RATE_W) - 1}} {'total':>5} {'s':>5}")
    lines = [f"driftd watch  {printable(endpoint, 200)}  cars {len(fleet.cars)}  (since this dashboard started: "
             f"messages {fleet.messages}  malformed {fleet.malformed}  evicted {fleet.evicted}  "
             f"new runs {fleet.restarts})", LEGEND, "", head, units]
    for r in fleet.rows():
        age_s = (now_ns - r.recv_ns) / NS_PER_S
        rates = " ".join(_f(r.rates_hz.get(s, math.nan), ".0f", "rate_hz").rjust(w)
                         for s, w in zip(SOURCE_ORDER, _RATE_W, strict=True))
        misses = _f(math.nan if r.deadline_misses is None else r.deadline_misses, "d", "deadline_misses")
        mode = printable(r.mode, MODE_CHARS)
        mode = mode if age_s < STALE_S else f"({mode})"
        faults = ",".join(printable(f, REASON_CHARS) for f in r.faults) or "-"
        centre = f"{_f(r.centre_x_m, '+.2f', 'centre_m')},{_f(r.centre_y_m, '+.2f', 'centre_m')}"
        lines.append(
            f"{printable(r.car, CAR_CHARS):<10} {mode:<9} {_f(r.circles, '7.1f', 'circles'):>7} "
            f"{_f(r.beta_rad, '+.3f', 'beta_rad'):>7} {_f(r.e_beta_rad, '+.3f', 'e_beta_rad'):>7} "
            f"{_f(r.radius_m, '.3f', 'radius_m'):>6} {_f(r.r_ref_m, '.3f', 'r_ref_m'):>6} {centre:>13} "
            f"{_f(r.speed_m_s, '.2f', 'speed_m_s'):>6} {_f(r.state_rate_hz, '.0f', 'state_rate_hz'):>6}  {rates} "
            f"{misses:>5} {age_s:5.1f}  {faults}")
    if waiting:
        lines.append(f"(waiting: {printable(waiting, 300)})")
    elif not fleet.cars:
        lines.append("(no car seen yet: waiting for one to publish on driftd/<car>/state)")
    return "\n".join(lines)


def client_config(connect: list[str]) -> Any:
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    conf.insert_json5("listen/endpoints", json.dumps([]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    # The car's own retry period: with zenoh's 1-4 s default a dashboard came back 1.4-1.9 s after the car did.
    conf.insert_json5("connect/retry", RECONNECT_RETRY)
    return conf


class Feed:
    """Zenoh subscriptions that append ``(key, payload, recv_ns)`` to a bounded deque (drop-oldest): the zenoh
    threads never wait for the dashboard. ``drain(fleet)`` folds what came in; ``arrived`` is set on each message."""

    def __init__(self, session: Any, car: str = "*", maxlen: int = 10_000) -> None:
        self.inbox: deque[tuple[str, bytes, int]] = deque(maxlen=maxlen)
        self.arrived = threading.Event()
        self._subs = [session.declare_subscriber(f"driftd/{car}/{topic}", self._on_sample)
                      for topic in ("state", "diag", "event")]

    def _on_sample(self, sample: Any) -> None:
        self.inbox.append((str(sample.key_expr), sample.payload.to_bytes(), _CLOCK.now_ns()))
        self.arrived.set()

    def drain(self, fleet: Fleet) -> int:
        n = 0
        while self.inbox:
            fleet.fold(*self.inbox.popleft())
            n += 1
        return n

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self._subs.clear()


def open_session(connect: list[str], stop: threading.Event, on_wait: Callable[[str], None],
                 timeout_s: float | None = None) -> Any:
    """A client session to ``connect``. While nothing answers there (no car, no router yet) ``on_wait(why)`` is
    told and the open is retried after 0.25 s doubling to 1 s (the car's own reconnect back-off), until ``stop`` is
    set or ``timeout_s`` has passed: None then. Any other failure (a malformed endpoint) raises ValueError with the
    one-line explanation."""
    import zenoh

    end_ns = None if timeout_s is None else _CLOCK.now_ns() + int(timeout_s * NS_PER_S)
    period_s = RECONNECT_INIT_MS / 1000
    while True:
        try:
            return zenoh.open(client_config(connect))
        except Exception as exc:  # zenoh's ZError
            why = explain(exc, connect_key="--connect")
            if not unreachable(exc):
                raise ValueError(why) from exc
            on_wait(why)
        left_s = math.inf if end_ns is None else (end_ns - _CLOCK.now_ns()) / NS_PER_S
        if left_s <= 0 or stop.wait(min(period_s, left_s)):
            return None
        period_s = min(2 * period_s, RECONNECT_MAX_MS / 1000)


def main(argv: list[str] | None = None) -> int:
    """``driftd watch``: exit 0 at Ctrl-C (or after ``--once``'s frame), 2 on a bad endpoint, or when ``--once``
    found nothing answering on it in its time."""
    import argparse

    p = argparse.ArgumentParser(prog="driftd watch", description="Live dashboard of every car on the bus; it waits "
                                "for a car or router to answer on the endpoint.")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="zenoh endpoint: a router or a daemon, repeatable (default tcp/127.0.0.1:7447)")
    p.add_argument("--car", default="*", help="one car id, or * for all (default)")
    p.add_argument("--refresh", type=float, default=5.0, metavar="HZ", help="redraws per second (default 5)")
    p.add_argument("--once", type=float, metavar="S",
                   help="print one frame after S seconds and exit (exit 2: nothing answered on the endpoint by then)")
    args = p.parse_args(argv)
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda signum, frame: stop.set()) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        return _watch(args, stop)
    finally:
        for sig, handler in previous.items():  # a caller in this process (a test) gets its own back
            signal.signal(sig, handler)


def _watch(args: Any, stop: threading.Event) -> int:
    """The dashboard's loop until ``stop`` (see :func:`main`)."""
    connect = args.connect or ["tcp/127.0.0.1:7447"]
    endpoint = " ".join(connect)
    fleet = Fleet(args.car)
    tty = sys.stdout.isatty()

    def draw(waiting: str = "") -> None:
        frame = render(fleet, _CLOCK.now_ns(), endpoint, waiting)
        sys.stdout.write(("\x1b[H\x1b[2J" if tty else "") + frame + "\n")
        sys.stdout.flush()

    waited: list[str] = []
    on_wait = waited.append if args.once is not None else (lambda why: draw(f"{why}; retrying, Ctrl-C stops"))
    t0_ns = _CLOCK.now_ns()
    try:
        session = open_session(connect, stop, on_wait, args.once)
    except ValueError as exc:
        print(f"driftd watch: {exc}", file=sys.stderr)
        return 2
    if session is None:
        if args.once is not None and waited:
            draw(waited[-1])
            return 2
        return 0
    feed = Feed(session, args.car)
    period = 1.0 / max(args.refresh, 0.5)
    try:
        if args.once is not None:
            stop.wait(max(args.once - (_CLOCK.now_ns() - t0_ns) / NS_PER_S, 0.0))
            feed.drain(fleet)
            draw()
            return 0
        while not stop.wait(period):
            feed.drain(fleet)
            fleet.expire(_CLOCK.now_ns())
            draw()
    finally:
        feed.close()
        session.close()
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
