"""The response table of the repetitive steering correction (driftd/control/lap_learning.py), measured.

    python bench/lap_response.py [--amp 0.02] [--harmonics 4] [--patch-seed 1] [--car I --seed S]

Two 60 s daemon runs (virtual time, shipped sim.toml) of the nominal car (the model) in the drift on a floor with
grip patches (``--car I`` takes bench/robust.py's car I of ``--seed S`` instead): one as it is, one with a known
steering correction ``amp * sum_n sin(n phi + 0.7 n)`` in place of the learned one. Demodulated over the lap phase
(from 15 s), the sideslip error's harmonics differ by ``G_n`` times the correction's: ``G_n = (e_n' - e_n) / u_n``.
Prints ``response_gain`` / ``response_phase_deg`` as a TOML snippet for ``[controller.lap_learning]`` and the
table. The learner is off in both runs' learning (the correction is imposed), on for its phase bookkeeping.
"""

from __future__ import annotations

import argparse
import cmath
import math
import pathlib
import sys
from typing import Any

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

from eval_control import _merge, run_daemon
from robust import Car, draw_car

T0_S = 15.0


class _Imposed:
    """Stands in for the controller's LapLearner: imposes the correction and records (t, phase, error, u)."""

    def __init__(self, amp_rad: float, harmonics: int) -> None:
        self.amp_rad, self.harmonics = amp_rad, harmonics
        self.c: list[complex] = []
        self.rows: list[tuple[float, float, float, float]] = []
        self._t_s = 0.0

    def reset(self) -> None:
        pass

    def step(self, phase_rad: float, rate_rad_s: float, e_beta_rad: float, dt_s: float, steady: bool = True) -> float:
        self._t_s += dt_s
        u = self.amp_rad * sum(math.sin(n * phase_rad + 0.7 * n) for n in range(1, self.harmonics + 1))
        self.rows.append((self._t_s, phase_rad, e_beta_rad, u))
        return u


def _harmonic(rows: list[tuple[float, float, float, float]], n: int, col: int) -> complex:
    used = [r for r in rows if r[0] > T0_S]
    return 2.0 * sum(r[col] * cmath.exp(-1j * n * r[1]) for r in used) / len(used)


def _run(car: Car, amp_rad: float, harmonics: int) -> _Imposed:
    imposed = _Imposed(amp_rad, harmonics)

    def make(daemon: Any, _res: Any):
        def hook(_step: Any) -> None:
            controller = daemon.pipeline.controller
            if controller.lap is not imposed:
                controller.lap = imposed
        return hook

    run_daemon(_merge(car.overrides(), {"controller": {"lap_learning": {"enabled": True}}}), car.run_seed, 60.0,
               make)
    return imposed


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--amp", type=float, default=0.02, help="correction per harmonic, rad (default 0.02)")
    ap.add_argument("--harmonics", type=int, default=4)
    ap.add_argument("--patch-seed", type=int, default=1)
    ap.add_argument("--car", type=int, help="bench/robust.py's car I instead of the nominal car")
    ap.add_argument("--seed", type=int, default=1, help="with --car: robust.py's seed")
    a = ap.parse_args()
    import logging

    import structlog

    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))
    car = (draw_car(a.seed, a.car) if a.car is not None
           else Car(name="nominal-patches", start="drift", run_seed=1, patches=True, patch_seed=a.patch_seed))
    base, imposed = _run(car, 0.0, a.harmonics), _run(car, a.amp, a.harmonics)
    gains, phases = [], []
    print(f"{car.name}: | n | base error rad | correction rad | G_n rad/rad | arg G_n deg |\n|---|---|---|---|---|")
    for n in range(1, a.harmonics + 1):
        e0, e1, u = (_harmonic(base.rows, n, 2), _harmonic(imposed.rows, n, 2), _harmonic(imposed.rows, n, 3))
        g = (e1 - e0) / u
        gains.append(round(abs(g), 2))
        phases.append(round(math.degrees(cmath.phase(g))))
        print(f"| {n} | {abs(e0):.4f} | {abs(u):.4f} | {abs(g):.2f} | {math.degrees(cmath.phase(g)):+.0f} |")
    print(f"\n[controller.lap_learning]\nresponse_gain = {gains}\nresponse_phase_deg = {[float(p) for p in phases]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
