"""Circle fitting for the radius loop: Kasa's least squares and the paper's resilient (Huber) variant.

The paper's resilient fit (sec. 3.4 (2))::

    minimise  sum_t (r_t^2 - r^2)^2 + lam sum_t |a_t|   s.t. (x_t - x0)^2 + (y_t - y0)^2 + a_t = r_t^2

eliminates r_t and a_t to Kasa's linear least squares with a Huber loss of threshold ``lam / 2`` on the residual
``e_t = b_t - A_t p``, ``b_t = x_t^2 + y_t^2``, ``A_t = (2 x_t, 2 y_t, 1)``, ``p = (x0, y0, c)``,
``c = r^2 - x0^2 - y0^2`` (derivation in docs/estimation.md). It is convex; we solve it by iteratively reweighted
least squares (IRLS) on 3x3 normal equations, warm-started from the previous fit.

Units: points in metres, so residuals (and ``lam``) are in m^2. A radial error ``dr`` at radius ``r`` gives a
residual of about ``2 r dr``: the default ``lam = 0.1 m^2`` (threshold 0.05 m^2) treats points more than ~2.5 cm
off a 1 m circle as outliers (l1 influence) and the rest as Gaussian (l2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

DEFAULT_LAM_M2 = 0.1
"""Default l1 weight lam of the resilient fit, m^2 (Huber threshold lam/2 = 0.05 m^2 = 2.5 cm at r = 1 m)."""


@dataclass(frozen=True, slots=True)
class CircleFit:
    """A fitted circle: centre (x0_m, y0_m), radius r_m. ``iterations``: IRLS iterations (0 for Kasa);
    ``inliers``: points whose residual is within the Huber threshold (all points for Kasa); ``ok`` is False when
    the points do not determine a circle (fewer than 3, collinear, non-finite), then the numbers are NaN."""

    x0_m: float
    y0_m: float
    r_m: float
    iterations: int = 0
    inliers: int = 0
    ok: bool = True

    @property
    def params(self) -> tuple[float, float, float]:
        """The linear parameters (x0, y0, c), c = r^2 - x0^2 - y0^2: what a warm start needs."""
        return self.x0_m, self.y0_m, self.r_m**2 - self.x0_m**2 - self.y0_m**2


_FAILED = CircleFit(math.nan, math.nan, math.nan, 0, 0, False)


def _design(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"points must be an (N, 2) array in metres, got shape {pts.shape}")
    a = np.empty((pts.shape[0], 3))
    a[:, 0:2] = 2.0 * pts
    a[:, 2] = 1.0
    b = np.einsum("ij,ij->i", pts, pts)
    return a, b


def _circle(p: np.ndarray, iterations: int, inliers: int) -> CircleFit:
    x0, y0, c = float(p[0]), float(p[1]), float(p[2])
    r2 = c + x0 * x0 + y0 * y0
    if not (math.isfinite(r2) and r2 > 0.0):
        return _FAILED
    return CircleFit(x0, y0, math.sqrt(r2), iterations, inliers, True)


def _solve(ata: np.ndarray, atb: np.ndarray) -> np.ndarray | None:
    """The 3x3 normal equations by Cramer's rule on Python floats (numpy's solve costs more in call overhead than
    the arithmetic). Collinear points make A^T A singular: a relative determinant test returns None then."""
    (a, b, c), (d, e, f), (g, h, i) = ata.tolist()
    u, v, w = atb.tolist()
    c0, c1, c2 = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * c0 + b * c1 + c * c2
    scale = max(1.0, abs(a), abs(e), abs(i))
    if not math.isfinite(det) or abs(det) <= 1e-12 * scale**3:
        return None
    x0 = (u * c0 + v * (c * h - b * i) + w * (b * f - c * e)) / det
    y0 = (u * c1 + v * (a * i - c * g) + w * (c * d - a * f)) / det
    z0 = (u * c2 + v * (b * g - a * h) + w * (a * e - b * d)) / det
    return np.array([x0, y0, z0])


def _converged(p_new: np.ndarray, p: np.ndarray, tol: float) -> bool:
    """Whether an IRLS step moved the 3 parameters less than ``tol`` relative to their size, on Python floats (the
    same comparison as numpy's max of abs, without four array calls per iteration)."""
    (a, b, c), (d, e, f) = p_new.tolist(), p.tolist()
    if not math.isfinite(a + b + c + d + e + f):  # numpy's nan comparisons are False; Python's max would hide one
        return False
    return max(abs(a - d), abs(b - e), abs(c - f)) <= tol * (1.0 + max(abs(a), abs(b), abs(c)))


def kasa_fit(points: np.ndarray) -> CircleFit:
    """Kasa's algebraic circle fit: ordinary least squares on b_t = A_t (x0, y0, c)."""
    a, b = _design(points)
    if a.shape[0] < 3 or not np.isfinite(b).all():
        return _FAILED
    return kasa_solve(a.T @ a, a.T @ b, a.shape[0])


def kasa_solve(ata: np.ndarray, atb: np.ndarray, n_points: int) -> CircleFit:
    """Kasa's fit from its normal equations ``A^T A p = A^T b`` (rows ``A_t = (2 x_t, 2 y_t, 1)``,
    ``b_t = x_t^2 + y_t^2``) over ``n_points`` points: for callers that keep the sums themselves (a sliding window
    adds and removes one point's terms). Not ok when the points are collinear or give no positive radius."""
    p = _solve(np.asarray(ata, dtype=float), np.asarray(atb, dtype=float))
    return _FAILED if p is None else _circle(p, 0, n_points)


def irls(
    a: np.ndarray, b: np.ndarray, lam: float, warm: np.ndarray | None, max_iter: int = 30, tol: float = 1e-7
) -> tuple[np.ndarray | None, int, int]:
    """Huber-IRLS on the linear model ``b ~ a p``: returns (p, iterations, inliers); p None when singular.

    Weights w_t = 1 inside the threshold delta = lam/2, delta / |e_t| outside: the stationarity condition of the
    Huber loss. Stops when p moves less than ``tol`` (relative) or after ``max_iter``. :func:`irls_stacked` on
    ``[a | b]``; shared by :func:`resilient_fit`.
    """
    return irls_stacked(np.column_stack((a, b)), lam, warm, max_iter, tol)


def _kasa_start(ab: np.ndarray) -> np.ndarray | None:
    """Kasa's solution, IRLS's cold start, on contiguous copies of a and b: numpy computes a^T a by a symmetric
    product whose rounding depends on the layout, and contiguous columns give the unstacked form's bits."""
    a, b = ab[:, :3].copy(), ab[:, 3].copy()
    return _solve(a.T @ a, a.T @ b)


def irls_stacked(
    ab: np.ndarray, lam: float, warm: np.ndarray | None, max_iter: int = 30, tol: float = 1e-7
) -> tuple[np.ndarray | None, int, int]:
    """:func:`irls` on the stacked rows ``ab = [a | b]`` (N, 4), C-contiguous: one weighted Gram product gives
    A^T W A and A^T W b together. :class:`RadiusEstimator` keeps its ring buffer in this form.

    An iteration whose weights are those of the one before (bit for bit: every point an inlier twice, the usual
    case on a clean circle) would solve the same equations to the same p, so it ends the loop without them: the
    result is the full loop's exactly, one Gram product and solve cheaper."""
    a, b = ab[:, :3], ab[:, 3]
    delta = 0.5 * lam
    if warm is None:
        p = _kasa_start(ab)
        if p is None:
            return None, 0, 0
    else:
        p = np.asarray(warm, dtype=float)
    w_prev = None
    for it in range(1, max_iter + 1):
        e = np.abs(b - a @ p)
        w = np.minimum(1.0, delta / np.maximum(e, 1e-300))
        if w_prev is not None and np.array_equal(w, w_prev) and math.isfinite(float(p.sum())):
            return p, it, int(np.count_nonzero(e <= delta))
        G = (ab.T * w) @ ab
        p_new = _solve(G[:3, :3], G[:3, 3])
        if p_new is None:
            return None, it, 0
        p, done = p_new, _converged(p_new, p, tol)
        if done:
            return p, it, int(np.count_nonzero(e <= delta))
        w_prev = w
    inliers = int(np.count_nonzero(np.abs(b - a @ p) <= delta))
    return p, max_iter, inliers


def polish(
    a: np.ndarray, b: np.ndarray, cut: float, p: np.ndarray, max_iter: int = 10, tol: float = 1e-7
) -> tuple[np.ndarray, int, int]:
    """Tukey-biweight IRLS from the Huber solution ``p``: weights (1 - (e/cut)^2)^2 inside ``cut``, 0 outside.

    Beyond the paper. The Huber loss bounds an outlier's influence but does not remove it, and on a 2 rad arc the
    (x0, y0, r) fit is ill-conditioned along the arc's bisector, so 10 % one-sided outliers still bias r by
    5-10 cm. A redescending loss removes gross outliers entirely; it is not convex, which is why it only starts
    from the convex Huber optimum. Returns (p, iterations, inliers); falls back to ``p`` when too few remain.
    :func:`polish_stacked` on ``[a | b]``.
    """
    return polish_stacked(np.column_stack((a, b)), cut, p, max_iter, tol)


def polish_stacked(
    ab: np.ndarray, cut: float, p: np.ndarray, max_iter: int = 10, tol: float = 1e-7
) -> tuple[np.ndarray, int, int]:
    """:func:`polish` on the stacked rows ``ab = [a | b]`` (N, 4), C-contiguous."""
    a, b = ab[:, :3], ab[:, 3]
    n = ab.shape[0]
    inliers = n
    for it in range(1, max_iter + 1):
        u = (b - a @ p) / cut
        w = np.maximum(1.0 - u * u, 0.0)  # np.clip's result (nan too) without its Python-level wrapper
        w *= w
        inliers = int(np.count_nonzero(w))
        if inliers < max(3, n // 4):
            return p, it, inliers
        G = (ab.T * w) @ ab
        p_new = _solve(G[:3, :3], G[:3, 3])
        if p_new is None:
            return p, it, inliers
        p, done = p_new, _converged(p_new, p, tol)
        if done:
            return p, it, inliers
    return p, max_iter, inliers


DEFAULT_CUT_FACTOR = 4.0
"""Tukey cut-off of :func:`polish` in units of the Huber threshold lam/2 (0.2 m^2 = ~10 cm at r = 1 m)."""


def resilient_fit(
    points: np.ndarray,
    lam: float | None = None,
    warm: CircleFit | tuple[float, float, float] | None = None,
    cut_factor: float | None = DEFAULT_CUT_FACTOR,
) -> CircleFit:
    """The paper's resilient circle fit (Huber threshold ``lam/2``, ``lam`` in m^2; default
    :data:`DEFAULT_LAM_M2`). ``warm``: a previous :class:`CircleFit` or (x0, y0, c) to start IRLS from
    (Kasa's solution otherwise). ``cut_factor``: then :func:`polish` with a Tukey cut-off of
    ``cut_factor * lam / 2``; None gives the paper's convex estimate alone. ``iterations`` counts both stages."""
    lam = DEFAULT_LAM_M2 if lam is None else float(lam)
    if not (math.isfinite(lam) and lam > 0.0):
        raise ValueError(f"lam must be a positive number of m^2, got {lam!r}")
    a, b = _design(points)
    if a.shape[0] < 3 or not np.isfinite(b).all():
        return _FAILED
    start = None
    if isinstance(warm, CircleFit):
        start = np.array(warm.params) if warm.ok else None
    elif warm is not None:
        start = np.asarray(warm, dtype=float)
        if start.shape != (3,) or not np.isfinite(start).all():
            raise ValueError(f"warm must be a CircleFit or (x0, y0, c), got {warm!r}")
    p, it, inl = irls(a, b, lam, start)
    if p is None:
        return _FAILED
    if cut_factor is not None:
        p, it2, inl = polish(a, b, cut_factor * 0.5 * lam, p)
        it += it2
    return _circle(p, it, inl)


class RadiusEstimator:
    """Resilient radius over a trajectory memory of ``window`` points (ring buffer, e.g. 150 = 1.5 s at 100 Hz).

    ``cut_factor``: the Tukey polish after the Huber stage (see :func:`polish`; None or 0 disables it).
    ``push(x_m, y_m)`` adds a point (the caller feeds it at a fixed rate from the fused positions); ``fit()``
    refits when new points came in, warm-started from the last fit. ``ready`` only once the memory is full: Kasa
    and its Huber variant are biased low on short noisy arcs, so the radius loop must not act before.
    """

    def __init__(
        self, window: int = 150, lam: float = DEFAULT_LAM_M2, cut_factor: float | None = DEFAULT_CUT_FACTOR
    ) -> None:
        if window < 3:
            raise ValueError(f"radius window must hold at least 3 points, got {window}")
        if not (math.isfinite(lam) and lam > 0.0):
            raise ValueError(f"lam must be a positive number of m^2, got {lam!r}")
        self.window = int(window)
        self.lam = float(lam)
        self.cut_factor = cut_factor if cut_factor else None
        self._ab = np.zeros((self.window, 4))  # rows (2 x, 2 y, 1, x^2 + y^2): [a | b] of irls_stacked
        self._ab[:, 2] = 1.0
        self._count = 0
        self._head = 0
        self._dirty = False
        self._p: np.ndarray | None = None
        self.last = _FAILED

    @property
    def ready(self) -> bool:
        return self._count >= self.window

    def reset(self) -> None:
        self._count = 0
        self._head = 0
        self._dirty = False
        self._p = None
        self.last = _FAILED

    def push(self, x_m: float, y_m: float) -> None:
        """Add a point (metres, ground frame); non-finite points are dropped (the caller counts them)."""
        if not (math.isfinite(x_m) and math.isfinite(y_m)):
            return
        i = self._head
        row = self._ab[i]
        row[0] = 2.0 * x_m
        row[1] = 2.0 * y_m
        row[3] = x_m * x_m + y_m * y_m
        self._head = (i + 1) % self.window
        self._count = min(self._count + 1, self.window)
        self._dirty = True

    def fit(self) -> CircleFit:
        """The fit over the current memory (cached until the next push); ``ok`` False while fewer than 3 points."""
        if not self._dirty:
            return self.last
        self._dirty = False
        n = self._count
        if n < 3:
            return self.last
        ab = self._ab if n == self.window else self._ab[:n]
        p, it, inl = irls_stacked(ab, self.lam, self._p)
        if p is None:
            self._p = None
            self.last = _FAILED
            return self.last
        # warm-start the next tick from the convex (Huber) optimum, never from the polished one
        self._p = p
        if self.cut_factor is not None:
            p, it2, inl = polish_stacked(ab, self.cut_factor * 0.5 * self.lam, p)
            it += it2
        fit = _circle(p, it, inl)
        if not fit.ok:
            self._p = None
        self.last = fit
        return fit
