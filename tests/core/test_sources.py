"""One name per measurement source: the sample type's ``SOURCE``, used alike by the queue, the estimator's fusers
and counters, the run summary and the device roles."""

from __future__ import annotations

import math

from driftd.config import ROLES
from driftd.estimation.core import EstimatorCore
from driftd.queue import MeasurementQueue, source_of
from hal.samples import (
    MEASUREMENT_TYPES,
    ROLE_SOURCES,
    SOURCES,
    AccelSample,
    ActuatorFeedback,
    AnchorFix,
    GyroSample,
    HeadingSample,
    PoseSample,
)

MS = 1_000_000
ONE_OF_EACH = (
    PoseSample(10 * MS, 10 * MS, 0.0, 0.0, 0.0, 0.0, True),
    AnchorFix(11 * MS, 11 * MS, 0, 1.0, 0.0, 1e-4, 1e-5),
    GyroSample(12 * MS, 12 * MS, 0.0),
    HeadingSample(13 * MS, 13 * MS, math.nan),
    AccelSample(14 * MS, 14 * MS, 0.0, 0.0),
    ActuatorFeedback(15 * MS, 15 * MS, 0.0, 0.0),
)


def test_every_measurement_type_names_one_distinct_source() -> None:
    assert len(set(SOURCES)) == len(MEASUREMENT_TYPES) == 6
    # the run summary's keys: they must not change (a new source adds one)
    assert SOURCES == ("zed", "d435i", "gyro", "heading", "accel", "wheel")
    assert [type(m) for m in ONE_OF_EACH] == list(MEASUREMENT_TYPES)


def test_queue_and_estimator_count_a_sample_under_its_type_source() -> None:
    q, core = MeasurementQueue(), EstimatorCore()
    assert tuple(core.fusers) == tuple(core.counters) == SOURCES
    for m in ONE_OF_EACH:
        q.push(m, now_ns=20 * MS)
        core.fuse(m)
        assert source_of(m) == m.SOURCE == core.fusers[m.SOURCE].source
    counted = q.counters()
    assert counted["accepted"] == {s: 1 for s in SOURCES if s != "heading"} and counted["nonfinite"] == {"heading": 1}
    assert {s: sum(c.values()) for s, c in core.counters.items()} == dict.fromkeys(SOURCES, 1)
    assert core.ignore_reasons["heading.non_finite"] == 1  # the reason keyed by the same name
    assert core.summary()["sources"].keys() == set(SOURCES)


def test_every_device_role_maps_to_the_sources_its_stream_yields() -> None:
    assert set(ROLE_SOURCES) == set(ROLES)
    assert sorted(s for sources in ROLE_SOURCES.values() for s in sources) == sorted(SOURCES)
