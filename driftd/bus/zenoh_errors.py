"""zenoh's errors as one line that names the fix.

zenoh raises ``zenoh.ZError`` with the Rust library's message, which ends in source paths of the machine that built
the wheel (``at /root/.cargo/git/checkouts/.../unicast.rs:338.``) and names no driftd setting. :func:`explain`
recognises the failures a user meets (a port in use, an address not on this machine, nothing answering on an
endpoint, a malformed endpoint) and says which option or config key to change; anything else is zenoh's message
without its source paths. Pure: tested on the messages of eclipse-zenoh 1.10.
"""

from __future__ import annotations

import re

_RUST_LOCATION = re.compile(r"\s*\bat /\S+?\.rs:\d+\.?")
_ENDPOINT = re.compile(r"\b(?:tcp|udp|tls|quic|ws|unixsock-stream|unixpipe|serial)/[^\s,)\]\"]+")
_JSON5_MESSAGE = re.compile(r'msg: "(.*?)(?:", location|"\s*\})')


def strip(message: str) -> str:
    """zenoh's ``message`` without its Rust source locations and the JSON5 error's wrapper."""
    found = _JSON5_MESSAGE.search(message)
    text = found.group(1) if found else message
    return _RUST_LOCATION.sub("", text).strip().rstrip("!").strip()


def unreachable(exc: BaseException | str) -> bool:
    """The session did not open because nothing answered on its connect endpoints (worth a retry later)."""
    return "Unable to connect to any of" in str(exc)


def explain(exc: BaseException | str, listen_key: str = "", connect_key: str = "") -> str:
    """One line for a session that did not open: what went wrong and which setting fixes it. ``listen_key`` and
    ``connect_key`` name where the endpoints came from (``[telemetry] listen``, ``--connect`` ...; "" when the
    session has none of that kind)."""
    message = str(exc)
    endpoints = [ep.rstrip(":.") for ep in _ENDPOINT.findall(message)]
    first = endpoints[0] if endpoints else "the endpoint"
    if "Address already in use" in message:
        return (f"{first} is already in use (another driftd or router on this machine?): stop it, or choose "
                f"another port in {listen_key}")
    if "Cannot assign requested address" in message:
        return (f"{first} is not an address of this machine: fix {listen_key} (127.0.0.1 for this machine only, "
                "0.0.0.0 for every interface)")
    if unreachable(message):
        tried = ", ".join(dict.fromkeys(endpoints)) or "the endpoint"
        return (f"nothing answers on {tried}: is driftd running on {first}? (start it, or point {connect_key} at "
                "a running car or router)")
    if "Endpoints must be of the form" in message:
        bad = strip(message).rpartition(": ")[2]
        keys = " and ".join(dict.fromkeys(k for k in (listen_key, connect_key) if k))
        return f"{bad!r} is not an endpoint: expected PROTOCOL/ADDRESS:PORT, e.g. tcp/127.0.0.1:7447 (check {keys})"
    return f"zenoh: {strip(message)}"
