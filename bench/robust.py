"""Issue 15's robustness benchmark: the onboard pipeline on randomized simulated cars that differ from its model.

Not part of pytest (minutes of CPU). Prints markdown (the per-car table, the nominal car, p50/p90/worst and the
issue's targets) on stdout, one progress line per run on stderr; docs/robustness.md holds its output::

    python bench/robust.py --cars 20 --seed 1                 # every core; ~25 min of CPU
    python bench/robust.py --cars 20 --seed 1 --only 3 8      # a subset (the same cars 3 and 8)
    python bench/robust.py --cars 20 --seed 1 --config tuned.toml --set controller.steering.ki=0.5 --json out.json

Each run is one ``driftd.runtime.Daemon`` in virtual time (bench/eval_control.py's ``run_daemon``: telemetry off,
the shipped driftd/config/sim.toml or ``--config FILE``), in its own process. A car's parameters are absolute
values drawn around the simulator's defaults (``hal.sim.imperfections.SimVehicleParams``), written to ``[sim]`` and
``[sim.vehicle]``; the estimator and controller keep their nominal model. ``--set KEY=VALUE`` (TOML value, dotted
key) is merged last, over the car. Car ``i`` of ``--seed S`` is drawn from ``random.Random(f"{S}:{i}")``: the same
car whatever ``--cars`` or ``--only``, and the same figures on every run.

The ranges (docs/robustness.md says why): grip (``floor_friction_scale``) x0.7-1.3; mass x0.85-1.15; yaw inertia
x0.8-1.2; CG: ``lf`` x0.95-1.05 with the wheelbase fixed; tyre B and C x0.85-1.15 each; servo and ESC lags
0.03-0.10 s; steering trim +/-0.03 rad; ESC gain error +/-10 %; grip patches (+/-15 %, ~0.75 m) on cars 2-3 of
every 4. Even cars start in the drift (``sim.start = "equilibrium"``: the true car's own equilibrium, handed over to
the controller), odd cars from rest at bench/eval_control.py's ``barrel_ahead`` pose (perturbed +/-0.05 m,
+/-0.03 rad), ``run.auto_start`` entering the drift. Percentiles are nearest-rank over the cars that have the figure
(a car that never drifted has no truth figures; it fails "held" instead).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import multiprocessing
import os
import random
import sys
import time
from dataclasses import asdict, dataclass, replace
from typing import Any

from eval_control import POSES, Result, _fmt, _merge, entry_hook, run_daemon

from hal.sim.imperfections import SimVehicleParams

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

PATCH_AMPLITUDE = 0.15
PATCH_SIZE_M = 0.75
REST_POSE = "barrel_ahead"
# issue 15 "Must show", over the randomized cars.
TARGET_P90_BETA_RAD = 0.008
TARGET_P90_RADIUS_M = 0.05
TARGET_WORST_BETA_RAD = 0.0102
TARGET_WORST_RADIUS_M = 0.157
TARGET_P90_EST_BETA_RAD = 0.008
TARGET_ENTRIES_FRACTION = 0.9


@dataclass(frozen=True)
class Car:
    """One simulated car: factors on the nominal car (``SimVehicleParams()``), absolute lags and errors."""

    name: str
    start: str  # "drift" (equilibrium) or "rest"
    run_seed: int
    grip: float = 1.0
    mass: float = 1.0
    yaw_inertia: float = 1.0
    lf: float = 1.0
    tyre_b: float = 1.0
    tyre_c: float = 1.0
    servo_tau_s: float = SimVehicleParams().servo_tau_s
    esc_tau_s: float = SimVehicleParams().esc_tau_s
    trim_rad: float = 0.0
    esc_gain_error: float = 0.0
    patches: bool = False
    patch_seed: int = 0
    pose: tuple[float, float, float] = (0.0, 0.0, 0.0)  # rest start: x, y, psi
    centre_barrel: bool = True  # rest start: a second barrel hangs at the circle's centre (--rest-barrels 2)
    accel_bias_m_s2: tuple[float, float] = (0.0, 0.0)  # the IMU's accelerometer (forward, left)
    accel_scale_error: float = 0.0

    def overrides(self) -> dict[str, Any]:
        """The config overrides that make this car (``[sim]``; a rest start also moves the planner's circle)."""
        nom = SimVehicleParams()
        span_m = nom.lf_m + nom.lr_m
        lf_m = nom.lf_m * self.lf
        vehicle = {"mass_kg": nom.mass_kg * self.mass, "yaw_inertia_kg_m2": nom.yaw_inertia_kg_m2 * self.yaw_inertia,
                   "lf_m": lf_m, "lr_m": span_m - lf_m, "tyre_b": nom.tyre_b * self.tyre_b,
                   "tyre_c": nom.tyre_c * self.tyre_c, "servo_tau_s": self.servo_tau_s, "esc_tau_s": self.esc_tau_s,
                   "steering_trim_rad": self.trim_rad, "esc_gain_error": self.esc_gain_error}
        sim: dict[str, Any] = {"floor_friction_scale": self.grip, "vehicle": vehicle}
        if self.patches:
            sim.update(floor_patch_amplitude=PATCH_AMPLITUDE, floor_patch_size_m=PATCH_SIZE_M,
                       floor_patch_seed=self.patch_seed)
        over: dict[str, Any] = {"sim": sim}
        if self.accel_bias_m_s2 != (0.0, 0.0) or self.accel_scale_error:
            over["devices"] = {"imu": {"driver": "mock", "options": {"accel_bias_m_s2": list(self.accel_bias_m_s2),
                                                  "accel_scale_error": self.accel_scale_error}}}
        if self.start == "rest":
            _, _, _, cx, cy = POSES[REST_POSE]
            sim.update(start="rest", start_x_m=self.pose[0], start_y_m=self.pose[1], start_psi_rad=self.pose[2])
            over["controller"] = {"planner": {"centre_x_m": cx, "centre_y_m": cy}}
        return over


def draw_car(seed: int, index: int) -> Car:
    """Car ``index`` of ``seed`` (module docstring: the ranges, which start, which have patches)."""
    rng = random.Random(f"{seed}:{index}")
    u = rng.uniform
    start = "drift" if index % 2 == 0 else "rest"
    x, y, psi, _, _ = POSES[REST_POSE]
    pose = (x + u(-0.05, 0.05), y + u(-0.05, 0.05), psi + u(-0.03, 0.03))
    car = Car(name=f"car{index:02d}", start=start, run_seed=rng.randrange(1, 2**31), grip=u(0.7, 1.3),
              mass=u(0.85, 1.15), yaw_inertia=u(0.8, 1.2), lf=u(0.95, 1.05), tyre_b=u(0.85, 1.15),
              tyre_c=u(0.85, 1.15), servo_tau_s=u(0.03, 0.10), esc_tau_s=u(0.03, 0.10), trim_rad=u(-0.03, 0.03),
              esc_gain_error=u(-0.10, 0.10), patches=(index // 2) % 2 == 1, patch_seed=rng.randrange(2**31),
              pose=pose if start == "rest" else (0.0, 0.0, 0.0))
    # Drawn last, so that every car keeps the draws it had before the accelerometer existed.
    return dataclasses.replace(car, accel_bias_m_s2=(u(-0.2, 0.2), u(-0.2, 0.2)), accel_scale_error=u(-0.03, 0.03))


# One effect at a time on the nominal car, at an end of its range (``--sensitivity``): which effect costs what.
SENSITIVITY: tuple[tuple[str, dict[str, Any]], ...] = (
    ("mass x0.85", {"mass": 0.85}), ("mass x1.15", {"mass": 1.15}),
    ("Iz x0.8", {"yaw_inertia": 0.8}), ("Iz x1.2", {"yaw_inertia": 1.2}),
    ("lf x0.95", {"lf": 0.95}), ("lf x1.05", {"lf": 1.05}),
    ("B x0.85", {"tyre_b": 0.85}), ("B x1.15", {"tyre_b": 1.15}),
    ("C x0.85", {"tyre_c": 0.85}), ("C x1.15", {"tyre_c": 1.15}),
    ("servo tau 0.10 s", {"servo_tau_s": 0.10}), ("ESC tau 0.10 s", {"esc_tau_s": 0.10}),
    ("trim -0.03 rad", {"trim_rad": -0.03}), ("trim +0.03 rad", {"trim_rad": 0.03}),
    ("ESC gain -10 %", {"esc_gain_error": -0.10}), ("ESC gain +10 %", {"esc_gain_error": 0.10}),
    ("patches +/-15 %", {"patches": True, "patch_seed": 1}),
)


def sensitivity_cars(seed: int) -> list[Car]:
    """The nominal car in the drift with one effect of :data:`SENSITIVITY` each, run seed ``seed``."""
    return [Car(name=label, start="drift", run_seed=seed, **kw) for label, kw in SENSITIVITY]


def nominal_cars(seed: int) -> list[Car]:
    """The nominal car (the model itself) in the drift and from the unperturbed rest pose, run seed ``seed``."""
    x, y, psi, _, _ = POSES[REST_POSE]
    return [Car(name="nominal", start="drift", run_seed=seed),
            Car(name="nominal-rest", start="rest", run_seed=seed, pose=(x, y, psi))]


# ------------------------------------------------------------------------------------------------ one run


def run_car(job: tuple[Car, float, str | None, dict[str, Any]]) -> dict[str, Any]:
    """One car's run (in a worker process): the car's figures and the run's, flat (one table row)."""
    car, duration_s, config_path, extra = job
    import logging

    import structlog

    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))
    w0 = time.perf_counter()
    over = _merge(car.overrides(), centre_barrel(car, config_path))
    res: Result = run_daemon(_merge(over, extra), car.run_seed, duration_s, entry_hook, config_path)
    s = res.summary
    truth, est = s.get("truth") or {}, s.get("estimate") or {}
    row: dict[str, Any] = asdict(car)
    row.update(beta_err_rad=truth.get("sideslip_error_median_rad"), radius_err_m=truth.get("radius_error_median_m"),
               est_beta_err_rad=est.get("sideslip_error_median_rad"), circles=s.get("circles"),
               t_drift_s=res.marks.get("drift"), mode_final=s["mode_final"], faults=list(s["faults"]),
               held=s["mode_final"] == "drift" and not s["faults"], wall_s=round(time.perf_counter() - w0, 1))
    return row


def centre_barrel(car: Car, config_path: str | None) -> dict[str, Any]:
    """A rest start's second barrel: the config's first anchor copied to the circle's centre, where the camera sees
    it all lap (the drift's nose points ~10 deg off the centre), and the start position the estimator needs to tell
    the two barrels apart at initialisation (``estimator.init_position_*``). Nothing for a drift start or with
    ``centre_barrel`` off (then the only barrel, 2.5 m from the circle's centre, is out of view most of each lap)."""
    if car.start != "rest" or not car.centre_barrel:
        return {}
    from dataclasses import asdict as fields_of

    from driftd.config import load

    first = fields_of(load(config_path).anchors[0])
    _, _, _, cx, cy = POSES[REST_POSE]
    return {"anchors": [first, dict(first, x_m=cx, y_m=cy)],
            "estimator": {"init_position_known": True, "init_position_m": [car.pose[0], car.pose[1]]}}


def run_all(cars: list[Car], duration_s: float, config_path: str | None, extra: dict[str, Any],
            jobs: int) -> list[dict[str, Any]]:
    """Every car's row, in the order of ``cars``; each run in a fresh process (nothing carried between runs)."""
    ctx = multiprocessing.get_context("spawn")
    out: dict[str, dict[str, Any]] = {}
    with ctx.Pool(processes=max(1, min(jobs, len(cars))), maxtasksperchild=1) as pool:
        for row in pool.imap_unordered(run_car, [(c, duration_s, config_path, extra) for c in cars]):
            out[row["name"]] = row
            print(f"{row['name']}: {_progress(row)}", file=sys.stderr, flush=True)
    return [out[c.name] for c in cars]


def _progress(row: dict[str, Any]) -> str:
    return (f"beta err {_fmt(row['beta_err_rad'])} rad, radius err {_fmt(row['radius_err_m'])} m, "
            f"mode {row['mode_final']}, faults {','.join(row['faults']) or '-'}, wall {row['wall_s']} s")


# ------------------------------------------------------------------------------------------------ statistics


def nearest_rank(values: list[float], q: float) -> float | None:
    """The nearest-rank ``q`` quantile (0 < q <= 1) of the finite values; None when there are none."""
    v = sorted(x for x in values if x is not None and math.isfinite(x))
    if not v:
        return None
    return v[max(0, math.ceil(q * len(v)) - 1)]


def statistics(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """p50/p90/worst of the three errors, entries reached from rest, cars holding the drift, faults."""
    stats: dict[str, Any] = {}
    for key in ("beta_err_rad", "radius_err_m", "est_beta_err_rad"):
        vals = [r[key] for r in rows]
        stats[key] = {"p50": nearest_rank(vals, 0.5), "p90": nearest_rank(vals, 0.9), "worst": nearest_rank(vals, 1.0),
                      "n": sum(1 for v in vals if v is not None)}
    rest = [r for r in rows if r["start"] == "rest"]
    stats["entries"] = {"reached": sum(1 for r in rest if r["t_drift_s"] is not None), "of": len(rest)}
    stats["held"] = {"cars": sum(1 for r in rows if r["held"]), "of": len(rows)}
    stats["faulted"] = {r["name"]: r["faults"] for r in rows if r["faults"]}
    return stats


def targets(stats: dict[str, Any]) -> list[tuple[str, str, str, bool]]:
    """issue 15's "Must show" over the randomized cars: (what, target, measured, met)."""
    def le(v: float | None, bound: float) -> bool:
        return v is not None and v <= bound

    b, r, e = stats["beta_err_rad"], stats["radius_err_m"], stats["est_beta_err_rad"]
    ent, held = stats["entries"], stats["held"]
    need_entries = math.ceil(TARGET_ENTRIES_FRACTION * ent["of"])
    return [
        ("every car holds the drift (no fault, mode drift)", f"{held['of']}/{held['of']}",
         f"{held['cars']}/{held['of']}", held["cars"] == held["of"]),
        ("entries from rest reached", f">= {need_entries}/{ent['of']}", f"{ent['reached']}/{ent['of']}",
         ent["reached"] >= need_entries),
        ("p90 truth sideslip error", f"<= {TARGET_P90_BETA_RAD} rad", _fmt(b["p90"]),
         le(b["p90"], TARGET_P90_BETA_RAD)),
        ("p90 truth radius error", f"<= {TARGET_P90_RADIUS_M} m", _fmt(r["p90"]), le(r["p90"], TARGET_P90_RADIUS_M)),
        ("worst truth sideslip error", f"<= {TARGET_WORST_BETA_RAD} rad", _fmt(b["worst"]),
         le(b["worst"], TARGET_WORST_BETA_RAD)),
        ("worst truth radius error", f"<= {TARGET_WORST_RADIUS_M} m", _fmt(r["worst"]),
         le(r["worst"], TARGET_WORST_RADIUS_M)),
        ("p90 estimate sideslip error", f"<= {TARGET_P90_EST_BETA_RAD} rad", _fmt(e["p90"]),
         le(e["p90"], TARGET_P90_EST_BETA_RAD)),
    ]


# ------------------------------------------------------------------------------------------------ markdown

COLUMNS = (  # (header, row key, format)
    ("car", "name", "{}"), ("start", "start", "{}"), ("grip", "grip", "x{:.2f}"), ("patches", "patches", None),
    ("mass", "mass", "x{:.2f}"), ("Iz", "yaw_inertia", "x{:.2f}"), ("lf", "lf", "x{:.3f}"),
    ("B", "tyre_b", "x{:.2f}"), ("C", "tyre_c", "x{:.2f}"), ("servo tau s", "servo_tau_s", "{:.3f}"),
    ("ESC tau s", "esc_tau_s", "{:.3f}"), ("trim rad", "trim_rad", "{:+.4f}"),
    ("ESC gain", "esc_gain_error", "{:+.3f}"), ("beta err rad", "beta_err_rad", None),
    ("radius err m", "radius_err_m", None), ("est beta err rad", "est_beta_err_rad", None),
    ("circles", "circles", None), ("entry (t drift s)", "t_drift_s", None), ("mode_final", "mode_final", "{}"),
    ("faults", "faults", None),
)


def _cell(row: dict[str, Any], key: str, fmt: str | None) -> str:
    v = row[key]
    if key == "t_drift_s":
        return "-" if row["start"] != "rest" else ("no" if v is None else f"yes ({v:.1f})")
    if key == "faults":
        return ",".join(v) or "-"
    if fmt is None or v is None:
        return _fmt(v)
    return fmt.format(v)


def markdown_table(rows: list[dict[str, Any]]) -> str:
    out = ["| " + " | ".join(c[0] for c in COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    out += ["| " + " | ".join(_cell(r, key, fmt) for _, key, fmt in COLUMNS) + " |" for r in rows]
    return "\n".join(out)


def markdown_stats(stats: dict[str, Any], nominal: list[dict[str, Any]]) -> str:
    nom = next((r for r in nominal if r["start"] == "drift"), None)
    head = "| figure | p50 | p90 | worst | cars |" + (" nominal car |" if nom else "")
    out = [head, "|" + "---|" * (head.count("|") - 1)]
    for key, label in (("beta_err_rad", "truth sideslip error, rad"), ("radius_err_m", "truth radius error, m"),
                       ("est_beta_err_rad", "estimate sideslip error, rad")):
        s = stats[key]
        line = f"| {label} | {_fmt(s['p50'])} | {_fmt(s['p90'])} | {_fmt(s['worst'])} | {s['n']} |"
        out.append(line + (f" {_fmt(nom[key])} |" if nom else ""))
    faulted = "; ".join(f"{k}: {','.join(v)}" for k, v in stats["faulted"].items()) or "none"
    out += ["", f"- entries from rest reached: {stats['entries']['reached']}/{stats['entries']['of']}; cars holding "
            f"the drift to the end (no fault, mode drift): {stats['held']['cars']}/{stats['held']['of']}; "
            f"faults: {faulted}"]
    out += ["", "| issue 15 target | bound | measured | met |", "|---|---|---|---|"]
    out += [f"| {what} | {bound} | {got} | {'yes' if ok else '**no**'} |" for what, bound, got, ok in targets(stats)]
    return "\n".join(out)


# ------------------------------------------------------------------------------------------------ main


def parse_set(items: list[str]) -> dict[str, Any]:
    """``["a.b.c=VALUE", ...]`` (VALUE in TOML syntax: 0.5, true, "x", [1, 2]) as a nested overrides dict."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            raise SystemExit(f"--set {item!r}: expected KEY=VALUE, e.g. controller.steering.ki=0.5")
        try:
            value = tomllib.loads(f"v = {text}")["v"]
        except tomllib.TOMLDecodeError:
            value = text  # a bare word: a string
        node = out
        *parents, leaf = key.strip().split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cars", type=int, default=20, help="randomized cars (default 20)")
    ap.add_argument("--seed", type=int, default=1, help="draws the cars and seeds their runs (default 1)")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="parallel runs (default: every core)")
    ap.add_argument("--only", type=int, nargs="+", metavar="I", help="run only these car indices (0-based)")
    ap.add_argument("--no-nominal", action="store_true", help="skip the nominal car's two runs")
    ap.add_argument("--sensitivity", action="store_true",
                    help="instead of random cars: the nominal car in the drift with one effect at a time")
    ap.add_argument("--duration", type=float, default=60.0, help="virtual seconds per run (default 60)")
    ap.add_argument("--config", metavar="FILE", help="daemon config (default: the shipped sim.toml; an overlay "
                                                     "starts with extends = \"builtin:sim\")")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="config override merged over every car, e.g. controller.steering.ki=0.5 (repeatable)")
    ap.add_argument("--json", metavar="FILE", help="write the rows and statistics as JSON")
    ap.add_argument("--rest-barrels", type=int, choices=(1, 2), default=2,
                    help="rest starts: 2 (default) adds a barrel at the circle's centre; 1 keeps only the barrel "
                         "ahead of the start, out of view most of each lap")
    a = ap.parse_args(argv)
    if a.cars < 0:
        ap.error("--cars must be >= 0 (0: only the nominal car)")
    indices = a.only if a.only is not None else list(range(a.cars))
    bad = [i for i in indices if not 0 <= i < a.cars]
    if bad:
        ap.error(f"--only {bad}: car indices run from 0 to {a.cars - 1}")
    extra = parse_set(a.set)
    cars = sensitivity_cars(a.seed) if a.sensitivity else [draw_car(a.seed, i) for i in indices]
    nominal = [] if a.no_nominal else nominal_cars(a.seed)
    if a.rest_barrels == 1:
        cars, nominal = ([replace(c, centre_barrel=False) for c in group] for group in (cars, nominal))
    w0 = time.perf_counter()
    rows = run_all(cars + nominal, a.duration, a.config, extra, a.jobs)
    wall_s = time.perf_counter() - w0
    car_rows, nom_rows = rows[:len(cars)], rows[len(cars):]
    stats = statistics(car_rows)
    cmd = "python bench/robust.py " + " ".join(sys.argv[1:] if argv is None else argv)
    what = "one effect at a time on the nominal car" if a.sensitivity else f"{len(cars)} of {a.cars} cars"
    print(f"## robustness: {what}, seed {a.seed}, {a.duration:.0f} s virtual each\n")
    print(f"`{cmd}`: config {a.config or 'driftd/config/sim.toml'}{', --set ' + ' '.join(a.set) if a.set else ''}; "
          f"{len(rows)} runs, wall {wall_s:.0f} s with {a.jobs} jobs\n")
    print(markdown_table(car_rows + nom_rows))
    print()
    print(markdown_stats(stats, nom_rows))
    if a.json:
        with open(a.json, "w", encoding="utf-8") as f:
            json.dump({"seed": a.seed, "cars": a.cars, "duration_s": a.duration, "config": a.config, "set": a.set,
                       "rows": car_rows, "nominal": nom_rows, "stats": stats, "wall_s": round(wall_s, 1)}, f,
                      indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
