"""Kasa and the resilient (Huber) circle fit, and the radius estimator's memory."""

from __future__ import annotations

import math

import numpy as np
import pytest

from driftd.estimation.circle import DEFAULT_LAM_M2, RadiusEstimator, kasa_fit, kasa_solve, resilient_fit


def arc(n=150, r=1.0, centre=(0.3, -0.2), span=2.07, noise=0.02, outlier_frac=0.1, seed=0):
    """1.5 s at 100 Hz of the paper's drift (1.382 rad/s -> 2.07 rad of arc), outliers pushed outwards."""
    rng = np.random.default_rng(seed)
    phi = np.linspace(0.0, span, n)
    pts = np.c_[centre[0] + r * np.cos(phi), centre[1] + r * np.sin(phi)] + rng.normal(0, noise, (n, 2))
    k = rng.choice(n, round(outlier_frac * n), replace=False)
    radial = np.c_[np.cos(phi[k]), np.sin(phi[k])]
    pts[k] += radial * rng.uniform(0.4, 1.2, (k.size, 1)) + rng.normal(0, 0.1, (k.size, 2))
    return pts


def huber(e, delta):
    a = np.abs(e)
    return np.where(a <= delta, e * e, 2 * delta * a - delta * delta)


def test_kasa_is_exact_on_a_clean_circle():
    fit = kasa_fit(arc(noise=0.0, outlier_frac=0.0))
    assert fit.ok
    assert fit.x0_m == pytest.approx(0.3, abs=1e-9) and fit.y0_m == pytest.approx(-0.2, abs=1e-9)
    assert fit.r_m == pytest.approx(1.0, abs=1e-9)


def test_kasa_from_running_sums_is_the_batch_fit():
    # A sliding window keeps A^T A and A^T b itself (adding the new point's terms, removing the oldest's):
    # the fit from those sums must be the batch fit of the points left in the window.
    pts = arc(seed=3)
    rows = np.c_[2.0 * pts, np.ones(len(pts))]
    b = np.einsum("ij,ij->i", pts, pts)
    ata, atb = rows[:100].T @ rows[:100], rows[:100].T @ b[:100]
    for k in range(100, len(pts)):
        ata += np.outer(rows[k], rows[k]) - np.outer(rows[k - 100], rows[k - 100])
        atb += rows[k] * b[k] - rows[k - 100] * b[k - 100]
    window, batch = kasa_solve(ata, atb, 100), kasa_fit(pts[-100:])
    assert window.ok and window.inliers == 100
    for got, want in ((window.x0_m, batch.x0_m), (window.y0_m, batch.y0_m), (window.r_m, batch.r_m)):
        assert got == pytest.approx(want, abs=1e-9)


def test_kasa_solve_refuses_collinear_points():
    pts = np.c_[np.linspace(0.0, 1.0, 20), np.linspace(0.0, 2.0, 20)]
    rows = np.c_[2.0 * pts, np.ones(20)]
    fit = kasa_solve(rows.T @ rows, rows.T @ np.einsum("ij,ij->i", pts, pts), 20)
    assert not fit.ok and math.isnan(fit.r_m)


@pytest.mark.parametrize("seed", range(5))
def test_resilient_fit_holds_the_radius_where_kasa_breaks(seed):
    pts = arc(seed=seed)
    kasa = kasa_fit(pts)
    res = resilient_fit(pts)
    assert abs(res.r_m - 1.0) <= 0.03
    assert math.hypot(res.x0_m - 0.3, res.y0_m + 0.2) <= 0.05
    assert abs(kasa.r_m - 1.0) >= 0.10
    assert 0.8 * 150 <= res.inliers <= 0.95 * 150  # the 15 outliers are out


def test_outliers_cost_the_polished_fit_nothing_and_the_paper_fit_little():
    err = {}
    for key, frac, cut in (("clean", 0.0, 4.0), ("polished", 0.1, 4.0), ("huber", 0.1, None), ("kasa", 0.1, -1)):
        e = [
            abs(
                (
                    kasa_fit(arc(seed=s, outlier_frac=frac))
                    if cut == -1
                    else resilient_fit(arc(seed=s, outlier_frac=frac), cut_factor=cut)
                ).r_m
                - 1.0
            )
            for s in range(20)
        ]
        err[key] = float(np.median(e))
    assert err["polished"] <= 1.2 * err["clean"] + 0.002
    assert err["polished"] < err["huber"] < err["kasa"] / 2


def test_elimination_of_r_t_and_a_t_gives_the_huber_loss():
    """min over a of (e + a)^2 + lam |a| (the paper's problem per point, r_t^2 = r^2 chosen) is Huber(e, lam/2)."""
    lam = DEFAULT_LAM_M2
    grid = np.linspace(-2, 2, 400001)
    for e in (-0.7, -0.05, -0.01, 0.0, 0.02, 0.049, 0.2, 1.3):
        brute = np.min((e + grid) ** 2 + lam * np.abs(grid))
        assert brute == pytest.approx(float(huber(np.array(e), lam / 2)), abs=1e-8)


def test_resilient_fit_minimises_the_huber_objective():
    pts = arc(seed=3)
    lam = DEFAULT_LAM_M2
    fit = resilient_fit(pts, lam, cut_factor=None)  # the paper's convex stage alone
    a = np.c_[2 * pts, np.ones(len(pts))]
    b = (pts**2).sum(1)
    p0 = np.array(fit.params)
    f0 = huber(b - a @ p0, lam / 2).sum()
    rng = np.random.default_rng(1)
    for _ in range(200):
        p = p0 + rng.normal(0, 1e-3, 3)
        assert huber(b - a @ p, lam / 2).sum() >= f0 - 1e-12


def test_warm_start_converges_faster_to_the_same_fit():
    pts = arc(seed=2)
    cold = resilient_fit(pts, cut_factor=None)
    warm = resilient_fit(pts, warm=cold, cut_factor=None)
    assert warm.iterations < cold.iterations
    assert warm.r_m == pytest.approx(cold.r_m, abs=1e-6)


def test_degenerate_and_bad_input():
    line = np.c_[np.linspace(0, 1, 20), np.zeros(20)]
    assert not kasa_fit(line).ok and not resilient_fit(line).ok
    assert not kasa_fit(np.zeros((2, 2))).ok
    assert not resilient_fit(np.array([[0.0, 1.0], [np.nan, 0.0], [1.0, 0.0]])).ok
    with pytest.raises(ValueError, match="shape"):
        kasa_fit(np.zeros((5, 3)))
    with pytest.raises(ValueError, match="lam"):
        resilient_fit(arc(), lam=-1.0)


def test_radius_estimator_is_ready_only_when_its_memory_is_full():
    est = RadiusEstimator(window=150)
    pts = arc(n=300, span=4.14, seed=4)
    for i, (x, y) in enumerate(pts):
        est.push(float(x), float(y))
        fit = est.fit()
        assert est.ready == (i >= 149)
    assert abs(fit.r_m - 1.0) <= 0.03
    est.push(math.nan, 0.0)  # dropped, not stored
    assert est.fit() is fit
    est.reset()
    assert not est.ready and not est.last.ok
