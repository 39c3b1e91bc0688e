"""Synthetic sensor data of a car in steady drift, written independently of the estimator's own frame code.

Truth: anticlockwise circle of radius ``radius_m`` about ``centre``, speed ``speed_m_s``, sideslip ``beta_rad``:
phi = omega t, p = c + r (cos phi, sin phi), theta = phi + pi/2, psi = theta - beta, yaw rate omega = v / r.
Sensors: ZED pose of the camera at the back (its frame started at t = 0, drifting linearly if asked), gyro with
bias, AHRS heading, anchor fixes from the D435i at the front (only when the anchor is within the field of view).
Outliers, non-finite values and tracking-lost poses are injected at the given fractions and counted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from hal.samples import AnchorFix, GyroSample, HeadingSample, PoseSample
from hal.units import NS_PER_S, wrap_angle

T0_NS = NS_PER_S  # the run starts at 1 s of host time


def _b2g(right: float, fwd: float, psi: float) -> tuple[float, float]:
    """Body (right, forward) -> ground (east, north): forward is (cos psi, sin psi), right is (sin psi, -cos psi)."""
    return fwd * math.cos(psi) + right * math.sin(psi), fwd * math.sin(psi) - right * math.cos(psi)


@dataclass
class SynthConfig:
    duration_s: float = 20.0
    seed: int = 0
    radius_m: float = 1.0
    speed_m_s: float = 1.382
    beta_rad: float = -1.4
    centre: tuple[float, float] = (0.0, 0.0)
    phi0_rad: float = 0.3
    anchors: tuple[tuple[float, float], ...] = ((0.0, 0.0),)
    report_anchor_id: bool = True  # False: every fix carries anchor_id -1
    zed_lever: tuple[float, float] = (0.0, -0.10)
    cam_lever: tuple[float, float] = (0.0, 0.15)
    zed_rate_hz: float = 100.0
    zed_noise_m: float = 0.01
    zed_yaw_noise_rad: float = 0.003
    zed_drift_m_per_min: float = 0.0
    zed_drift_deg_per_min: float = 0.0
    zed_scale: float = 1.0  # visual-odometry scale error: the ZED reports scale * true displacement
    gyro_rate_hz: float = 200.0
    gyro_bias_rad_s: float = 0.005
    gyro_noise_rad_s: float = 0.01
    heading_rate_hz: float = 100.0
    heading_noise_rad: float = 0.005
    anchor_rate_hz: float = 60.0
    range_noise_frac: float = 0.015
    range_bias_m: float = 0.0  # added to every fix's range (a detector calibration error)
    bearing_noise_rad: float = 0.005
    fov_half_rad: float = 0.6
    zed_outlier_frac: float = 0.0
    anchor_outlier_frac: float = 0.0
    nonfinite_frac: float = 0.0
    tracking_lost_frac: float = 0.0


@dataclass
class Truth:
    t_ns: int
    x: float
    y: float
    vx: float
    vy: float
    psi: float
    yaw_rate: float
    beta: float


@dataclass
class SynthRun:
    cfg: SynthConfig
    measurements: list = field(default_factory=list)
    injected: dict = field(default_factory=dict)

    def truth(self, t_ns: int) -> Truth:
        c = self.cfg
        t = (t_ns - T0_NS) / NS_PER_S
        w = c.speed_m_s / c.radius_m
        phi = c.phi0_rad + w * t
        theta = phi + 0.5 * math.pi
        return Truth(
            t_ns,
            c.centre[0] + c.radius_m * math.cos(phi),
            c.centre[1] + c.radius_m * math.sin(phi),
            c.speed_m_s * math.cos(theta),
            c.speed_m_s * math.sin(theta),
            wrap_angle(theta - c.beta_rad),
            w,
            c.beta_rad,
        )


def generate(cfg: SynthConfig) -> SynthRun:
    rng = np.random.default_rng(cfg.seed)
    run = SynthRun(cfg)
    inj = {
        "zed_outliers": 0,
        "anchor_outliers": 0,
        "nonfinite": {"zed": 0, "d435i": 0, "gyro": 0, "heading": 0},
        "tracking_lost": 0,
    }
    out: list = []
    end_ns = T0_NS + int(cfg.duration_s * NS_PER_S)

    def times(rate_hz: float, phase_ns: int):
        period = round(NS_PER_S / rate_hz)
        t = T0_NS + phase_ns
        while t < end_ns:
            yield t
            t += period

    def nonfinite(source: str) -> bool:
        if cfg.nonfinite_frac > 0 and rng.random() < cfg.nonfinite_frac:
            inj["nonfinite"][source] += 1
            return True
        return False

    # ZED frame at t = 0: origin at the camera, Y along the heading psi0 (rotation a0 = psi0 - pi/2 to ground)
    tr0 = run.truth(T0_NS)
    lx, ly = _b2g(cfg.zed_lever[0], cfg.zed_lever[1], tr0.psi)
    o0 = (tr0.x + lx, tr0.y + ly)
    psi0 = tr0.psi
    gamma = rng.uniform(0, 2 * math.pi)
    drift_v = cfg.zed_drift_m_per_min / 60.0
    drift_w = math.radians(cfg.zed_drift_deg_per_min) / 60.0
    for t in times(cfg.zed_rate_hz, 1_000_000):
        tr = run.truth(t)
        ts = (t - T0_NS) / NS_PER_S
        ox, oy = o0[0] + drift_v * ts * math.cos(gamma), o0[1] + drift_v * ts * math.sin(gamma)
        a = psi0 - 0.5 * math.pi + drift_w * ts
        lx, ly = _b2g(cfg.zed_lever[0], cfg.zed_lever[1], tr.psi)
        qx, qy = tr.x + lx - ox, tr.y + ly - oy
        zx = cfg.zed_scale * (math.cos(a) * qx + math.sin(a) * qy) + rng.normal(0, cfg.zed_noise_m)
        zy = cfg.zed_scale * (-math.sin(a) * qx + math.cos(a) * qy) + rng.normal(0, cfg.zed_noise_m)
        yaw = wrap_angle(tr.psi - psi0 - drift_w * ts + rng.normal(0, cfg.zed_yaw_noise_rad))
        ok = True
        if cfg.zed_outlier_frac > 0 and rng.random() < cfg.zed_outlier_frac:
            ang, mag = rng.uniform(0, 2 * math.pi), rng.uniform(0.3, 1.0)
            zx += mag * math.cos(ang)
            zy += mag * math.sin(ang)
            inj["zed_outliers"] += 1
        elif cfg.tracking_lost_frac > 0 and rng.random() < cfg.tracking_lost_frac:
            ok = False
            inj["tracking_lost"] += 1
        elif nonfinite("zed"):
            zx = math.nan
        out.append(PoseSample(t, t + 20_000_000, zx, zy, 0.1, yaw, ok))
    for t in times(cfg.gyro_rate_hz, 500_000):
        tr = run.truth(t)
        z = tr.yaw_rate + cfg.gyro_bias_rad_s + rng.normal(0, cfg.gyro_noise_rad_s)
        out.append(GyroSample(t, t + 2_000_000, math.inf if nonfinite("gyro") else z))
    for t in times(cfg.heading_rate_hz, 3_000_000):
        tr = run.truth(t)
        z = wrap_angle(tr.psi + rng.normal(0, cfg.heading_noise_rad))
        out.append(HeadingSample(t, t + 5_000_000, math.nan if nonfinite("heading") else z))
    for t in times(cfg.anchor_rate_hz, 7_000_000):
        tr = run.truth(t)
        lx, ly = _b2g(cfg.cam_lever[0], cfg.cam_lever[1], tr.psi)
        cx, cy = tr.x + lx, tr.y + ly
        for aid, (ax, ay) in enumerate(cfg.anchors):
            dx, dy = ax - cx, ay - cy
            d_right = dx * math.sin(tr.psi) - dy * math.cos(tr.psi)
            d_fwd = dx * math.cos(tr.psi) + dy * math.sin(tr.psi)
            brg = math.atan2(d_right, d_fwd)
            rng_m = math.hypot(dx, dy)
            if abs(brg) > cfg.fov_half_rad or not 0.3 < rng_m < 8.0:
                continue
            sd_r = cfg.range_noise_frac * rng_m
            zr = rng_m + cfg.range_bias_m + rng.normal(0, sd_r)
            zb = brg + rng.normal(0, cfg.bearing_noise_rad)
            if cfg.anchor_outlier_frac > 0 and rng.random() < cfg.anchor_outlier_frac:
                if rng.random() < 0.5:
                    zr *= rng.uniform(1.3, 2.0)
                else:
                    zb += rng.choice([-1, 1]) * rng.uniform(0.15, 0.4)
                inj["anchor_outliers"] += 1
            elif nonfinite("d435i"):
                zr = math.nan
            out.append(
                AnchorFix(
                    t, t + 45_000_000, aid if cfg.report_anchor_id else -1, zr, zb, sd_r**2, cfg.bearing_noise_rad**2
                )
            )
    out.sort(key=lambda m: m.t_ns)
    run.measurements = out
    run.injected = inj
    return run


@dataclass
class Errors:
    t_s: np.ndarray
    pos: np.ndarray
    beta: np.ndarray
    radius: np.ndarray  # NaN while the radius is not ready
    centre: np.ndarray


def run_core(run: SynthRun, core, eval_period_ns: int = 10_000_000, skip_s: float = 3.0) -> Errors:
    """Feed every measurement in order; every ``eval_period_ns`` of sample time compare estimate(t) with truth."""
    rows = []
    next_eval = T0_NS + int(skip_s * NS_PER_S)
    for m in run.measurements:
        while m.t_ns > next_eval:
            est = core.estimate(next_eval)
            if est.valid:
                tr = run.truth(next_eval)
                r_err = abs(est.radius_m - run.cfg.radius_m) if est.radius_ready else math.nan
                c_err = (
                    math.hypot(est.circle_x0_m - run.cfg.centre[0], est.circle_y0_m - run.cfg.centre[1])
                    if est.radius_ready
                    else math.nan
                )
                rows.append(
                    (
                        (next_eval - T0_NS) / NS_PER_S,
                        math.hypot(est.x_m - tr.x, est.y_m - tr.y),
                        abs(wrap_angle(est.beta_rad - tr.beta)),
                        r_err,
                        c_err,
                    )
                )
            next_eval += eval_period_ns
        core.fuse(m)
    a = np.array(rows) if rows else np.zeros((0, 5))
    return Errors(a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4])
