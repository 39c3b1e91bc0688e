"""Injected faults: a schedule the mock drivers consult at each sample.

A fault names its ``source`` (a sensor's measurement source, ``SOURCE`` in hal.samples: ``zed``, ``d435i``, ``gyro``,
``heading``; ``actuator`` for the ESC, its feedback and its link; or ``*`` for all), its
``kind`` and a window ``[start_s, start_s + duration_s)`` of simulated time since the run started (duration 0 or
inf: for good). Kinds:

- ``dropout``: no samples at all; ``burst``: samples held back, then delivered at once when the window ends;
- ``reorder``: consecutive samples delivered in swapped pairs; ``extra_latency``: ``magnitude`` seconds added;
- ``nonfinite``: values replaced by NaN; ``stuck``: the last value repeated (with fresh time stamps);
- ``jump``: a position offset of ``magnitude`` metres (ZED) while active; ``tracking_loss``: ZED tracking state not OK;
- ``outliers``: each sample replaced by a wild value with probability ``magnitude`` (ZED: 0.5 m jumps; D435i: a
  blue distractor in view);
- ``link_loss``: the actuator link is down (``send`` raises DeviceLostError, the ESC times out on its own).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from hal.params import param
from hal.samples import SOURCES as SAMPLE_SOURCES

KINDS = ("dropout", "burst", "reorder", "extra_latency", "nonfinite", "stuck", "jump", "tracking_loss",
         "outliers", "link_loss")
# A fault names the source of the samples it hits (hal.samples SOURCE: the ESC's link is "wheel"), or "*" for all.
SOURCES = (*SAMPLE_SOURCES, "*")


@dataclass(frozen=True, slots=True)
class FaultSpec:
    source: str = param("zed", choices=SOURCES, doc="which sensor or device")
    kind: str = param("dropout", choices=KINDS, doc="what goes wrong")
    start_s: float = param(0.0, ge=0.0, doc="start, simulated seconds since the run started")
    duration_s: float = param(math.inf, ge=0.0, doc="how long; inf = for good")
    magnitude: float = param(0.0, doc="kind-specific size (seconds, metres or a probability)")


class FaultSchedule:
    """Answers "is a fault of this kind active for this source now?". ``t0_ns`` is the run's start."""

    def __init__(self, faults: Sequence[FaultSpec] = (), t0_ns: int = 0) -> None:
        self.faults = tuple(faults)
        self.t0_ns = t0_ns

    def active(self, source: str, kind: str, t_ns: int) -> FaultSpec | None:
        t_s = (t_ns - self.t0_ns) / 1e9
        for f in self.faults:
            if f.kind != kind or f.source not in (source, "*"):
                continue
            end = math.inf if f.duration_s in (0.0, math.inf) else f.start_s + f.duration_s
            if f.start_s <= t_s < end:
                return f
        return None

    def window_end_ns(self, fault: FaultSpec) -> int | None:
        """When ``fault`` ends, host ns, or None for a fault that lasts for good."""
        if fault.duration_s in (0.0, math.inf):
            return None
        return self.t0_ns + int((fault.start_s + fault.duration_s) * 1e9)
