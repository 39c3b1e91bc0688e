"""Issue 4's estimation evaluation: scenarios through the real daemon (driftd.runtime.Daemon) in virtual time.

Not part of pytest (minutes of CPU). Prints one table per scenario; docs/estimation.md records the output::

    /work/venv/bin/python bench/eval_estimation.py                 # every scenario, seeds 1-5
    /work/venv/bin/python bench/eval_estimation.py --only clean --seeds 1 2
    /work/venv/bin/python bench/eval_estimation.py --only zed_drift --jobs 1   # runs go 2 at a time by default

How it works: the daemon runs the default simulation config (plus each scenario's overrides) and its fused estimate
drives the controller, as on the car. Beside it, two *shadow* estimator cores are fed exactly the measurements the
daemon fuses, in the same order: ZED-only (``use_anchor = False``: the anchor fixes only initialise it) and
D435i-only (``use_zed = False``). The shadows do not drive anything, so all three estimates are compared with
truth on the same trajectory. Errors are evaluated at every control tick from ``run.settle_s`` (10 s) after the
drift began to the end of the run, as in the run summary: position error |p_est - p_true|, radius error
|dist(p_est, centre) - dist(p_true, centre)|, sideslip error |wrap_angle(beta_est - beta_true)|; medians.

Scenarios:
- ``clean``: default config, 60 s (50 s of steady drift), seeds 1-5.
- ``zed_drift``: the ZED frame drifts at a constant 5 cm/min (each axis) and 1 deg/min on top of its random walk,
  5 minutes of steady drift; fused error of the first and the last minute.
- ``latency``: D435i latency 30 ms and 60 ms (fused: the ``late`` counter) against dropping the fixes (the ZED-only
  shadow, which has had no fix since initialisation).
- ``outliers``: 5 % ZED jumps of 0.5 m and 5 % distractor frames (faults kind ``outliers``); injected vs rejected
  counts, accuracy against ``clean``.
- The update rate (fused ZED + D435i per second against the delivered rate) is printed for every run.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import multiprocessing
import sys
import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

import driftd.runtime as runtime
from driftd.config import load
from driftd.estimation.core import EstimatorCore
from driftd.observers import TickHook
from driftd.pipeline import Pipeline
from hal.clock import VirtualClock, run
from hal.units import NS_PER_S, wrap_angle

SHADOWS = {"zed_only": {"use_anchor": False}, "d435i_only": {"use_zed": False}}
ESTIMATES = ("fused", *SHADOWS)


class _ShadowPipeline(Pipeline):
    """The daemon's pipeline, also feeding every measurement it fuses to the shadow cores."""

    shadow_params: dict[str, dict[str, Any]] = SHADOWS

    def __init__(self, cfg: Any, t0_ns: int) -> None:
        super().__init__(cfg, t0_ns)
        base = cfg.component("estimator")
        self.shadows = {name: EstimatorCore(replace(base, **over)) for name, over in self.shadow_params.items()}

    def fuse(self, m: Any) -> None:
        super().fuse(m)
        for core in self.shadows.values():
            core.fuse(m)


@contextlib.contextmanager
def _shadowed() -> Any:
    saved = runtime.Pipeline
    runtime.Pipeline = _ShadowPipeline  # the Daemon builds its pipeline by this name
    try:
        yield
    finally:
        runtime.Pipeline = saved


@dataclass
class Run:
    summary: dict[str, Any]
    t_s: np.ndarray
    err: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)  # estimate -> pos/rad/beta -> per tick
    counts: dict[str, Any] = field(default_factory=dict)

    def median(self, est: str, what: str, t0_s: float = -math.inf, t1_s: float = math.inf) -> float:
        sel = (self.t_s >= t0_s) & (self.t_s < t1_s)
        v = self.err[est][what][sel]
        v = v[np.isfinite(v)]
        return float(np.median(v)) if v.size else math.nan


def run_daemon(overrides: dict[str, Any], seed: int, duration_s: float) -> Run:
    cfg = load(None, {"telemetry": {"enabled": False}, **overrides})
    with _shadowed():
        daemon = runtime.Daemon(cfg, VirtualClock(), seed=seed, duration_s=duration_s)
        rows: list[tuple[float, ...]] = []
        settle_ns = int(cfg.run.settle_s * NS_PER_S)

        drift_since: list[int] = []  # the first tick in the drift mode (the summary's evaluation window)

        def hook(step: Any) -> None:
            if not drift_since and step.mode == "drift":
                drift_since.append(step.t_ns)
            if not drift_since or step.t_ns < drift_since[0] + settle_ns:
                return
            p = daemon.pipeline
            cx, cy, _, _ = p.reference()
            tr = daemon.world.truth_at(step.t_ns)
            d_true = math.hypot(tr.x_m - cx, tr.y_m - cy)
            row = [(step.t_ns - drift_since[0] - settle_ns) / NS_PER_S]
            for est in (step.estimate, *(c.estimate(step.t_ns) for c in p.shadows.values())):
                if est is None or not est.valid:
                    row += [math.nan] * 3
                    continue
                row += [math.hypot(est.x_m - tr.x_m, est.y_m - tr.y_m),
                        abs(math.hypot(est.x_m - cx, est.y_m - cy) - d_true),
                        abs(wrap_angle(est.beta_rad - tr.beta_rad))]
            rows.append(tuple(row))

        daemon.observers.append(TickHook(hook))
        summary = run(daemon.run(), daemon.clock)
    a = np.array(rows) if rows else np.full((0, 1 + 3 * len(ESTIMATES)), math.nan)
    r = Run(summary, a[:, 0])
    for i, est in enumerate(ESTIMATES):
        r.err[est] = {"pos": a[:, 1 + 3 * i], "rad": a[:, 2 + 3 * i], "beta": a[:, 3 + 3 * i]}
    p = daemon.pipeline
    q = daemon.pipeline.queue.counters()
    dur = summary["sim_duration_s"]
    delivered = sum(q["accepted"].get(s, 0) for s in ("zed", "d435i"))
    fused = sum(p.estimator.counters[s]["fused"] for s in ("zed", "d435i"))
    seen = sum(sum(p.estimator.counters[s].values()) for s in ("zed", "d435i"))
    r.counts = {
        "zed_outliers_injected": daemon.devices["pose"].counters.get("outliers", 0),
        "distractor_frames": daemon.devices["rgbd"].counters.get("distractors", 0),
        "frames": p.frames,
        "detections": p.detections,
        "zed_rejected": p.estimator.counters["zed"]["rejected"],
        "anchor_rejected": p.estimator.counters["d435i"]["rejected"],
        "late": dict(q["late"]),
        "pos_fused_hz": fused / dur,
        "pos_delivered_hz": delivered / dur,
        "pos_seen_by_estimator": seen,
        "update_rate_hz": summary["estimator"]["update_rate_hz"],
        "resets": p.estimator.resets,
        "zed_reframes": p.estimator.summary()["zed_reframes"],
    }
    return r


JOBS = 2  # --jobs: daemon runs in parallel (one process each; the machine has 2 cores)


def _run_args(args: tuple[dict[str, Any], int, float]) -> Run:
    return run_daemon(*args)


def run_many(jobs: list[tuple[dict[str, Any], int, float]]) -> list[Run]:
    """``run_daemon`` for every (overrides, seed, duration_s), ``JOBS`` at a time (forked workers), in order."""
    if JOBS <= 1 or len(jobs) <= 1:
        return [run_daemon(*j) for j in jobs]
    with multiprocessing.get_context("fork").Pool(min(JOBS, len(jobs))) as pool:
        return pool.map(_run_args, jobs, chunksize=1)


def _f(v: float, nd: int = 4) -> str:
    return "-" if not math.isfinite(v) else f"{v:.{nd}f}"


def _closed_loop(r: Run) -> str:
    t = r.summary["truth"]
    return (f"circles {r.summary['circles']}, truth radius err {t['radius_error_median_m']}, truth beta err "
            f"{t['sideslip_error_median_rad']}, faults {r.summary['faults'] or '-'}")


def accuracy_table(runs: dict[int, Run], title: str) -> None:
    print(f"\n## {title}\n")
    print("| seed | estimate | position err m | radius err m | beta err rad |")
    print("|---|---|---|---|---|")
    for seed, r in runs.items():
        for est in ESTIMATES:
            print(f"| {seed} | {est} | {_f(r.median(est, 'pos'), 5)} | {_f(r.median(est, 'rad'), 5)} | "
                  f"{_f(r.median(est, 'beta'), 5)} |")
    for est in ESTIMATES:
        vals = [[r.median(est, w) for r in runs.values()] for w in ("pos", "rad", "beta")]
        print(f"| median | {est} | {_f(float(np.median(vals[0])), 5)} | {_f(float(np.median(vals[1])), 5)} | "
              f"{_f(float(np.median(vals[2])), 5)} |")
    print()
    for seed, r in runs.items():
        c = r.counts
        print(f"- seed {seed}: {_closed_loop(r)}; position updates {c['pos_fused_hz']:.1f} Hz fused of "
              f"{c['pos_delivered_hz']:.1f} Hz delivered (all sources {c['update_rate_hz']} Hz), "
              f"late {c['late'] or '-'}")


def scenario_clean(seeds: list[int]) -> dict[int, Run]:
    runs = dict(zip(seeds, run_many([({}, s, 60.0) for s in seeds]), strict=True))
    accuracy_table(runs, "clean: default config, 50 s of steady drift")
    return runs


def scenario_zed_drift(seeds: list[int]) -> None:
    pose = {"driver": "mock", "options": {"drift_rate_x_m_per_min": 0.05, "drift_rate_y_m_per_min": 0.05,
                                          "yaw_drift_rate_rad_per_min": math.radians(1.0)}}
    print("\n## zed_drift: ZED frame drifting 5 cm/min per axis and 1 deg/min (plus its random walk), 5 min\n")
    print("| seed | estimate | pos err min 1 | pos err min 5 | ratio | radius err min 1 | radius err min 5 | ratio |")
    print("|---|---|---|---|---|---|---|---|")
    for s, r in zip(seeds, run_many([({"devices": {"pose": pose}}, s, 310.0) for s in seeds]), strict=True):
        end = float(r.t_s[-1]) if r.t_s.size else 0.0
        for est in ("fused", "zed_only"):
            p1, p5 = r.median(est, "pos", 0, 60), r.median(est, "pos", end - 60, math.inf)
            r1, r5 = r.median(est, "rad", 0, 60), r.median(est, "rad", end - 60, math.inf)
            print(f"| {s} | {est} | {_f(p1)} | {_f(p5)} | {_f(p5 / p1, 2)} | {_f(r1)} | {_f(r5)} | {_f(r5 / r1, 2)} |")
        print(f"|  | ({_closed_loop(r)}; zed reframes {r.counts['zed_reframes']}) | | | | | | |")


def scenario_latency(seeds: list[int]) -> None:
    print("\n## latency: D435i fixes 30 and 60 ms late, fused at the 80 ms horizon vs dropped (ZED-only shadow)\n")
    print("| seed | latency ms | late (dropped by the queue) | fused anchor fixes | fused pos err | fused radius err |"
          " dropped pos err | dropped radius err |")
    print("|---|---|---|---|---|---|---|---|")
    cases = [(s, lat) for s in seeds for lat in (30.0, 60.0)]
    jobs = [({"devices": {"rgbd": {"driver": "mock", "options": {"latency_ms": lat}}}}, s, 60.0) for s, lat in cases]
    for (s, lat), r in zip(cases, run_many(jobs), strict=True):
            fused = r.summary["estimator"]["fused"].get("d435i", 0)
            print(f"| {s} | {lat:.0f} | {r.counts['late'].get('d435i', 0)} | {fused} | {_f(r.median('fused', 'pos'))} |"
                  f" {_f(r.median('fused', 'rad'))} | {_f(r.median('zed_only', 'pos'))} |"
                  f" {_f(r.median('zed_only', 'rad'))} |")


def scenario_outliers(seeds: list[int], clean: dict[int, Run] | None) -> None:
    faults = [{"source": "zed", "kind": "outliers", "magnitude": 0.05},
              {"source": "d435i", "kind": "outliers", "magnitude": 0.05}]
    print("\n## outliers: 5 % ZED jumps of 0.5 m, 5 % frames with a distractor (20 % of them barrel-shaped)\n")
    print("| seed | ZED jumps injected | ZED rejected | distractor frames | anchor rejected |"
          " fused pos err (clean) | fused radius err (clean) | fused beta err (clean) |")
    print("|---|---|---|---|---|---|---|---|")
    for s, r in zip(seeds, run_many([({"faults": faults}, s, 60.0) for s in seeds]), strict=True):
        c = r.counts
        base = clean.get(s) if clean else None

        def both(what: str, r: Run = r, base: Run | None = base) -> str:
            b = base.median("fused", what) if base else math.nan
            return f"{_f(r.median('fused', what), 5)} ({_f(b, 5)})"

        print(f"| {s} | {c['zed_outliers_injected']} | {c['zed_rejected']} | {c['distractor_frames']} | "
              f"{c['anchor_rejected']} | {both('pos')} | {both('rad')} | {both('beta')} |")


def main(argv: list[str] | None = None) -> int:
    global JOBS
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    ap.add_argument("--only", nargs="+", choices=("clean", "zed_drift", "latency", "outliers"),
                    default=["clean", "zed_drift", "latency", "outliers"])
    ap.add_argument("--jobs", type=int, default=JOBS, help="daemon runs in parallel (processes)")
    args = ap.parse_args(argv)
    JOBS = max(1, args.jobs)
    import logging

    import structlog

    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))
    t0 = time.perf_counter()
    # outliers compares with clean; without "clean" in --only its bracketed figures are left blank (saves 5 runs)
    clean = scenario_clean(args.seeds) if "clean" in args.only else None
    if "zed_drift" in args.only:
        scenario_zed_drift(args.seeds[:1])
    if "latency" in args.only:
        scenario_latency(args.seeds[:2])
    if "outliers" in args.only:
        scenario_outliers(args.seeds, clean)
    print(f"\n(wall {time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
