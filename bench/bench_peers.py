"""driftd against its peers on the same data, in the same process: circle fits and telemetry encoding.

Circle fits (the radius loop's job): ``driftd.estimation.circle.kasa_fit`` and ``resilient_fit`` (cold, default lam;
also the paper's Huber-only variant) against the ``circle-fit`` package (Chernov's algebraic fits hyperLSQ,
hyperSVD, taubinSVD, prattSVD; its geometric fits standardLSQ and taubinSVD -> lm) and a scipy geometric
least-squares fit (``scipy.optimize.least_squares`` on the residual |p - c| - r, analytic Jacobian, started from
the centroid and the mean distance; plain and with a Huber loss at 2.5 cm). Data: a 1.5 s drift arc at 100 Hz
(N = 150 points, r = 1 m, 1.382 m/s: a 2.07 rad arc), 2 cm Gaussian noise per axis, random centre and phase, with
0 / 5 / 10 % of the points moved 0.5 m in a random direction (outliers). Each trial runs every fit on the same
points in turn (so the machine's load hits them all alike); figures are medians over the trials: cost per fit,
radius error |r - 1|, centre error; cost also as a ratio to ``resilient_fit`` in the same run.

Telemetry: msgpack encoding (``driftd.bus.telemetry.encode``) of one message of each kind (state, diag, event, anchor,
built by the real builders from a short virtual-time daemon run) against ``json.dumps(...).encode()`` of the same
dict, best of several rounds, and the payload sizes; also the cost of building the dict (``state_message`` runs on
the control tick, the encoding in the publisher task).

Unless ``--no-existing``: the EKF vs filterpy (bench/bench_ekf.py) and anchor detection vs a naive full-frame
pipeline (bench/bench_vision.py) run as subprocesses and their ratio lines are quoted.

    /work/venv/bin/python bench/bench_peers.py [--trials 300] [--seed 0] [--no-existing] [--json OUT.json]

Needs ``circle-fit`` and ``scipy`` (pip install circle-fit scipy).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import pathlib
import re
import subprocess
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import structlog

from driftd.estimation.circle import kasa_fit, resilient_fit
from driftd.observers import TickHook

HERE = pathlib.Path(__file__).resolve().parent
ARC_S, RATE_HZ, SPEED_M_S, R_M, NOISE_M, JUMP_M = 1.5, 100.0, 1.382, 1.0, 0.02, 0.5
OUTLIER_FRACS = (0.0, 0.05, 0.10)

Fit = Callable[[np.ndarray], tuple[float, float, float]]


# ---------------------------------------------------------------------------------------------------- circle fits

def drift_arc(rng: np.random.Generator, outlier_frac: float) -> tuple[np.ndarray, tuple[float, float]]:
    """150 points of a 1.5 s arc (metres), the given fraction of them jumped 0.5 m; returns (points, centre)."""
    n = round(ARC_S * RATE_HZ)
    cx, cy = rng.uniform(-2.0, 2.0, 2)
    phi = rng.uniform(-math.pi, math.pi) + np.arange(n) * (SPEED_M_S / R_M / RATE_HZ)
    pts = np.c_[cx + R_M * np.cos(phi), cy + R_M * np.sin(phi)] + rng.normal(0.0, NOISE_M, (n, 2))
    k = round(outlier_frac * n)
    if k:
        idx = rng.choice(n, k, replace=False)
        ang = rng.uniform(-math.pi, math.pi, k)
        pts[idx] += JUMP_M * np.c_[np.cos(ang), np.sin(ang)]
    return pts, (float(cx), float(cy))


def _driftd(fn: Callable[[np.ndarray], Any]) -> Fit:
    def fit(pts: np.ndarray) -> tuple[float, float, float]:
        f = fn(pts)
        return f.x0_m, f.y0_m, f.r_m

    return fit


def _scipy_geometric(loss: str) -> Fit:
    from scipy.optimize import least_squares

    def fit(pts: np.ndarray) -> tuple[float, float, float]:
        x, y = pts[:, 0], pts[:, 1]

        def res(p: np.ndarray) -> np.ndarray:
            return np.hypot(x - p[0], y - p[1]) - p[2]

        def jac(p: np.ndarray) -> np.ndarray:
            dx, dy = x - p[0], y - p[1]
            d = np.maximum(np.hypot(dx, dy), 1e-12)
            return np.column_stack((-dx / d, -dy / d, -np.ones_like(d)))

        c = pts.mean(axis=0)
        p0 = np.array([c[0], c[1], float(np.hypot(x - c[0], y - c[1]).mean())])
        if loss == "linear":
            sol = least_squares(res, p0, jac=jac, method="lm")
        else:
            sol = least_squares(res, p0, jac=jac, method="trf", loss=loss, f_scale=0.025)
        return float(sol.x[0]), float(sol.x[1]), float(sol.x[2])

    return fit


def _circle_fit_pkg() -> list[tuple[str, Fit]]:
    import circle_fit as cf

    def wrap(fn: Callable[[np.ndarray], tuple[float, ...]]) -> Fit:
        return lambda pts: tuple(float(v) for v in fn(pts)[:3])  # type: ignore[return-value]

    def taubin_lm(pts: np.ndarray) -> tuple[float, float, float]:
        xc, yc, r, _ = cf.taubinSVD(pts)
        out = cf.lm(pts, np.array([xc, yc, r]))
        return float(out[0]), float(out[1]), float(out[2])

    return [
        ("circle-fit hyperLSQ (algebraic, iterative)", wrap(cf.hyperLSQ)),
        ("circle-fit hyperSVD (algebraic)", wrap(cf.hyperSVD)),
        ("circle-fit taubinSVD (algebraic)", wrap(cf.taubinSVD)),
        ("circle-fit prattSVD (algebraic)", wrap(cf.prattSVD)),
        ("circle-fit standardLSQ (geometric, leastsq)", wrap(cf.standardLSQ)),
        ("circle-fit taubinSVD -> lm (geometric LM)", taubin_lm),
    ]


def circle_methods() -> list[tuple[str, Fit]]:
    return [
        ("driftd kasa_fit", _driftd(kasa_fit)),
        ("driftd resilient_fit (Huber + Tukey, default)", _driftd(lambda p: resilient_fit(p, lam=None))),
        ("driftd resilient_fit (Huber only, the paper)", _driftd(lambda p: resilient_fit(p, cut_factor=None))),
        *_circle_fit_pkg(),
        ("scipy least_squares geometric (lm)", _scipy_geometric("linear")),
        ("scipy least_squares geometric, Huber loss 2.5 cm", _scipy_geometric("huber")),
    ]


def circle_bench(trials: int, seed: int) -> list[dict[str, Any]]:
    """One row per (method, outlier fraction): median cost (us), radius error (m), centre error (m), p90 radius."""
    import warnings

    methods = circle_methods()
    rng = np.random.default_rng(seed)
    arc0, _ = drift_arc(rng, 0.0)
    for _, fn in methods:  # warm-up: imports, caches, first-call costs
        fn(arc0)
    rows: list[dict[str, Any]] = []
    for frac in OUTLIER_FRACS:
        cost = {name: [] for name, _ in methods}
        r_err = {name: [] for name, _ in methods}
        c_err = {name: [] for name, _ in methods}
        for _ in range(trials):
            pts, (cx, cy) = drift_arc(rng, frac)
            for name, fn in methods:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")  # circle-fit's LM can warn on a singular step: count the result
                    t0 = time.perf_counter_ns()
                    try:
                        x0, y0, r = fn(pts)
                    except Exception:  # a peer that fails on a trial scores an infinite error, not a crash
                        x0 = y0 = r = math.nan
                    cost[name].append(time.perf_counter_ns() - t0)
                ok = all(math.isfinite(v) for v in (x0, y0, r))
                r_err[name].append(abs(r - R_M) if ok else math.inf)
                c_err[name].append(math.hypot(x0 - cx, y0 - cy) if ok else math.inf)
        ref = float(np.median(cost["driftd resilient_fit (Huber + Tukey, default)"]))
        for name, _ in methods:
            c = float(np.median(cost[name]))
            rows.append({
                "group": "circle", "method": name, "outliers": frac, "n_points": len(arc0), "trials": trials,
                "cost_us": c / 1e3, "cost_vs_resilient": c / ref,
                "radius_err_m": float(np.median(r_err[name])),
                "radius_err_p90_m": float(np.percentile(r_err[name], 90)),
                "centre_err_m": float(np.median(c_err[name])),
            })
    return rows


# ---------------------------------------------------------------------------------------------------- telemetry

def telemetry_messages() -> dict[str, Callable[[], dict[str, Any]]]:
    """A builder call for each message kind (it returns a real body), from a 4 s virtual-time daemon run."""
    from driftd.bus.telemetry import anchor_message, event_message, state_message
    from driftd.config import load
    from driftd.runtime import Daemon
    from hal.clock import VirtualClock, run
    from hal.samples import RgbdFrame
    from hal.sim.render import BarrelRenderer

    steps: list[Any] = []
    daemon = Daemon(load(None, {"telemetry": {"enabled": False}}), VirtualClock(), seed=1, duration_s=4.0)
    daemon.observers.append(TickHook(steps.append))
    run(daemon.run(), daemon.clock)
    state = next((s for s in reversed(steps) if s.estimate is not None and s.estimate.valid), None)
    event = next((ev for s in steps for ev in s.output.events), None)
    if state is None or event is None:
        raise RuntimeError("the 4 s daemon run gave no valid estimate or no mode change (is run.auto_start off in "
                           "the sim config?): no state/event message to encode")
    truth = daemon.world.truth_at(daemon.clock.now_ns())
    color, depth = BarrelRenderer(rng=np.random.default_rng(1)).render_car(truth.x_m, truth.y_m, truth.psi_rad,
                                                                           daemon.world.params.anchors)
    frame = RgbdFrame(truth.t_ns, truth.t_ns + 40_000_000, 1, color, depth)
    fixes = daemon.pipeline.detect_fixes(frame)
    return {"state": lambda: state_message(state), "diag": daemon.diag, "event": lambda: event_message(event),
            "anchor": lambda: anchor_message(frame, fixes)}


def telemetry_bench(rounds: int = 5, reps: int = 5000) -> list[dict[str, Any]]:
    from driftd.bus.telemetry import SCHEMA, encode

    rows = []
    for topic, build in telemetry_messages().items():
        t_ns = 123_456_789_000
        body = build()

        def as_json(topic: str = topic, body: dict[str, Any] = body, t_ns: int = t_ns) -> bytes:
            return json.dumps({"schema": SCHEMA, "topic": topic, "t_ns": t_ns, **body}).encode()

        best_mp = best_js = best_build = math.inf
        for _ in range(rounds):  # interleaved rounds: the load moves both alike
            tb = time.perf_counter_ns()
            for _ in range(reps // 5):
                build()
            best_build = min(best_build, (time.perf_counter_ns() - tb) / (reps // 5))
            t0 = time.perf_counter_ns()
            for _ in range(reps):
                encode(topic, t_ns, body)
            t1 = time.perf_counter_ns()
            for _ in range(reps):
                as_json()
            t2 = time.perf_counter_ns()
            best_mp, best_js = min(best_mp, (t1 - t0) / reps), min(best_js, (t2 - t1) / reps)
        rows.append({"group": "telemetry", "topic": topic, "msgpack_us": best_mp / 1e3, "json_us": best_js / 1e3,
                     "json_vs_msgpack": best_js / best_mp, "build_us": best_build / 1e3,
                     "msgpack_bytes": len(encode(topic, t_ns, body)), "json_bytes": len(as_json())})
    return rows


# ---------------------------------------------------------------------------------------------------- existing benches

EXISTING = {
    "bench_ekf.py": (r"ratio filterpy/driftd: ([0-9.]+)x", "EKF predict + update: filterpy / driftd"),
    "bench_vision.py": (r"naive / detect\s+median ([0-9.]+)x", "anchor detection: naive full-frame / driftd"),
}


def existing_bench(script: str) -> dict[str, Any]:
    """Run one of the existing peer benches by path; quote its ratio line (its full output is kept too)."""
    pattern, label = EXISTING[script]
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, str(HERE / script)], capture_output=True, text=True, check=False)
    m = re.search(pattern, proc.stdout)
    return {"group": "existing", "script": script, "figure": label, "ratio": float(m.group(1)) if m else None,
            "returncode": proc.returncode, "wall_s": time.perf_counter() - t0, "output": proc.stdout + proc.stderr}


# ---------------------------------------------------------------------------------------------------- report

def markdown(rows: list[dict[str, Any]]) -> str:
    out = []
    circle = [r for r in rows if r["group"] == "circle"]
    if circle:
        n, trials = circle[0]["n_points"], circle[0]["trials"]
        out.append(f"Circle fits, N = {n}, 1.5 s arc r = 1 m, 2 cm noise, {trials} trials per column, medians "
                   "(radius error / centre error in mm; cost in us and as x resilient_fit's cost in the same run)\n")
        head = "| fit | " + " | ".join(f"{f:.0%} outliers: cost us (x) / r err / c err" for f in OUTLIER_FRACS)
        out.append(head + " |")
        out.append("|---|" + "---|" * len(OUTLIER_FRACS))
        for name in dict.fromkeys(r["method"] for r in circle):
            cells = []
            for f in OUTLIER_FRACS:
                r = next(x for x in circle if x["method"] == name and x["outliers"] == f)
                cells.append(f"{r['cost_us']:.1f} ({r['cost_vs_resilient']:.2f}x) / {r['radius_err_m'] * 1e3:.1f} / "
                             f"{r['centre_err_m'] * 1e3:.1f}")
            out.append(f"| {name} | " + " | ".join(cells) + " |")
    tele = [r for r in rows if r["group"] == "telemetry"]
    if tele:
        out.append("\nTelemetry encoding per message (best of 5 rounds of 5000)\n")
        out.append("| message | msgpack us | json.dumps us | json / msgpack | msgpack bytes | json bytes | "
                   "building the dict us |")
        out.append("|---|---|---|---|---|---|---|")
        for r in tele:
            out.append(f"| {r['topic']} | {r['msgpack_us']:.2f} | {r['json_us']:.2f} | {r['json_vs_msgpack']:.2f}x | "
                       f"{r['msgpack_bytes']} | {r['json_bytes']} | {r['build_us']:.2f} |")
    ex = [r for r in rows if r["group"] == "existing"]
    if ex:
        out.append("\nExisting peer benches (run by path)\n")
        out.append("| figure | ratio | command |")
        out.append("|---|---|---|")
        for r in ex:
            ratio = f"{r['ratio']:.2f}x" if r["ratio"] is not None else f"not found (exit {r['returncode']})"
            out.append(f"| {r['figure']} | {ratio} | `python bench/{r['script']}` |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=300, help="random arcs per outlier fraction")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-existing", action="store_true", help="skip bench_ekf.py and bench_vision.py")
    ap.add_argument("--json", metavar="PATH", help="also write the rows as JSON (bench/run_all.py reads it)")
    args = ap.parse_args(argv)
    if args.trials < 10:
        ap.error(f"--trials must be at least 10, got {args.trials}")
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))
    rows = circle_bench(args.trials, args.seed) + telemetry_bench()
    if not args.no_existing:
        for script in EXISTING:
            r = existing_bench(script)
            print(f"--- {script} (exit {r['returncode']}, {r['wall_s']:.1f} s)\n{r['output'].rstrip()}\n")
            rows.append({k: v for k, v in r.items() if k != "output"})
    print(markdown(rows))
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
