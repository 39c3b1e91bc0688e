"""EKF update cost: driftd's engine against filterpy's ExtendedKalmanFilter on the same model and data.

Both filters run the default drift model (12 states) over the same 20 s synthetic drift sequence (ZED 100 Hz,
gyro 200 Hz, heading 100 Hz, anchor 60 Hz) from the same initial state, in the same process. The model code
(transition, Jacobians, innovations) is shared and evaluated once per measurement for both; what differs is the
filter algebra (prediction, S, gain, Joseph update). Also: EstimatorCore.fuse per measurement (everything:
bookkeeping, gating, the 100 Hz radius and sideslip taps) and the resilient circle fit at N = 150.

    /work/venv/bin/python bench/bench_ekf.py          (needs filterpy: pip install filterpy)

The daemon's configuration (``vehicle_model = true``: 5 tyre-model calls per prediction step) is measured apart:
``EstimatorCore.fuse`` and ``estimate`` on the same synthetic drift plus 50 Hz actuator feedback at the drift
equilibrium, with the sim.toml ``[estimator]`` table; ``estimate`` also with 8 accelerometer samples inside the
horizon, as the daemon's tick passes them. ``--baseline DIR`` runs that part also on another checkout
(``git worktree add DIR <commit>``; DIR holds ``driftd/`` and ``hal/``), alternating the two in subprocesses so that
both are measured in the same minute, and prints the ratios::

    /work/venv/bin/python bench/bench_ekf.py --vehicle-only --baseline /tmp/base
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import pathlib
import subprocess
import sys
import time

import numpy as np
import structlog

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tests" / "estimation"))
from estim_synth import SynthConfig, generate

from driftd.estimation.circle import RadiusEstimator, kasa_fit, resilient_fit
from driftd.estimation.core import EstimatorCore
from hal.samples import AccelSample, AnchorFix, GyroSample, HeadingSample, PoseSample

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


def vehicle_model_costs(repeats: int = 3) -> dict[str, float]:
    """us per fuse() and per estimate() 80 ms ahead, with the daemon's [estimator] (vehicle model on).

    CPU time of this process (``time.process_time_ns``), not wall time: the machine is shared, and a wall clock
    charges this process for the time others ran. ``fuse_us`` counts the 100 Hz radius/sideslip tap in the fuse that
    crossed it, as every tree did before the tap was left pending (``EstimatorCore.run_taps``); a tree that has it
    also gives ``fuse_alone_us`` (the fuse's callback in the daemon) and ``tap_us`` (per tap: the callback after
    the batch), and ``prepare_us`` / ``estimate_prepared_us``: the tick's estimate with 8 accelerometer samples
    split into the work ahead of the tick (``EstimatorCore.prepare``) and what is left at the tick."""
    from driftd.config import load
    from hal.samples import ActuatorFeedback
    from hal.vehicle.equilibrium import solve_equilibrium

    clock = time.process_time_ns
    params = load(None, {"telemetry": {"enabled": False}}).component("estimator")
    eq = solve_equilibrium(params.vehicle, 1.0, -1.4, 1)
    run = generate(SynthConfig(duration_s=10.0, seed=1, speed_m_s=eq.speed_m_s))
    fb = [ActuatorFeedback(t, t, eq.omega_ff_rad_s, eq.delta_ff_rad) for t in range(0, 10_000_000_000, 20_000_000)]
    meas = sorted([*run.measurements, *fb], key=lambda m: m.t_ns)
    best: dict[str, float] = {}

    def keep(key: str, ns: float, n: int) -> None:
        best[key] = min(best.get(key, np.inf), ns / n / 1e3)

    for _ in range(repeats):
        c = EstimatorCore(params)
        run_taps = getattr(c, "run_taps", None)
        fuse_ns = tap_ns = taps = 0
        for m in meas:
            start = clock()
            c.fuse(m)
            mid = clock()
            n = run_taps() if run_taps is not None else 0
            tap_ns += clock() - mid
            fuse_ns += mid - start
            taps += n
        keep("fuse_us", fuse_ns + tap_ns, len(meas))
        if run_taps is not None:
            keep("fuse_alone_us", fuse_ns, len(meas))
            keep("tap_us", tap_ns, max(taps, 1))
        start = clock()
        for k in range(500):
            c.estimate(c.t_ns + 80_000_000 + k)
        keep("estimate_us", clock() - start, 500)
        # The daemon's tick: the accelerometer's samples still in the queue (100 Hz over the 80 ms horizon) update
        # the prediction at their times. Specific force at the drift's centripetal level, body left.
        fresh = [AccelSample(c.t_ns + 5_000_000 + 10_000_000 * i, 0, 0.0, eq.speed_m_s**2) for i in range(8)]
        start = clock()
        for k in range(500):
            c.estimate(c.t_ns + 80_000_000 + k, fresh)
        keep("estimate_accel_us", clock() - start, 500)
        if hasattr(c, "prepare"):
            prep_ns = tick_ns = 0
            for k in range(500):  # new samples each time (1 ns apart): nothing prepared before holds
                f = [AccelSample(m.t_ns + k, m.t_recv_ns, m.fwd_m_s2, m.left_m_s2) for m in fresh]
                start = clock()
                c.prepare(c.t_ns + 79_000_000 + k, f)
                mid = clock()
                c.estimate(c.t_ns + 80_000_000 + k, f)
                tick_ns += clock() - mid
                prep_ns += mid - start
            keep("prepare_us", prep_ns, 500)
            keep("estimate_prepared_us", tick_ns, 500)
    assert c.actuator is not None and c.actuator.ready and c.initialised
    return best


def compare_vehicle(baseline: str | None, rounds: int = 3) -> None:
    """The vehicle-model costs of this tree (and of ``baseline``), alternating subprocesses, best of ``rounds``."""
    here = pathlib.Path(__file__).resolve()
    trees = {"this tree": str(here.parents[1])}
    if baseline:
        trees["baseline"] = str(pathlib.Path(baseline).resolve())
    best: dict[str, dict[str, float]] = {}
    for _ in range(rounds):
        for name, root in trees.items():
            env = dict(os.environ, PYTHONPATH=root)
            out = subprocess.run([sys.executable, str(here), "--vehicle-json"], env=env, capture_output=True,
                                 text=True, check=True, cwd=root).stdout
            r = json.loads(out.strip().splitlines()[-1])
            b = best.setdefault(name, r)
            for k, v in r.items():
                b[k] = min(b[k], v)
    for name, r in best.items():
        print(f"vehicle model ({name}): EstimatorCore.fuse {r['fuse_us']:.1f} us per measurement (the 100 Hz tap "
              f"included), estimate() 80 ms ahead {r['estimate_us']:.1f} us, with 8 fresh accelerometer samples "
              f"(the daemon's tick) {r['estimate_accel_us']:.1f} us")
        if "tap_us" in r:
            print(f"  the fuse alone {r['fuse_alone_us']:.1f} us, a tap (run_taps) {r['tap_us']:.1f} us; the tick's "
                  f"estimate prepared ahead {r['prepare_us']:.1f} us, then at the tick "
                  f"{r['estimate_prepared_us']:.1f} us")
    if baseline:
        a, b = best["baseline"], best["this tree"]
        print(f"  ratio baseline/this tree: fuse {a['fuse_us'] / b['fuse_us']:.2f}x, "
              f"estimate {a['estimate_us'] / b['estimate_us']:.2f}x, "
              f"with the accelerometer {a['estimate_accel_us'] / b['estimate_accel_us']:.2f}x")
        if "tap_us" in b:
            print(f"  the daemon's callbacks, baseline/this tree: the fuse {a['fuse_us'] / b['fuse_alone_us']:.2f}x, "
                  f"the tick's estimate {a['estimate_accel_us'] / b['estimate_prepared_us']:.2f}x")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicle-only", action="store_true", help="only the vehicle-model fuse/estimate costs")
    ap.add_argument("--baseline", help="another checkout (driftd/, hal/) to measure in the same run")
    ap.add_argument("--vehicle-json", action="store_true", help=argparse.SUPPRESS)  # the subprocess mode
    args = ap.parse_args()
    if args.vehicle_json:
        print(json.dumps(vehicle_model_costs()))
        return
    compare_vehicle(args.baseline)
    if args.vehicle_only:
        return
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
