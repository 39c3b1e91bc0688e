"""``driftd cmd VERB``: send one command to a car and print its reply.

Exit codes: 0 the car accepted it, 1 it refused it (the reply says why), 2 no reply (no daemon, time-out, no
session) or a bad key file / argument. The reply is printed as one JSON line on stdout.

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


def send(session: Any, car: str, verb: str, payload: bytes, timeout_s: float) -> dict[str, Any] | None:
    """The first decodable reply to one query, or None when none came within ``timeout_s``."""
    for reply in session.get(f"driftd/{car}/cmd/{verb}", payload=payload, timeout=timeout_s):
        if reply.ok is not None:
            try:
                return decode_reply(reply.ok.payload.to_bytes())
            except ValueError:
                continue
    return None


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="driftd cmd", description="Send a command to a car; print its reply.")
    p.add_argument("verb", choices=VERBS)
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
    payload = encode_request(args.car, args.verb, cmd_args, nonce=next_nonce(), key=key)
    import zenoh

    try:
        session = zenoh.open(client_config(args.connect))
    except Exception as exc:
        print(f"driftd cmd: no zenoh session to {args.connect}: {exc}", file=sys.stderr)
        return 2
    try:
        reply = send(session, args.car, args.verb, payload, args.timeout)
    finally:
        session.close()
    if reply is None:
        print(f"driftd cmd: no reply from car {args.car!r} via {args.connect} within {args.timeout} s",
              file=sys.stderr)
        return 2
    print(json.dumps(reply, sort_keys=True))
    return 0 if reply.get("ok") is True else 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
