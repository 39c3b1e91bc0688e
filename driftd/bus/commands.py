"""Commands over Zenoh: the request codec with its HMAC, the pure gate, and the queryable that feeds the pipeline.

Protocol (docs/telemetry.md, "Commands"): a query on ``driftd/<car>/cmd/<verb>`` whose payload is a msgpack map
``{verb, args, nonce, t_ns?, mac}``; ``mac`` is HMAC-SHA256 (hex) of :func:`canonical` under the key file's bytes.
The reply is a msgpack map ``{schema, car, verb, ok, mode, reason, t_ns}``.

Rules, in the order the gate applies them:

1. a payload longer than ``commands.max_payload_bytes`` is refused (``oversized``) before it is decoded;
2. ``estop`` is accepted whenever its payload is empty or a map whose ``verb`` (if any) is ``estop`` and whose
   ``args`` (if any) are empty: no MAC, no nonce needed (a stop is always safe to obey);
3. anything else must be a well-formed map (``malformed``) for a known verb (``unknown_verb``);
4. unless ``commands.allow_unauthenticated``, the MAC must verify (``unauthenticated``) and the nonce must be greater
   than the last accepted one (``replayed``): a verified nonce is consumed even when the controller then refuses
   the command.

Threads: zenoh calls :meth:`CommandServer._on_query` on one of its own threads and it never waits there. The gate
runs there (under a lock: it is cheap, and a flood of refusals then never reaches the event loop) and a refusal is
answered at once; an accepted command joins a bounded inbox that the asyncio loop drains between two control ticks
(``Daemon.command``: the next tick sees the new mode), e-stops first and coalesced; one replier thread sends the
replies of executed commands, so no network call ever runs on the control loop (and no zenoh thread is held by
it: behind 2000 e-stops a real one used to wait 260 ms for the 2000 round trips to the loop before it).
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import math
import os
import queue
import re
import stat
import threading
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack

from driftd import logs
from driftd.bus.telemetry import SCHEMA
from driftd.config import CommandParams
from driftd.files import read_regular
from hal.clock import MonotonicClock, wall_ns
from hal.units import NS_PER_S

VERBS = ("arm", "disarm", "start", "stop", "estop", "reset", "set_reference")
REFERENCE_ARGS: dict[str, type] = {"centre_x_m": float, "centre_y_m": float, "radius_m": float,
                                   "beta_ref_rad": float, "direction": str}
FIELDS = frozenset({"verb", "args", "nonce", "t_ns", "mac"})
DOMAIN = "driftd-cmd-v1"  # first element of the canonical form: a MAC for anything else never verifies here
NONCE_MAX = 2**64 - 1
KEY_MIN_BYTES = 16
_PLAIN_VERB = re.compile(r"[A-Za-z0-9_-]{1,64}")  # a key chunk with no wildcard or separator: safe to reply on
REFUSALS = ("oversized", "malformed", "unknown_verb", "unauthenticated", "stale", "replayed", "overloaded",
            "superseded", "no_answer", "internal")
_WATCH = MonotonicClock(spin_ns=0)  # real time for the reply deadlines (the loop's clock may be virtual)


class KeyFileError(OSError):
    """The HMAC key file is missing, unreadable, too open (group/other bits) or too short."""


def load_key(path: str | os.PathLike[str]) -> bytes:
    """The key: the file's bytes without surrounding whitespace (e.g. 64 hex characters from ``openssl rand -hex
    32``). Refused when the file is missing, not a regular file, readable or writable by group/others, or shorter
    than 16 bytes: every error names the file (and its mode)."""
    p = Path(path)
    try:
        st = p.stat()
    except FileNotFoundError:
        raise KeyFileError(f"commands.key_file {p}: missing (authenticated commands need it; create it with "
                           f"'openssl rand -hex 32 > {p} && chmod 600 {p}')") from None
    except OSError as exc:
        raise KeyFileError(f"commands.key_file {p}: cannot stat: {exc.strerror or exc}") from exc
    mode = stat.S_IMODE(st.st_mode)
    if not stat.S_ISREG(st.st_mode):
        raise KeyFileError(f"commands.key_file {p}: not a regular file")
    if mode & 0o077:
        raise KeyFileError(f"commands.key_file {p}: mode {mode:04o} lets group/others access the key; "
                           f"run 'chmod 600 {p}'")
    try:
        key = read_regular(p, 1 << 16).strip()  # bounded, regular files only (driftd/files.py): a key is ~64 bytes
    except OSError as exc:
        raise KeyFileError(f"commands.key_file {p}: cannot read: {exc.strerror or exc}") from exc
    if len(key) < KEY_MIN_BYTES:
        raise KeyFileError(f"commands.key_file {p}: key is {len(key)} bytes, at least {KEY_MIN_BYTES} needed")
    return key


def canonical(car: str, verb: str, args: Mapping[str, Any], nonce: int, t_ns: int | None) -> bytes:
    """What the MAC covers: msgpack of ``[DOMAIN, car, verb, nonce, t_ns or nil, [[key, value]... sorted by key]]``
    (ints in their shortest form, floats as float64, strings as str). The car id is in it, so a command signed for
    one car is refused by another sharing the key."""
    pairs = [[k, args[k]] for k in sorted(args)]
    return msgpack.packb([DOMAIN, car, verb, nonce, t_ns, pairs], use_bin_type=True)


def sign(key: bytes, car: str, verb: str, args: Mapping[str, Any], nonce: int, t_ns: int | None) -> str:
    return hmac.new(key, canonical(car, verb, args, nonce, t_ns), hashlib.sha256).hexdigest()


def encode_request(car: str, verb: str, args: Mapping[str, Any] | None = None, *, nonce: int,
                   key: bytes | None = None, t_ns: int | None = None) -> bytes:
    """A request payload (the client side); unsigned when ``key`` is None. A signed request carries ``t_ns``, the
    sender's wall clock now unless given (the car refuses one outside ``commands.max_age_s``)."""
    args = dict(args or {})
    if key is not None and t_ns is None:
        t_ns = wall_ns()
    msg: dict[str, Any] = {"verb": verb, "args": args, "nonce": nonce}
    if t_ns is not None:
        msg["t_ns"] = t_ns
    if key is not None:
        msg["mac"] = sign(key, car, verb, args, nonce, t_ns)
    return msgpack.packb(msg, use_bin_type=True)


@dataclass(frozen=True, slots=True)
class Decision:
    """The gate's verdict. ``refusal`` is the counter name (one of :data:`REFUSALS`) when not accepted."""

    accepted: bool
    verb: str
    args: dict[str, Any] = field(default_factory=dict)
    reason: str = ""
    refusal: str = ""
    authenticated: bool = False


def _refuse(verb: str, refusal: str, reason: str) -> Decision:
    return Decision(False, verb, {}, reason, refusal)


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_mac(v: Any) -> bool:
    return isinstance(v, str) and len(v) == 64 and all(c in "0123456789abcdefABCDEF" for c in v)


class CommandGate:
    """Pure and synchronous: ``check(verb, payload)`` -> :class:`Decision`. Keeps the last accepted nonce and the
    counters; one lock makes it safe to call from several zenoh threads."""

    def __init__(self, params: CommandParams, car_id: str, key: bytes | None,
                 wall_ns: Callable[[], int] = wall_ns) -> None:
        if key is None and not params.allow_unauthenticated:
            raise ValueError("commands: a key is required unless commands.allow_unauthenticated")
        self.params = params
        self.car_id = car_id
        self.key = key
        self._wall_ns = wall_ns
        self.boot_wall_ns = wall_ns()  # a command signed before this gate existed was meant for an earlier boot
        self.last_nonce = 0
        self.received = 0
        self.accepted: dict[str, int] = {}
        self.refused: dict[str, int] = {r: 0 for r in REFUSALS}
        self._lock = threading.Lock()

    def check(self, verb: str, payload: bytes) -> Decision:
        with self._lock:
            self.received += 1
            d = self._check(verb, payload)
            if d.accepted:
                self.accepted[d.verb] = self.accepted.get(d.verb, 0) + 1
            else:
                self.refused[d.refusal] = self.refused.get(d.refusal, 0) + 1
            return d

    def count(self, refusal: str, n: int = 1) -> None:
        with self._lock:
            self.refused[refusal] = self.refused.get(refusal, 0) + n

    def counters(self) -> dict[str, Any]:
        with self._lock:
            return {"received": self.received, "accepted": dict(self.accepted), "refused": dict(self.refused),
                    "last_nonce": self.last_nonce}

    def _check(self, verb: str, payload: bytes) -> Decision:
        limit = self.params.max_payload_bytes
        if len(payload) > limit:
            return _refuse(verb, "oversized", f"payload of {len(payload)} bytes exceeds {limit}")
        msg: Any = {}
        if payload:
            try:
                msg = msgpack.unpackb(payload, raw=False, strict_map_key=True, use_list=True)
            except Exception as exc:
                return _refuse(verb, "malformed", f"not msgpack: {type(exc).__name__}")
        if not isinstance(msg, dict):
            return _refuse(verb, "malformed", f"payload is a {type(msg).__name__}, not a map")
        if verb == "estop":
            return self._estop(msg)
        if verb not in VERBS:
            return _refuse(verb, "unknown_verb", f"unknown verb {verb!r} (verbs: {', '.join(VERBS)})")
        problem = self._shape(verb, msg)
        if problem:
            return _refuse(verb, "malformed", problem)
        args = dict(msg.get("args") or {})
        nonce, t_ns, mac = msg.get("nonce"), msg.get("t_ns"), msg.get("mac")
        authenticated = False
        if self.key is not None and mac is not None and nonce is not None:
            want = sign(self.key, self.car_id, verb, args, nonce, t_ns)
            authenticated = hmac.compare_digest(want, mac.lower())
        if not self.params.allow_unauthenticated:
            if mac is None or nonce is None:
                return _refuse(verb, "unauthenticated", "mac and nonce required")
            if not authenticated:
                return _refuse(verb, "unauthenticated", "mac does not verify")
        if authenticated:
            stale = self._staleness(t_ns)
            if stale:
                return _refuse(verb, "stale", stale)
            if nonce <= self.last_nonce:
                return _refuse(verb, "replayed", f"nonce {nonce} is not greater than the last accepted")
            self.last_nonce = nonce
        return Decision(True, verb, _typed(args), "", "", authenticated)

    def _staleness(self, t_ns: int | None) -> str:
        """Why a signed command's ``t_ns`` (the sender's wall clock) is not fresh, or "": within
        ``commands.max_age_s`` of the car's wall clock, and not before this daemon started (the last nonce is kept in
        memory only: without this a command captured before a restart could be replayed once after it)."""
        max_age_s = self.params.max_age_s
        if max_age_s <= 0:
            return ""
        if t_ns is None:
            return "t_ns (the sender's wall clock, ns) is required in a signed command"
        age_s = (self._wall_ns() - t_ns) / NS_PER_S
        if abs(age_s) > max_age_s:
            when = f"{age_s:.1f} s ago" if age_s > 0 else f"{-age_s:.1f} s in the future"
            return (f"signed {when} by the car's clock, beyond commands.max_age_s {max_age_s:g} s (a replay, or "
                    "the two clocks differ: sync them)")
        if t_ns < self.boot_wall_ns:
            return f"signed {(self.boot_wall_ns - t_ns) / NS_PER_S:.3f} s before this daemon started"
        return ""

    def _estop(self, msg: dict[str, Any]) -> Decision:
        if msg.get("verb", "estop") != "estop":
            return _refuse("estop", "malformed", f"verb {msg.get('verb')!r} sent to the estop key")
        if msg.get("args"):
            return _refuse("estop", "malformed", "estop takes no arguments")
        # A valid signature still consumes its nonce (so it cannot be replayed as proof of anything later).
        nonce, mac = msg.get("nonce"), msg.get("mac")
        authenticated = False
        if self.key is not None and _is_int(nonce) and _is_mac(mac):
            t_ns = msg.get("t_ns") if _is_int(msg.get("t_ns")) else None
            authenticated = hmac.compare_digest(sign(self.key, self.car_id, "estop", {}, nonce, t_ns), mac.lower())
            if authenticated and nonce > self.last_nonce:
                self.last_nonce = nonce
        return Decision(True, "estop", {}, "", "", authenticated)

    def _shape(self, verb: str, msg: dict[str, Any]) -> str:
        unknown = set(msg) - FIELDS
        if unknown:
            return f"unknown fields {sorted(map(str, unknown))}"
        if msg.get("verb") != verb:
            return f"verb field {msg.get('verb')!r} does not match the key's verb {verb!r}"
        nonce = msg.get("nonce")
        if nonce is not None and not (_is_int(nonce) and 0 < nonce <= NONCE_MAX):
            return f"nonce must be an integer in 1..2^64-1, got {nonce!r}"
        t_ns = msg.get("t_ns")
        if t_ns is not None and not _is_int(t_ns):
            return f"t_ns must be an integer, got {t_ns!r}"
        mac = msg.get("mac")
        if mac is not None and not _is_mac(mac):
            return "mac must be 64 hex characters"
        args = msg.get("args")
        if args is None:
            return ""
        if not isinstance(args, dict):
            return f"args must be a map, got {type(args).__name__}"
        if verb != "set_reference":
            return f"{verb} takes no arguments" if args else ""
        for k, v in args.items():
            want = REFERENCE_ARGS.get(k)
            if want is None:
                return f"unknown set_reference argument {k!r} (known: {', '.join(REFERENCE_ARGS)})"
            if want is float and not ((_is_int(v) or isinstance(v, float)) and math.isfinite(v)):
                return f"set_reference {k} must be a finite number, got {v!r}"
            if want is str and not isinstance(v, str):
                return f"set_reference {k} must be a string, got {v!r}"
        return ""


def _typed(args: dict[str, Any]) -> dict[str, Any]:
    return {k: float(v) if REFERENCE_ARGS.get(k) is float else v for k, v in args.items()}


class _RateLimitedLog:
    """At most one warning per refusal kind per ``interval_ns`` of the injected clock; the rest are counted and
    reported with the next one (``suppressed``)."""

    def __init__(self, log: Any, now_ns: Callable[[], int], interval_ns: int = 1_000_000_000) -> None:
        self.log, self.now_ns, self.interval_ns = log, now_ns, interval_ns
        self._last: dict[str, int] = {}
        self._suppressed: dict[str, int] = {}
        self._lock = threading.Lock()

    def refused(self, d: Decision) -> None:
        now = self.now_ns()
        with self._lock:
            last = self._last.get(d.refusal)
            if last is not None and now - last < self.interval_ns:
                self._suppressed[d.refusal] = self._suppressed.get(d.refusal, 0) + 1
                return
            self._last[d.refusal] = now
            suppressed = self._suppressed.pop(d.refusal, 0)
        self.log.warning("command_refused", verb=d.verb[:40], refusal=d.refusal, reason=d.reason[:200],
                         suppressed=suppressed)


@dataclass(slots=True, eq=False)
class _Request:
    """An accepted command on its way to the loop: the zenoh query it answers, the gate's decision, and the
    watcher's monotonic time by which it must be answered (``no_answer`` after). ``answered`` is set, under the
    server's lock, by whoever replies first (the replier thread or the close)."""

    query: Any
    decision: Decision
    deadline_ns: int
    answered: bool = False


class CommandServer:
    """The queryable ``driftd/<car>/cmd/*`` on an open zenoh session.

    ``apply(verb, now_ns, args) -> CommandResult`` is ``Daemon.command``: it is only ever called on the asyncio
    loop passed to :meth:`open`. ``mode()`` is read from the zenoh thread for refusal replies (a snapshot).
    ``reply_timeout_s``: real time within which the loop must have executed an accepted command (``no_answer``
    after).

    No zenoh thread ever waits for the loop: the gate runs on the zenoh thread and a refusal is answered there
    (counted, rate-limited log, one reply); an accepted command joins a FIFO inbox (at most
    ``commands.max_pending`` commands other than e-stops: past that ``overloaded``) and the thread returns. The loop
    drains the inbox one command per callback (so the control tick interleaves), except that an e-stop in the
    inbox is executed at once, ahead of everything: one ``apply("estop")`` for every e-stop waiting, and every
    command that arrived before the last of them is answered ``superseded`` without being executed (it would
    otherwise run after the e-stop, a ``reset`` undoing it). Replies to executed commands are sent by one replier
    thread, never on the loop.
    """

    def __init__(self, params: CommandParams, car_id: str, now_ns: Callable[[], int],
                 apply: Callable[[str, int, dict[str, Any]], Any], mode: Callable[[], str], *,
                 key: bytes | None = None, reply_timeout_s: float = 1.0) -> None:
        self.gate = CommandGate(params, car_id, key)
        self.car_id = car_id
        self.key_expr = f"driftd/{car_id}/cmd/*"
        self._now_ns = now_ns
        self._apply = apply
        self._mode = mode
        self.reply_timeout_s = reply_timeout_s
        self.log = logs.get("commands")
        self._refusal_log = _RateLimitedLog(self.log, now_ns)
        self._loop: Any = None
        self._queryables: list[Any] = []  # on the telemetry session, and on the operator session if any
        self._operator_session: Any = None
        self._lock = threading.Lock()
        self._inbox: deque[_Request] = deque()  # accepted, not yet taken by the loop, arrival order
        self._inbox_commands = 0  # of which not e-stops (bounded by max_pending)
        self._inbox_estops = 0
        self._drain_scheduled = False
        self._waiting: deque[_Request] = deque()  # accepted, maybe not yet answered, arrival (= deadline) order
        self._outbox: queue.SimpleQueue[tuple[list[_Request], dict[str, Any]] | None] = queue.SimpleQueue()
        self._replier: threading.Thread | None = None
        self._closing = False
        self.executed_ok = 0
        self.executed_refused = 0
        self.estop_applies = 0  # apply("estop") calls: one per batch of e-stops waiting together

    @classmethod
    def from_config(cls, params: CommandParams, car_id: str, now_ns: Callable[[], int],
                    apply: Callable[[str, int, dict[str, Any]], Any], mode: Callable[[], str]) -> CommandServer:
        """Loads the key file when one is configured (and always when authentication is required): raises
        :class:`KeyFileError` naming the file and its mode."""
        key = None
        if params.key_file or not params.allow_unauthenticated:
            if not params.key_file:
                raise KeyFileError("commands.key_file: not set, and commands.allow_unauthenticated is false")
            key = load_key(params.key_file)
        return cls(params, car_id, now_ns, apply, mode, key=key)

    @classmethod
    def for_daemon(cls, daemon: Any, session: Any) -> CommandServer:
        """Opened on ``session`` (the telemetry's) and the running loop (call inside ``Daemon.run``); commands go to
        ``Daemon.command``, the one way into the pipeline (which tells the observers)."""
        import asyncio

        server = cls.from_config(daemon.cfg.commands, daemon.cfg.car.id, daemon.clock.now_ns, daemon.command,
                                 daemon.pipeline.mode)
        server.open(session, asyncio.get_running_loop())
        if daemon.cfg.commands.listen:
            try:
                server.open_operator_session(daemon.cfg.telemetry, daemon.cfg.commands.listen)
            except OSError:
                server.close()
                raise
        return server

    def open_operator_session(self, telemetry: Any, listen: tuple[str, ...]) -> None:
        """A second zenoh session (peer, ``listen`` only, nothing published) with the same queryable: zenoh counts
        pending connections per session runtime, so idle connections flooding ``telemetry.listen`` do not reach
        this one's ``accept_pending`` (give it an interface or port only operators can reach)."""
        import resource

        import zenoh

        from driftd.bus.telemetry import fd_budget_problem, zenoh_config
        from driftd.bus.zenoh_errors import explain

        problem = fd_budget_problem(telemetry, 2, resource.getrlimit(resource.RLIMIT_NOFILE)[0])
        if problem:
            raise OSError(f"{problem} (commands.listen opens a second session)")
        try:
            self._operator_session = zenoh.open(zenoh_config(telemetry, mode="peer", listen=listen, connect=()))
            self._queryables.append(self._operator_session.declare_queryable(self.key_expr, self._on_query))
        except Exception as exc:  # zenoh's ZError
            raise OSError(f"operator session not opened: {explain(exc, '[commands] listen')}") from exc
        self.log.info("commands_operator_listen", listen=list(listen))

    def open(self, session: Any, loop: Any) -> None:
        self.attach(loop)
        try:
            self._queryables.append(session.declare_queryable(self.key_expr, self._on_query))
        except Exception as exc:  # zenoh's ZError
            raise OSError(f"zenoh queryable {self.key_expr} not declared: {exc}") from exc
        self.log.info("commands_open", key_expr=self.key_expr, authenticated=self.gate.key is not None,
                      allow_unauthenticated=self.gate.params.allow_unauthenticated)

    def attach(self, loop: Any) -> None:
        """Serve commands onto ``loop`` (without a zenoh session: the tests feed :meth:`_on_query` themselves)."""
        self._loop = loop
        if self._replier is None:
            self._replier = threading.Thread(target=self._replier_main, name="driftd-cmd-reply", daemon=True)
            self._replier.start()

    def close(self) -> None:
        """Answers every command still waiting (``daemon stopping``), sends the replies due, then undeclares the
        queryable."""
        with self._lock:
            self._closing = True
            left = [r for r in self._waiting if not r.answered]
        self._outbox.put((left, {"ok": False, "mode": self._safe_mode(), "reason": "daemon stopping", "t_ns": None}))
        self._outbox.put(None)
        if self._replier is not None:
            self._replier.join(5.0)
        queryables, self._queryables = self._queryables, []
        for q in queryables:
            try:
                q.undeclare()
            except Exception as exc:
                self.log.warning("commands_undeclare_failed", error=str(exc))
        session, self._operator_session = self._operator_session, None
        if session is not None:
            with contextlib.suppress(Exception):
                session.close()

    def counters(self) -> dict[str, Any]:
        """For ``diag``: received, accepted by verb, refused by kind, executed ok/refused, the last nonce."""
        c = self.gate.counters()
        c["executed_ok"], c["executed_refused"] = self.executed_ok, self.executed_refused
        return c

    # ------------------------------------------------------------------------------------------- zenoh threads

    def _on_query(self, query: Any) -> None:
        """Zenoh thread. Never raises and never waits for the loop: a failure is counted and logged."""
        try:
            key = str(query.key_expr)
            verb = key.rsplit("/", 1)[-1]
            payload = query.payload.to_bytes() if query.payload is not None else b""
            d = self.gate.check(verb, payload)
            if d.accepted:
                refusal = self._enqueue(query, d)
                if not refusal:
                    return  # answered by the replier once the loop has executed it
                d = _refuse(d.verb, *refusal)
                self.gate.count(d.refusal)
            self._refusal_log.refused(d)
            self._send(query, d.verb, {"ok": False, "mode": self._safe_mode(),
                                       "reason": f"{d.refusal}: {d.reason}", "t_ns": None})
        except Exception as exc:
            self.gate.count("internal")
            self.log.error("command_reply_failed", error=f"{type(exc).__name__}: {exc}")
            with contextlib.suppress(Exception):  # already finalised
                query.drop()

    def _enqueue(self, query: Any, d: Decision) -> tuple[str, str] | None:
        """Into the inbox, the loop woken once per drain: None, or the (refusal, reason) that kept it out."""
        estop = d.verb == "estop"
        with self._lock:
            if self._closing or self._loop is None:
                return ("no_answer", "daemon stopping")
            if not estop and self._inbox_commands >= self.gate.params.max_pending:
                return ("overloaded", f"{self._inbox_commands} commands already wait for the control loop "
                                      f"(commands.max_pending); an estop is always taken")
            req = _Request(query, d, _WATCH.now_ns() + int(self.reply_timeout_s * NS_PER_S))
            while self._waiting and self._waiting[0].answered:
                self._waiting.popleft()
            first = not self._waiting  # the replier may be waiting without a deadline: wake it
            self._inbox.append(req)
            self._waiting.append(req)
            if estop:
                self._inbox_estops += 1
            else:
                self._inbox_commands += 1
            wake, self._drain_scheduled = not self._drain_scheduled, True
        if wake:
            with contextlib.suppress(RuntimeError):  # the loop is closed: the close answers it
                self._loop.call_soon_threadsafe(self._drain)
        if first:
            self._outbox.put(([], {}))  # wakes the replier to watch this deadline
        return None

    def _send(self, query: Any, verb: str, body: dict[str, Any]) -> None:
        try:
            query.reply(self.reply_key(verb), msgpack.packb(self._reply(verb, body), use_bin_type=True))
        finally:
            with contextlib.suppress(Exception):  # already finalised
                query.drop()

    def _replier_main(self) -> None:
        """Sends the replies the loop hands over, and ``no_answer`` to a request past its deadline."""
        while True:
            timeout_s = self._next_deadline_s()
            try:
                item = self._outbox.get(timeout=timeout_s)
            except queue.Empty:
                self._expire()
                continue
            if item is None:
                return
            requests, body = item
            for req in self._claim(requests):
                self._send_safely(req, body)

    def _claim(self, requests: list[_Request]) -> list[_Request]:
        """The requests nobody answered yet, now marked answered (the first replier wins)."""
        with self._lock:
            mine = [r for r in requests if not r.answered]
            for r in mine:
                r.answered = True
            while self._waiting and self._waiting[0].answered:
                self._waiting.popleft()
        return mine

    def _next_deadline_s(self) -> float | None:
        with self._lock:
            while self._waiting and self._waiting[0].answered:
                self._waiting.popleft()
            if not self._waiting:
                return None
            return max(0.0, (self._waiting[0].deadline_ns - _WATCH.now_ns()) / NS_PER_S)

    def _expire(self) -> None:
        now = _WATCH.now_ns()
        with self._lock:
            late = [r for r in self._waiting if not r.answered and r.deadline_ns <= now]
        for req in self._claim(late):
            self.gate.count("no_answer")
            self.log.warning("command_no_answer", verb=req.decision.verb)
            self._send_safely(req, {"ok": False, "mode": self._safe_mode(), "t_ns": None,
                                    "reason": f"no_answer: the control loop did not answer within "
                                              f"{self.reply_timeout_s} s"})

    def _send_safely(self, req: _Request, body: dict[str, Any]) -> None:
        try:
            self._send(req.query, req.decision.verb, body)
        except Exception as exc:
            self.gate.count("internal")
            self.log.error("command_reply_failed", error=f"{type(exc).__name__}: {exc}")

    # ------------------------------------------------------------------------------------------------- the loop

    def _drain(self) -> None:
        """Loop. Every e-stop waiting (and everything before the last of them), or else one command; called again
        while the inbox is not empty, so a tick that falls due runs in between."""
        with self._lock:
            if self._closing:  # answered "daemon stopping" already; the final command has been sent
                return
            if self._inbox_estops:
                last = max(i for i, r in enumerate(self._inbox) if r.decision.verb == "estop")
                batch = [self._inbox.popleft() for _ in range(last + 1)]
                self._inbox_estops, self._inbox_commands = 0, len(self._inbox)  # only commands after it remain
            else:
                batch = [self._inbox.popleft()] if self._inbox else []
                self._inbox_commands -= len(batch)
            again = self._drain_scheduled = bool(self._inbox)
        if batch and batch[-1].decision.verb == "estop":
            self._estops(batch)
        elif batch and not batch[0].answered:  # past its deadline: too late to act (the reply already said so)
            self._execute(batch[0].decision.verb, batch[0].decision.args, batch)
        if again:
            self._loop.call_soon(self._drain)

    def _estops(self, batch: list[_Request]) -> None:
        estops = [r for r in batch if r.decision.verb == "estop"]
        superseded = [r for r in batch if r.decision.verb != "estop"]
        self.estop_applies += 1
        self._execute("estop", {}, estops)
        if superseded:
            self.gate.count("superseded", len(superseded))
            self._outbox.put((superseded, {"ok": False, "mode": self._safe_mode(), "t_ns": None,
                                           "reason": "superseded: an estop arrived before it was executed"}))

    def _execute(self, verb: str, args: dict[str, Any], requests: list[_Request]) -> None:
        """Loop: one ``apply`` for ``requests`` (one command, or e-stops that waited together); their replies go
        to the replier thread."""
        now = self._now_ns()
        try:
            res = self._apply(verb, now, args)
            out = {"ok": bool(res.ok), "mode": str(res.mode), "reason": res.reason, "t_ns": now}
        except Exception as exc:
            self.gate.count("internal")
            self.log.error("command_failed", verb=verb, error=f"{type(exc).__name__}: {exc}")
            out = {"ok": False, "mode": self._safe_mode(), "reason": f"internal: {type(exc).__name__}", "t_ns": now}
        if out["ok"]:
            self.executed_ok += len(requests)
        else:
            self.executed_refused += len(requests)
        self.log.info("command", verb=verb, ok=out["ok"], mode=out["mode"], reason=out["reason"],
                      authenticated=any(r.decision.authenticated for r in requests), requests=len(requests))
        self._outbox.put((requests, out))

    def reply_key(self, verb: str) -> str:
        """Where the reply goes: ``driftd/<this car>/cmd/<verb>``, a concrete key that intersects every query this
        queryable matched (``driftd/*/cmd/estop`` included: zenoh drops a reply whose key does not intersect the
        query's, which is how a wildcard query went unanswered); ``.../cmd/unknown`` when the verb chunk is not a
        plain word (a wildcard verb, already refused as ``unknown_verb``)."""
        plain = _PLAIN_VERB.fullmatch(verb) is not None
        return f"driftd/{self.car_id}/cmd/{verb if plain else 'unknown'}"

    def _reply(self, verb: str, body: dict[str, Any]) -> dict[str, Any]:
        return {"schema": SCHEMA, "car": self.car_id, "verb": verb[:64], **body}

    def _safe_mode(self) -> str:
        try:
            return str(self._mode())
        except Exception:
            return "unknown"


def decode_reply(payload: bytes) -> dict[str, Any]:
    """A reply map, or ValueError naming what was wrong."""
    try:
        msg = msgpack.unpackb(payload, raw=False)
    except Exception as exc:
        raise ValueError(f"reply is not msgpack: {type(exc).__name__}") from exc
    if not isinstance(msg, dict) or "ok" not in msg:
        raise ValueError(f"reply is not a reply map: {msg!r:.80}")
    return msg
