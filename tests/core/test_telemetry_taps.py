"""What the daemon hands to the telemetry bus: a state per tick, an anchor message per frame, events, 1 Hz diag."""

from __future__ import annotations

import asyncio
import math

import msgpack

from driftd.bus.telemetry import TelemetryTap, encode
from driftd.config import load
from driftd.runtime import Daemon
from hal.clock import VirtualClock, run


class FakeBus:
    def __init__(self) -> None:
        self.taps: list[tuple[str, int, dict]] = []
        self.dropped = 0
        self.wanted = {"truth": True}  # a viewer subscribes to the truth

    def tap(self, topic: str, t_ns: int, body: dict) -> None:
        self.taps.append((topic, t_ns, body))

    async def run(self) -> None:
        await asyncio.Event().wait()


def test_taps_per_tick_per_frame_and_per_second():
    cfg = load(None, {"telemetry": {"enabled": False}})
    daemon = Daemon(cfg, VirtualClock(), seed=1, duration_s=3.0)
    bus = FakeBus()
    daemon.observers.append(TelemetryTap(bus))  # type: ignore[arg-type]
    run(daemon.run(), daemon.clock)
    by_topic: dict[str, list] = {}
    for topic, t_ns, body in bus.taps:
        by_topic.setdefault(topic, []).append((t_ns, body))
    assert abs(len(by_topic["state"]) - 300) <= 1  # every 100 Hz tick
    assert abs(len(by_topic["anchor"]) - 180) <= 3  # every 60 Hz frame
    assert 2 <= len(by_topic["diag"]) <= 3  # 1 Hz
    assert by_topic["diag"][-1][1]["anchors"] == [{"x_m": 0.0, "y_m": 0.0, "bottom_height_m": 0.3, "height_m": 0.4,
                                                   "diameter_m": 0.3}]  # the sim's one barrel, for the viewers
    assert [t for t, _ in by_topic["truth"]] == [t for t, _ in by_topic["state"]]  # subscribed: every tick
    assert by_topic["truth"][-1][1].keys() >= {"x_m", "y_m", "psi_rad", "vx_m_s", "vy_m_s", "beta_rad"}
    assert any(b["to"] == "drift" for _, b in by_topic["event"])
    seen = [b for _, b in by_topic["anchor"] if b["detections"]]
    assert len(seen) >= 0.9 * len(by_topic["anchor"])  # the barrel is in view during the drift
    d = seen[-1]["detections"][0]
    assert 0.5 < d["range_m"] < 1.5 and abs(d["bearing_rad"]) < 0.5 and d["anchor_id"] == -1
    assert 0.025 <= seen[-1]["latency_s"] <= 0.06  # the mock's 40 ms
    # Every message encodes (NaN included) and decodes as a map with the schema version.
    for topic, t_ns, body in bus.taps[:50] + bus.taps[-50:]:
        msg = msgpack.unpackb(encode(topic, t_ns, body))
        assert msg["schema"] == 1 and msg["topic"] == topic and msg["t_ns"] == t_ns
    state = by_topic["state"][-1][1]
    assert state["mode"] == "drift" and math.isfinite(state["beta_rad"])
