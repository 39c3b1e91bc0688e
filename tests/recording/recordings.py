"""Recordings made once per session in virtual time (the daemon end to end, telemetry off)."""

from __future__ import annotations

import functools
import tempfile
from pathlib import Path

from driftd.config import load
from driftd.runtime import Daemon
from hal.clock import VirtualClock, run

_DIR = Path(tempfile.mkdtemp(prefix="driftd-rec-"))


MOVE_AT_S = 3.0
MOVE_TO_X_M = 0.5
MOVE_RATE_M_S = 0.03


@functools.cache
def recording(duration_s: float, seed: int = 1, moved: bool = False) -> Path:
    """A virtual-time run of the default simulated car recorded to MCAP (cached per session). ``moved``: a scripted
    set_reference moves the centre from (0, 0) to (MOVE_TO_X_M, 0) at MOVE_AT_S, the active centre following at
    MOVE_RATE_M_S (so that it still moves when a short run ends: the report's "reference of each moment")."""
    path = _DIR / f"run-{duration_s:g}s-seed{seed}{'-moved' if moved else ''}.mcap"
    move = {"at_s": MOVE_AT_S, "verb": "set_reference", "centre_x_m": MOVE_TO_X_M}
    over = {"telemetry": {"enabled": False}, "run": {"commands": [move] if moved else []}}
    if moved:
        over["controller"] = {"planner": {"centre_rate_m_s": MOVE_RATE_M_S}}
    cfg = load(None, over)
    daemon = Daemon(cfg, VirtualClock(), seed=seed, duration_s=duration_s, record=str(path))
    run(daemon.run(), daemon.clock)
    return path

