"""Single-track (bicycle) model of the drifting car: Pacejka tyres on combined slip, first-order servo and ESC.

The one model of the car: the simulator integrates it (:func:`step`), the estimator predicts with it
(:func:`constants` + :func:`accel_forward_left`), the equilibrium solver (:mod:`hal.vehicle.equilibrium`) finds the
steady drift of it. Its parameters (:class:`VehicleParams`) are the config's ``[vehicle]`` table (the car the daemon
believes) and ``[sim.vehicle]`` (the simulated car's true parameters, by default the same).

Public API in the project's frames (docs/frames.md): ground X east, Y north; body X right, Y forward; heading
``psi`` = direction of body forward, CCW from ground X; ``beta = atan2(-v_right, v_fwd)``. Inside, the derivative uses
the usual vehicle-dynamics convention (x forward, y left: ``vx = v_fwd``, ``vy = -v_right``), because the tyre
formulas in docs/vehicle-model.md are written that way.

Model (figures and their sources: docs/vehicle-model.md):

- tyres on "theoretical slip" with a friction circle: ``Omega = omega * wheel_radius``,
  ``s_x = (V_x - Omega) / |Omega|``, ``s_y = V_y / |Omega|`` in each wheel's frame (front rotated by ``delta``),
  ``mu(s) = D sin(C atan(B s - E (B s - atan(B s))))``, ``F = -mu F_z (s_x, s_y) / s``. ``|Omega|`` is floored at
  ``slip_floor_m_s`` so a locked or resting wheel gives bounded, non-stiff forces;
- drive: ``"4wd"`` (both axles at the one ESC wheel speed) or ``"rwd"`` (front wheel free rolling: lateral force only);
- longitudinal load transfer through the CG height, solved exactly (the forces are linear in the loads);
- steering servo and ESC wheel-speed loop: first order (``tau`` 0.05 s each), commands clamped to the steering lock
  and the wheel-speed limit. ``brake`` drives the wheel speed to 0 with ``brake_tau_s``; a released motor
  (``wheel_cmd_rad_s=None``: ESC time-out) rolls with the ground, ``coast_slip`` slower (drivetrain drag);
- fixed-step classical RK4 on the 8 states. The model is not stiff: 200 Hz matches 1 kHz to well under a millimetre
  over 10 s of drift (``tests/vehicle/test_model.py``), so :data:`DEFAULT_DT_S` is 5 ms.

Scalars go through :mod:`math`: numpy on scalars is about 3x slower and this runs 800 derivative calls per
simulated second.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from hal.params import param
from hal.units import wrap_angle

G_M_S2 = 9.81
DEFAULT_DT_S = 0.005
DRIVES = ("4wd", "rwd")


@dataclass(frozen=True, slots=True)
class VehicleParams:
    """Physical parameters; defaults are the reference ``racecar`` preset with the paper's slippery floor (D 0.20)."""

    mass_kg: float = param(4.69, gt=0.0, le=100.0, doc="total mass")
    yaw_inertia_kg_m2: float = param(0.07, gt=0.0, le=10.0, doc="yaw moment of inertia about the CG")
    lf_m: float = param(0.19, gt=0.0, le=2.0, doc="CG to front axle")
    lr_m: float = param(0.1275, gt=0.0, le=2.0, doc="CG to rear axle")
    cg_height_m: float = param(0.10, ge=0.0, le=1.0, doc="CG height, for longitudinal load transfer")
    tyre_b: float = param(0.9, gt=0.0, le=100.0, doc="Pacejka stiffness factor B")
    tyre_c: float = param(2.13, gt=0.0, le=10.0, doc="Pacejka shape factor C")
    tyre_e: float = param(1.0, ge=-10.0, le=1.0, doc="Pacejka curvature factor E")
    tyre_d: float = param(0.20, gt=0.0, le=3.0, doc="Pacejka peak friction coefficient D (0.20: paper's floor)")
    wheel_radius_m: float = param(0.0565, gt=0.0, le=1.0, doc="wheel radius")
    steering_lock_rad: float = param(0.46, gt=0.0, le=1.2, doc="steering command limit, +/-")
    wheel_speed_max_rad_s: float = param(350.0, gt=0.0, le=5000.0, doc="ESC wheel-speed command limit, +/-")
    servo_tau_s: float = param(0.05, gt=0.0, le=1.0, doc="first-order steering servo time constant")
    esc_tau_s: float = param(0.05, gt=0.0, le=1.0, doc="first-order ESC wheel-speed loop time constant")
    brake_tau_s: float = param(0.05, gt=0.0, le=1.0, doc="time constant of the wheel speed going to 0 when braking")
    coast_slip: float = param(0.05, ge=0.0, le=1.0,
                              doc="released motor: wheels roll this fraction slower than the ground (drag)")
    drive: str = param("4wd", choices=DRIVES, doc="4wd: both axles at the ESC wheel speed; rwd: rear only")
    slip_floor_m_s: float = param(0.1, gt=0.0, le=5.0, doc="floor on |wheel surface speed| in the slip divisions")


@dataclass(frozen=True, slots=True)
class VehicleState:
    """The car at one instant, project frames. Position of the CG in the ground frame; velocity in body axes.

    ``steering_rad`` and ``wheel_speed_rad_s`` are the *actual* servo angle and wheel speed (after the first-order
    lags), not the commands.
    """

    x_m: float = 0.0
    y_m: float = 0.0
    psi_rad: float = 0.0
    v_right_m_s: float = 0.0
    v_fwd_m_s: float = 0.0
    yaw_rate_rad_s: float = 0.0
    steering_rad: float = 0.0
    wheel_speed_rad_s: float = 0.0


def beta_rad(state: VehicleState) -> float:
    """Sideslip ``atan2(-v_right, v_fwd)``, rad (0 at rest)."""
    return math.atan2(-state.v_right_m_s, state.v_fwd_m_s)


def ground_velocity(state: VehicleState) -> tuple[float, float]:
    """CG velocity in the ground frame (east, north), m/s."""
    c, s = math.cos(state.psi_rad), math.sin(state.psi_rad)
    return (state.v_fwd_m_s * c + state.v_right_m_s * s, state.v_fwd_m_s * s - state.v_right_m_s * c)


class Constants:
    """Derived constants of one VehicleParams (from :func:`constants`), so the hot loop reads attributes of one small
    object, not dataclass fields and products of them."""

    __slots__ = ("b", "c", "d", "e", "eps", "h", "iz", "lf", "lock", "lr", "m", "mg", "params", "rw", "rwd", "span",
                 "wmax")

    def __init__(self, p: VehicleParams) -> None:
        self.params = p
        self.m, self.iz, self.lf, self.lr, self.h = p.mass_kg, p.yaw_inertia_kg_m2, p.lf_m, p.lr_m, p.cg_height_m
        self.b, self.c, self.d, self.e = p.tyre_b, p.tyre_c, p.tyre_d, p.tyre_e
        self.rw, self.eps, self.lock, self.wmax = p.wheel_radius_m, p.slip_floor_m_s, p.steering_lock_rad, \
            p.wheel_speed_max_rad_s
        self.mg = p.mass_kg * G_M_S2
        self.span = p.lf_m + p.lr_m
        self.rwd = p.drive == "rwd"

    def with_grip(self, scale: float) -> Constants:
        """A copy with the peak friction ``D`` times ``scale`` (the floor under the car, for one step)."""
        k = Constants.__new__(Constants)
        for name in Constants.__slots__:
            setattr(k, name, getattr(self, name))
        k.d = self.d * scale
        return k


# A few parameter sets are live at once (the world's, the estimator's model of the car, a test's): one cached entry
# per object, so that alternating between them does not rebuild the constants on every call.
_cache: dict[int, Constants] = {}
_CACHE_MAX = 16


def constants(p: VehicleParams) -> Constants:
    """The derived constants of ``p`` (cached per object: a few parameter sets are live at once). TypeError when
    ``p`` is not a VehicleParams."""
    k = _cache.get(id(p))
    if k is None or k.params is not p:  # the entry holds p, so its id cannot be reused while cached
        if not isinstance(p, VehicleParams):
            raise TypeError(f"params must be a VehicleParams, got {type(p).__name__}")
        if len(_cache) >= _CACHE_MAX:
            _cache.clear()
        k = _cache[id(p)] = Constants(p)
    return k


def accel_forward_left(k: Constants, vx: float, vy: float, r: float, delta: float, omega: float
                       ) -> tuple[float, float, float]:
    """Body accelerations (dvx, dvy, dr) in the x-forward/y-left convention: ``vx`` forward and ``vy`` left speed
    m/s, yaw rate ``r`` rad/s, actual steering ``delta`` rad (positive left) and wheel speed ``omega`` rad/s, on the
    constants ``k`` of :func:`constants`. The hot path (the RK4 step and the estimator's prediction): no checks."""
    b, c, d, e, eps = k.b, k.c, k.d, k.e, k.eps
    cd, sd = math.cos(delta), math.sin(delta)
    vyf = vy + k.lf * r
    vxw = vx * cd + vyf * sd
    vyw = vyf * cd - vx * sd
    surf = omega * k.rw
    # Front tyre, wheel frame, per unit load.
    if k.rwd:
        # Free-rolling front wheel: no longitudinal slip, lateral slip against its own rolling speed.
        sx, sy = 0.0, vyw / max(abs(vxw), eps)
    else:
        den = max(abs(surf), eps)
        sx, sy = (vxw - surf) / den, vyw / den
    s = math.sqrt(sx * sx + sy * sy)
    if s > 1e-12:
        bs = b * s
        f = -d * math.sin(c * math.atan(bs - e * (bs - math.atan(bs)))) / s
        fxw, fyw = f * sx, f * sy
    else:
        fxw = fyw = 0.0
    kfx, kfy = fxw * cd - fyw * sd, fxw * sd + fyw * cd
    # Rear tyre, always driven.
    den = max(abs(surf), eps)
    sx, sy = (vx - surf) / den, (vy - k.lr * r) / den
    s = math.sqrt(sx * sx + sy * sy)
    if s > 1e-12:
        bs = b * s
        f = -d * math.sin(c * math.atan(bs - e * (bs - math.atan(bs)))) / s
        krx, kry = f * sx, f * sy
    else:
        krx = kry = 0.0
    # Load transfer: Fz_f = (mg lr - h Fx)/L, Fz_r = (mg lf + h Fx)/L with Fx = Fz_f kfx + Fz_r krx: linear in Fx.
    span, h = k.span, k.h
    fx_total = k.mg * (kfx * k.lr + krx * k.lf) / (span + h * (kfx - krx))
    fzf = (k.mg * k.lr - h * fx_total) / span
    fzr = (k.mg * k.lf + h * fx_total) / span
    if fzf < 0.0:  # a wheelie: all load on the rear (never near the drift operating point)
        fzf, fzr = 0.0, k.mg
    elif fzr < 0.0:
        fzf, fzr = k.mg, 0.0
    fyf, fyr = fzf * kfy, fzr * kry
    m = k.m
    return ((fzf * kfx + fzr * krx) / m + r * vy,
            (fyf + fyr) / m - r * vx,
            (k.lf * fyf - k.lr * fyr) / k.iz)


def _tyre_jacobian(k: Constants, sx: float, sy: float, ax: float, ay: float, ar: float, bx: float, by: float,
                   br: float) -> tuple[float, float, float, float, float, float, float, float]:
    """One tyre's force per unit load ``(fx, fy) = -mu(s) (sx, sy) / s`` and its derivatives on (vx, vy, r), given the
    slips' derivatives (ax, ay, ar) of ``sx`` and (bx, by, br) of ``sy``: (fx, fy, dfx/dvx, dfx/dvy, dfx/dr, dfy/dvx,
    dfy/dvy, dfy/dr). The value is :func:`accel_forward_left`'s, the same operations; scalars throughout (tuples
    and generators cost more than the arithmetic)."""
    s = math.sqrt(sx * sx + sy * sy)
    if not s > 1e-12:
        return 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    b, c, d, e = k.b, k.c, k.d, k.e
    bs = b * s
    g = bs - e * (bs - math.atan(bs))
    cg = c * math.atan(g)
    f = -d * math.sin(cg) / s
    dmu_ds = d * math.cos(cg) * c / (1.0 + g * g) * (b - e * (b - b / (1.0 + bs * bs)))
    q = (-dmu_ds - f) / (s * s)  # df/ds / s, with f = -mu / s; ds = (sx dsx + sy dsy) / s
    fx, fy = q * sx, q * sy
    gx, gy, gr = fx * ax + fy * bx, fx * ay + fy * by, fx * ar + fy * br  # s * ds along (vx, vy, r), times q
    return (f * sx, f * sy, gx * sx + f * ax, gy * sx + f * ay, gr * sx + f * ar, gx * sy + f * bx,
            gy * sy + f * by, gr * sy + f * br)


def accel_forward_left_jacobian(k: Constants, vx: float, vy: float, r: float, delta: float, omega: float
                                ) -> tuple[tuple[float, float, float], tuple[tuple[float, float, float], ...]]:
    """:func:`accel_forward_left` (bit-identical values) and its analytic Jacobian on (vx, vy, r): three rows
    (dvx, dvy, dr). For the estimator's prediction: one call instead of four more for forward differences. At the
    kinks (a slip floor, the wheelie clamp) it is the derivative of the side the point is on."""
    eps, lf, lr = k.eps, k.lf, k.lr
    cd, sd = math.cos(delta), math.sin(delta)
    vyf = vy + lf * r
    vxw = vx * cd + vyf * sd
    vyw = vyf * cd - vx * sd
    surf = omega * k.rw
    if k.rwd:
        den = max(abs(vxw), eps)
        sy = vyw / den
        ds = (1.0 if vxw > 0.0 else -1.0) * sy / den if abs(vxw) > eps else 0.0  # d(1/den) on d vxw, times vyw
        front = _tyre_jacobian(k, 0.0, sy, 0.0, 0.0, 0.0, -sd / den - ds * cd, cd / den - ds * sd,
                               lf * cd / den - ds * lf * sd)
    else:
        den = max(abs(surf), eps)
        front = _tyre_jacobian(k, (vxw - surf) / den, vyw / den, cd / den, sd / den, lf * sd / den, -sd / den,
                               cd / den, lf * cd / den)
    fxw, fyw, fxa, fxb, fxr, fya, fyb, fyr_ = front
    kfx, kfy = fxw * cd - fyw * sd, fxw * sd + fyw * cd
    kfx_a, kfx_b, kfx_r = fxa * cd - fya * sd, fxb * cd - fyb * sd, fxr * cd - fyr_ * sd
    kfy_a, kfy_b, kfy_r = fxa * sd + fya * cd, fxb * sd + fyb * cd, fxr * sd + fyr_ * cd
    den = max(abs(surf), eps)
    krx, kry, krx_a, krx_b, krx_r, kry_a, kry_b, kry_r = _tyre_jacobian(
        k, (vx - surf) / den, (vy - lr * r) / den, 1.0 / den, 0.0, 0.0, 0.0, 1.0 / den, -lr / den)
    span, h, mg = k.span, k.h, k.mg
    den_fx = span + h * (kfx - krx)
    fx_total = mg * (kfx * lr + krx * lf) / den_fx
    fzf = (mg * lr - h * fx_total) / span
    fzr = (mg * lf + h * fx_total) / span
    # d fzf = -h d fx_total / span, d fx_total = (mg (lr d kfx + lf d krx) - fx_total h (d kfx - d krx)) / den_fx
    kz = -h / (span * den_fx)
    z_a = kz * (mg * (kfx_a * lr + krx_a * lf) - fx_total * h * (kfx_a - krx_a))
    z_b = kz * (mg * (kfx_b * lr + krx_b * lf) - fx_total * h * (kfx_b - krx_b))
    z_r = kz * (mg * (kfx_r * lr + krx_r * lf) - fx_total * h * (kfx_r - krx_r))
    if fzf < 0.0:
        fzf, fzr, z_a, z_b, z_r = 0.0, mg, 0.0, 0.0, 0.0
    elif fzr < 0.0:
        fzf, fzr, z_a, z_b, z_r = mg, 0.0, 0.0, 0.0, 0.0
    # fzr = mg - fzf in the derivatives
    fyf, fyr = fzf * kfy, fzr * kry
    yf_a, yf_b, yf_r = z_a * kfy + fzf * kfy_a, z_b * kfy + fzf * kfy_b, z_r * kfy + fzf * kfy_r
    yr_a, yr_b, yr_r = fzr * kry_a - z_a * kry, fzr * kry_b - z_b * kry, fzr * kry_r - z_r * kry
    m, iz = k.m, k.iz
    dk = kfx - krx
    values = ((fzf * kfx + fzr * krx) / m + r * vy, (fyf + fyr) / m - r * vx, (lf * fyf - lr * fyr) / iz)
    rows = (
        ((z_a * dk + fzf * kfx_a + fzr * krx_a) / m, (z_b * dk + fzf * kfx_b + fzr * krx_b) / m + r,
         (z_r * dk + fzf * kfx_r + fzr * krx_r) / m + vy),
        ((yf_a + yr_a) / m - r, (yf_b + yr_b) / m, (yf_r + yr_r) / m - vx),
        ((lf * yf_a - lr * yr_a) / iz, (lf * yf_b - lr * yr_b) / iz, (lf * yf_r - lr * yr_r) / iz),
    )
    return values, rows


def body_accelerations(v_right_m_s: float, v_fwd_m_s: float, yaw_rate_rad_s: float, steering_rad: float,
                       wheel_speed_rad_s: float, params: VehicleParams) -> tuple[float, float, float]:
    """Time derivatives of (v_right, v_fwd, yaw rate) in body axes at the given actual steering and wheel speed.

    Used by the equilibrium solver (a steady drift has all three at 0).
    """
    dvx, dvy, dr = accel_forward_left(constants(params), v_fwd_m_s, -v_right_m_s, yaw_rate_rad_s, steering_rad,
                                      wheel_speed_rad_s)
    return (-dvy, dvx, dr)


def step(state: VehicleState, steering_cmd_rad: float, wheel_cmd_rad_s: float | None, dt_s: float,
         params: VehicleParams, brake: bool = False, grip_scale: float = 1.0) -> VehicleState:
    """Advance ``state`` by ``dt_s`` seconds with one classical RK4 step, commands held over the step.

    ``steering_cmd_rad`` (positive left) is clamped to the lock, ``wheel_cmd_rad_s`` to the wheel-speed limit;
    ``None`` means the motor is released (ESC time-out): the wheels roll with the ground. ``brake`` overrides the
    wheel command. ``grip_scale`` multiplies the tyres' peak friction ``D`` over this step (the floor under the car:
    :class:`hal.sim.imperfections.GripField`). ``dt_s`` must be in (0, 0.05]: RK4 is only accurate for steps well
    below the 0.05 s lags. Non-finite commands raise ValueError (the caller decides what a NaN command means; the car
    does not).
    """
    if not 0.0 < dt_s <= 0.05:
        raise ValueError(f"dt_s must be in (0, 0.05] s, got {dt_s!r}")
    k = constants(params)
    if grip_scale != 1.0:
        k = k.with_grip(grip_scale)
    if not math.isfinite(steering_cmd_rad):
        raise ValueError(f"steering_cmd_rad is not finite: {steering_cmd_rad!r}")
    if wheel_cmd_rad_s is not None and not math.isfinite(wheel_cmd_rad_s):
        raise ValueError(f"wheel_cmd_rad_s is not finite: {wheel_cmd_rad_s!r}")
    dcmd = min(max(steering_cmd_rad, -k.lock), k.lock)
    inv_servo = 1.0 / params.servo_tau_s
    released = False
    if brake:
        wcmd, inv_esc = 0.0, 1.0 / params.brake_tau_s
    elif wheel_cmd_rad_s is None:
        released, wcmd, inv_esc = True, 0.0, 1.0 / params.esc_tau_s
        coast = 1.0 / (k.rw * (1.0 + params.coast_slip))
    else:
        wcmd, inv_esc = min(max(wheel_cmd_rad_s, -k.wmax), k.wmax), 1.0 / params.esc_tau_s

    def deriv(x: float, y: float, psi: float, vx: float, vy: float, r: float, delta: float, omega: float
              ) -> tuple[float, float, float, float, float, float, float, float]:
        ax, ay, ar = accel_forward_left(k, vx, vy, r, delta, omega)
        c, s = math.cos(psi), math.sin(psi)
        target = vx * coast if released else wcmd
        return (vx * c - vy * s, vx * s + vy * c, r, ax, ay, ar, (dcmd - delta) * inv_servo,
                (target - omega) * inv_esc)

    # Unrolled RK4 on the 8 states (x, y, psi, vx, vy, r, delta, omega): a generic loop over tuples is ~2x slower.
    x0, y0, p0 = state.x_m, state.y_m, state.psi_rad
    u0, v0, r0, d0, w0 = state.v_fwd_m_s, -state.v_right_m_s, state.yaw_rate_rad_s, state.steering_rad, \
        state.wheel_speed_rad_s
    h2 = 0.5 * dt_s
    a1 = deriv(x0, y0, p0, u0, v0, r0, d0, w0)
    a2 = deriv(x0 + h2 * a1[0], y0 + h2 * a1[1], p0 + h2 * a1[2], u0 + h2 * a1[3], v0 + h2 * a1[4],
               r0 + h2 * a1[5], d0 + h2 * a1[6], w0 + h2 * a1[7])
    a3 = deriv(x0 + h2 * a2[0], y0 + h2 * a2[1], p0 + h2 * a2[2], u0 + h2 * a2[3], v0 + h2 * a2[4],
               r0 + h2 * a2[5], d0 + h2 * a2[6], w0 + h2 * a2[7])
    a4 = deriv(x0 + dt_s * a3[0], y0 + dt_s * a3[1], p0 + dt_s * a3[2], u0 + dt_s * a3[3], v0 + dt_s * a3[4],
               r0 + dt_s * a3[5], d0 + dt_s * a3[6], w0 + dt_s * a3[7])
    h6 = dt_s / 6.0
    return VehicleState(
        x_m=x0 + h6 * (a1[0] + 2.0 * (a2[0] + a3[0]) + a4[0]),
        y_m=y0 + h6 * (a1[1] + 2.0 * (a2[1] + a3[1]) + a4[1]),
        psi_rad=wrap_angle(p0 + h6 * (a1[2] + 2.0 * (a2[2] + a3[2]) + a4[2])),
        v_right_m_s=-(v0 + h6 * (a1[4] + 2.0 * (a2[4] + a3[4]) + a4[4])),
        v_fwd_m_s=u0 + h6 * (a1[3] + 2.0 * (a2[3] + a3[3]) + a4[3]),
        yaw_rate_rad_s=r0 + h6 * (a1[5] + 2.0 * (a2[5] + a3[5]) + a4[5]),
        steering_rad=d0 + h6 * (a1[6] + 2.0 * (a2[6] + a3[6]) + a4[6]),
        wheel_speed_rad_s=w0 + h6 * (a1[7] + 2.0 * (a2[7] + a3[7]) + a4[7]),
    )
