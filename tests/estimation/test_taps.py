"""The radius/sideslip taps left pending by the fuses: when they run changes no estimate; the fit's shortcuts."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from estim_synth import T0_NS, SynthConfig, generate

from driftd.estimation import circle
from driftd.estimation.circle import _converged, _solve, irls, irls_stacked
from driftd.estimation.core import EstimatorCore, EstimatorParams
from hal.units import NS_PER_S


def same(a, b) -> bool:
    """Field by field, bit for bit, NaN equal to NaN."""
    return all(x == y or (isinstance(x, float) and math.isnan(x) and math.isnan(y))
               for x, y in zip(dataclasses.astuple(a), dataclasses.astuple(b), strict=True))


def test_taps_run_late_give_the_estimates_of_taps_run_at_once():
    run = generate(SynthConfig(duration_s=6.0, seed=2))
    eager, lazy = EstimatorCore(EstimatorParams()), EstimatorCore(EstimatorParams())
    next_eval, pending_seen, compared = T0_NS + NS_PER_S, 0, 0
    for m in run.measurements:
        while m.t_ns > next_eval:
            pending_seen = max(pending_seen, lazy.taps_pending)
            a, b = eager.estimate(next_eval), lazy.estimate(next_eval)  # lazy's run its taps here, first
            assert lazy.taps_pending == 0
            assert same(a, b), (next_eval, a, b)
            compared += a.valid and a.radius_ready
            next_eval += 30_000_000  # three taps (100 Hz) between estimates
        eager.fuse(m)
        eager.run_taps()
        lazy.fuse(m)
    assert pending_seen >= 3 and compared > 100
    lazy.run_taps()
    assert (eager.sideslip.accepted, eager.sideslip.predicted) == (lazy.sideslip.accepted, lazy.sideslip.predicted)


def _irls_reference(a, b, lam, p, max_iter=30, tol=1e-7):
    """The Huber IRLS loop without the unchanged-weights shortcut (every iteration solves)."""
    delta = 0.5 * lam
    ab = np.column_stack((a, b))
    for it in range(1, max_iter + 1):
        e = np.abs(b - a @ p)
        w = np.minimum(1.0, delta / np.maximum(e, 1e-300))
        G = (ab.T * w) @ ab
        p_new = _solve(G[:3, :3], G[:3, 3])
        p, done = p_new, _converged(p_new, p, tol)
        if done:
            return p, it, int(np.count_nonzero(e <= delta))
    return p, max_iter, int(np.count_nonzero(np.abs(b - a @ p) <= delta))


def test_irls_shortcut_is_the_full_loop_bit_for_bit(monkeypatch):
    solves = []
    monkeypatch.setattr(circle, "_solve", lambda g, h: solves.append(1) or _solve(g, h))
    rng = np.random.default_rng(5)
    saved = 0
    for noise, outliers in ((0.002, 0), (0.01, 0), (0.03, 5), (0.05, 20)):
        phi = np.linspace(0.0, 2.07, 150)
        pts = np.c_[np.cos(phi), np.sin(phi)] + rng.normal(0, noise, (150, 2))
        pts[rng.choice(150, outliers, replace=False)] += 0.6
        a = np.c_[2.0 * pts, np.ones(150)]
        b = np.einsum("ij,ij->i", pts, pts)
        warm = np.array([0.01, -0.01, 0.99])
        ref = _irls_reference(a, b, 0.1, warm)
        solves.clear()
        got = irls(a, b, 0.1, warm)
        saved += ref[1] - len(solves)  # iterations that solved nothing: the unchanged-weights shortcut
        assert ref[1:] == got[1:] and np.array_equal(ref[0], got[0]), (noise, ref, got)
        stacked = irls_stacked(np.column_stack((a, b)), 0.1, warm)
        assert stacked[1:] == got[1:] and np.array_equal(stacked[0], got[0])
    assert saved >= 1  # the clean arc at least (every point an inlier twice)
