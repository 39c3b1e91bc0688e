"""The run summary: fixed keys (schema 1), filled from what the run saw; null where a subsystem is absent.

Keys::

    schema                  1
    sim_duration_s          simulated (or real) seconds the daemon ran
    wall_s                  wall-clock seconds (the only key that differs between two runs of one seed)
    seed                    the seed of every random stream
    circles                 full turns around the desired centre inside the evaluation window
    truth                   radius_error_median_m, radius_error_mean_m, sideslip_error_median_rad,
                            sideslip_error_mean_rad, centre_offset_m  (truth against the reference)
    estimate                position_error_median_m, radius_error_median_m, sideslip_error_median_rad
                            (estimate against truth)
    control                 rate_hz, period_error_p99_ms, deadline_misses, tick_compute_p50_ms, tick_compute_p99_ms,
                            sensor_to_command_p50_ms, sensor_to_command_p99_ms
    estimator               update_rate_hz, fused, rejected, late (each a map source -> count)
    mode_final              the controller mode when the run ended
    faults                  the failsafe reasons that fired, in order
    process                 cpu_user_s, cpu_system_s, cpu_share, rss_peak_mb, sim_cpu_share (wall-clock figures,
                            like wall_s)
    recording               null without --record, else path, messages, dropped, failed (null, or why the
                            recording stopped early: "ENOSPC: No space left on device"; driftd run then exits 4)

Control figures: ``period_error`` is each tick's wake-up minus its deadline; ``tick_compute`` is estimate ->
command (the pipeline's control step, wall clock); ``sensor_to_command`` is, per command sent, the time from the
``t_recv_ns`` of the newest measurement (by ``t_ns``) fused into the estimate it used to when ``actuator.send``
returned (daemon clock; most of it is the queue's fusion horizon). ``cpu_share`` is the process's CPU seconds
(every thread) over the wall seconds of the run: 1.0 = one core busy; ``sim_cpu_share`` the same for the simulated
world's own process (real time, every device a mock: hal/sim/process.py; null otherwise), which is not in it.

Evaluation window ("after the drift is established"): from ``settle_s`` (config ``run.settle_s``, default 10 s)
after the controller first entered the ``drift`` mode until the end of the run. Radius error is
|distance from the true position to the desired centre - r0|; sideslip error is |beta_true - beta_ref|;
``centre_offset_m`` is the distance from the desired centre to the centre of a circle fitted (Kasa) to the true
positions in the window. Estimate errors compare the controller's estimate with truth at the same tick: position
error is the Euclidean distance, radius error |r_est - r_true| of the distances to the desired centre, sideslip
error |beta_est - beta_true| (wrapped).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from driftd.estimation.circle import kasa_fit
from driftd.observers import Observer
from hal.units import wrap_angle

SCHEMA = 1
CONTROL_KEYS = ("rate_hz", "period_error_p99_ms", "deadline_misses", "tick_compute_p50_ms", "tick_compute_p99_ms",
                "sensor_to_command_p50_ms", "sensor_to_command_p99_ms")
PROCESS_KEYS = ("cpu_user_s", "cpu_system_s", "cpu_share", "rss_peak_mb", "sim_cpu_share")


# Columns of the evaluation window's table (one row per control tick).
_T, _TX, _TY, _TB, _EX, _EY, _EB = range(7)
MAX_ROWS = 1 << 16  # ~3.7 MB of float64 at most: a 100 Hz run keeps every tick for 11 minutes, then thins out


@dataclass
class SummaryCollector:
    """Fed once per control tick in the evaluation window; turns into the summary dict at the end.

    Bounded memory however long the daemon runs: the rows live in one float64 table that grows to ``max_rows``;
    when full, every second row is dropped and from then on only every ``stride``-th tick is kept (a uniform
    thinning of the whole window, so medians and means stay those of the window). The circle count does not
    depend on it (accumulated at every tick).
    """

    centre_x_m: float = 0.0
    centre_y_m: float = 0.0
    radius_m: float = 1.0
    beta_ref_rad: float = -1.4
    max_rows: int = MAX_ROWS
    _table: np.ndarray = field(init=False, repr=False)
    _n: int = 0
    _stride: int = 1  # keep one tick in this many
    _seen: int = 0
    _turned_rad: float = 0.0  # signed angle swept around the centre, accumulated per row (O(1) for the status line)
    _last_angle: float | None = None

    def __post_init__(self) -> None:
        if self.max_rows < 2:
            raise ValueError(f"max_rows must be >= 2, got {self.max_rows}")
        self._table = np.empty((min(1024, self.max_rows), 7))

    def add(self, t_ns: int, truth: Any, estimate: Any) -> None:
        angle = math.atan2(truth.y_m - self.centre_y_m, truth.x_m - self.centre_x_m)
        if self._last_angle is not None:
            self._turned_rad += wrap_angle(angle - self._last_angle)
        self._last_angle = angle
        self._seen += 1
        if (self._seen - 1) % self._stride:
            return
        ex = ey = eb = math.nan
        if estimate is not None and getattr(estimate, "valid", False):
            ex, ey, eb = estimate.x_m, estimate.y_m, estimate.beta_rad
        if self._n == len(self._table):
            self._make_room()
        self._table[self._n] = (t_ns, truth.x_m, truth.y_m, truth.beta_rad, ex, ey, eb)
        self._n += 1

    def _make_room(self) -> None:
        if len(self._table) < self.max_rows:
            grown = np.empty((min(2 * len(self._table), self.max_rows), 7))
            grown[: self._n] = self._table[: self._n]
            self._table = grown
            return
        kept = self._table[: self._n : 2].copy()  # rows 0, 2, 4, ...: ticks 0, 2s, 4s, ... of the window
        self._n = len(kept)
        self._table[: self._n] = kept
        self._stride *= 2

    @property
    def rows(self) -> np.ndarray:
        """The kept rows (a view): columns t_ns, true x, y, beta, estimated x, y, beta (NaN without an estimate)."""
        return self._table[: self._n]

    def set_reference(self, centre_x_m: float, centre_y_m: float, radius_m: float, beta_ref_rad: float) -> None:
        """The reference the errors are measured against (the controller's target at the end of the run)."""
        self.centre_x_m, self.centre_y_m = centre_x_m, centre_y_m
        self.radius_m, self.beta_ref_rad = radius_m, beta_ref_rad

    def truth_block(self) -> dict[str, float | None]:
        rows = self.rows
        if len(rows) < 2:
            return dict.fromkeys(("radius_error_median_m", "radius_error_mean_m", "sideslip_error_median_rad",
                                  "sideslip_error_mean_rad", "centre_offset_m"))
        x, y = rows[:, _TX], rows[:, _TY]
        d = np.hypot(x - self.centre_x_m, y - self.centre_y_m)
        rad_err = np.abs(d - self.radius_m)
        beta_err = np.abs(_wrap_array(rows[:, _TB] - self.beta_ref_rad))
        centre = kasa_fit(np.column_stack((x, y)))
        return {
            "radius_error_median_m": _r(np.median(rad_err)),
            "radius_error_mean_m": _r(np.mean(rad_err)),
            "sideslip_error_median_rad": _r(np.median(beta_err)),
            "sideslip_error_mean_rad": _r(np.mean(beta_err)),
            "centre_offset_m": _r(math.hypot(centre.x0_m - self.centre_x_m, centre.y0_m - self.centre_y_m)),
        }

    def estimate_block(self) -> dict[str, float | None]:
        rows = self.rows[np.isfinite(self.rows[:, _EX])]
        if not len(rows):
            return dict.fromkeys(("position_error_median_m", "radius_error_median_m", "sideslip_error_median_rad"))
        tx, ty, ex, ey = rows[:, _TX], rows[:, _TY], rows[:, _EX], rows[:, _EY]
        d_true = np.hypot(tx - self.centre_x_m, ty - self.centre_y_m)
        d_est = np.hypot(ex - self.centre_x_m, ey - self.centre_y_m)
        beta_err = np.abs(_wrap_array(rows[:, _EB] - rows[:, _TB]))
        return {
            "position_error_median_m": _r(np.median(np.hypot(ex - tx, ey - ty))),
            "radius_error_median_m": _r(np.median(np.abs(d_est - d_true))),
            "sideslip_error_median_rad": _r(np.median(beta_err)),
        }

    def circles(self) -> float | None:
        """Full turns around the desired centre so far (the sweep is accumulated as rows arrive)."""
        if self._seen < 2:
            return None
        return _r(abs(self._turned_rad) / (2.0 * math.pi), 3)


class SummaryTap(Observer):
    """Simulation only: feeds ``collector`` with truth (``truth_at(t_ns)``, the simulated world's) and the estimate
    at every tick of the evaluation window, which opens ``settle_ns`` after the first tick in the ``drift`` mode."""

    def __init__(self, collector: SummaryCollector, truth_at: Any, settle_ns: int) -> None:
        self.collector = collector
        self.truth_at = truth_at
        self.settle_ns = settle_ns
        self.drift_since_ns: int | None = None

    def on_tick(self, step: Any, missed: int) -> None:
        t_ns = step.t_ns
        if self.drift_since_ns is None:
            if step.mode != "drift":
                return
            self.drift_since_ns = t_ns
        if t_ns >= self.drift_since_ns + self.settle_ns:
            self.collector.add(t_ns, self.truth_at(t_ns), step.estimate)


def _wrap_array(a: np.ndarray) -> np.ndarray:
    """:func:`wrap` on every element."""
    w = np.fmod(a + math.pi, 2.0 * math.pi)
    w = np.where(w <= 0.0, w + 2.0 * math.pi, w)
    return w - math.pi


def _r(v: float, nd: int = 5) -> float:
    return round(float(v), nd)


def empty() -> dict[str, Any]:
    """The summary with every key present and nothing measured."""
    return {
        "schema": SCHEMA,
        "sim_duration_s": None,
        "wall_s": None,
        "seed": None,
        "circles": None,
        "truth": SummaryCollector().truth_block(),
        "estimate": SummaryCollector().estimate_block(),
        "control": dict.fromkeys(CONTROL_KEYS),
        "estimator": {"update_rate_hz": None, "fused": {}, "rejected": {}, "late": {}},
        "mode_final": None,
        "faults": [],
        "process": dict.fromkeys(PROCESS_KEYS),
        "recording": None,
    }


def format_table(summary: dict[str, Any]) -> str:
    """The summary as an aligned two-column table for a terminal."""
    lines: list[str] = []

    def put(key: str, value: Any) -> None:
        if isinstance(value, dict) and value and all(v is None or isinstance(v, dict | int | float | str)
                                                     for v in value.values()):
            if all(not isinstance(v, dict) for v in value.values()) and key in ("fused", "rejected", "late"):
                lines.append(f"{key:<36} {', '.join(f'{k}={v}' for k, v in sorted(value.items())) or '-'}")
                return
            for k, v in value.items():
                put(f"{key}.{k}", v)
            return
        if isinstance(value, list):
            value = ", ".join(map(str, value)) or "-"
        lines.append(f"{key:<36} {'-' if value is None or value == {} else value}")

    for k, v in summary.items():
        put(k, v)
    return "\n".join(lines)
