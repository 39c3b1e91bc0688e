"""The repetitive steering correction (driftd/control/lap_learning.py): it learns away a sideslip error that repeats
every lap through a plant whose response is the table's (or within 60 deg of it), leaves an error below its dead
zone alone, stays bounded, and the controller starts it again on every new circle."""

from __future__ import annotations

import cmath
import math
import random

import pytest

from driftd.control.lap_learning import LapLearner, LapLearningParams

RATE = 1.38  # rad/s: the drift's lap rate at r 1 m
DT = 0.01


def _laps(learner: LapLearner, laps: int, disturbance, skew_deg: float = 0.0) -> list[float]:
    """A quasi-static plant: the sideslip error is ``disturbance(phase)`` plus each learned harmonic through the
    table's response turned by ``skew_deg`` (a car that is not the model). The median |error| of each lap."""
    p = learner.p
    table = zip(p.response_gain, p.response_phase_deg, strict=True)
    g = [cmath.rect(m, math.radians(ph + skew_deg)) for m, ph in table]
    out, t = [], 0.0
    for _ in range(laps):
        errs = []
        for _ in range(round(2 * math.pi / RATE / DT)):
            phase = RATE * t
            e = disturbance(phase) + sum((gn * c * cmath.exp(1j * n * phase)).real
                                         for n, (gn, c) in enumerate(zip(g, learner.c, strict=True), start=1))
            learner.step(phase, RATE, e, DT)
            errs.append(abs(e))
            t += DT
        out.append(sorted(errs)[len(errs) // 2])
    return out


def _patches(phase: float) -> float:
    return 0.02 * math.sin(2 * phase + 0.3) + 0.015 * math.sin(4 * phase - 1.0)


@pytest.mark.parametrize("skew_deg", [0.0, -60.0, 60.0])
def test_an_error_that_repeats_every_lap_is_learned_away(skew_deg: float) -> None:
    learner = LapLearner(LapLearningParams(enabled=True, settle_s=0.0))
    per_lap = _laps(learner, 10, _patches, skew_deg)
    print(f"skew {skew_deg:+.0f} deg, median |error| per lap:", [round(v, 4) for v in per_lap])
    assert per_lap[0] > 0.01
    assert per_lap[-1] < 0.5 * per_lap[0]
    if skew_deg == 0.0:
        assert per_lap[-1] < 0.004  # each harmonic learned down to the dead zone


@pytest.mark.parametrize("skew_deg", [-110.0, 110.0])
def test_a_response_far_from_the_table_is_found_on_the_car(skew_deg: float) -> None:
    """Beyond 90 deg from the table the fixed update pushes the wrong way; the estimate of G_n turns it round."""
    rng = random.Random(1)

    def noisy(phase: float) -> float:
        return _patches(phase) + rng.gauss(0.0, 0.005)  # the estimate's noise, ~its median error

    fixed = _laps(LapLearner(LapLearningParams(enabled=True, settle_s=0.0, adapt_response=False)), 12, noisy, skew_deg)
    learner = LapLearner(LapLearningParams(enabled=True, settle_s=0.0, adapt_response=True))
    adapted = _laps(learner, 12, noisy, skew_deg)
    print(f"skew {skew_deg:+.0f}: fixed", [round(v, 4) for v in fixed], "adapted", [round(v, 4) for v in adapted])
    assert fixed[-1] > 0.6 * fixed[0]  # the table alone does not get there in 12 laps
    assert adapted[-1] < 0.4 * adapted[0]
    for n in (2, 4):  # the harmonics the disturbance has: their G_n turned most of the way (the prior pulls back)
        true = learner.table[n - 1] * cmath.rect(1.0, math.radians(skew_deg))
        assert abs(math.degrees(cmath.phase(learner.response[n - 1] / true))) < 45.0


@pytest.mark.parametrize("settling_laps", [1, 2, 3])
def test_an_error_that_changes_by_itself_does_not_turn_the_response_round(settling_laps: int) -> None:
    """After a drift start the error still grows while the steering integral learns the car (seed 2's car 14: its
    harmonic 2 went 8 -> 16 -> 24 mrad over three laps whatever the correction did). Those laps read as a response
    far from the table's; taken at once, they turned the update the wrong way and the error grew for laps after
    the settling ended. Bounded per lap, the estimate stays near the plant's (the table here) and the error
    falls from the lap the settling ends."""

    def settling(phase: float) -> float:
        laps = phase / (2 * math.pi)
        return (0.01 + 0.02 * min(laps / settling_laps, 1.0)) * math.sin(2 * phase + 0.3)

    learner = LapLearner(LapLearningParams(enabled=True, settle_s=0.0, adapt_response=True))
    per_lap = _laps(learner, 10, settling)
    print(f"settling {settling_laps} laps, median |error| per lap:", [round(v, 4) for v in per_lap])
    assert max(per_lap[settling_laps + 1:]) < per_lap[settling_laps]
    assert per_lap[-1] < 0.004


def test_laps_while_the_circle_moves_are_no_evidence() -> None:
    """After an entry the planner still moves the circle: the error then changes for reasons of its own."""
    learner = LapLearner(LapLearningParams(enabled=True, settle_s=0.0, adapt_response=True))
    steps = round(2 * math.pi / RATE / DT)
    for i in range(8 * steps):
        phase = RATE * i * DT
        learner.step(phase, RATE, 0.02 * math.sin(2 * phase) + 0.0001 * i * DT, DT, steady=False)
    assert learner.c[1] != 0j  # it learned (the correction follows the moving circle)
    assert learner.response == learner.table  # but took no lap as evidence of G_n


def test_without_evidence_the_response_stays_the_table() -> None:
    learner = LapLearner(LapLearningParams(enabled=True, settle_s=0.0, adapt_response=True))
    _laps(learner, 6, lambda ph: 0.001 * math.sin(2 * ph))  # below the dead zone: c never moves
    assert learner.response == learner.table
    learner.response[0] = 1j
    learner.reset()
    assert learner.response == learner.table


def test_an_error_below_the_dead_zone_is_left_to_the_feedback() -> None:
    learner = LapLearner(LapLearningParams(enabled=True, settle_s=0.0, deadzone_rad=0.004))
    _laps(learner, 6, lambda ph: 0.003 * math.sin(2 * ph))
    assert all(c == 0j for c in learner.c)


def test_nothing_is_learned_while_the_drift_settles() -> None:
    learner = LapLearner(LapLearningParams(enabled=True, settle_s=3.0))
    for i in range(290):
        assert learner.step(RATE * i * DT, RATE, 0.05, DT) == 0.0
    assert all(c == 0j for c in learner.c)


def test_the_correction_stays_bounded() -> None:
    p = LapLearningParams(enabled=True, settle_s=0.0, limit_rad=0.02)
    learner = LapLearner(p)
    _laps(learner, 6, lambda ph: 0.3 * math.sin(2 * ph))  # beyond what the bound can cancel
    assert max(abs(c) for c in learner.c) <= p.limit_rad + 1e-12
    assert max(abs(learner.correction(k * 0.01)) for k in range(629)) <= 4 * p.limit_rad


def test_a_response_table_of_two_lengths_is_refused() -> None:
    problems = LapLearningParams(response_gain=(0.3, 0.2), response_phase_deg=(90.0,)).problems()
    assert problems and "one phase per gain" in problems[0]


def test_it_is_off_unless_enabled_and_starts_again_on_a_new_circle() -> None:
    from dataclasses import replace

    from driftd.control.controller import ControllerParams, DriftController

    assert DriftController(ControllerParams()).lap is None
    ctl = DriftController(ControllerParams(lap_learning=LapLearningParams(enabled=True)))
    ctl._lap_correction(_estimate(), 1, 0.0, DT)
    ctl.lap.c = [0.01 + 0j] * len(ctl.lap.c)
    ctl._lap_correction(_estimate(), 1, 0.0, DT)
    assert ctl.lap.c[0] != 0j  # the same circle: what it learned stays
    ctl.planner.set_reference(replace(ctl.planner.active, radius_m=1.2))
    assert ctl._lap_correction(_estimate(), 1, 0.0, DT) == 0.0
    assert all(c == 0j for c in ctl.lap.c)


def _estimate():
    from driftd.estimation.estimate import Estimate

    return Estimate(t_ns=0, x_m=1.0, y_m=0.0, vx_m_s=0.0, vy_m_s=1.4, speed_m_s=1.4, theta_rad=math.pi / 2,
                    psi_rad=0.0, yaw_rate_rad_s=1.4, beta_rad=-1.4, beta_var_rad2=1e-4, pos_var_m2=1e-4)
