"""``driftd report FILE --out DIR``: the paper's figures from a flight recording, and a summary JSON.

Figures (PNG, in DIR):

- ``trajectory.png``: the car's path (truth when recorded, else the fused estimate) with the reference circle,
  its centre and the anchors; the evaluation window drawn solid, the rest of the run faint.
- ``radius_error.png``, ``sideslip_error.png``: box plots as in the paper's Figs. 9-10 (box: quartiles; band:
  median; whiskers: minimum and maximum; triangle: mean). "Truth" is the tracking error of the car itself
  (|distance to centre - r0|, |beta - beta_ref|); "ZED only", "D435i only" and "Fused" are estimation errors
  against truth (|r_est - r_true| of the distances to the centre, |wrap_angle(beta_est - beta_true)|). The ZED-only
  (``use_anchor = false``) and D435i-only (``use_zed = false``) estimates are recomputed by replaying the recorded
  measurements through extra estimator cores fed exactly what the daemon fused (bench/eval_estimation.py's method).
- ``timeseries.png``: sideslip beta, radius (distance to the centre), steering delta and wheel speed omega against
  time, with their references, the drift start and the evaluation window.

Evaluation window: from ``run.settle_s`` after the controller first entered ``drift`` to the end (as the run
summary); when the recording is shorter, from the drift start; without a drift, every tick with a valid estimate.
Without truth (a recording from the car) the box plots are skipped and the summary says so.
Needs matplotlib (the optional extra ``report``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from driftd.recording import schema as rs
from driftd.recording.reader import RecordingError, read_recording
from driftd.recording.replay import Replayer
from hal.units import NS_PER_S, wrap_angle

SHADOWS = {"zed_only": {"use_anchor": False}, "d435i_only": {"use_zed": False}}
LABELS = {"truth": "Truth\n(tracking)", "zed_only": "ZED only", "d435i_only": "D435i only", "fused": "Fused\n(EKF)"}
FIGURES = ("trajectory.png", "radius_error.png", "sideslip_error.png", "timeseries.png")


def _xyb(est: Any) -> tuple[float, float, float]:
    if est is None or not est.valid:
        return math.nan, math.nan, math.nan
    return est.x_m, est.y_m, est.beta_rad


def collect(path: str | Path) -> dict[str, Any]:
    """Per-tick arrays: t_s, mode, truth/fused/shadow x, y, beta, steering, wheel speed; plus the reference."""
    rec = read_recording(path)
    replayer = Replayer(rec, shadows=SHADOWS)
    truth = {m["seq"]: m for m in rec.topic(rs.TRUTH)}
    rows: list[list[float]] = []
    modes: list[str] = []

    def on_tick(step: Any, shadows: dict[str, Any]) -> None:
        # seq of this tick = the recorded tick's; truth is looked up by its time (one truth message per tick).
        tr = truth_by_t.get(step.t_ns)
        t = [tr["x_m"], tr["y_m"], tr["beta_rad"]] if tr is not None else [math.nan] * 3
        row = [(step.t_ns - rec.t0_ns) / NS_PER_S, *[math.nan if v is None else v for v in t]]
        for est in (step.estimate, shadows["zed_only"], shadows["d435i_only"]):
            row += _xyb(est)
        row += [step.command.steering_rad, step.command.wheel_speed_rad_s]
        rows.append(row)
        modes.append(step.mode)

    truth_by_t = {m["tick_ns"]: m for m in truth.values()}
    replayer.run(compare=False, on_tick=on_tick)
    a = np.array(rows, dtype=float) if rows else np.zeros((0, 15))
    cx, cy, r0, beta_ref = replayer.pipeline.reference()
    cfg = replayer.cfg
    cols = {"t_s": 0, "truth": 1, "fused": 4, "zed_only": 7, "d435i_only": 10}
    out: dict[str, Any] = {"t_s": a[:, 0], "mode": np.array(modes), "steering_rad": a[:, 13],
                           "wheel_speed_rad_s": a[:, 14], "has_truth": bool(truth),
                           "reference": {"centre_x_m": cx, "centre_y_m": cy, "radius_m": r0, "beta_ref_rad": beta_ref},
                           "anchors_xy_m": [list(p) for p in cfg.component("estimator").anchors_xy_m],
                           "settle_s": cfg.run.settle_s, "damage": rec.damage, "file": str(path)}
    for name, c in cols.items():
        if name != "t_s":
            out[name] = {"x": a[:, c], "y": a[:, c + 1], "beta": a[:, c + 2]}
    return out


def window(d: dict[str, Any]) -> tuple[np.ndarray, str]:
    t, mode = d["t_s"], d["mode"]
    drift = np.flatnonzero(mode == "drift")
    if drift.size:
        t_drift = t[drift[0]]
        sel = t >= t_drift + d["settle_s"]
        if sel.sum() >= 10:
            return sel, f"from {d['settle_s']:g} s after the drift began (t >= {t_drift + d['settle_s']:.1f} s)"
        return t >= t_drift, f"from the drift start (t >= {t_drift:.1f} s; shorter than settle_s)"
    return np.isfinite(d["fused"]["x"]), "every tick with a valid estimate (no drift in this recording)"


def errors(d: dict[str, Any], sel: np.ndarray) -> dict[str, dict[str, np.ndarray]]:
    ref = d["reference"]
    cx, cy, r0, bref = ref["centre_x_m"], ref["centre_y_m"], ref["radius_m"], ref["beta_ref_rad"]
    tr = d["truth"]
    d_true = np.hypot(tr["x"][sel] - cx, tr["y"][sel] - cy)
    b_true = tr["beta"][sel]
    out = {"truth": {"radius": np.abs(d_true - r0), "sideslip": np.abs([wrap_angle(b - bref) for b in b_true])}}
    for name in ("zed_only", "d435i_only", "fused"):
        e = d[name]
        d_est = np.hypot(e["x"][sel] - cx, e["y"][sel] - cy)
        out[name] = {"radius": np.abs(d_est - d_true),
                     "sideslip": np.abs([wrap_angle(b) for b in (e["beta"][sel] - b_true)])}
    for v in out.values():
        for k in v:
            v[k] = np.asarray(v[k], dtype=float)
            v[k] = v[k][np.isfinite(v[k])]
    return out


def _stats(v: np.ndarray) -> dict[str, Any]:
    if not v.size:
        return {"n": 0, "median": None, "mean": None, "p90": None, "max": None}
    return {"n": int(v.size), "median": float(np.median(v)), "mean": float(np.mean(v)),
            "p90": float(np.percentile(v, 90)), "max": float(np.max(v))}


def _box(plt: Any, errs: dict[str, dict[str, np.ndarray]], what: str, unit: str, title: str, path: Path) -> None:
    names = [n for n in ("truth", "zed_only", "d435i_only", "fused") if errs[n][what].size]
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    ax.boxplot([errs[n][what] for n in names], whis=(0, 100), showmeans=True, widths=0.5,
               meanprops={"marker": "^", "markerfacecolor": "tab:green", "markeredgecolor": "tab:green"},
               medianprops={"color": "tab:orange"})
    ax.set_xticks(range(1, len(names) + 1), [LABELS[n] for n in names])
    ax.set_ylabel(f"{title} ({unit})")
    ax.set_ylim(bottom=0.0)
    ax.grid(True, axis="y", alpha=0.3)
    ax.set_title(f"{title}: tracking (Truth) and estimation errors against truth\n"
                 "box: quartiles, band: median, whiskers: min/max, triangle: mean", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _trajectory(plt: Any, d: dict[str, Any], sel: np.ndarray, path: Path) -> None:
    ref = d["reference"]
    src = d["truth"] if d["has_truth"] else d["fused"]
    fig, ax = plt.subplots(figsize=(6.0, 6.8))
    a = np.linspace(0, 2 * np.pi, 361)
    ax.plot(ref["centre_x_m"] + ref["radius_m"] * np.cos(a), ref["centre_y_m"] + ref["radius_m"] * np.sin(a), "--",
            color="tab:red", lw=1.2, zorder=5, label=f"reference circle r0 = {ref['radius_m']:g} m")
    ax.plot(src["x"], src["y"], color="0.75", lw=0.7, label="whole run")
    ax.plot(src["x"][sel], src["y"][sel], color="k", lw=0.8,
            label="truth (evaluation window)" if d["has_truth"] else "fused estimate (evaluation window)")
    if d["has_truth"]:
        ax.plot(d["fused"]["x"][sel], d["fused"]["y"][sel], color="tab:blue", lw=0.6, alpha=0.7,
                label="fused estimate (window)")
    ax.plot([ref["centre_x_m"]], [ref["centre_y_m"]], "+", color="tab:red", ms=10, label="desired centre")
    anchors = np.array(d["anchors_xy_m"], dtype=float).reshape(-1, 2)
    ax.plot(anchors[:, 0], anchors[:, 1], "o", color="tab:blue", mfc="none", ms=9, label="anchor")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.09), ncol=2, frameon=False)
    ax.set_title("Trajectory, ground frame (anticlockwise drift)" if ref["beta_ref_rad"] < 0 else
                 "Trajectory, ground frame", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _timeseries(plt: Any, d: dict[str, Any], sel: np.ndarray, path: Path) -> None:
    ref = d["reference"]
    t = d["t_s"]
    fig, axes = plt.subplots(4, 1, figsize=(8.0, 8.0), sharex=True)
    dist = {k: np.hypot(d[k]["x"] - ref["centre_x_m"], d[k]["y"] - ref["centre_y_m"]) for k in ("truth", "fused")}
    ax = axes[0]
    ax.plot(t, d["fused"]["beta"], color="tab:blue", lw=0.6, alpha=0.8, label="fused estimate")
    if d["has_truth"]:  # on top: the estimate's tick-to-tick noise would hide it
        ax.plot(t, d["truth"]["beta"], color="k", lw=1.0, label="truth")
    ax.axhline(ref["beta_ref_rad"], color="tab:red", ls="--", lw=1, label="beta_ref")
    ax.set_ylabel("sideslip beta (rad)")
    ax = axes[1]
    ax.plot(t, dist["fused"], color="tab:blue", lw=0.6, alpha=0.8, label="fused estimate")
    if d["has_truth"]:
        ax.plot(t, dist["truth"], color="k", lw=1.0, label="truth")
    ax.axhline(ref["radius_m"], color="tab:red", ls="--", lw=1, label="r0")
    ax.set_ylabel("radius r (m)\n(distance to centre)")
    axes[2].plot(t, d["steering_rad"], color="tab:purple", lw=0.8, label="command")
    axes[2].set_ylabel("steering delta (rad)\n(+ left)")
    axes[3].plot(t, d["wheel_speed_rad_s"], color="tab:brown", lw=0.8, label="command")
    axes[3].set_ylabel("wheel speed\nomega (rad/s)")
    axes[3].set_xlabel("time since start (s)")
    drift = np.flatnonzero(d["mode"] == "drift")
    w = np.flatnonzero(sel)
    for ax in axes:
        if drift.size:
            ax.axvline(t[drift[0]], color="tab:green", lw=0.8, ls=":")
        if w.size:
            ax.axvspan(t[w[0]], t[w[-1]], color="tab:green", alpha=0.06)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="lower right", ncol=3, framealpha=0.9)
    axes[0].set_title("Time series (dotted: drift mode entered; shaded: evaluation window)", fontsize=10)
    finite = [np.nanmin(dist["fused"][sel]) if w.size else np.nan, np.nanmax(dist["fused"][sel]) if w.size else np.nan]
    if all(math.isfinite(v) for v in finite):  # the approach from the start spans metres: show the drift's band
        lo, hi = min(finite[0], ref["radius_m"]), max(finite[1], ref["radius_m"])
        pad = max(0.05, 0.2 * (hi - lo))
        axes[1].set_ylim(lo - pad, hi + pad)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def report(path: str | Path, out_dir: str | Path) -> dict[str, Any]:
    """Write the figures and ``summary.json`` into ``out_dir``; returns the summary."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    d = collect(path)
    sel, how = window(d)
    summary: dict[str, Any] = {"file": str(path), "damage": d["damage"], "ticks": int(d["t_s"].size),
                               "window": how, "window_ticks": int(sel.sum()), "reference": d["reference"],
                               "figures": []}
    _trajectory(plt, d, sel, out / "trajectory.png")
    summary["figures"].append("trajectory.png")
    if d["has_truth"]:
        errs = errors(d, sel)
        summary["radius_error_m"] = {n: _stats(v["radius"]) for n, v in errs.items()}
        summary["sideslip_error_rad"] = {n: _stats(v["sideslip"]) for n, v in errs.items()}
        _box(plt, errs, "radius", "m", "|radius error|", out / "radius_error.png")
        _box(plt, errs, "sideslip", "rad", "|sideslip error|", out / "sideslip_error.png")
        summary["figures"] += ["radius_error.png", "sideslip_error.png"]
    else:
        summary["note"] = "no truth in this recording: error box plots skipped"
    _timeseries(plt, d, sel, out / "timeseries.png")
    summary["figures"].append("timeseries.png")
    (out / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    return summary


def main(argv: list[str] | None = None) -> int:
    from driftd.cli import plain

    ap = argparse.ArgumentParser(prog="driftd report", description=plain(__doc__.splitlines()[0]))
    ap.add_argument("file", type=Path, help="the flight recording (driftd run --record)")
    ap.add_argument("--out", type=Path, required=True, metavar="DIR", help="directory for the PNGs and summary.json")
    args = ap.parse_args(argv)
    from driftd import logs

    logs.configure("warning")
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        print("driftd report: needs matplotlib (pip install 'driftd[report]')", file=sys.stderr)
        return 2
    try:
        s = report(args.file, args.out)
    except (RecordingError, rs.FieldError) as exc:
        print(f"driftd report: {exc}", file=sys.stderr)
        return 2
    print(f"{args.out}: {', '.join(s['figures'])}, summary.json ({s['window_ticks']} ticks: {s['window']})")
    if s["damage"]:
        print(f"note: {s['damage']}", file=sys.stderr)
    return 0


__all__ = ["FIGURES", "collect", "errors", "main", "report", "window"]
