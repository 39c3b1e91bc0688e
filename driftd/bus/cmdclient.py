"""``driftd cmd VERB``: send one command to a car and print its reply.

Exit codes: 0 the car accepted it, 1 it refused it (the reply says why), 2 no reply (no daemon, time-out, no
session) or a bad key file / argument. The reply is printed as one JSON line on stdout. A wildcard car id
(``--car '*'``) reaches every car: each reply is one line (its ``car`` says whose), the exit code is 0 when every car
that answered accepted it; a wildcard command is sent unsigned (a signature names one car), so only ``estop`` (and
unsigned simulations) can use one.

The nonce is the wall clock in ns (``time.time_ns``), bumped past the last one this process used: strictly
increasing across invocations as long as the host's clock does not step back by more than the gap between two
commands. The wall clock is used here, not the daemon's Clock, because the nonce must keep growing across
processes and reboots of the client.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

from driftd.bus.commands import REFERENCE_ARGS, VERBS, KeyFileError, decode_reply, encode_request, load_key
from driftd.bus.zenoh_errors import explain

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"  # the simulated daemon's default listener
_last_nonce = 0


def next_nonce() -> int:
    global _last_nonce
    _last_nonce = max(time.time_ns(), _last_nonce + 1)
    return _last_nonce


def parse_args_kv(items: list[str]) -> dict[str, Any]:
    """``k=v`` pairs; set_reference's numeric fields become floats, ``direction`` stays a string. Raises
    ValueError naming the bad item."""
    out: dict[str, Any] = {}
    for item in items:
        k, sep, v = item.partition("=")
        if not sep or not k:
            raise ValueError(f"--arg {item!r}: expected key=value")
        if REFERENCE_ARGS.get(k) is float:
            try:
                out[k] = float(v)
            except ValueError:
                raise ValueError(f"--arg {k}: {v!r} is not a number") from None
        else:
            out[k] = v
    return out


def client_config(connect: str) -> Any:
    """A client session to one explicit endpoint: no listener, no multicast scouting."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))
    conf.insert_json5("connect/endpoints", json.dumps([connect]))
    conf.insert_json5("listen/endpoints", json.dumps([]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def is_wildcard(car: str) -> bool:
    """A car id that is a zenoh wildcard (``*``, ``**``, ``a$*``): the query reaches every matching car."""
    return any(c in car for c in "*$")


def send(session: Any, car: str, verb: str, payload: bytes, timeout_s: float) -> dict[str, Any] | None:
    """The first decodable reply to one query, or None when none came within ``timeout_s``."""
    replies = send_all(session, car, verb, payload, timeout_s, first_only=True)
    return replies[0] if replies else None


def send_all(session: Any, car: str, verb: str, payload: bytes, timeout_s: float, *,
             first_only: bool = False) -> list[dict[str, Any]]:
    """Every decodable reply to one query (each car answers on ``driftd/<its id>/cmd/<verb>``), in arrival order,
    until every queryable has answered or ``timeout_s``. Target ALL and no consolidation: with a wildcard car id
    each car's reply counts."""
    import zenoh

    out: list[dict[str, Any]] = []
    for reply in session.get(f"driftd/{car}/cmd/{verb}", payload=payload, timeout=timeout_s,
                             target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE):
        if reply.ok is None:
            continue
        try:
            out.append(decode_reply(reply.ok.payload.to_bytes()))
        except ValueError:
            continue
        if first_only:
            break
    return out


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="driftd cmd", description="Send a command to a car; print its reply.")
    p.add_argument("verb", choices=VERBS, help="what to ask the car (set_reference takes --arg)")
    p.add_argument("--arg", action="append", default=[], metavar="K=V",
                   help="set_reference fields: centre_x_m, centre_y_m, radius_m, beta_ref_rad, direction")
    p.add_argument("--connect", default=DEFAULT_CONNECT, help=f"zenoh endpoint (default {DEFAULT_CONNECT})")
    p.add_argument("--car", default="sim", help="car id (default sim)")
    p.add_argument("--key", metavar="FILE", help="HMAC key file (mode 0600); unsigned without it")
    p.add_argument("--timeout", type=float, default=2.0, metavar="S", help="reply time-out (default 2 s)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        cmd_args = parse_args_kv(args.arg)
        key = load_key(args.key) if args.key else None
    except (ValueError, KeyFileError) as exc:
        print(f"driftd cmd: {exc}", file=sys.stderr)
        return 2
    wildcard = is_wildcard(args.car)
    if wildcard and key is not None and args.verb != "estop":
        print(f"driftd cmd: --car {args.car!r} is a wildcard but a signature names one car: only estop (which "
              "needs none) can go to several cars; give one car id", file=sys.stderr)
        return 2
    payload = encode_request(args.car, args.verb, cmd_args, nonce=next_nonce(), key=None if wildcard else key)
    import zenoh

    try:
        session = zenoh.open(client_config(args.connect))
    except Exception as exc:
        print(f"driftd cmd: {explain(exc, connect_key='--connect')}", file=sys.stderr)
        return 2
    try:
        replies = send_all(session, args.car, args.verb, payload, args.timeout, first_only=not wildcard)
    finally:
        session.close()
    if not replies:
        print(f"driftd cmd: no reply from car {args.car!r} via {args.connect} within {args.timeout} s: is that "
              f"car's driftd on this bus? (driftd watch --connect {args.connect} lists the cars)", file=sys.stderr)
        return 2
    for reply in replies:
        print(json.dumps(reply, sort_keys=True))
    return 0 if all(reply.get("ok") is True for reply in replies) else 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
