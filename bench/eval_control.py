"""Issue 5's control evaluation on the ONBOARD pipeline: scenarios through the real daemon in virtual time.

Not part of pytest (minutes of CPU). Prints one table per scenario; docs/control.md records the output::

    /work/venv/bin/python bench/eval_control.py                        # every scenario, seeds 1-5
    /work/venv/bin/python bench/eval_control.py --only models --seeds 1 2
    /work/venv/bin/python bench/eval_control.py --only profile         # cProfile of one 20 s run
    /work/venv/bin/python bench/eval_control.py --jobs 2               # seeds in parallel processes

Every run is ``driftd.runtime.Daemon`` on the shipped driftd/config/sim.toml (its [estimator] and [controller.*]
sections are the closed-loop settings: steering loop, planner gamma, the entry's loop) plus the scenario's
overrides, telemetry off, ``hal.clock.VirtualClock``; the controller acts on the fused onboard estimate (mock ZED,
IMU, rendered and detected D435i frames), and truth comes from the sim world. Commands reach the controller as an
operator's would, through ``Pipeline.command`` (scheduled by a daemon hook at a tick time).

Scenarios:
- ``models``: 60 s from steady drift, seeds 1-5, for the default pipeline (11-state drift EKF, 1.5 s resilient
  circle fit), the paper's 4-state EKF (``[estimator] model = "paper"``), a 1 s plain Kasa window (no Huber, no
  Tukey: ``radius_lam_m2`` huge, ``radius_tukey_cut`` 0) on the default EKF, and both together. Columns from the run
  summary: circles (the summary's evaluation window, 10 s after the drift began to the end), truth radius and
  sideslip error medians, faults, tick compute p99, wall time.
- ``centre``: 60 s from steady drift, ``set_reference`` centre (0.5, 0) at t = 20 s. ``settle``: time from the
  command after which the true |distance to the new centre - r0| stays below 0.1 m to the end of the run.
- ``entry``: from rest (``[sim] start = "rest"``), ``run.auto_start`` arms and starts as soon as the estimate is
  valid; 40 s. The start pose is perturbed per seed (position +-0.05 m, heading +-0.03 rad, uniform, from the seed).
  Poses: ``tangent`` (1 m from the centre, heading on the tangent: the issue's pose) and ``tangent_back`` (on the
  same tangent line, 2.4 m back, so that the barrel is inside the colour camera's field of view; see the docstring
  of :data:`POSES`). ``drift``: the controller reached drift mode and held it to the end without a fault; figures:
  time to valid estimate, to entry, to drift, median |d - r0| (truth) over the last 10 s.
- ``profile``: cProfile of one 20 s default run, grouped by subsystem, plus the top functions by own time.
"""

from __future__ import annotations

import argparse
import cProfile
import math
import pstats
import random
import sys
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any

from driftd.config import load
from driftd.observers import TickHook
from driftd.runtime import Daemon
from hal.clock import VirtualClock, run
from hal.units import NS_PER_S

PLAIN_KASA_1S = {"radius_window_s": 1.0, "radius_lam_m2": 1e9, "radius_tukey_cut": 0.0}
MODELS: dict[str, dict[str, Any]] = {
    "default": {},
    "paper": {"estimator": {"model": "paper"}},
    "kasa_1s": {"estimator": dict(PLAIN_KASA_1S)},
    "paper+kasa_1s": {"estimator": {"model": "paper", **PLAIN_KASA_1S}},
}
# Rest-start poses for an anticlockwise circle r0 = 1 m; the barrel hangs at (0, 0). The D435i colour camera looks
# along body forward (hal.camera.CameraMount: yaw 0, fx 615 px on 640 px: +-27.5 deg horizontal half field of view).
# ``tangent``: the pose, 1 m from the centre at the barrel, heading on the tangent: the barrel is 90 deg to
# the left, never in view, so the filter never initialises (it needs two anchor fixes). ``tangent_back``: heading
# north 0.8 m right of the barrel and 2.4 m behind it, centre at the barrel: the camera (0.15 m ahead of the car
# centre) sees the barrel at atan(0.8 / 2.25) = 19.6 deg, its 0.30 m width spanning +-3.5 deg (+-1.7 deg of heading
# perturbation): inside the image. ``circle_ahead``: the same start, which is the pose (1 m from the circle
# centre, on its tangent) for a circle centred at (-0.2, -2.4): the barrel is 2.4 m from that centre. Its seed 2
# (heading -0.03 rad: barrel at 22 deg + its 3.5 deg half-width) never initialised. ``barrel_ahead``: 0.3 m right
# of the barrel, 2.4 m behind, heading north, circle centred 1 m to the left at (-0.7, -2.4): the barrel at
# atan(0.3 / 2.25) = 7.6 deg, well inside the image for any perturbation.
POSES: dict[str, tuple[float, float, float, float, float]] = {  # x, y, psi, circle centre x, y
    "tangent": (1.0, 0.0, math.pi / 2, 0.0, 0.0),
    "tangent_back": (0.8, -2.4, math.pi / 2, 0.0, 0.0),
    "circle_ahead": (0.8, -2.4, math.pi / 2, -0.2, -2.4),
    "barrel_ahead": (0.3, -2.4, math.pi / 2, -0.7, -2.4),
}


@dataclass
class Result:
    summary: dict[str, Any]
    rows: list[tuple[float, ...]] = field(default_factory=list)  # per tick, scenario-specific
    marks: dict[str, float] = field(default_factory=dict)  # named times, s since start


def run_daemon(overrides: dict[str, Any], seed: int, duration_s: float,
               make_hook: Callable[[Daemon, Result], Callable[[Any], None]] | None = None,
               config_path: str | None = None) -> Result:
    """One daemon run on ``config_path`` (default: the shipped sim.toml) + ``overrides`` (telemetry off), virtual
    time."""
    cfg = load(config_path, _merge({"telemetry": {"enabled": False}}, overrides))
    daemon = Daemon(cfg, VirtualClock(), seed=seed, duration_s=duration_s)
    res = Result({})
    if make_hook is not None:
        daemon.observers.append(TickHook(make_hook(daemon, res)))
    res.summary = run(daemon.run(), daemon.clock)
    return res


def _merge(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _t(daemon: Daemon, t_ns: int) -> float:
    return (t_ns - daemon.t_start_ns) / NS_PER_S


# ------------------------------------------------------------------------------------------------ scenarios

def models_run(name: str, seed: int) -> dict[str, Any]:
    s = run_daemon(MODELS[name], seed, 60.0).summary
    tr = s.get("truth") or {}
    return {"variant": name, "seed": seed, "circles": s.get("circles"),
            "radius_err_m": tr.get("radius_error_median_m"), "beta_err_rad": tr.get("sideslip_error_median_rad"),
            "faults": ",".join(s["faults"]) or "-", "mode": s["mode_final"],
            "tick_p99_ms": (s.get("control") or {}).get("tick_compute_p99_ms"), "wall_s": s["wall_s"]}


def centre_hook(t_cmd_s: float, new_centre: tuple[float, float]):
    def make(daemon: Daemon, res: Result) -> Callable[[Any], None]:
        def hook(step: Any) -> None:
            t = _t(daemon, step.t_ns)
            if "cmd" not in res.marks and t >= t_cmd_s:
                r = daemon.pipeline.command("set_reference", step.t_ns,
                                            {"centre_x_m": new_centre[0], "centre_y_m": new_centre[1]})
                res.marks["cmd"] = t
                res.marks["cmd_ok"] = float(r.ok)
            tr = daemon.world.truth_at(step.t_ns)
            cx, cy = new_centre if "cmd" in res.marks else (0.0, 0.0)
            res.rows.append((t, math.hypot(tr.x_m - cx, tr.y_m - cy)))
        return hook
    return make


def settle_time(rows: list[tuple[float, ...]], t_from_s: float, r0_m: float, tol_m: float) -> float:
    """Time from ``t_from_s`` after which |d - r0| < tol holds to the end (NaN if it never does by the end)."""
    last_bad = t_from_s
    after = [(t, d) for t, d, *_ in rows if t >= t_from_s]
    for t, d in after:
        if abs(d - r0_m) >= tol_m:
            last_bad = t
    if not after or last_bad >= after[-1][0]:
        return math.nan
    return last_bad - t_from_s + 0.01


def centre_run(seed: int) -> dict[str, Any]:
    res = run_daemon({}, seed, 60.0, centre_hook(20.0, (0.5, 0.0)))
    s = res.summary
    settle = settle_time(res.rows, res.marks["cmd"], 1.0, 0.1)
    max_dev = max(abs(d - 1.0) for t, d in res.rows if t >= res.marks["cmd"])
    tail = [abs(d - 1.0) for t, d in res.rows if t >= 50.0]
    return {"seed": seed, "accepted": bool(res.marks["cmd_ok"]), "settle_s": settle, "max_dev_m": max_dev,
            "tail_med_m": _median(tail), "faults": ",".join(s["faults"]) or "-", "mode": s["mode_final"]}


def entry_hook(daemon: Daemon, res: Result) -> Callable[[Any], None]:
    def hook(step: Any) -> None:
        t = _t(daemon, step.t_ns)
        if "valid" not in res.marks and step.estimate is not None and step.estimate.valid:
            res.marks["valid"] = t
        if step.mode not in ("disarmed", "armed") and "entry" not in res.marks:
            res.marks["entry"] = t
        if step.mode == "drift" and "drift" not in res.marks:
            res.marks["drift"] = t
        tr = daemon.world.truth_at(step.t_ns)
        cx, cy, _, _ = daemon.pipeline.reference()
        res.rows.append((t, math.hypot(tr.x_m - cx, tr.y_m - cy)))
    return hook


def entry_run(pose: str, seed: int, duration_s: float = 40.0, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    x, y, psi, cx, cy = POSES[pose]
    rng = random.Random(seed)
    x += rng.uniform(-0.05, 0.05)
    y += rng.uniform(-0.05, 0.05)
    psi += rng.uniform(-0.03, 0.03)
    over = {"sim": {"start": "rest", "start_x_m": x, "start_y_m": y, "start_psi_rad": psi},
            "controller": {"planner": {"centre_x_m": cx, "centre_y_m": cy}}}  # entry loop: sim.toml's
    res = run_daemon(_merge(over, extra or {}), seed, duration_s, entry_hook)
    res.marks["cx"], res.marks["cy"] = cx, cy
    s, m = res.summary, res.marks
    tail = [abs(d - 1.0) for t, d in res.rows if t >= duration_s - 10.0]
    drift = s["mode_final"] == "drift" and not s["faults"]
    res.marks.pop("cx"), res.marks.pop("cy")
    return {"pose": pose, "seed": seed, "start": f"({x:.2f}, {y:.2f}, {psi:.2f})", "drift": drift,
            "t_valid_s": m.get("valid", math.nan), "t_entry_s": m.get("entry", math.nan),
            "t_drift_s": m.get("drift", math.nan), "max_d_m": max((d for _, d in res.rows), default=math.nan),
            "tail_med_m": _median(tail), "faults": ",".join(s["faults"]) or "-", "mode": s["mode_final"],
            "frames": s["estimator"]["fused"].get("d435i", 0)}


# ------------------------------------------------------------------------------------------------ profile

GROUPS = (  # (group, substrings of "file:function"), first match wins
    ("rendering (hal/sim/render, hal/mock/rgbd)", ("hal/sim/render", "hal/mock/rgbd", "hal/camera")),
    ("detection + rendering OpenCV calls (cv2)", ("<cvtColor>", "<inRange>", "<resize>", "<morphologyEx>",
                                                  "<findContours>", "<add>", "<subtract>", "<boundingRect>",
                                                  "<contourArea>", "<fillPoly>", "<GaussianBlur>", "<randn>",
                                                  "<multiply>", "<remap>", "cv2")),
    ("detection (perception/anchor)", ("perception/anchor",)),
    ("EKF + radius + sideslip (driftd/estimation)", ("driftd/estimation",)),
    ("physics (hal/vehicle, hal/sim/world)", ("hal/vehicle", "hal/sim/world")),
    ("other sensor mocks (hal/mock)", ("hal/mock",)),
    ("controller (driftd/control)", ("driftd/control",)),
    ("queue + runtime + pipeline + summary", ("driftd/queue", "driftd/runtime", "driftd/pipeline",
                                              "driftd/summary", "driftd/timing")),
    ("virtual clock / asyncio", ("hal/clock", "asyncio", "selectors", "heapq", "contextvars")),
    ("numpy", ("numpy",)),
    ("logging (structlog)", ("structlog", "driftd/logs")),
)


def profile_run(duration_s: float = 20.0, top: int = 25) -> None:
    pr = cProfile.Profile()
    pr.enable()
    w0 = time.perf_counter()
    run_daemon({}, 1, duration_s)
    wall = time.perf_counter() - w0
    pr.disable()
    st = pstats.Stats(pr)
    raw = st.stats  # type: ignore[attr-defined]
    total = sum(tt for (_, _, tt, _, _) in raw.values())
    groups: dict[str, float] = {}
    for (file, _line, func), (_cc, _nc, tt, _ct, _callers) in raw.items():
        key = f"{file}:{func}"
        g = next((name for name, subs in GROUPS if any(s in key for s in subs)), "other")
        groups[g] = groups.get(g, 0.0) + tt
    print(f"\n## profile: one {duration_s:.0f} s default run, seed 1: wall {wall:.2f} s under cProfile, "
          f"own time total {total:.2f} s")
    print("| subsystem (own time of its functions) | s | % |\n|---|---|---|")
    for g, v in sorted(groups.items(), key=lambda kv: -kv[1]):
        print(f"| {g} | {v:.2f} | {100 * v / total:.0f} |")
    print(f"\ntop {top} functions by own time:\n| function | calls | own s | cum s |\n|---|---|---|---|")
    rows = sorted(raw.items(), key=lambda kv: -kv[1][2])[:top]
    for (file, line, func), (_cc, nc, tt, ct, _) in rows:
        short = "/".join(file.split("/")[-2:])
        print(f"| {short}:{line} {func} | {nc} | {tt:.2f} | {ct:.2f} |")


# ------------------------------------------------------------------------------------------------ tables

def _median(v: list[float]) -> float:
    v = sorted(x for x in v if math.isfinite(x))
    if not v:
        return math.nan
    n = len(v)
    return v[n // 2] if n % 2 else 0.5 * (v[n // 2 - 1] + v[n // 2])


def _fmt(v: Any) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return "-" if not math.isfinite(v) else f"{v:.4g}" if abs(v) < 1 else f"{v:.2f}"
    return "-" if v is None else str(v)


def table(rows: list[dict[str, Any]]) -> str:
    if not rows:
        return "(no rows)"
    keys = list(rows[0])
    out = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    out += ["| " + " | ".join(_fmt(r[k]) for k in keys) + " |" for r in rows]
    return "\n".join(out)


def _map(pool: ProcessPoolExecutor | None, fn: Callable[..., Any], *args: list[Any]) -> list[Any]:
    if pool is None:
        return [fn(*a) for a in zip(*args, strict=True)]
    return list(pool.map(fn, *args))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", choices=("models", "centre", "entry", "profile"), action="append")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    ap.add_argument("--variants", nargs="+", default=list(MODELS), choices=list(MODELS))
    ap.add_argument("--poses", nargs="+", default=list(POSES), choices=list(POSES))
    ap.add_argument("--jobs", type=int, default=1, help="parallel worker processes (wall times then overlap)")
    a = ap.parse_args(argv)
    only = set(a.only or ("models", "centre", "entry", "profile"))
    import logging

    import structlog

    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))
    pool = ProcessPoolExecutor(a.jobs) if a.jobs > 1 else None
    seeds = a.seeds
    if "models" in only:
        combos = [(v, s) for v in a.variants for s in seeds]
        rows = _map(pool, models_run, [c[0] for c in combos], [c[1] for c in combos])
        print(f"\n## models: 60 s from steady drift, seeds {seeds} (summary window: 10 s after drift began)")
        print(table(rows))
        for v in a.variants:
            sel = [r for r in rows if r["variant"] == v]
            ok = sum(1 for r in sel if r["faults"] == "-" and r["mode"] == "drift")
            print(f"- {v}: held the drift in {ok}/{len(sel)}; median radius err "
                  f"{_fmt(_median([r['radius_err_m'] or math.nan for r in sel]))} m, beta err "
                  f"{_fmt(_median([r['beta_err_rad'] or math.nan for r in sel]))} rad")
        sys.stdout.flush()
    if "centre" in only:
        rows = _map(pool, centre_run, seeds)
        print("\n## centre: set_reference centre (0.5, 0) at t = 20 s while drifting; settle = time until the true "
              "|d - r0| stays < 0.1 m (target <= 30 s)")
        print(table(rows))
        sys.stdout.flush()
    if "entry" in only:
        combos = [(p, s) for p in a.poses for s in seeds]
        rows = _map(pool, entry_run, [c[0] for c in combos], [c[1] for c in combos])
        print("\n## entry from rest, 40 s, auto_start; start pose perturbed per seed (+-0.05 m, +-0.03 rad)")
        print(table(rows))
        for p in a.poses:
            sel = [r for r in rows if r["pose"] == p]
            print(f"- {p}: reached and held drift in {sum(r['drift'] for r in sel)}/{len(sel)}")
        sys.stdout.flush()
    if pool is not None:
        pool.shutdown()
    if "profile" in only:
        profile_run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
