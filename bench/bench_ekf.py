"""EKF update cost: driftd's engine against filterpy's ExtendedKalmanFilter on the same model and data.

Both filters run the default drift model (11 states) over the same 20 s synthetic drift sequence (ZED 100 Hz,
gyro 200 Hz, heading 100 Hz, anchor 60 Hz) from the same initial state, in the same process. The model code
(transition, Jacobians, innovations) is shared and evaluated once per measurement for both; what differs is the
filter algebra (prediction, S, gain, Joseph update). Also: EstimatorCore.fuse per measurement (everything:
bookkeeping, gating, the 100 Hz radius and sideslip taps) and the resilient circle fit at N = 150.

    /work/venv/bin/python bench/bench_ekf.py          (needs filterpy: pip install filterpy)
"""

from __future__ import annotations

import logging
import pathlib
import sys
import time

import numpy as np
import structlog

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tests" / "estimation"))
from estim_synth import SynthConfig, generate

from driftd.estimation.circle import RadiusEstimator, kasa_fit, resilient_fit
from driftd.estimation.core import EstimatorCore
from hal.samples import AnchorFix, GyroSample, HeadingSample, PoseSample

structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))


def measurement(model, x, m, mem, anchors):
    if isinstance(m, GyroSample):
        return model.gyro(x, m.yaw_rate_rad_s)
    if isinstance(m, HeadingSample):
        return model.heading(x, m.heading_rad)
    if isinstance(m, PoseSample):
        return model.zed(x, m, mem)
    if isinstance(m, AnchorFix):
        return model.anchor(x, m, anchors[m.anchor_id], mem)
    return None


def run_driftd(core, seq, t0):
    ekf, model, mem = core.ekf, core.model, core.mem
    t = t0
    start = time.perf_counter()
    for m in seq:
        dt = (m.t_ns - t) * 1e-9
        t = m.t_ns
        xp = model.transition(ekf.x, dt, ekf.F)
        model.noise(ekf.x, dt, ekf.Q)
        ekf.predict(xp)
        y, H, R = measurement(model, ekf.x, m, mem, core.anchors)
        ekf.update(y, H, R, 1e300)
    return time.perf_counter() - start, ekf.x.copy()


def run_filterpy(core, seq, t0, x0, P0):
    from filterpy.kalman import ExtendedKalmanFilter

    model, mem = core.model, core.mem

    class Ekf(ExtendedKalmanFilter):
        def predict_x(self, u=0):
            self.x = model.transition(self.x, self._dt, self.F)

    f = Ekf(dim_x=model.n, dim_z=3)
    f.x, f.P = x0.copy(), P0.copy()
    t = t0
    cache = {}
    start = time.perf_counter()
    for m in seq:
        f._dt = dt = (m.t_ns - t) * 1e-9
        t = m.t_ns
        model.noise(f.x, dt, f.Q)
        f.predict()
        y, H, R = measurement(model, f.x, m, mem, core.anchors)
        cache["H"], cache["y"] = H, y
        # z := y and h(x) := z - y = 0, so filterpy's residual z - h(x) is exactly the model's wrapped innovation
        f.update(y, lambda _x: cache["H"], lambda _x: np.zeros_like(cache["y"]), R=R)
    return time.perf_counter() - start, f.x.copy()


def main() -> None:
    run = generate(SynthConfig(duration_s=20.0, seed=1))
    meas = run.measurements
    core = EstimatorCore()
    k = 0
    while not (core.initialised and core.mem.zed_frame is not None):
        core.fuse(meas[k])
        k += 1
    seq = [m for m in meas[k:] if m.t_ns > core.t_ns]
    x0, P0, t0 = core.ekf.x.copy(), core.ekf.P.copy(), core.t_ns

    best_ours, best_fp = np.inf, np.inf
    for _ in range(3):
        core.ekf.reset(x0, P0)
        dt_ours, x_ours = run_driftd(core, seq, t0)
        dt_fp, x_fp = run_filterpy(core, seq, t0, x0, P0)
        best_ours, best_fp = min(best_ours, dt_ours), min(best_fp, dt_fp)
    n = len(seq)
    print(f"measurements: {n} (predict + update each), model 'drift' n={core.model.n}")
    print(f"driftd Ekf      : {best_ours / n * 1e6:6.1f} us per measurement")
    print(f"filterpy EKF    : {best_fp / n * 1e6:6.1f} us per measurement")
    print(
        f"ratio filterpy/driftd: {best_fp / best_ours:.2f}x; final state max |diff| {np.abs(x_ours - x_fp).max():.2e}"
    )

    # model cost alone (shared by both), to show what the engines spend on algebra
    xs = x0.copy()
    F = np.eye(core.model.n)
    Q = np.zeros((core.model.n, core.model.n))
    start = time.perf_counter()
    for m in seq:
        core.model.transition(xs, 0.005, F)
        core.model.noise(xs, 0.005, Q)
        measurement(core.model, xs, m, core.mem, core.anchors)
    model_us = (time.perf_counter() - start) / n * 1e6
    print(f"  of which model (transition, noise, innovation, H): {model_us:.1f} us")

    best = np.inf
    for _ in range(3):
        c = EstimatorCore()
        start = time.perf_counter()
        for m in meas:
            c.fuse(m)
        best = min(best, time.perf_counter() - start)
    print(
        f"EstimatorCore.fuse (all bookkeeping, gates, 100 Hz radius + sideslip): {best / len(meas) * 1e6:.1f} us "
        f"per measurement, {len(meas) / best:.0f} measurements/s"
    )
    start = time.perf_counter()
    for _ in range(1000):
        c.estimate(c.t_ns + 75_000_000)
    print(f"EstimatorCore.estimate (output predictor, 75 ms ahead): {(time.perf_counter() - start) * 1e3:.1f} us")

    rng = np.random.default_rng(0)
    phi = np.linspace(0, 2.07, 150)
    pts = np.c_[np.cos(phi), np.sin(phi)] + rng.normal(0, 0.02, (150, 2))
    pts[rng.choice(150, 15, replace=False)] += 0.6
    for label, fn in (
        ("kasa_fit", lambda: kasa_fit(pts)),
        ("resilient_fit cold, Huber only", lambda: resilient_fit(pts, cut_factor=None)),
        ("resilient_fit cold, Huber + Tukey", lambda: resilient_fit(pts)),
    ):
        start = time.perf_counter()
        for _ in range(2000):
            fit = fn()
        print(f"{label:36s} N=150: {(time.perf_counter() - start) / 2000 * 1e6:6.1f} us ({fit.iterations} it)")
    warm = resilient_fit(pts, cut_factor=None)
    start = time.perf_counter()
    for _ in range(2000):
        fit = resilient_fit(pts, warm=warm)
    print(
        f"{'resilient_fit warm, Huber + Tukey':36s} N=150: {(time.perf_counter() - start) / 2000 * 1e6:6.1f} us "
        f"({fit.iterations} it)"
    )
    est = RadiusEstimator(150)
    phi = np.arange(3000) * 0.01382
    track = np.c_[np.cos(phi), np.sin(phi)] + rng.normal(0, 0.01, (3000, 2))
    for x, y in track[:150]:
        est.push(float(x), float(y))
    est.fit()
    start = time.perf_counter()
    for x, y in track[150:]:
        est.push(float(x), float(y))
        est.fit()
    print(f"RadiusEstimator push + warm fit per 100 Hz tick: {(time.perf_counter() - start) / 2850 * 1e6:.1f} us")


if __name__ == "__main__":
    main()
