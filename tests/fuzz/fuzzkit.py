"""Shared pieces of the fuzz tests: the example budget, hostile scalars, and a writer of hand-made recordings.

Every test in tests/fuzz takes its ``max_examples`` from :func:`fuzz`: a modest default so the folder runs in well
under a minute on one core, or ``DRIFTD_FUZZ_EXAMPLES`` examples each when that variable is set, for a long run::

    DRIFTD_FUZZ_EXAMPLES=20000 taskset -c 1 python -m pytest -q tests/fuzz -p no:cacheprovider
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

ENV = "DRIFTD_FUZZ_EXAMPLES"


def budget(default: int) -> int:
    """``default``, or the number of examples ``DRIFTD_FUZZ_EXAMPLES`` asks for."""
    raw = os.environ.get(ENV, "").strip()
    return max(1, int(raw)) if raw else default


def fuzz(default: int) -> Any:
    """Hypothesis settings for a fuzz test: no deadline (one shared core), ``budget(default)`` examples."""
    return settings(max_examples=budget(default), deadline=None, derandomize=not os.environ.get(ENV),
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.function_scoped_fixture, HealthCheck.filter_too_much])


# Scalars a hostile sender would try: wrong types, non-finite and huge numbers, odd strings.
HOSTILE_NUMBERS = st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 2**63, -(2**63), 2**64 - 1, 0,
                                   -1, 5e-324, -0.0, 1e19])
SCALARS = (st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats() | HOSTILE_NUMBERS
           | st.text(max_size=20) | st.binary(max_size=20))
VALUES = st.recursive(SCALARS, lambda inner: st.lists(inner, max_size=4)
                      | st.dictionaries(st.text(max_size=8), inner, max_size=4), max_leaves=12)


def finite(*values: float) -> bool:
    return all(isinstance(v, int) or math.isfinite(v) for v in values)


def write_recording(path: Path, messages: list[tuple[str, bytes]], meta: dict[str, str] | None = None,
                    config: dict[str, Any] | None = None) -> Path:
    """A structurally valid MCAP with driftd metadata and the given raw message bodies (topic, JSON bytes)."""
    from mcap.writer import Writer

    from driftd.recording import schema as rs

    with open(path, "wb") as stream:
        w = Writer(stream)
        w.start(profile=rs.PROFILE, library="fuzz")
        channels = {}
        for topic in rs.ALL_TOPICS:
            sid = w.register_schema(name=rs.SCHEMAS[topic]["title"], encoding="jsonschema",
                                    data=json.dumps(rs.SCHEMAS[topic]).encode())
            channels[topic] = w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        table = config if config is not None else sim_config_table()
        w.add_metadata("driftd", {"format": str(rs.SCHEMA_VERSION), "seed": "1", "t0_ns": "1000000000",
                                  "config": json.dumps(table), **(meta or {})})
        for i, (topic, data) in enumerate(messages):
            w.add_message(channels[topic], log_time=i, data=data, publish_time=i)
        w.add_metadata("driftd.end", {"reason": "fuzz", "dropped": "0"})
        w.finish()
    return path


def sim_config_table() -> dict[str, Any]:
    """The shipped sim config as the recorder stores it (telemetry off)."""
    from driftd.config import load
    from driftd.recording.recorder import config_table

    return json.loads(json.dumps(config_table(load(None, {"telemetry": {"enabled": False}}))))
