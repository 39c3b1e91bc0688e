"""Who can reach the car's command queryable: a config that takes unauthenticated commands from beyond loopback is
refused (docs/telemetry.md, "Threat model").

Pure functions on the config's endpoint strings (zenoh's ``proto/address[?metadata][#config]``). An endpoint is
*local* when it is a Unix socket or its host is a loopback address (127.0.0.0/8, ::1) or ``localhost``; any other
host (a LAN address, 0.0.0.0, [::], a host name) is reachable from the network. A connect endpoint counts too:
through a router on the LAN, every client of that router reaches the car's commands.
"""

from __future__ import annotations

import ipaddress
from typing import Any

LOCAL_PROTOCOLS = ("unixsock-stream", "unixpipe")


def is_local(endpoint: str) -> bool:
    """Whether only this host can use ``endpoint`` (see the module doc); a malformed one is not local."""
    proto, sep, rest = endpoint.partition("/")
    if not sep:
        return False
    if proto in LOCAL_PROTOCOLS:
        return True
    address = rest.split("?", 1)[0].split("#", 1)[0]
    host = address.rsplit(":", 1)[0] if ":" in address else address
    host = host.removeprefix("[").removesuffix("]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def exposure_problems(telemetry: Any, commands: Any) -> list[str]:
    """Why this config would take unauthenticated commands from the network: each endpoint beyond loopback (and
    multicast scouting) while ``commands.allow_unauthenticated``; [] when commands need the key or stay local."""
    if not (telemetry.enabled and commands.allow_unauthenticated):
        return []
    fix = ("anyone who reaches it could arm and drive the car: set commands.allow_unauthenticated = false with a "
           "commands.key_file (it may be inherited from builtin:sim), or keep every endpoint on 127.0.0.1")
    out = []
    for section, key in (("telemetry", "listen"), ("telemetry", "connect"), ("commands", "listen")):
        params = telemetry if section == "telemetry" else commands
        for i, ep in enumerate(getattr(params, key)):
            if not is_local(ep):
                out.append(f"{section}.{key}[{i}]: {ep[:80]!r} is reachable beyond loopback while "
                           f"commands.allow_unauthenticated = true: {fix}")
    if telemetry.multicast_scouting:
        out.append(f"telemetry.multicast_scouting: true lets peers on the network find the car while "
                   f"commands.allow_unauthenticated = true: {fix}")
    return out
