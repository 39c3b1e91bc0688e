"""How driftd's costs grow: trajectory window N, number of anchors, cars simulated in one process.

1. **Window N** (``estimator.radius_window_s`` = N / ``radius_rate_hz``, 100 Hz: N = 50 ... 1000 points):
   ``RadiusEstimator`` push + warm fit per 100 Hz tick on a drift track with 5 % outliers (the component alone),
   and a virtual-time ``Daemon`` run of the shipped sim config per N: the per-measurement cost of
   ``Pipeline.fuse`` and of the radius fit inside it (counted once the window is full), and the control tick's
   compute p99 (``control.tick_compute_p99_ms``: estimate -> command; the fit is not in it, it runs at fuse time).
2. **Anchors** 1 ... 8 (the config's ``[[anchors]]``, which the world and the estimator read; one at the circle's
   centre, the others on a 2.5 m ring around it): the same daemon run per count: ``Pipeline.detect_fixes`` per
   frame, ``Pipeline.fuse`` per anchor fix (association = one NIS per configured anchor) and per other
   measurement, the tick's compute p99, and the wall time of the whole run (rendering included).
   Before initialisation the bench labels each fix with its anchor from the simulator's truth: the estimator
   ignores unlabelled fixes while there are several anchors (``ambiguous_before_init``), so without a label a
   several-anchor daemon never initialises. Everything after initialisation is the unmodified path.
3. **Cars** 1, 2, 4, 8 ``hal.sim.world.SimWorld`` in one process, stepped round-robin at 100 Hz commands
   (physics only), and the same plus a colour + depth pair rendered per car at 60 Hz (``BarrelRenderer``, noise
   on, as the D435i mock does): wall per simulated second, and per car as a ratio to one car (1.00 = linear).

Every figure is also given as a ratio to the baseline of the same run (N = 150, 1 anchor, 1 car).

    /work/venv/bin/python bench/bench_scaling.py [--only window anchors cars] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import pathlib
import time
from typing import Any

import numpy as np
import structlog

import driftd.runtime as runtime
from driftd.config import load
from driftd.estimation.circle import RadiusEstimator
from driftd.pipeline import Pipeline
from hal.clock import VirtualClock, perf_ns, run
from hal.samples import AnchorFix
from hal.units import NS_PER_S

WINDOWS = (50, 100, 150, 300, 600, 1000)
ANCHORS = (1, 2, 4, 8)
CARS = (1, 2, 4, 8)
RING_M = 1.8


def _pct(values: list[int], q: float) -> float:
    return float(np.percentile(np.asarray(values, dtype=float), q)) / 1e3 if values else math.nan  # us


# ---------------------------------------------------------------------------------------------------- the daemon

class _BenchPipeline(Pipeline):
    """The daemon's Pipeline with timers around the calls (and truth labels before initialisation, see above)."""

    daemon: Any = None  # the Daemon being run (its world gives the truth labels)
    label = True  # False: the unmodified path before initialisation too (--no-label)

    def __init__(self, *a: Any, **kw: Any) -> None:
        super().__init__(*a, **kw)
        self.t_fuse_anchor: list[int] = []
        self.t_fuse_other: list[int] = []
        self.t_fit: list[int] = []
        self.t_fit_cpu: list[int] = []
        self.t_detect: list[int] = []
        self.t_control: list[int] = []
        self.t_control_cpu: list[int] = []
        radius = self.estimator.radius
        fit = radius.fit

        def timed_fit() -> Any:
            t0, c0 = perf_ns(), time.thread_time_ns()
            out = fit()
            if radius.ready:
                self.t_fit_cpu.append(time.thread_time_ns() - c0)
                self.t_fit.append(perf_ns() - t0)
            return out

        radius.fit = timed_fit  # type: ignore[method-assign]

    def detect_fixes(self, frame: Any) -> list[AnchorFix]:
        t0 = perf_ns()
        fixes = super().detect_fixes(frame)
        self.t_detect.append(perf_ns() - t0)
        if self.label and not self.estimator.initialised and len(self.estimator.anchors) > 1:
            fixes = [self._label(f) for f in fixes]
        return fixes

    def _label(self, fix: AnchorFix) -> AnchorFix:
        """The configured anchor nearest to where the truth pose puts this fix (body right/forward -> ground)."""
        s = self.daemon.world.truth_at(fix.t_ns)
        lever_r, lever_f = self.estimator.p.d435_lever_m
        right = lever_r + fix.range_m * math.sin(fix.bearing_rad)
        fwd = lever_f + fix.range_m * math.cos(fix.bearing_rad)
        c, sn = math.cos(s.psi_rad), math.sin(s.psi_rad)
        ax, ay = s.x_m + fwd * c + right * sn, s.y_m + fwd * sn - right * c
        dist = [math.hypot(ax - x, ay - y) for x, y in self.estimator.anchors]
        return dataclasses.replace(fix, anchor_id=int(np.argmin(dist)))

    def fuse(self, m: Any) -> None:
        t0 = perf_ns()
        super().fuse(m)
        dt = perf_ns() - t0
        if self.estimator.radius.ready:
            (self.t_fuse_anchor if isinstance(m, AnchorFix) else self.t_fuse_other).append(dt)

    def control(self, now_ns: int, **kw: Any) -> Any:
        t0, c0 = perf_ns(), time.thread_time_ns()
        step = super().control(now_ns, **kw)
        self.t_control_cpu.append(time.thread_time_ns() - c0)
        self.t_control.append(perf_ns() - t0)
        return step


def daemon_run(duration_s: float, overrides: dict[str, Any], seed: int = 1, label: bool = True) -> dict[str, Any]:
    over = {"telemetry": {"enabled": False}, **overrides}
    cfg = load(None, over)
    daemon = runtime.Daemon(cfg, VirtualClock(), seed=seed, duration_s=duration_s)
    _BenchPipeline.daemon = daemon
    _BenchPipeline.label = label
    saved = runtime.Pipeline
    runtime.Pipeline = _BenchPipeline  # type: ignore[misc]
    try:
        w0, c0 = time.perf_counter(), time.process_time()
        summary = run(daemon.run(), daemon.clock)
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    finally:
        runtime.Pipeline = saved  # type: ignore[misc]
        _BenchPipeline.daemon = None
    p: _BenchPipeline = daemon.pipeline  # type: ignore[assignment]
    ctl = summary.get("control") or {}
    return {
        "wall_s": wall, "cpu_s": cpu, "initialised": p.estimator.initialised, "mode_final": summary.get("mode_final"),
        "fuse_other_us": _pct(p.t_fuse_other, 50), "fuse_other_p99_us": _pct(p.t_fuse_other, 99),
        "fuse_anchor_us": _pct(p.t_fuse_anchor, 50), "fuse_anchor_p99_us": _pct(p.t_fuse_anchor, 99),
        "fit_us": _pct(p.t_fit, 50), "fit_cpu_p99_us": _pct(p.t_fit_cpu, 99), "fits": len(p.t_fit),
        "detect_us": _pct(p.t_detect, 50), "control_us": _pct(p.t_control, 50),
        "control_cpu_p99_us": _pct(p.t_control_cpu, 99),
        "tick_compute_p99_ms": ctl.get("tick_compute_p99_ms"),
        "anchor_fused_by_id": p.estimator.summary()["anchor_fused_by_id"],
    }


# ---------------------------------------------------------------------------------------------------- 1. window N

def radius_component(n: int, ticks: int = 1500, seed: int = 0) -> float:
    """RadiusEstimator push + warm fit per 100 Hz tick (us, median) on a drift track, 2 cm noise, 5 % outliers."""
    rng = np.random.default_rng(seed)
    phi = np.arange(n + ticks) * 0.01382
    track = np.c_[np.cos(phi), np.sin(phi)] + rng.normal(0.0, 0.02, (n + ticks, 2))
    jump = rng.random(n + ticks) < 0.05
    track[jump] += 0.5 * np.c_[np.cos(phi[jump] * 7.0), np.sin(phi[jump] * 7.0)]
    est = RadiusEstimator(n)
    for x, y in track[:n]:
        est.push(float(x), float(y))
    est.fit()
    ts = []
    for x, y in track[n:]:
        t0 = perf_ns()
        est.push(float(x), float(y))
        est.fit()
        ts.append(perf_ns() - t0)
    return _pct(ts, 50)


def window_bench(windows: tuple[int, ...]) -> list[dict[str, Any]]:
    rows = []
    for n in windows:
        comp = radius_component(n)
        # long enough that the window is full for most of the run (the fit only counts once it is)
        d = daemon_run(max(6.0, n / 100.0 + 4.0), {"estimator": {"radius_window_s": n / 100.0}})
        rows.append({"group": "window", "n": n, "component_fit_us": comp, **d})
    base = next((r for r in rows if r["n"] == 150), rows[0])
    for r in rows:
        for k in ("component_fit_us", "fit_us", "fuse_other_us", "control_us"):
            r[f"{k}_x"] = (r[k] / base[k]) if r[k] and base[k] else None
    return rows


# ---------------------------------------------------------------------------------------------------- 2. anchors

def anchor_layout(n: int) -> list[tuple[float, float]]:
    """One anchor at the circle's centre, the others evenly on a 2.5 m ring (hanging: the car passes under)."""
    out = [(0.0, 0.0)]
    for k in range(n - 1):
        a = 2 * math.pi * k / (n - 1) + 0.4
        out.append((round(RING_M * math.cos(a), 3), round(RING_M * math.sin(a), 3)))
    return out


def anchor_bench(counts: tuple[int, ...], duration_s: float = 8.0, label: bool = True) -> list[dict[str, Any]]:
    rows = []
    for n in counts:
        xy = anchor_layout(n)
        over = {"anchors": [{"x_m": x, "y_m": y} for x, y in xy]}  # the world's and the estimator's
        rows.append({"group": "anchors", "anchors": n, **daemon_run(duration_s, over, label=label)})
    base = rows[0]
    for r in rows:
        for k in ("detect_us", "fuse_anchor_us", "fuse_other_us", "control_us", "cpu_s"):
            r[f"{k}_x"] = (r[k] / base[k]) if r[k] and base[k] else None
    return rows


# ---------------------------------------------------------------------------------------------------- 3. cars

def cars_run(n: int, seconds: float, render: bool) -> float:
    """CPU seconds (this process) to simulate ``seconds`` of ``n`` cars (100 Hz commands; + 60 Hz frame pairs if
    ``render``). CPU time, not wall: on this shared VM the wall time mostly measures the other processes."""
    from hal.sim.render import BarrelRenderer, RenderParams
    from hal.sim.world import SimWorld, WorldParams

    worlds = [SimWorld(WorldParams(start_phase_rad=2 * math.pi * i / n), VirtualClock()) for i in range(n)]
    renderers = []
    if render:
        for i in range(n):
            r = BarrelRenderer(params=RenderParams(image_noise_sigma=3.0, depth_subpixel_px=0.08,
                                                   depth_hole_prob=0.01), rng=np.random.default_rng(i))
            s = worlds[i].state_at(worlds[i].t0_ns)
            r.render_car(s.x_m, s.y_m, s.psi_rad, worlds[i].anchors)  # builds its noise pools, as open() would
            renderers.append(r)
    eq = worlds[0].equilibrium
    cmd_ns, frame_ns = 10_000_000, round(NS_PER_S / 60)
    end = round(seconds * NS_PER_S)
    next_frame = frame_ns
    t0 = time.process_time()
    for k in range(1, end // cmd_ns + 1):
        t = k * cmd_ns
        while render and next_frame <= t:
            for w, r in zip(worlds, renderers, strict=True):
                s = w.state_at(w.t0_ns + next_frame)
                r.render_car(s.x_m, s.y_m, s.psi_rad, w.anchors)
            next_frame += frame_ns
        for w in worlds:
            w.apply_command(w.t0_ns + t, eq.delta_ff_rad, eq.omega_ff_rad_s)
    return time.process_time() - t0


def cars_bench(counts: tuple[int, ...], seconds: float, repeat: int = 2) -> list[dict[str, Any]]:
    rows = []
    for render in (False, True):
        best = {n: math.inf for n in counts}
        for _ in range(repeat):  # rounds over every count: a load change hits them all
            for n in counts:
                best[n] = min(best[n], cars_run(n, seconds, render))
        base = best[counts[0]] / seconds / counts[0]
        for n in counts:
            per_sim_s = best[n] / seconds
            rows.append({"group": "cars", "cars": n, "render": render, "sim_seconds": seconds, "cpu_s": best[n],
                         "ms_per_sim_s": per_sim_s * 1e3, "per_car_x": per_sim_s / n / base,
                         "realtime_factor": 1.0 / per_sim_s})
    return rows


# ---------------------------------------------------------------------------------------------------- report

def _f(v: Any, fmt: str = ".1f", suffix: str = "") -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:{fmt}}{suffix}"


def markdown(rows: list[dict[str, Any]]) -> str:
    out = []
    win = [r for r in rows if r["group"] == "window"]
    if win:
        out.append("Trajectory window N (ratios to N = 150 in the same run)\n")
        out.append("| N | RadiusEstimator push + fit per tick us (x) | daemon: fit per tick us (x), CPU p99 us | "
                   "daemon: fuse per non-anchor measurement us (x) | control step us (x), CPU p99 us | "
                   "daemon's tick compute p99 ms (wall) |")
        out.append("|---|---|---|---|---|---|")
        for r in win:
            out.append(f"| {r['n']} | {_f(r['component_fit_us'])} ({_f(r['component_fit_us_x'], '.2f')}x) | "
                       f"{_f(r['fit_us'])} ({_f(r['fit_us_x'], '.2f')}x), {_f(r['fit_cpu_p99_us'], '.0f')} | "
                       f"{_f(r['fuse_other_us'])} ({_f(r['fuse_other_us_x'], '.2f')}x) | "
                       f"{_f(r['control_us'])} ({_f(r['control_us_x'], '.2f')}x), "
                       f"{_f(r['control_cpu_p99_us'], '.0f')} | "
                       f"{_f(r['tick_compute_p99_ms'], '.3f')} |")
    anc = [r for r in rows if r["group"] == "anchors"]
    if anc:
        out.append("\nAnchors (world and estimator; ratios to 1 anchor in the same run; 8 s virtual-time runs)\n")
        out.append("| anchors | detect per frame us (x) | fuse per anchor fix us (x) | fuse per other measurement "
                   "us (x) | control step us (x), CPU p99 us | daemon's tick compute p99 ms (wall) | run CPU s (x) | "
                   "fixes fused by anchor |")
        out.append("|---|---|---|---|---|---|---|---|")
        for r in anc:
            out.append(f"| {r['anchors']} | {_f(r['detect_us'])} ({_f(r['detect_us_x'], '.2f')}x) | "
                       f"{_f(r['fuse_anchor_us'])} ({_f(r['fuse_anchor_us_x'], '.2f')}x) | "
                       f"{_f(r['fuse_other_us'])} ({_f(r['fuse_other_us_x'], '.2f')}x) | "
                       f"{_f(r['control_us'])} ({_f(r['control_us_x'], '.2f')}x), "
                       f"{_f(r['control_cpu_p99_us'], '.0f')} | "
                       f"{_f(r['tick_compute_p99_ms'], '.3f')} | "
                       f"{_f(r['cpu_s'], '.2f')} ({_f(r['cpu_s_x'], '.2f')}x) | "
                       f"{r['anchor_fused_by_id'] if r['initialised'] else 'never initialised'} |")
    cars = [r for r in rows if r["group"] == "cars"]
    if cars:
        out.append(f"\nCars simulated in one process ({cars[0]['sim_seconds']:g} simulated s, best of 2 rounds, CPU "
                   "time; per car x = cost per car / one car's)\n")
        out.append("| cars | physics only: CPU ms per sim s (per car x) | physics + 60 Hz rendering: CPU ms per sim s "
                   "(per car x) | real-time factor with rendering (one core) |")
        out.append("|---|---|---|---|")
        for n in dict.fromkeys(r["cars"] for r in cars):
            p = next(r for r in cars if r["cars"] == n and not r["render"])
            q = next(r for r in cars if r["cars"] == n and r["render"])
            out.append(f"| {n} | {p['ms_per_sim_s']:.1f} ({p['per_car_x']:.2f}x) | {q['ms_per_sim_s']:.1f} "
                       f"({q['per_car_x']:.2f}x) | {q['realtime_factor']:.1f}x |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", nargs="+", choices=("window", "anchors", "cars"), default=["window", "anchors", "cars"])
    ap.add_argument("--car-seconds", type=float, default=5.0, help="simulated seconds per cars run")
    ap.add_argument("--no-label", action="store_true",
                    help="anchors: no truth labels before initialisation (shows that several anchors never initialise)")
    ap.add_argument("--json", metavar="PATH", help="also write the rows as JSON (bench/run_all.py reads it)")
    args = ap.parse_args(argv)
    if args.car_seconds <= 0:
        ap.error(f"--car-seconds must be positive, got {args.car_seconds}")
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))
    rows: list[dict[str, Any]] = []
    if "window" in args.only:
        rows += window_bench(WINDOWS)
    if "anchors" in args.only:
        rows += anchor_bench(ANCHORS, label=not args.no_label)
    if "cars" in args.only:
        rows += cars_bench(CARS, args.car_seconds)
    print(markdown(rows))
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
