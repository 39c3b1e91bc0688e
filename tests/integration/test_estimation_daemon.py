"""Issue 4's quick checks on the whole daemon in virtual time (the full figures: bench/eval_estimation.py).

- D435i fixes 60 ms late are all fused at the 80 ms horizon (the queue's ``late`` counter stays 0), and with a
  horizon shorter than the latency they are all dropped and counted ``late``.
- Every delivered position measurement (ZED 100 Hz + D435i 60 Hz) is fused: update rate >= 0.99 x delivered.
- 5 % injected outliers (ZED jumps of 0.5 m, distractor frames) are rejected, about as many as were injected, and
  the estimate stays accurate.
"""

from __future__ import annotations

import math
from typing import Any

from driftd.config import load
from driftd.runtime import Daemon
from hal.clock import VirtualClock, run

DURATION_S = 8.0


def _run(overrides: dict[str, Any], duration_s: float = DURATION_S, seed: int = 1) -> tuple[dict[str, Any], Daemon]:
    cfg = load(None, {"telemetry": {"enabled": False}, "run": {"settle_s": 3.0}, **overrides})
    daemon = Daemon(cfg, VirtualClock(), seed=seed, duration_s=duration_s)
    return run(daemon.run(), daemon.clock), daemon


def test_late_fixes_are_fused_and_every_position_measurement_counts() -> None:
    s, d = _run({"devices": {"rgbd": {"driver": "mock", "options": {"latency_ms": 60.0}}}})
    assert s["faults"] == [] and s["mode_final"] == "drift"
    q = d.pipeline.queue.counters()
    assert q["late"].get("d435i", 0) == 0
    est = d.pipeline.estimator.counters
    delivered = q["accepted"]["zed"] + q["accepted"]["d435i"]
    fused = est["zed"]["fused"] + est["d435i"]["fused"]
    # what is still inside the 80 ms horizon at the end, and the ZED's frame-fixing pose, were not fusable yet
    assert fused >= 0.99 * delivered - 0.08 * 160 - 2, (fused, delivered)
    assert fused / DURATION_S >= 155.0  # ~ ZED 100 + D435i 60 Hz, minus the start-up
    assert s["estimate"]["position_error_median_m"] <= 0.01


def test_fixes_later_than_the_horizon_are_dropped_and_counted() -> None:
    s, d = _run({"devices": {"rgbd": {"driver": "mock", "options": {"latency_ms": 60.0}}},
                 "queue": {"horizon_s": 0.04}}, duration_s=2.0)
    late = d.pipeline.queue.counters()["late"].get("d435i", 0)
    assert late >= 0.9 * d.pipeline.detections > 0
    assert d.pipeline.estimator.counters["d435i"]["fused"] == 0  # nothing to initialise from: never drives
    assert s["mode_final"] != "drift"


def test_injected_outliers_are_rejected_and_the_estimate_holds() -> None:
    faults = [{"source": "zed", "kind": "outliers", "magnitude": 0.05},
              {"source": "d435i", "kind": "outliers", "magnitude": 0.05}]
    s, d = _run({"faults": faults})
    assert s["faults"] == [] and s["mode_final"] == "drift"
    injected = d.devices["pose"].counters["outliers"]
    rejected = d.pipeline.estimator.counters["zed"]["rejected"]
    assert injected > 20
    # every jump of 0.5 m is far outside the gate; a handful may fall before the filter is initialised
    assert 0.9 * injected <= rejected <= injected + 3, (injected, rejected)
    assert d.devices["rgbd"].counters["distractors"] > 10
    extra = d.pipeline.detections - d.pipeline.frames  # the barrel is in view in every frame
    anchor_rejected = d.pipeline.estimator.counters["d435i"]["rejected"]
    assert anchor_rejected >= 0.8 * extra - 2, (extra, anchor_rejected)
    assert math.isfinite(s["estimate"]["position_error_median_m"])
    assert s["estimate"]["position_error_median_m"] <= 0.01
    assert s["estimate"]["radius_error_median_m"] <= 0.01
