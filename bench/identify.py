"""Issue 16's `driftd identify` validation: record the identification manoeuvre on simulated cars that differ from
the nominal one, identify each, compare with the true car (docs/identify.md holds the output).

    python bench/identify.py --cars 8 --seed 1        # ~40 s of CPU per car
    python bench/identify.py --cars 8 --seed 1 --keep DIR         # and keep the recordings in DIR
    python bench/identify.py --cars 8 --seed 1 --reuse DIR        # fit the recordings kept in DIR again (no runs)
    python bench/identify.py --cars 8 --seed 1 --reuse DIR --drop /imu/accel      # as on a car without one

Car ``i`` is bench/robust.py's car ``i`` of ``--seed`` (grip, B, C, lags, trim, ESC gain drawn there) started in the
drift, with its drawn mass, inertia and CG (x0.85-1.15, x0.8-1.2, lf x0.95-1.05) also given to the `[vehicle]` table
(the user weighs and measures them: identify takes them as known), and no grip patches. Each run is
``driftd run --virtual-time --duration 65`` with ``[identify] excite = true`` and a recording; the truth is the
drawn car (``tyre_d`` x ``floor_friction_scale``), never read by the fit.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
from pathlib import Path

from eval_control import run_daemon
from robust import draw_car

from driftd.identify.cli import identify
from driftd.recording.reader import read_recording
from hal.vehicle.equilibrium import solve_equilibrium
from hal.vehicle.model import VehicleParams


def true_car(car) -> dict[str, float]:
    nom = VehicleParams()
    return {"tyre_d": nom.tyre_d * car.grip, "tyre_b": nom.tyre_b * car.tyre_b, "tyre_c": nom.tyre_c * car.tyre_c,
            "servo_tau_s": car.servo_tau_s, "esc_tau_s": car.esc_tau_s, "steering_trim_rad": car.trim_rad}


MEASURED_KEYS = ("mass_kg", "yaw_inertia_kg_m2", "lf_m", "lr_m")


def record(car, duration_s: float, path: Path) -> None:
    """Car ``car``'s run with the manoeuvre, recorded to ``path``."""
    over = car.overrides()
    over["identify"] = {"excite": True}
    over["vehicle"] = measured(car)  # the user weighs and measures the car; its tyres and lags stay nominal
    import eval_control

    orig = eval_control.Daemon

    def recording_daemon(*a, **kw):
        return orig(*a, record=str(path), **kw)

    eval_control.Daemon = recording_daemon
    try:
        run_daemon(over, car.run_seed, duration_s)
    finally:
        eval_control.Daemon = orig


def measured(car) -> dict[str, float]:
    """What identify takes as known: the drawn car's mass, inertia and CG."""
    return {k: car.overrides()["sim"]["vehicle"][k] for k in MEASURED_KEYS}


def one(seed: int, index: int, duration_s: float, tmp: Path, reuse: bool, drop: tuple[str, ...] = ()
        ) -> dict[str, float]:
    car = dataclasses.replace(draw_car(seed, index), start="drift", patches=False)
    path = tmp / f"{car.name}.mcap"
    if not reuse:
        record(car, duration_s, path)
    rec = read_recording(path)
    for topic in drop:  # the fit as on a car without that sensor
        rec.messages.pop(topic, None)
    result = identify(rec)
    got = result["vehicle"]
    true = true_car(car)
    car_m = dataclasses.replace(VehicleParams(), **measured(car))
    eq_t = solve_equilibrium(dataclasses.replace(car_m, **{k: true[k] for k in ("tyre_d", "tyre_b", "tyre_c")}))
    eq_i = solve_equilibrium(dataclasses.replace(car_m, **{k: got[k] for k in ("tyre_d", "tyre_b", "tyre_c")}))
    return {"car": car.name, **{f"{k}_true": true[k] for k in true}, **{f"{k}_fit": got[k] for k in got},
            "delta_eq_err_rad": eq_i.delta_ff_rad - eq_t.delta_ff_rad,
            "omega_eq_err": eq_i.omega_ff_rad_s / eq_t.omega_ff_rad_s - 1.0, "esc_gain": car.esc_gain_error,
            "mass": car.mass, "yaw_inertia": car.yaw_inertia, "lf": car.lf,
            "velocity_source": result["fit"]["velocity_source"]}


def markdown(rows: list[dict[str, float]]) -> str:
    head = ("| car | D true | D fit | err % | trim true | trim fit | servo tau true | fit | ESC tau true | fit | "
            "B true / fit | C true / fit | eq. steering err rad | eq. wheel speed err % |")
    out = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        out.append(
            f"| {r['car']} | {r['tyre_d_true']:.4f} | {r['tyre_d_fit']:.4f} | "
            f"{100 * (r['tyre_d_fit'] / r['tyre_d_true'] - 1):+.1f} | {r['steering_trim_rad_true']:+.4f} | "
            f"{r['steering_trim_rad_fit']:+.4f} | {r['servo_tau_s_true']:.3f} | {r['servo_tau_s_fit']:.3f} | "
            f"{r['esc_tau_s_true']:.3f} | {r['esc_tau_s_fit']:.3f} | {r['tyre_b_true']:.2f} / {r['tyre_b_fit']:.2f} | "
            f"{r['tyre_c_true']:.2f} / {r['tyre_c_fit']:.2f} | {r['delta_eq_err_rad']:+.4f} | "
            f"{100 * r['omega_eq_err']:+.1f} |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cars", type=int, default=4)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--only", type=int, nargs="+", metavar="I")
    ap.add_argument("--duration", type=float, default=65.0)
    ap.add_argument("--keep", type=Path, metavar="DIR", help="keep the recordings in DIR (default: a temporary one)")
    ap.add_argument("--reuse", type=Path, metavar="DIR", help="fit the recordings a --keep left in DIR, run nothing")
    ap.add_argument("--drop", nargs="+", default=(), metavar="TOPIC",
                    help="fit without these recorded topics (e.g. /imu/accel: a car without an accelerometer)")
    a = ap.parse_args(argv)
    import logging

    import structlog

    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        out = a.reuse or a.keep or Path(tmp)
        out.mkdir(parents=True, exist_ok=True)
        for i in a.only if a.only is not None else range(a.cars):
            rows.append(one(a.seed, i, a.duration, out, a.reuse is not None, tuple(a.drop)))
            print(rows[-1], file=sys.stderr, flush=True)
    print(markdown(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
