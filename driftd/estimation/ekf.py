"""A lean asynchronous extended Kalman filter engine: one measurement per update, at its own time.

The model (``driftd.estimation.models``) owns the physics: it fills the transition Jacobian ``F`` and the process
noise ``Q`` for a step ``dt`` and returns the predicted state; for each measurement it returns the innovation
``y = z - h(x)`` (angles already wrapped), the Jacobian ``H`` and the noise ``R``. This engine owns the algebra:

- prediction ``P = F P F^T + Q``;
- innovation covariance ``S = H P H^T + R``, normalised innovation squared ``NIS = y^T S^-1 y``, gated against
  the chi-square quantile of the measurement's dimension (:func:`chi2_quantile`);
- the update in Joseph form ``P = (I - K H) P (I - K H)^T + K R K^T``, then symmetrised, so P stays symmetric
  positive semi-definite under rounding and under the sub-optimal gains that gating and floors produce. It is
  evaluated in an expanded but algebraically identical form that needs only n x m products (see ``update``); a
  scalar measurement (most of them) as the exactly symmetric rank-1 downdate ``P - v v^T`` it reduces to.

Matrices are small (n <= 10, m <= 3): the costs are numpy call overheads, so S is inverted in closed form and the
fixed-size work arrays are allocated once.
"""

from __future__ import annotations

import math

import numpy as np


def _lower_gamma_regularised(k: float, x: float) -> float:
    """P(k, x) by its power series (fine for the small k and x of gating quantiles)."""
    if x <= 0.0:
        return 0.0
    term = 1.0 / k
    total = term
    n = 1
    while n < 500:
        term *= x / (k + n)
        total += term
        if term < total * 1e-15:
            break
        n += 1
    return math.exp(-x + k * math.log(x) - math.lgamma(k)) * total


def chi2_cdf(x: float, dof: int) -> float:
    """The chi-square CDF with ``dof`` degrees of freedom."""
    return _lower_gamma_regularised(0.5 * dof, 0.5 * x)


def chi2_quantile(prob: float, dof: int) -> float:
    """The chi-square quantile: the NIS gate for a ``dof``-dimensional measurement at acceptance ``prob``."""
    if not 0.0 < prob < 1.0:
        raise ValueError(f"gate probability must be in (0, 1), got {prob!r}")
    if dof < 1:
        raise ValueError(f"degrees of freedom must be >= 1, got {dof}")
    if dof == 2:
        return -2.0 * math.log1p(-prob)
    lo, hi = 0.0, 10.0 * dof + 100.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if chi2_cdf(mid, dof) < prob:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-10:
            break
    return 0.5 * (lo + hi)


def _inv_small(s: np.ndarray) -> np.ndarray | None:
    """Inverse of a 1x1, 2x2 or 3x3 SPD matrix in closed form (None when singular or not finite)."""
    m = s.shape[0]
    if m == 1:
        d = s[0, 0]
        return None if not (d > 0.0 and math.isfinite(d)) else np.array([[1.0 / d]])
    if m == 2:
        a, b, c, d = s[0, 0], s[0, 1], s[1, 0], s[1, 1]
        det = a * d - b * c
        if not (det > 0.0 and math.isfinite(det)):
            return None
        return np.array([[d, -b], [-c, a]]) / det
    if m == 3:
        (a, b, c), (d, e, f), (g, h, i) = s.tolist()
        A, B, C = e * i - f * h, -(d * i - f * g), d * h - e * g
        det = a * A + b * B + c * C
        if not (det > 0.0 and math.isfinite(det)):
            return None
        return (
            np.array(
                [
                    [A, -(b * i - c * h), b * f - c * e],
                    [B, a * i - c * g, -(a * f - c * d)],
                    [C, -(a * h - b * g), a * e - b * d],
                ]
            )
            / det
        )
    try:
        return np.linalg.inv(s)
    except np.linalg.LinAlgError:
        return None


class Ekf:
    """State ``x`` (n,), covariance ``P`` (n, n) and the work arrays ``F``, ``Q`` the model fills.

    ``F`` starts as the identity and the model overwrites only its state-dependent entries, so it must write every
    entry it ever changes on every call. Not thread-safe; one instance per filter.
    """

    def __init__(self, n: int) -> None:
        self.n = n
        self.x = np.zeros(n)
        self.P = np.eye(n)
        self.F = np.eye(n)
        self.Q = np.zeros((n, n))
        self._eye = np.eye(n)
        self.last_nis = math.nan

    def reset(self, x: np.ndarray, P: np.ndarray) -> None:
        if x.shape != (self.n,) or P.shape != (self.n, self.n):
            raise ValueError(f"state must be ({self.n},) and covariance ({self.n}, {self.n})")
        self.x = np.array(x, dtype=float)
        self.P = 0.5 * (P + P.T)

    def predict(self, x_pred: np.ndarray) -> None:
        """Accept the model's predicted state; propagate P with the F and Q the model just filled."""
        self.x = x_pred
        P = self.F @ self.P @ self.F.T
        P += self.Q
        self.P = P

    def nis(self, y: np.ndarray, H: np.ndarray, R: np.ndarray) -> float:
        """Normalised innovation squared of a candidate measurement (inf when S is singular)."""
        S = H @ self.P @ H.T + R
        Si = _inv_small(S)
        return math.inf if Si is None else float(y @ Si @ y)

    def update(self, y: np.ndarray, H: np.ndarray, R: np.ndarray, gate: float) -> tuple[bool, float]:
        """Fuse one measurement with innovation ``y`` (m,), Jacobian ``H`` (m, n), noise ``R`` (m, m).

        Returns (accepted, nis). NIS above ``gate`` (or a singular S) leaves the state untouched.
        """
        x, P, nis = kalman_update(self.x, self.P, y, H, R, gate)
        self.last_nis = nis
        if x is None:
            return False, nis
        self.x, self.P = x, P
        return True, nis


def kalman_update(x: np.ndarray, P: np.ndarray, y: np.ndarray, H: np.ndarray, R: np.ndarray, gate: float
                  ) -> tuple[np.ndarray | None, np.ndarray, float]:
    """One gated EKF update of (x, P), which it does not change: (x+, P+, nis), or (None, P, nis) when the NIS
    is above ``gate`` or S is singular (nis inf). The filter's and the output predictor's (the fast sensors across
    the fusion horizon) update."""
    if H.shape[0] == 1:
        return _update_scalar(x, P, y, H[0], float(R[0, 0]), gate)
    PHt = P @ H.T
    S = H @ PHt
    S += R
    Si = _inv_small(S)
    if Si is None:
        return None, P, math.inf
    Siy = Si @ y
    nis = float(y @ Siy)
    if not nis <= gate:
        return None, P, nis
    K = PHt @ Si
    x = x + PHt @ Siy
    # Joseph form (I - KH) P (I - KH)^T + K R K^T, expanded so that only n x m products appear:
    # with A = P - K H P and A H^T = P H^T - K (S - R) it equals A + (K R - A H^T) K^T exactly, for any K.
    A = P - K @ PHt.T
    AHt = PHt - K @ (S - R)
    A += (K @ R - AHt) @ K.T
    # Symmetrise: rounding leaves P asymmetric at the 1e-17 level, which compounds over thousands of updates.
    A += A.T
    A *= 0.5
    return x, A, nis


def _update_scalar(x: np.ndarray, P: np.ndarray, y: np.ndarray, h: np.ndarray, r: float, gate: float
                   ) -> tuple[np.ndarray | None, np.ndarray, float]:
    """``kalman_update`` of a scalar measurement (m = 1, ``h`` the one row of H): with the gain k = P h / s it is
    gated, never scaled, so the Joseph form equals P - (P h)(P h)^T / s exactly in algebra. That is evaluated as
    P - v v^T with v = P h / sqrt(s): symmetric bit for bit (v_i v_j = v_j v_i) and 6 numpy calls instead of 15 (the
    gyro, heading, wheel and accelerometer are most updates, and the output predictor runs 8 a tick)."""
    ph = P @ h
    s = float(h @ ph) + r
    if not (s > 0.0 and math.isfinite(s)):
        return None, P, math.inf
    yv = float(y[0])
    siy = yv / s
    nis = yv * siy
    if not nis <= gate:
        return None, P, nis
    v = ph * (1.0 / math.sqrt(s))
    return x + ph * siy, P - np.multiply.outer(v, v), nis
