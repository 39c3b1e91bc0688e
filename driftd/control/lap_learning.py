"""Repetitive control of the sideslip: a steering correction learned per harmonic of the lap.

A floor's grip patches are fixed to the floor and the car passes them at the same phase of every lap, so the
sideslip error they cause repeats lap after lap (traced on bench/robust.py's patch cars: the error's lap-to-lap
correlation is 0.92-0.98 and the per-phase mean holds 90 % of its variance; 93-95 % of its power is at 0.2-1 Hz,
the lap's harmonics 1-5). Feedback cannot
cancel it: the drift's own mode is at the lap rate and the servo and the estimate lag. A correction that knows the
phase acts ahead of the patch.

The correction is ``u(phi) = sum_n Re(c_n exp(i n phi))`` over harmonics ``n = 1..N`` of the lap phase ``phi``
(the angle of the car about the circle's centre, increasing along the direction of travel). Each tick the
sideslip error's harmonics are demodulated, ``e_n = 2 <e exp(-i n phi)>`` over the lap, and every ``c_n`` moves
by ``-gain_per_lap * e_n / G_n`` per lap, where ``G_n`` (``response_gain``, ``response_phase_deg``) is the closed
loop's response of the sideslip error to a steering correction at that harmonic: the error's change per unit of
``c_n``. The table is measured on the nominal car (the model) on a patched floor by injecting a known correction
(docs/control.md, "Repetitive control"); the update converges while the true car's response is within 90 deg of
the table's. Measured on bench/robust.py's cars the response is not the model's everywhere (car 03, grip x0.77:
G_2 80 deg from the table's), so with ``adapt_response`` each ``G_n`` is also estimated on the car, lap by lap,
from how the lap's error moved with the lap's correction, the table as its prior. The mean (n = 0) is the
steering integral's.
"""

from __future__ import annotations

import cmath
import math
from dataclasses import dataclass

from hal.params import param


@dataclass(frozen=True, slots=True)
class LapLearningParams:
    """The harmonics learned, the learning rate, the closed loop's response per harmonic and the bounds."""

    enabled: bool = param(False, doc="learn a steering correction per harmonic of the lap (grip patches; "
                                      "docs/control.md 'Repetitive control')")
    gain_per_lap: float = param(0.5, ge=0.0, le=1.0, doc="share of each harmonic's error taken out per lap "
                                                          "(1: all of it at once if the response table were exact)")
    response_gain: tuple[float, ...] = param((0.35, 0.14, 0.26, 0.15, 0.22),
                                             doc="|G_n|: rad of sideslip error per rad of steering correction at "
                                                 "harmonic n = 1, 2, ... of the lap (its length is the number of "
                                                 "harmonics learned)")
    response_phase_deg: tuple[float, ...] = param((135.0, 149.0, 108.0, 84.0, 54.0),
                                                  doc="arg G_n, degrees, one per harmonic in response_gain")
    limit_rad: float = param(0.2, gt=0.0, le=0.5, doc="bound of the correction (and of each harmonic's amplitude)")
    leak_per_s: float = param(0.002, ge=0.0, le=10.0, doc="forgetting, per second (a patch that moves or wears)")
    deadzone_rad: float = param(0.002, ge=0.0, le=0.1, doc="a harmonic is learned only by what its lap-averaged "
                                                            "error exceeds this (a car without patches has no "
                                                            "repeating error to learn: its settling and noise "
                                                            "stay out)")
    adapt_response: bool = param(True, doc="estimate the phase of each harmonic's response G_n on the car, lap "
                                            "by lap, from how the lap's error moved with the lap's correction "
                                            "(least squares with the table as its prior; the magnitude stays the "
                                            "table's): a car whose response is more than ~60 deg from the "
                                            "table's learns slowly or not at all without it")
    response_prior_rad: float = param(0.03, gt=0.0, le=1.0, doc="the table's weight in that estimate, as the "
                                                                "change of c_n (rad) one lap's evidence must "
                                                                "make to count as much as the table")
    response_memory_laps: float = param(6.0, ge=1.0, le=100.0, doc="laps over which the response estimate's "
                                                                   "evidence is kept (older laps fade)")
    response_turn_deg_per_lap: float = param(45.0, gt=0.0, le=180.0, doc="how far that estimate's phase may "
                                             "move per lap (one lap's evidence can be a change of the error "
                                             "that the correction did not cause: the drift still settling, "
                                             "the lap's noise; consistent laps still turn it round in a few)")
    settle_s: float = param(3.0, ge=0.0, le=600.0, doc="learning starts this long after the drift begins or the "
                                                       "target circle changes (the first transient does not "
                                                       "repeat)")

    def problems(self) -> list[str]:
        """Checks the field bounds cannot express (reported under ``controller.lap_learning.``)."""
        out = []
        if len(self.response_gain) != len(self.response_phase_deg):
            out.append(f"response_gain has {len(self.response_gain)} harmonics and response_phase_deg "
                       f"{len(self.response_phase_deg)}: give one phase per gain")
        if not self.response_gain or any(not (0.0 < g <= 100.0) for g in self.response_gain):
            out.append(f"response_gain {self.response_gain}: each must be in (0, 100] rad/rad, at least one")
        return out


class LapLearner:
    """The learned harmonics. ``reset`` for a new circle; ``step`` every drift tick."""

    def __init__(self, p: LapLearningParams) -> None:
        self.p = p
        self.table = [cmath.rect(g, math.radians(ph)) for g, ph in zip(p.response_gain, p.response_phase_deg,
                                                                     strict=True)]
        self.reset()

    def reset(self) -> None:
        n = len(self.table)
        self.c = [0j] * n
        self.e = [0j] * n  # each harmonic's error, averaged over the last lap
        self.response = list(self.table)  # G_n as estimated on this car (the table until it has evidence)
        self._k = [-self.p.gain_per_lap / g for g in self.response]  # what each lap's error moves c_n by
        self._c_avg = [0j] * n  # c_n averaged as e_n is, so that e_avg = d + G c_avg holds for a static plant
        self._last: list[tuple[complex, complex]] | None = None  # the previous lap's (e_n, c_avg_n)
        self._s_ec = [0j] * n  # the evidence: sum of de conj(dc) and |dc|^2 over the laps, fading
        self._s_cc = [0.0] * n
        self._lap_s = 0.0  # share of the current lap done
        self._lap_steady = True  # the circle held still for all of it
        self._wait_s = self.p.settle_s

    def correction(self, phase_rad: float) -> float:
        """The steering correction at ``phase_rad`` (rad, anticlockwise frame)."""
        return sum((c * cmath.exp(1j * n * phase_rad)).real for n, c in enumerate(self.c, start=1))

    def step(self, phase_rad: float, rate_rad_s: float, e_beta_rad: float, dt_s: float, steady: bool = True) -> float:
        """Learn from the sideslip error ``e_beta_rad`` at ``phase_rad`` (the lap advancing at ``rate_rad_s``)
        over ``dt_s``; the correction for now. ``steady`` False while the circle itself still moves: the error
        then changes for reasons of its own, so that lap is no evidence of the response."""
        p = self.p
        if self._wait_s > 0.0:
            self._wait_s -= dt_s
            return self.correction(phase_rad)
        lap_share = abs(rate_rad_s) * dt_s / (2.0 * math.pi)
        blend = min(lap_share, 1.0)
        leak = max(0.0, 1.0 - p.leak_per_s * dt_s)
        for i, k in enumerate(self._k):
            e = self.e[i] = self.e[i] + (2.0 * e_beta_rad * cmath.exp(-1j * (i + 1) * phase_rad) - self.e[i]) * blend
            size = abs(e)
            excess = (size - p.deadzone_rad) / size if size > p.deadzone_rad else 0.0
            c = (self.c[i] + k * e * excess * lap_share) * leak
            self.c[i] = c if abs(c) <= p.limit_rad else c * (p.limit_rad / abs(c))
            if p.adapt_response:  # only the response estimate reads it
                self._c_avg[i] += (self.c[i] - self._c_avg[i]) * blend
        if p.adapt_response:
            self._lap_steady = self._lap_steady and steady
            self._lap_s += lap_share
            if self._lap_s >= 1.0:
                self._lap_s -= 1.0
                self._lap_done()
        u = self.correction(phase_rad)
        return min(max(u, -p.limit_rad), p.limit_rad)

    def _lap_done(self) -> None:
        """A lap ended: the change of each harmonic's error since the last lap against the change of its averaged
        correction is evidence of G_n (de = G dc); the estimate is the table's prior plus that evidence, least
        squares. Only its phase is taken: a wrong phase turns the update away from the error (beyond 90 deg, the
        wrong way), a wrong magnitude only makes it slower or faster, and an underestimated one would multiply
        the lap's noise into the correction. The phase moves at most ``response_turn_deg_per_lap`` a lap: after a
        drift start the error still changes for reasons of its own (seed 2's car 14: one lap turned G_2 by 138 deg,
        where the car's own is 5 deg from the table's) and the lap's noise is as large as the correction's effect;
        evidence that holds lap after lap still turns it round in a few laps."""
        p = self.p
        now = list(zip(self.e, self._c_avg, strict=True))
        last, self._last = self._last, now
        steady, self._lap_steady = self._lap_steady, True
        if last is None or not steady:
            self._last = now if steady else None
            return
        fade = 1.0 - 1.0 / p.response_memory_laps
        prior = p.response_prior_rad ** 2
        max_turn = math.radians(p.response_turn_deg_per_lap)
        for i, ((e1, c1), (e0, c0)) in enumerate(zip(now, last, strict=True)):
            de, dc = e1 - e0, c1 - c0
            self._s_ec[i] = self._s_ec[i] * fade + de * dc.conjugate()
            self._s_cc[i] = self._s_cc[i] * fade + abs(dc) ** 2
            table = self.table[i]
            g = (prior * table + self._s_ec[i]) / (prior + self._s_cc[i])
            turn = min(max(cmath.phase(g / self.response[i]), -max_turn), max_turn)
            self.response[i] *= cmath.rect(1.0, turn)
            self._k[i] = -p.gain_per_lap / self.response[i]
