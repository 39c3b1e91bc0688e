"""Recordings made once per session in virtual time (the daemon end to end, telemetry off)."""

from __future__ import annotations

import functools
import tempfile
from pathlib import Path

from driftd.config import load
from driftd.runtime import Daemon
from hal.clock import VirtualClock, run

_DIR = Path(tempfile.mkdtemp(prefix="driftd-rec-"))


@functools.cache
def recording(duration_s: float, seed: int = 1) -> Path:
    """A virtual-time run of the default simulated car recorded to MCAP (cached per session)."""
    path = _DIR / f"run-{duration_s:g}s-seed{seed}.mcap"
    cfg = load(None, {"telemetry": {"enabled": False}})
    daemon = Daemon(cfg, VirtualClock(), seed=seed, duration_s=duration_s, record=str(path))
    run(daemon.run(), daemon.clock)
    return path

