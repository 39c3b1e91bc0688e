"""Steady circular drift of the vehicle model: the feed-forward steering and wheel speed, and its stability.

A steady drift on a circle of radius ``R`` at sideslip ``beta`` has constant body velocity
``(v_right, v_fwd) = V (-sin beta, cos beta)`` and yaw rate ``V / R``; the unknowns are the steering angle ``delta``,
the wheel speed ``omega`` and the speed ``V``, and the residual is the three body accelerations of
:func:`hal.vehicle.model.body_accelerations`. Several solution branches exist (docs/vehicle-model.md), so the
solver runs damped Newton (numeric Jacobian, no scipy) from a grid of starts inside the bounds and keeps the
solutions that converge; it prefers a stable one, then the one with the smallest steering angle.

Clockwise circles (``direction = -1``) are the mirror image: ``beta_rad`` is given for the anticlockwise manoeuvre
(the paper's -1.4), and the mirrored equilibrium has sideslip ``-beta_rad``, steering ``-delta`` and a negative
yaw rate; the wheel speed and speed are the same. :attr:`Equilibrium.beta_rad` is the actual (signed) sideslip.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from hal.units import wrap_angle
from hal.vehicle.model import VehicleParams, VehicleState, body_accelerations

_TOL = 1e-9
_SPEED_BOUNDS_M_S = (0.05, 20.0)


@dataclass(frozen=True, slots=True)
class Equilibrium:
    """A steady drift. ``eigenvalues``: of the model linearised over (v_right, v_fwd, yaw rate, wheel speed) with
    the steering and wheel-speed commands held at the feed-forward values; ``stable`` when all real parts < 0.
    ``residual``: max |body acceleration| left at the solution (m/s^2 or rad/s^2)."""

    delta_ff_rad: float
    omega_ff_rad_s: float
    speed_m_s: float
    yaw_rate_rad_s: float
    beta_rad: float
    radius_m: float
    direction: int
    eigenvalues: tuple[complex, ...]
    stable: bool
    residual: float


def _residual(params: VehicleParams, radius_m: float, beta: float, u: tuple[float, float, float]
              ) -> tuple[float, float, float]:
    delta, omega, v = u
    return body_accelerations(-v * math.sin(beta), v * math.cos(beta), v / radius_m, delta, omega, params)


def _newton(params: VehicleParams, radius_m: float, beta: float, u0: tuple[float, float, float],
            lo: np.ndarray, hi: np.ndarray, iters: int = 60) -> tuple[np.ndarray, float] | None:
    u = np.array(u0, dtype=float)
    f = np.array(_residual(params, radius_m, beta, tuple(u)))
    norm = float(np.max(np.abs(f)))
    scale = np.array([1e-6, 1e-4, 1e-6])
    for _ in range(iters):
        if norm < _TOL:
            return u, norm
        jac = np.empty((3, 3))
        for j in range(3):
            du = np.zeros(3)
            du[j] = scale[j] * max(1.0, abs(u[j]))
            jac[:, j] = (np.array(_residual(params, radius_m, beta, tuple(u + du))) - f) / du[j]
        try:
            step = np.linalg.solve(jac, -f)
        except np.linalg.LinAlgError:
            return None
        # Damped step: halve until the residual drops (and stay inside the bounds).
        lam = 1.0
        while lam > 1e-4:
            cand = np.clip(u + lam * step, lo, hi)
            fc = np.array(_residual(params, radius_m, beta, tuple(cand)))
            nc = float(np.max(np.abs(fc)))
            if nc < norm:
                u, f, norm = cand, fc, nc
                break
            lam *= 0.5
        else:
            return None
    return (u, norm) if norm < _TOL else None


def _eigenvalues(params: VehicleParams, radius_m: float, beta: float, u: np.ndarray) -> tuple[complex, ...]:
    delta, omega, v = (float(a) for a in u)
    x0 = np.array([-v * math.sin(beta), v * math.cos(beta), v / radius_m, omega])

    def f(x: np.ndarray) -> np.ndarray:
        acc = body_accelerations(x[0], x[1], x[2], delta, x[3], params)
        return np.array([*acc, (omega - x[3]) / params.esc_tau_s])

    jac = np.empty((4, 4))
    for j in range(4):
        h = 1e-6 * max(1.0, abs(x0[j]))
        dx = np.zeros(4)
        dx[j] = h
        jac[:, j] = (f(x0 + dx) - f(x0 - dx)) / (2.0 * h)
    eig = np.linalg.eigvals(jac)
    return tuple(complex(z) for z in sorted(eig, key=lambda z: (z.real, z.imag)))


def solve_equilibrium(params: VehicleParams | None = None, radius_m: float = 1.0, beta_rad: float = -1.4,
                      direction: int = +1) -> Equilibrium:
    """The steady drift on a circle of ``radius_m`` at sideslip ``beta_rad`` (anticlockwise sense, see module doc).

    Raises ValueError for bad arguments or when no solution exists within the bounds (steering lock, wheel-speed
    limit, speed 0.05-20 m/s): e.g. rear-wheel drive at beta -1.4 needs more counter-steer than the lock allows.
    """
    params = params or VehicleParams()
    if not (math.isfinite(radius_m) and radius_m > 0.0):
        raise ValueError(f"radius_m must be a positive finite number, got {radius_m!r}")
    if not (math.isfinite(beta_rad) and -math.pi / 2 < beta_rad < math.pi / 2):
        raise ValueError(f"beta_rad must be in (-pi/2, pi/2) (the car moves forward), got {beta_rad!r}")
    if direction not in (1, -1):
        raise ValueError(f"direction must be +1 (anticlockwise) or -1 (clockwise), got {direction!r}")
    lock, wmax = params.steering_lock_rad, params.wheel_speed_max_rad_s
    lo = np.array([-lock, 0.0, _SPEED_BOUNDS_M_S[0]])
    hi = np.array([lock, wmax, _SPEED_BOUNDS_M_S[1]])
    v_guess = math.sqrt(params.tyre_d * 9.81 * radius_m)
    found: list[tuple[np.ndarray, float]] = []
    for v0 in (v_guess, 0.6 * v_guess, 1.5 * v_guess):
        for d0 in (0.0, 0.1 * lock, 0.4 * lock, -0.4 * lock, -0.8 * lock):
            for w_ratio in (1.5, 4.0, 8.0, 15.0):
                w0 = min(w_ratio * v0 / params.wheel_radius_m, 0.95 * wmax)
                sol = _newton(params, radius_m, beta_rad, (d0, w0, v0), lo, hi)
                if sol is None:
                    continue
                if all(np.max(np.abs(sol[0] - other[0])) > 1e-5 for other in found):
                    found.append(sol)
    if not found:
        raise ValueError(f"no drift equilibrium for radius {radius_m} m, beta {beta_rad} rad, drive "
                         f"{params.drive!r}, D {params.tyre_d} within steering +/-{lock} rad, wheel speed <= {wmax} "
                         "rad/s")
    candidates = []
    for u, res in found:
        eig = _eigenvalues(params, radius_m, beta_rad, u)
        stable = all(z.real < 0.0 for z in eig)
        candidates.append((not stable, abs(float(u[0])), u, res, eig, stable))
    candidates.sort(key=lambda c: (c[0], c[1]))
    _, _, u, res, eig, stable = candidates[0]
    delta, omega, v = (float(a) for a in u)
    return Equilibrium(delta_ff_rad=direction * delta, omega_ff_rad_s=omega, speed_m_s=v,
                       yaw_rate_rad_s=direction * v / radius_m, beta_rad=direction * beta_rad, radius_m=radius_m,
                       direction=direction, eigenvalues=eig, stable=stable, residual=res)


def track_equilibrium(params: VehicleParams, near: Equilibrium, radius_m: float, beta_rad: float) -> Equilibrium:
    """The steady drift at ``radius_m``, ``beta_rad`` on the branch of ``near`` (anticlockwise sense; ``near`` solved
    for the same ``params``): one damped Newton run started at ``near``'s steering, wheel speed and speed, instead of
    :func:`solve_equilibrium`'s grid of ~60 starts. For a reference that moves from a solved one (the controller's
    ``set_reference``): ~1/60 of the CPU. Falls back to the full solve when that run fails or lands on an unstable
    point, so it finds what :func:`solve_equilibrium` finds whenever the new point is on a stable branch near ``near``.
    """
    if not (math.isfinite(radius_m) and radius_m > 0.0 and math.isfinite(beta_rad)
            and -math.pi / 2 < beta_rad < math.pi / 2):
        return solve_equilibrium(params, radius_m, beta_rad)  # its error names the bad argument
    lock, wmax = params.steering_lock_rad, params.wheel_speed_max_rad_s
    lo = np.array([-lock, 0.0, _SPEED_BOUNDS_M_S[0]])
    hi = np.array([lock, wmax, _SPEED_BOUNDS_M_S[1]])
    u0 = (near.direction * near.delta_ff_rad, near.omega_ff_rad_s, near.speed_m_s)
    sol = _newton(params, radius_m, beta_rad, u0, lo, hi)
    if sol is not None:
        u, res = sol
        eig = _eigenvalues(params, radius_m, beta_rad, u)
        if all(z.real < 0.0 for z in eig):
            delta, omega, v = (float(a) for a in u)
            return Equilibrium(delta_ff_rad=delta, omega_ff_rad_s=omega, speed_m_s=v, yaw_rate_rad_s=v / radius_m,
                               beta_rad=beta_rad, radius_m=radius_m, direction=1, eigenvalues=eig, stable=True,
                               residual=res)
    return solve_equilibrium(params, radius_m, beta_rad)


def steady_drift(params: VehicleParams) -> Callable[[float, float], Equilibrium]:
    """``(radius_m, beta_rad) -> Equilibrium`` of ``params`` along a sequence of references: the first call solves
    it whole, each later one tracks the branch from the previous answer (:func:`track_equilibrium`), and asking
    for the previous point again returns it without a solve. One per model: the feed-forward and the state feedback
    of a controller share it, so a new reference is solved once for both."""
    last: list[Equilibrium] = []

    def steady(radius_m: float, beta_rad: float) -> Equilibrium:
        if last and last[0].radius_m == radius_m and last[0].direction * last[0].beta_rad == beta_rad:
            return last[0]
        eq = track_equilibrium(params, last[0], radius_m, beta_rad) if last else solve_equilibrium(
            params, radius_m, beta_rad)
        last[:] = [eq]
        return eq

    return steady


def equilibrium_state(eq: Equilibrium, centre_xy: tuple[float, float] = (0.0, 0.0), radius_m: float | None = None,
                      phase_rad: float = 0.0, offset_xy_m: tuple[float, float] = (0.0, 0.0)) -> VehicleState:
    """The car in the steady drift ``eq`` at angle ``phase_rad`` (CCW from ground X, seen from ``centre_xy``) on the
    circle of ``radius_m`` (default ``eq.radius_m``), its position moved by ``offset_xy_m`` (ground frame, m).

    The velocity is tangent to the circle in the sense of ``eq.direction``; the heading is velocity direction minus
    the sideslip; servo and wheel speed are at their feed-forward values.
    """
    r = eq.radius_m if radius_m is None else radius_m
    if not (math.isfinite(r) and r > 0.0):
        raise ValueError(f"radius_m must be a positive finite number, got {radius_m!r}")
    theta = phase_rad + eq.direction * math.pi / 2
    psi = wrap_angle(theta - eq.beta_rad)
    v = eq.speed_m_s
    return VehicleState(
        x_m=centre_xy[0] + r * math.cos(phase_rad) + offset_xy_m[0],
        y_m=centre_xy[1] + r * math.sin(phase_rad) + offset_xy_m[1],
        psi_rad=psi,
        v_right_m_s=-v * math.sin(eq.beta_rad),
        v_fwd_m_s=v * math.cos(eq.beta_rad),
        yaw_rate_rad_s=eq.yaw_rate_rad_s,
        steering_rad=eq.delta_ff_rad,
        wheel_speed_rad_s=eq.omega_ff_rad_s,
    )
