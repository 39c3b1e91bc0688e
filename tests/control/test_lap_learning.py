"""The lap-indexed steering correction (driftd/control/lap_learning.py): it learns a disturbance that repeats at
the same phase of every lap, keeps a zero mean (the steady offset is the PID integral's) and stays bounded."""

from __future__ import annotations

import math

from driftd.control.lap_learning import LapLearner, LapLearningParams

RATE = 1.38  # rad/s: the drift's lap rate at r 1 m
DT = 0.01


def _laps(learner: LapLearner, laps: int, disturbance, gain_rad_per_rad: float = -1.0) -> list[float]:
    """A plant whose sideslip error is ``disturbance(phase)`` plus the correction applied ``lead_s`` earlier times
    ``gain``; the median |error| of each lap."""
    lead = learner.p.lead_s
    applied: list[tuple[float, float]] = []  # (t, correction)
    out, t = [], 0.0
    for _ in range(laps):
        errs = []
        for _ in range(round(2 * math.pi / RATE / DT)):
            phase = RATE * t
            past = [u for ts, u in applied if ts <= t - lead]
            e = disturbance(phase) + gain_rad_per_rad * (past[-1] if past else 0.0)
            applied.append((t, learner.step(phase, RATE, e, DT)))
            applied = applied[-200:]
            errs.append(abs(e))
            t += DT
        out.append(sorted(errs)[len(errs) // 2])
    return out


def test_a_disturbance_that_repeats_every_lap_is_learned_away() -> None:
    learner = LapLearner(LapLearningParams(enabled=True, gain=0.5, lead_s=0.3))
    per_lap = _laps(learner, 12, lambda ph: 0.03 * math.sin(3 * ph))
    print("median |error| per lap:", [round(v, 4) for v in per_lap])
    assert per_lap[0] > 0.015
    assert per_lap[-1] < 0.3 * per_lap[0]


def test_the_learned_correction_has_no_mean_and_stays_bounded() -> None:
    p = LapLearningParams(enabled=True, gain=0.5, limit_rad=0.02)
    learner = LapLearner(p)
    _laps(learner, 6, lambda ph: 0.05 + 0.2 * math.sin(ph))  # a steady offset and a disturbance beyond the limit
    assert abs(sum(learner.u) / len(learner.u)) < 1e-9
    assert max(abs(u) for u in learner.u) <= p.limit_rad


def test_it_is_off_unless_enabled() -> None:
    from driftd.control.controller import ControllerParams, DriftController

    assert DriftController(ControllerParams()).lap is None
