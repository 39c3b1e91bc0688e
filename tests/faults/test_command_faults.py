"""Fault rows, group "bus": a command flood and malformed Zenoh payloads on the command key, at steady drift.

The daemon runs in virtual time with telemetry off; a :class:`CommandServer` (the real one: gate, refusal log,
hand-off to the loop, replies) is attached to its pipeline and fed through ``_on_query``, the callback zenoh calls
on its own threads, with stand-in query objects. Flood: at one tick, virtual time is held while four "zenoh
threads" deliver thousands of requests (unsigned, garbage, oversized, replayed, and signed ones that are executed),
then an unsigned e-stop; time resumes only when every request has been answered, so the whole flood lands between
two ticks. Measured: the next tick's mode (the e-stop's latency), the tick spacing around the flood, every request
counted by kind, and the loop time the executed commands took (real, informational).
"""

from __future__ import annotations

import asyncio
import itertools
import threading
import time
from typing import Any

import msgpack
from daemon_kit import DaemonRun, driven_without_fresh_estimate
from fault_matrix import Row

from driftd.bus.commands import CommandServer, encode_request, sign
from driftd.config import load
from driftd.observers import TickHook
from driftd.runtime import Daemon
from hal.clock import VirtualClock, run
from hal.units import NS_PER_S

KEY = b"fault-matrix-command-key-32bytes"
PERIOD_NS = 10_000_000


class _Payload:
    def __init__(self, data: bytes | None, broken: bool = False) -> None:
        self.data, self.broken = data, broken

    def to_bytes(self) -> bytes:
        if self.broken:
            raise RuntimeError("payload buffer gone")
        return self.data or b""


class FakeQuery:
    """What zenoh hands the queryable callback: ``key_expr``, ``payload`` (or None), ``reply``, ``drop``."""

    def __init__(self, key: str, data: bytes | None, *, broken: bool = False, reply_fails: bool = False,
                 no_payload: bool = False) -> None:
        self.key_expr = key
        self.payload = None if no_payload else _Payload(data, broken)
        self.reply_fails = reply_fails
        self.replies: list[dict[str, Any]] = []

    def reply(self, key: str, data: bytes) -> None:
        if self.reply_fails:
            raise RuntimeError("session closed under the reply")
        self.replies.append(msgpack.unpackb(data, raw=False))

    def drop(self) -> None:
        pass


def _key(verb: str) -> str:
    return f"driftd/sim/cmd/{verb}"


class Harness:
    """The simulated daemon plus a CommandServer on its pipeline; ``at_s`` -> ``action(harness)`` on the loop."""

    def __init__(self, duration_s: float, at_s: float, action: Any, max_pending: int = 16) -> None:
        cfg = load(None, {"telemetry": {"enabled": False}})
        self.params = cfg.commands.__class__(allow_unauthenticated=False, key_file="unused",
                                             max_payload_bytes=cfg.commands.max_payload_bytes, max_pending=max_pending)
        self.daemon = Daemon(cfg, VirtualClock(), seed=1, duration_s=duration_s)
        self.run = DaemonRun(daemon=self.daemon, summary={})
        self.server: CommandServer | None = None
        self.at_ns = int(at_s * NS_PER_S)
        self.action = action
        self.acted_at: int | None = None  # index of the first step after the action
        self.apply_ns: list[int] = []  # real time each executed command took on the loop
        self.daemon.observers.append(TickHook(self._hook))

    def _hook(self, step: Any) -> None:
        d = self.daemon
        self.run.steps.append(step)
        if self.server is None:
            self.server = CommandServer(self.params, d.cfg.car.id, d.clock.now_ns, self._timed_apply(d),
                                        d.pipeline.mode, key=KEY, reply_timeout_s=30.0)
            self.server.attach(asyncio.get_running_loop())
        if self.acted_at is None and step.t_ns - d.t_start_ns >= self.at_ns:
            self.acted_at = len(self.run.steps)
            self.action(self)

    def _timed_apply(self, daemon: Daemon) -> Any:
        def apply(verb: str, now_ns: int, args: dict[str, Any]) -> Any:
            t0 = time.perf_counter_ns()
            try:
                return daemon.command(verb, now_ns, args)
            finally:
                self.apply_ns.append(time.perf_counter_ns() - t0)
        return apply

    def go(self) -> DaemonRun:
        self.run.summary = run(self.daemon.run(), self.daemon.clock)
        if self.server is not None:
            self.server.close()  # joins the replier thread: every reply has been sent
        return self.run

    # -- holding virtual time while real threads talk to the loop --------------------------------------------
    def hold_time_until_done(self, work: Any) -> None:
        """Freeze the virtual clock, run ``work()`` on a thread; the loop keeps serving call_soon_threadsafe
        hand-offs meanwhile and time resumes once ``work`` returned (so it all happens within one tick)."""
        clock, loop = self.daemon.clock, asyncio.get_running_loop()
        clock.advance = lambda dt_ns: None  # the virtual selector's jump becomes a no-op: the loop polls

        def thaw() -> None:
            del clock.advance

        def body() -> None:
            try:
                work()
            finally:
                loop.call_soon_threadsafe(thaw)

        threading.Thread(target=body, name="zenoh-flood", daemon=True).start()


def _send_all(server: CommandServer, queries: list[FakeQuery]) -> None:
    for q in queries:
        server._on_query(q)


N_UNSIGNED, N_GARBAGE, N_BIG, N_REPLAY, N_SIGNED = 1500, 1000, 300, 600, 600


def _flood(h: Harness) -> None:
    server = h.server
    assert server is not None
    replayed = encode_request("sim", "arm", nonce=1, key=KEY)  # accepted once before the flood: replays from here
    server._on_query(FakeQuery(_key("arm"), b"\xc1"))  # a warm-up refusal on the loop thread itself
    h.pre = server.counters()
    unsigned = [FakeQuery(_key(("arm", "start", "reset")[i % 3]), encode_request("sim", "start", nonce=i + 1))
                for i in range(N_UNSIGNED)]
    for q in unsigned:  # the verb field must match the key: make the unsigned ones well-formed
        verb = q.key_expr.rsplit("/", 1)[1]
        q.payload = _Payload(encode_request("sim", verb, nonce=7))
    garbage = [FakeQuery(_key("set_reference"), b"\xc1" + bytes([i % 256]) * (i % 50)) for i in range(N_GARBAGE)]
    big = [FakeQuery(_key("stop"), b"\x00" * (server.gate.params.max_payload_bytes + 1)) for _ in range(N_BIG)]
    replays = [FakeQuery(_key("arm"), replayed) for _ in range(N_REPLAY)]
    ref = h.daemon.pipeline.reference()  # the current circle: executing it changes nothing, it only costs time
    args = {"centre_x_m": ref[0], "centre_y_m": ref[1], "radius_m": ref[2]}
    signed = [FakeQuery(_key("set_reference"), encode_request("sim", "set_reference", args, nonce=100 + i, key=KEY))
              for i in range(N_SIGNED)]
    estop = FakeQuery(_key("estop"), b"")
    h.queries = {"unsigned": unsigned, "garbage": garbage, "big": big, "replays": replays, "signed": signed,
                 "estop": [estop]}

    def work() -> None:
        server._on_query(FakeQuery(_key("arm"), replayed))  # the nonce the replays reuse, executed once
        threads = [threading.Thread(target=_send_all, args=(server, part), name=f"zenoh-{i}")
                   for i, part in enumerate((unsigned, garbage + big, replays, signed))]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        h.estop_sent_at = len(h.run.steps)
        server._on_query(estop)

    h.hold_time_until_done(work)


def test_command_flood_is_counted_ticks_keep_their_period_and_estop_acts_next_tick(fault_row):
    h = Harness(2.5, 1.5, _flood, max_pending=N_SIGNED + 1)  # every signed one fits in the inbox
    r = h.go()
    server, steps = h.server, r.steps
    assert server is not None and h.acted_at is not None
    c = server.counters()
    total = N_UNSIGNED + N_GARBAGE + N_BIG + N_REPLAY + N_SIGNED + 2  # + the first arm and the e-stop
    assert c["received"] - h.pre["received"] == total
    refused = {k: c["refused"][k] - h.pre["refused"][k] for k in c["refused"]}
    # Signed commands still in the inbox when the e-stop came are answered "superseded", never executed after it.
    superseded = [q for q in h.queries["signed"] if q.replies[0]["reason"].startswith("superseded")]
    assert refused == {"oversized": N_BIG, "malformed": N_GARBAGE, "unknown_verb": 0,
                       "unauthenticated": N_UNSIGNED, "stale": 0, "replayed": N_REPLAY, "overloaded": 0,
                       "superseded": len(superseded), "no_answer": 0, "internal": 0}
    assert c["accepted"] == {"arm": 1, "set_reference": N_SIGNED, "estop": 1}
    assert c["last_nonce"] == 100 + N_SIGNED - 1
    assert c["executed_ok"] + c["executed_refused"] == 1 + N_SIGNED - len(superseded) + 1
    for name, qs in h.queries.items():  # every request got exactly one reply
        assert all(len(q.replies) == 1 for q in qs), name
        ok = [q for q in qs if q.replies[0]["ok"] is True]
        assert len(ok) == {"signed": N_SIGNED - len(superseded), "estop": 1}.get(name, 0), name
    # The flood sat between two ticks: the spacing never broke, no tick was missed, and the one after is e-stop.
    ts = [s.t_ns for s in steps]
    assert all(abs(b - a - PERIOD_NS) <= 1_000 for a, b in itertools.pairwise(ts))  # asyncio's float timers: +-1 ns
    assert all(s.output.diagnostics is not None for s in steps)
    assert h.estop_sent_at == h.acted_at  # no tick ran while the flood was being served
    before, after = steps[h.acted_at - 1], steps[h.acted_at]
    assert before.mode == "drift" and after.mode == "estop" and after.command.brake
    estop_t = h.queries["estop"][0].replies[0]["t_ns"]
    latency_ns = after.t_ns - estop_t
    assert 0 < latency_ns <= PERIOD_NS
    assert all(s.mode == "estop" for s in steps[h.acted_at:])
    assert driven_without_fresh_estimate(r) == [] and r.ends_safe()
    per_cmd_us = sum(h.apply_ns) / len(h.apply_ns) / 1e3
    fault_row(Row("bus", f"command flood: {total} requests in one tick ({N_UNSIGNED} unsigned, {N_GARBAGE} garbage, "
                         f"{N_BIG} oversized, {N_REPLAY} replayed, {N_SIGNED} signed) from 4 zenoh threads, "
                         "then an unsigned e-stop",
                  f"every request answered and counted by kind; refusals never reach the loop; the "
                  f"{len(h.apply_ns)} executed ones took {per_cmd_us:.0f} us of loop time each (real), "
                  f"{len(superseded)} signed ones still queued when the e-stop came answered 'superseded'; ticks "
                  "kept their 10 ms spacing; e-stop braking at the next tick",
                  f"{latency_ns / 1e6:.1f} ms (1 tick) to e-stop", True, True))


def _malformed(h: Harness) -> None:
    server = h.server
    assert server is not None
    h.pre = server.counters()
    good_mac = sign(KEY, "sim", "set_reference", {"radius_m": float("nan")}, 5, None)
    cases = [
        FakeQuery(_key("arm"), b"\xc1\xc1"),                                   # not msgpack
        FakeQuery(_key("arm"), msgpack.packb([1, 2, 3])),                      # not a map
        FakeQuery(_key("start"), None, no_payload=True),                       # no payload at all
        FakeQuery(_key("reset"), b"", broken=True),                            # payload unreadable
        FakeQuery(_key("*"), encode_request("sim", "arm", nonce=9, key=KEY)),  # wildcard key: unknown verb
        FakeQuery(_key("$*"), b""),
        FakeQuery(_key("warp"), msgpack.packb({"verb": "warp"})),
        FakeQuery(_key("arm"), msgpack.packb({"verb": "arm", "nonce": 2**64 - 1, "mac": "zz"})),
        FakeQuery(_key("arm"), msgpack.packb({"verb": "arm", "nonce": -1})),
        FakeQuery(_key("arm"), msgpack.packb({"verb": "arm", "extra": {"deep": [1] * 50}})),
        FakeQuery(_key("set_reference"), msgpack.packb({"verb": "set_reference", "args": {"radius_m": float("nan")},
                                                        "nonce": 5, "mac": good_mac})),
        FakeQuery(_key("set_reference"), msgpack.packb({"verb": "set_reference", "args": [1.0], "nonce": 6})),
        FakeQuery(_key("arm"), encode_request("sim", "arm", nonce=10), reply_fails=True),  # unsigned, reply fails
        FakeQuery(_key("stop"), b"\x00" * 100_000),
        FakeQuery("driftd", b""),                                              # no verb chunk at all
    ]
    for q in cases:
        server._on_query(q)  # never raises: on the zenoh thread a raise would be lost, here it fails the test
    h.queries = {"cases": cases}


def test_malformed_zenoh_payloads_on_the_command_key_are_refused_counted_and_the_car_keeps_driving(fault_row):
    h = Harness(2.5, 1.0, _malformed)
    r = h.go()
    server, steps = h.server, r.steps
    assert server is not None and h.acted_at is not None
    cases = h.queries["cases"]
    c = server.counters()
    refused = {k: c["refused"][k] - h.pre["refused"][k] for k in c["refused"]}
    n = len(cases)
    # Every request is counted by kind; nothing reached the controller. The unreadable payload never reached the
    # gate (counted internal), and the refusal whose reply could not be sent is counted twice (its kind + internal).
    assert c["received"] - h.pre["received"] == n - 1
    assert refused == {"oversized": 1, "malformed": 8, "unknown_verb": 4, "unauthenticated": 1, "stale": 0,
                       "replayed": 0, "overloaded": 0, "superseded": 0, "no_answer": 0, "internal": 2}
    assert c["accepted"] == {} and c["executed_ok"] + c["executed_refused"] == 0
    replied = [q for q in cases if q.replies]
    assert len(replied) == n - 2 and all(q.replies[0]["ok"] is False for q in replied)
    # The daemon kept driving: drift before, during and after, no fault, ticks unbroken.
    after = steps[h.acted_at:]
    assert after and all(s.mode == "drift" for s in after) and not r.summary["faults"]
    ts = [s.t_ns for s in steps]
    assert all(abs(b - a - PERIOD_NS) <= 1_000 for a, b in itertools.pairwise(ts))  # asyncio's float timers: +-1 ns
    assert driven_without_fresh_estimate(r) == [] and r.ends_safe()
    drift_s = (after[-1].t_ns - after[0].t_ns) / NS_PER_S
    fault_row(Row("bus", f"{n} malformed Zenoh queries on driftd/<car>/cmd/* (not msgpack, not a map, no or "
                         "unreadable payload, wildcard and unknown verbs, bad nonce/mac, NaN argument with a valid "
                         "MAC, oversized, a reply that fails)",
                  "each refused and counted by kind (malformed, unknown_verb, oversized, internal), none reached "
                  f"the controller; the car kept drifting ({drift_s:.1f} s after, no fault)",
                  "- (refused on the zenoh thread; 0 ticks affected)", True, True))


N_STORM, N_QUEUED = 2000, 100


def _storm(h: Harness) -> None:
    """On the loop thread itself, inside a tick's hook: a zenoh thread that waited for the loop would never return
    here (it used to wait up to 1 s per accepted command)."""
    server = h.server
    assert server is not None
    h.pre = server.counters()
    ref = h.daemon.pipeline.reference()
    args = {"centre_x_m": ref[0], "centre_y_m": ref[1], "radius_m": ref[2]}
    queued = [FakeQuery(_key("set_reference"), encode_request("sim", "set_reference", args, nonce=100 + i, key=KEY))
              for i in range(N_QUEUED)]
    unsigned = [FakeQuery(_key("arm"), encode_request("sim", "arm", nonce=i + 1)) for i in range(N_STORM)]
    garbage = [FakeQuery(_key("start"), b"\xc1" + bytes([i % 256])) for i in range(N_STORM)]
    estops = [FakeQuery(_key("estop"), b"") for _ in range(N_STORM)]
    real = FakeQuery(_key("estop"), encode_request("sim", "estop", nonce=10_000, key=KEY))
    t0 = time.perf_counter_ns()
    for q in queued:
        server._on_query(q)
    for a, b, c in zip(unsigned, garbage, estops, strict=True):
        server._on_query(a)
        server._on_query(b)
        server._on_query(c)
    server._on_query(real)
    h.storm_ns = time.perf_counter_ns() - t0
    refusals = unsigned + garbage + queued[server.gate.params.max_pending:]
    h.answered_in_the_tick = (sum(len(q.replies) for q in refusals), len(refusals),
                              sum(len(q.replies) for q in [*estops, real, *queued[:server.gate.params.max_pending]]))
    h.queries = {"queued": queued, "unsigned": unsigned, "garbage": garbage, "estops": estops, "real": [real]}


def test_estop_behind_a_storm_of_refusals_and_estops_acts_within_one_period(fault_row):
    h = Harness(2.5, 1.5, _storm)
    r = h.go()
    server, steps = h.server, r.steps
    assert server is not None and h.acted_at is not None
    n_fit = server.gate.params.max_pending
    # Every refusal was answered on the calling thread before it returned; nothing accepted was (the loop was busy
    # running this very hook): no zenoh thread ever waits for the loop.
    answered, n_refusals, accepted_answered = h.answered_in_the_tick
    assert answered == n_refusals and accepted_answered == 0
    c = server.counters()
    refused = {k: c["refused"][k] - h.pre["refused"][k] for k in c["refused"]}
    assert refused == {"oversized": 0, "malformed": N_STORM, "unknown_verb": 0, "unauthenticated": N_STORM,
                       "stale": 0, "replayed": 0, "overloaded": N_QUEUED - n_fit, "superseded": n_fit, "no_answer": 0,
                       "internal": 0}
    # The e-stops that waited together were one apply on the loop; the queued commands before them never ran.
    assert server.estop_applies == 1 and len(h.apply_ns) == 1
    for name, qs in h.queries.items():
        assert all(len(q.replies) == 1 for q in qs), name
    assert all(q.replies[0]["ok"] and q.replies[0]["mode"] == "estop" for q in h.queries["estops"] + h.queries["real"])
    assert all(not q.replies[0]["ok"] for q in h.queries["queued"])
    before, after = steps[h.acted_at - 1], steps[h.acted_at]
    assert before.mode == "drift" and after.mode == "estop" and after.command.brake
    latency_ns = after.t_ns - h.queries["real"][0].replies[0]["t_ns"]
    assert 0 < latency_ns <= PERIOD_NS
    ts = [s.t_ns for s in steps]
    assert all(abs(b - a - PERIOD_NS) <= 1_000 for a, b in itertools.pairwise(ts))
    assert all(s.mode == "estop" for s in steps[h.acted_at:]) and r.ends_safe()
    n_total = N_QUEUED + 3 * N_STORM + 1
    per_query_us = h.storm_ns / n_total / 1e3
    fault_row(Row("bus", f"{N_STORM} unauthenticated arms, {N_STORM} malformed requests, {N_STORM} unsigned e-stops "
                         f"and {N_QUEUED} signed set_reference, then a signed e-stop, all delivered in one tick on the "
                         "loop's own thread (the zenoh side used to wait for the loop per accepted command: 260 ms "
                         "behind 2000 e-stops)",
                  f"refusals answered on the calling thread ({per_query_us:.0f} us per request, real); "
                  f"{N_QUEUED - n_fit} set_reference refused 'overloaded' (inbox of commands.max_pending = {n_fit}), "
                  f"the {n_fit} queued ones 'superseded'; the {N_STORM + 1} e-stops coalesced into 1 apply "
                  f"({h.apply_ns[0] / 1e3:.0f} us of loop time, real); ticks kept their 10 ms spacing",
                  f"{latency_ns / 1e6:.1f} ms (1 tick) to e-stop", True, True))
