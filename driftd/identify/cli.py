"""``driftd identify REC.mcap [--json] [--out FILE.toml]``: the car's tyres, trim and lags from a recorded drift.

Prints the fitted values (or, with ``--json``, ``{"vehicle": {...}, "fit": {...}}``); ``--out`` writes a
``[vehicle]`` table to paste into the car's config. Exit 0 after a fit, 2 when the file cannot be used (one line
says why). The procedure and the validation: docs/identify.md.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from driftd.identify.data import DriftSeries, IdentifyError, recording_series
from driftd.identify.fit import fit_chassis, fit_esc

VEHICLE_KEYS = ("tyre_d", "tyre_b", "tyre_c", "servo_tau_s", "esc_tau_s", "steering_trim_rad")


def identify(rec: Any) -> dict[str, Any]:
    """``{"vehicle": {...}, "fit": {...}}`` of a :class:`~driftd.recording.reader.Recording` (IdentifyError when
    it holds too little drift)."""
    believed = rec.config().vehicle
    nominal = believed.physics()
    series = recording_series(rec)
    esc = fit_esc(series)
    chassis = fit_chassis(series, nominal)
    # The recorded commands had the configured trim taken out on their way to the servo: the fit sees the rest.
    trim_rad = chassis.values["steering_trim_rad"] + believed.steering_trim_rad
    vehicle = {**chassis.values, "esc_tau_s": esc.tau_s, "steering_trim_rad": trim_rad}
    fit = {"drift_s": round(float(len(series) * (series.t_s[1] - series.t_s[0])), 2),
           "segments": int(series.segment[-1]) + 1, "velocity_source": series.velocity_source,
           "notes": list(series.notes), **_smoother_block(series),
           "windows": chassis.windows, "iterations": chassis.iterations,
           "sigma": {k: float(v) for k, v in chassis.sigma.items()},
           "residual_rms": {"v_fwd_m_s": chassis.rms[0], "v_left_m_s": chassis.rms[1],
                            "yaw_rate_rad_s": chassis.rms[2]},
           "esc_gain": esc.gain, "esc_rms_rad_s": esc.rms_rad_s,
           "nominal": {k: getattr(believed, k) for k in VEHICLE_KEYS}}
    return {"vehicle": {k: float(vehicle[k]) for k in VEHICLE_KEYS}, "fit": fit}


def _smoother_block(series: DriftSeries) -> dict[str, Any]:
    """The velocity smoother's diagnostics (none when the estimator's velocities were used)."""
    sm = series.smoother
    if sm is None:
        return {}
    out: dict[str, Any] = {"zed_refused": sm.zed_refused}
    if series.velocity_source == "zed+accel":
        out.update(accel_scale=sm.accel_scale, accel_bias_m_s2=list(sm.accel_bias_m_s2))
    return out


def vehicle_toml(result: dict[str, Any], source: str) -> str:
    """The ``[vehicle]`` table of ``result``, to paste into the car's config."""
    v = result["vehicle"]
    lines = [f"# driftd identify {source}: paste into the car's config (docs/identify.md)", "[vehicle]"]
    lines += [f"{k} = {v[k]:.6g}" for k in VEHICLE_KEYS]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="driftd identify", description=__doc__.splitlines()[0])
    ap.add_argument("file", type=Path, help="a recording (driftd run --record), with [identify] excite = true")
    ap.add_argument("--json", action="store_true", help="print the result as JSON")
    ap.add_argument("--out", type=Path, metavar="FILE.toml", help="write the [vehicle] table to this file")
    args = ap.parse_args(argv)
    from driftd import logs
    from driftd.recording.reader import RecordingError, read_recording

    logs.configure("warning")
    try:
        result = identify(read_recording(args.file))
    except (RecordingError, IdentifyError) as exc:
        print(f"driftd identify: {exc}", file=sys.stderr)
        return 2
    if args.out:
        args.out.write_text(vehicle_toml(result, str(args.file)), encoding="utf-8")
    if args.json:
        print(json.dumps(result, indent=2, sort_keys=True))
    else:
        for k, v in result["vehicle"].items():
            print(f"{k:20s} {v:.5g}  (+/- {result['fit']['sigma'].get(k, float('nan')):.2g})")
        for note in result["fit"]["notes"]:
            print(f"note: {note}")
    return 0
