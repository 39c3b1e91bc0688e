"""The measurement queue: a heap on ``t_ns`` with a fusion horizon.

Drivers deliver samples out of order (the D435i's fixes arrive 30-60 ms after they were true, the ZED's ~20 ms,
the IMU's ~5 ms). The estimator fuses on a *delayed horizon* (PX4 EKF2's scheme): a sample is released once it is
older than ``now - horizon``, all released samples in ``t_ns`` order, and the output predictor carries the state
forward to now for the controller. A sample that arrives after the horizon has passed its time cannot be fused in
order any more: it is dropped and counted ``late`` (choose ``horizon_s`` above the worst latency you expect; the
``late`` counter says when it is not).

Rejected and counted, never raised: non-finite values (``nonfinite``), a ``t_ns`` in the future beyond a tolerance
(``future``), a ``t_ns`` not after the previous one of the same source (``duplicate`` when equal, ``backwards`` when
earlier; the fixes of one D435i frame share its ``t_ns``: among them only a repeat of the very same fix is a
``duplicate``), a full queue (``overflow``: the oldest sample is dropped, so the newest information wins).
"""

from __future__ import annotations

import heapq
import math
from collections import Counter
from dataclasses import dataclass, fields

from hal.params import param
from hal.samples import MEASUREMENT_TYPES, AnchorFix, Measurement

REJECT_KINDS = ("late", "duplicate", "backwards", "nonfinite", "future", "overflow")


@dataclass(frozen=True, slots=True)
class QueueParams:
    horizon_s: float = param(0.08, ge=0.0, le=1.0,
                             doc="fusion horizon: samples are fused once older than now - horizon")
    capacity: int = param(4096, ge=16, le=1_000_000, doc="samples held at most; the oldest is dropped beyond")
    future_tolerance_s: float = param(0.005, ge=0.0, le=1.0, doc="how far ahead of now a t_ns may be (clock skew)")


def source_of(m: Measurement) -> str:
    """The source name a sample is counted under: its type's ``SOURCE`` (hal.samples)."""
    if not isinstance(m, MEASUREMENT_TYPES):
        raise TypeError(f"not a measurement: {type(m).__name__}")
    return m.SOURCE


_CHECKED: dict[type, tuple[str, ...]] = {}  # per sample type, the fields whose floats must be finite


def _finite(m: Measurement) -> bool:
    names = _CHECKED.get(type(m))
    if names is None:  # dataclasses.fields() on every push: 0.3 % of a daemon run
        names = _CHECKED[type(m)] = tuple(f.name for f in fields(m) if not f.name.startswith("box_"))  # type: ignore[arg-type]
    for name in names:
        v = getattr(m, name)
        if isinstance(v, float) and not math.isfinite(v):
            return False
    return True


class MeasurementQueue:
    """Not thread-safe: producers and consumer run on one event loop."""

    def __init__(self, params: QueueParams | None = None) -> None:
        self.params = params or QueueParams()
        self._horizon_ns = int(self.params.horizon_s * 1e9)
        self._future_ns = int(self.params.future_tolerance_s * 1e9)
        self._heap: list[tuple[int, int, Measurement]] = []
        self._seq = 0  # ties on t_ns come out in arrival order
        self._released_ns = -1  # t_ns of the newest sample handed to the estimator
        self._last_by_source: dict[str, int] = {}
        self._frame_fixes: set[tuple[int, float, float]] = set()  # (anchor_id, range, bearing) at the last fix t_ns
        self.accepted: Counter[str] = Counter()
        self.rejected: dict[str, Counter[str]] = {k: Counter() for k in REJECT_KINDS}
        self.max_depth = 0

    def __len__(self) -> int:
        return len(self._heap)

    def push(self, m: Measurement, now_ns: int) -> str | None:
        """Queue ``m``. Returns None when accepted, else the reject kind (already counted)."""
        source = source_of(m)
        reason = self._check(m, source, now_ns)
        if reason is not None:
            self.rejected[reason][source] += 1
            return reason
        if isinstance(m, AnchorFix):
            if self._last_by_source.get(source) != m.t_ns:
                self._frame_fixes.clear()
            self._frame_fixes.add((m.anchor_id, m.range_m, m.bearing_rad))
        self._last_by_source[source] = m.t_ns
        if len(self._heap) >= self.params.capacity:
            _, _, dropped = heapq.heappop(self._heap)
            self.rejected["overflow"][source_of(dropped)] += 1
        heapq.heappush(self._heap, (m.t_ns, self._seq, m))
        self._seq += 1
        self.accepted[source] += 1
        self.max_depth = max(self.max_depth, len(self._heap))
        return None

    def _check(self, m: Measurement, source: str, now_ns: int) -> str | None:
        if not isinstance(m.t_ns, int) or not _finite(m):
            return "nonfinite"
        if m.t_ns > now_ns + self._future_ns:
            return "future"
        last = self._last_by_source.get(source)
        if last is not None:
            if m.t_ns == last and not (isinstance(m, AnchorFix)
                                       and (m.anchor_id, m.range_m, m.bearing_rad) not in self._frame_fixes):
                return "duplicate"
            if m.t_ns < last:
                return "backwards"
        if m.t_ns <= self._released_ns:
            return "late"
        return None

    def release_ns(self, now_ns: int) -> int:
        """Samples with ``t_ns`` at or before this are due."""
        return now_ns - self._horizon_ns

    def next_due_ns(self) -> int | None:
        """When the oldest queued sample becomes due (host ns), None when empty."""
        if not self._heap:
            return None
        return self._heap[0][0] + self._horizon_ns

    def pop_due(self, now_ns: int) -> list[Measurement]:
        """Every sample older than the horizon, in ``t_ns`` order."""
        out: list[Measurement] = []
        while (m := self.pop_next_due(now_ns)) is not None:
            out.append(m)
        return out

    def pop_next_due(self, now_ns: int) -> Measurement | None:
        """The oldest sample if it is older than the horizon (None: nothing is due)."""
        heap = self._heap
        if not heap or heap[0][0] > self.release_ns(now_ns):
            return None
        t_ns, _, m = heapq.heappop(heap)
        self._released_ns = t_ns
        return m

    def pending(self, source: str) -> list[Measurement]:
        """The queued (not yet due) samples of ``source``, in ``t_ns`` order; the queue is unchanged."""
        return [m for _, _, m in sorted(e for e in self._heap if source == e[2].SOURCE)]

    def counters(self) -> dict[str, dict[str, int]]:
        """``{"accepted": {source: n}, "late": {...}, ...}`` for diagnostics and the run summary."""
        out = {"accepted": dict(self.accepted)}
        out.update({k: dict(v) for k, v in self.rejected.items()})
        return out
