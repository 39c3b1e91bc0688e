"""``driftd report FILE --out DIR [--format png,pdf,svg]``: the paper's figures from a flight recording, and a summary.

Every error is taken against **the reference of that moment**: the planner's active reference at each tick (the one
the loops tracked; after a ``set_reference`` it moves to the new circle at the planner's rates), never the final one
applied to the whole run. Figures (each in every ``--format``, in DIR; each says the recording's seed, the
evaluation window and N in its footer):

- ``trajectory``: left, the path in the ground frame (truth when recorded, else the fused estimate) with every
  commanded reference circle, the active centre's path, the anchors, the evaluation window solid; right, one panel
  per commanded reference (the window cut at each change): the path about the reference circle of each moment with
  the radial error magnified (x k, rings every few mm), so a 1 mm error of a steady drift is visible.
- ``radius_error``, ``sideslip_error``: box plots as in the paper's radius and sideslip figures (box: quartiles;
  band: median; whiskers: minimum and maximum; triangle: mean), in mm and mrad, one panel per source on its own
  scale (the ZED-only error is ten times the others'). "Truth" is the tracking error of the car itself
  (|distance to the centre - r0|, |beta - beta_ref|); "ZED only", "D435i only" and "Fused" are estimation errors
  against truth (|r_est - r_true| of the distances to the centre, |wrap_angle(beta_est - beta_true)|). The
  ZED-only (``use_anchor = false``) and D435i-only (``use_zed = false``) estimates are recomputed by replaying the
  recorded measurements through extra estimator cores fed exactly what the daemon fused (bench/eval_estimation.py's
  method).
- ``errors``: the tracking errors against time, r - r0 (mm; r: the distance to the reference centre) and
  beta - beta_ref (mrad), truth and fused estimate.
- ``timeseries``: the reference (centre and r0, active and commanded), sideslip beta, distance to the centre, speed,
  yaw rate, steering delta and wheel speed omega against time.

Every time plot marks each mode change (green, dotted) and each change of the commanded reference (red, dash-dot),
and shades the evaluation window: from ``run.settle_s`` after the controller first entered ``drift`` to the end (as
the run summary); when the recording is shorter, from the drift start; without a drift, every tick with a valid
estimate. Without truth (a recording from the car) the box plots are skipped and the summary says so.
Needs matplotlib (the optional extra ``report``).
"""

from __future__ import annotations

import argparse
import itertools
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
SOURCES = ("truth", "zed_only", "d435i_only", "fused")
LABELS = {"truth": "Truth\n(tracking)", "zed_only": "ZED only", "d435i_only": "D435i only", "fused": "Fused\n(EKF)"}
FIGURES = ("trajectory", "radius_error", "sideslip_error", "errors", "timeseries")
FORMATS = ("png", "pdf", "svg")
_STATE = ("x", "y", "beta", "speed", "yaw_rate")  # per tick, truth and fused; the shadows have x, y, beta
_REF = ("x", "y", "r", "beta")  # a reference per tick: centre, r0, beta_ref (the car's sense: clockwise flips it)
_MERGE_S = 1.0  # marks of one kind closer than this share a label (arm and start come 10 ms apart)
_MAX_ZOOMS = 3  # magnified trajectory panels: one per steady stretch of the window, the last few


def _wrap(angle_rad: np.ndarray) -> np.ndarray:
    """hal.units.wrap_angle elementwise; NaN stays NaN (ticks without an estimate)."""
    out = np.full(angle_rad.shape, math.nan)
    ok = np.isfinite(angle_rad)
    out[ok] = [wrap_angle(a) for a in angle_rad[ok]]
    return out


# ------------------------------------------------------------------------------------------------ data

def _num(v: Any) -> float:
    return math.nan if v is None else float(v)


def _truth_row(m: dict[str, Any] | None) -> list[float]:
    if m is None:
        return [math.nan] * len(_STATE)
    vx, vy = _num(m["vx_m_s"]), _num(m["vy_m_s"])
    return [_num(m["x_m"]), _num(m["y_m"]), _num(m["beta_rad"]), math.hypot(vx, vy), _num(m["yaw_rate_rad_s"])]


def _estimate_row(est: Any, n: int = len(_STATE)) -> list[float]:
    if est is None or not est.valid:
        return [math.nan] * n
    return [est.x_m, est.y_m, est.beta_rad, est.speed_m_s, est.yaw_rate_rad_s][:n]


def _ref_row(ref: Any) -> list[float]:
    return [ref.centre_x_m, ref.centre_y_m, ref.radius_m, ref.beta_ref_rad * ref.sign]


def collect(path: str | Path) -> dict[str, Any]:
    """Per-tick arrays from replaying ``path``: ``t_s``, ``mode``, truth/fused (x, y, beta, speed, yaw_rate) and
    shadow (x, y, beta) states, steering and wheel speed commands, and the planner's ``ref`` (active: what the loops
    tracked) and ``target`` (commanded) references after each tick; plus ``reference`` (the final target)."""
    rec = read_recording(path)
    replayer = Replayer(rec, shadows=SHADOWS)
    planner = replayer.pipeline.controller.planner
    truth_by_tick = {m["tick_ns"]: m for m in rec.topic(rs.TRUTH)}
    rows: list[list[float]] = []
    modes: list[str] = []

    def on_tick(step: Any, shadows: dict[str, Any]) -> None:
        row = [(step.t_ns - rec.t0_ns) / NS_PER_S, *_truth_row(truth_by_tick.get(step.t_ns)),
               *_estimate_row(step.estimate)]
        for name in SHADOWS:
            row += _estimate_row(shadows[name], 3)
        row += [step.command.steering_rad, step.command.wheel_speed_rad_s, *_ref_row(planner.active),
                *_ref_row(planner.target)]
        rows.append(row)
        modes.append(step.mode)

    replayer.run(compare=False, on_tick=on_tick)
    width = 1 + 2 * len(_STATE) + 3 * len(SHADOWS) + 2 + 2 * len(_REF)
    a = np.array(rows, dtype=float) if rows else np.zeros((0, width))
    columns = iter(a.T)
    out: dict[str, Any] = {"t_s": next(columns)}
    for name in ("truth", "fused", *SHADOWS):
        out[name] = {k: next(columns) for k in (_STATE if name in ("truth", "fused") else _STATE[:3])}
    out["steering_rad"], out["wheel_speed_rad_s"] = next(columns), next(columns)
    out["ref"] = {k: next(columns) for k in _REF}
    out["target"] = {k: next(columns) for k in _REF}
    cx, cy, r0, beta_ref = replayer.pipeline.reference()
    out.update(mode=np.array(modes), has_truth=bool(truth_by_tick), seed=rec.seed, file=str(path), damage=rec.damage,
               reference={"centre_x_m": cx, "centre_y_m": cy, "radius_m": r0, "beta_ref_rad": beta_ref},
               anchors_xy_m=[list(p) for p in replayer.cfg.component("estimator").anchors_xy_m],
               settle_s=replayer.cfg.run.settle_s)
    return out


def window(d: dict[str, Any]) -> tuple[np.ndarray, str]:
    """The evaluation window (a mask over the ticks) and how it was chosen, in words."""
    t, mode = d["t_s"], d["mode"]
    drift = np.flatnonzero(mode == "drift")
    if drift.size:
        t_drift = t[drift[0]]
        sel = t >= t_drift + d["settle_s"]
        if sel.sum() >= 10:
            return sel, f"from {d['settle_s']:g} s after the drift began (t >= {t_drift + d['settle_s']:.1f} s)"
        return t >= t_drift, f"from the drift start (t >= {t_drift:.1f} s; shorter than settle_s)"
    return np.isfinite(d["fused"]["x"]), "every tick with a valid estimate (no drift in this recording)"


def tracking(d: dict[str, Any], name: str) -> tuple[np.ndarray, np.ndarray]:
    """Source ``name``'s signed errors at every tick against the reference of that tick: radial (distance to its
    centre - its r0, m) and sideslip (wrap(beta - beta_ref), rad)."""
    ref, s = d["ref"], d[name]
    return np.hypot(s["x"] - ref["x"], s["y"] - ref["y"]) - ref["r"], _wrap(s["beta"] - ref["beta"])


def errors(d: dict[str, Any], sel: np.ndarray) -> dict[str, dict[str, np.ndarray]]:
    """|error| per source in the window (finite values only): ``radius`` m and ``sideslip`` rad. Truth's is its
    tracking error; the estimates' are against truth (distances to the centre of each tick, sideslip)."""
    ref, tr = d["ref"], d["truth"]
    d_true = np.hypot(tr["x"] - ref["x"], tr["y"] - ref["y"])
    radial, sideslip = tracking(d, "truth")
    out = {"truth": {"radius": np.abs(radial[sel]), "sideslip": np.abs(sideslip[sel])}}
    for name in ("zed_only", "d435i_only", "fused"):
        e = d[name]
        d_est = np.hypot(e["x"] - ref["x"], e["y"] - ref["y"])
        out[name] = {"radius": np.abs(d_est - d_true)[sel], "sideslip": np.abs(_wrap(e["beta"] - tr["beta"]))[sel]}
    return {n: {k: v[np.isfinite(v)] for k, v in errs.items()} for n, errs in out.items()}


def marks(d: dict[str, Any]) -> list[dict[str, Any]]:
    """Each mode change (``kind`` "mode", labelled with the new mode) and each change of the commanded reference
    (``kind`` "reference", labelled with what changed), at the first tick that shows it."""
    t, mode, target = d["t_s"], d["mode"], d["target"]
    out = [{"t_s": float(t[i]), "kind": "mode", "label": str(mode[i])}
           for i in range(1, t.size) if mode[i] != mode[i - 1]]
    for i in range(1, t.size):
        before, after = ([float(target[k][j]) for k in _REF] for j in (i - 1, i))
        if before != after:
            out.append({"t_s": float(t[i]), "kind": "reference", "label": _reference_change(before, after)})
    return sorted(out, key=lambda m: m["t_s"])


def _reference_change(before: list[float], after: list[float]) -> str:
    parts = []
    if before[:2] != after[:2]:
        parts.append(f"centre ({before[0]:g}, {before[1]:g}) -> ({after[0]:g}, {after[1]:g}) m")
    if before[2] != after[2]:
        parts.append(f"r0 {before[2]:g} -> {after[2]:g} m")
    if before[3] != after[3]:
        parts.append(f"beta_ref {before[3]:g} -> {after[3]:g} rad")
    return "set_reference: " + ", ".join(parts)


def _stats(v: np.ndarray) -> dict[str, Any]:
    if not v.size:
        return {"n": 0, "median": None, "mean": None, "p90": None, "max": None}
    return {"n": int(v.size), "median": float(np.median(v)), "mean": float(np.mean(v)),
            "p90": float(np.percentile(v, 90)), "max": float(np.max(v))}


# ------------------------------------------------------------------------------------------------ figures

def caption(d: dict[str, Any], sel: np.ndarray, n: str | None = None) -> str:
    """The footer every figure carries: file, seed, evaluation window and N."""
    t = d["t_s"][sel]
    span = f"t = {t[0]:.1f}-{t[-1]:.1f} s" if t.size else "empty"
    return (f"{Path(d['file']).name}   seed {d['seed']}   window {span}   "
            f"N = {n if n is not None else f'{int(sel.sum())} ticks'}")


def _finish(plt: Any, fig: Any, text: str, out: Path, stem: str, formats: tuple[str, ...]) -> list[str]:
    """Footer, layout, one file per format; returns the file names."""
    fig.text(0.01, 0.004, text, fontsize=7, color="0.3", va="bottom")
    fig.tight_layout(rect=(0, 0.025, 1, 1))
    names = [f"{stem}.{fmt}" for fmt in formats]
    for name in names:
        fig.savefig(out / name, dpi=120)
    plt.close(fig)
    return names


def _merged(marks_: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Marks of one kind within ``_MERGE_S`` of the previous one joined into one label ("armed > drift")."""
    out: list[dict[str, Any]] = []
    for m in marks_:
        last = next((o for o in reversed(out) if o["kind"] == m["kind"]), None)
        if last is not None and m["t_s"] - last["t_s_end"] < _MERGE_S:
            last.update(label=f"{last['label']} > {m['label']}", t_s_end=m["t_s"])
        else:
            out.append({**m, "t_s_end": m["t_s"]})
    return out


def _mark(axes: Any, d: dict[str, Any], sel: np.ndarray, labelled: Any) -> None:
    """Mode changes (green dotted), reference changes (red dash-dot), the shaded window; labels on ``labelled``."""
    t = d["t_s"]
    w = np.flatnonzero(sel)
    for ax in axes:
        if w.size:
            ax.axvspan(t[w[0]], t[w[-1]], color="tab:green", alpha=0.06)
        for m in d["marks"]:
            style = ("tab:green", ":") if m["kind"] == "mode" else ("tab:red", "-.")
            ax.axvline(m["t_s"], color=style[0], ls=style[1], lw=0.9)
    for m in _merged(d["marks"]):
        text = labelled.annotate(m["label"], (m["t_s_end"], 0.97), xycoords=("data", "axes fraction"),
                                 xytext=(3, 0), textcoords="offset points", va="top", fontsize=6.5,
                                 color="tab:green" if m["kind"] == "mode" else "tab:red",
                                 bbox={"boxstyle": "square,pad=0.1", "fc": "white", "ec": "none", "alpha": 0.75})
        text.set_in_layout(False)  # a long label must not squeeze the panels


def _box(plt: Any, d: dict[str, Any], errs: dict[str, dict[str, np.ndarray]], what: str, unit: str, scale: float,
         title: str, sel: np.ndarray) -> Any:
    """One panel per source, each on its own scale from 0 (a dominant source would flatten the others)."""
    names = [n for n in SOURCES if errs[n][what].size]
    fig, axes = plt.subplots(1, max(len(names), 1), figsize=(2.3 * max(len(names), 1) + 0.6, 4.4), squeeze=False)
    for ax, name in zip(axes[0], names, strict=False):
        v = errs[name][what] * scale
        ax.boxplot([v], whis=(0, 100), showmeans=True, widths=0.5,
                   meanprops={"marker": "^", "markerfacecolor": "tab:green", "markeredgecolor": "tab:green"},
                   medianprops={"color": "tab:orange"})
        ax.set_xticks([1], [LABELS[name]])
        ax.set_ylim(bottom=0.0)
        ax.grid(True, axis="y", alpha=0.3)
        ax.set_title(f"median {np.median(v):.3g} {unit}\nmean {np.mean(v):.3g} {unit}, N = {v.size}", fontsize=8)
    axes[0][0].set_ylabel(f"{title} ({unit})")
    fig.suptitle(f"{title}: tracking (Truth) and estimation errors against truth, each panel on its own scale\n"
                 "box: quartiles, band: median, whiskers: min/max, triangle: mean", fontsize=9)
    n = ", ".join(f"{n} {errs[n][what].size}" for n in names)
    return fig, caption(d, sel, n or "0")


def zoom(err_m: np.ndarray, r0_m: float) -> tuple[float, float]:
    """(k, ring step mm) for a magnified panel: k the largest 1/2/5 x 10^n that draws the radial error's 95th
    percentile within 30 % of r0, rings every 1/2/5 x 10^n mm at least half of it. The rare larger errors (the
    window's first seconds, the estimate's outliers) reach the outer rings or run off the panel rather than shrink
    the drift's millimetres."""
    e = np.abs(err_m[np.isfinite(err_m)])
    big_m = float(np.percentile(e, 95.0)) if e.size else 0.0
    if not big_m > 0.0:
        return 1.0, 1.0
    k = 0.3 * r0_m / big_m
    p = 10.0 ** math.floor(math.log10(k))
    return max(1.0, max(m * p for m in (1.0, 2.0, 5.0) if m * p <= k)), _nice_step(big_m * 1e3 / 2.0)


def _nice_step(span: float) -> float:
    p = 10.0 ** math.floor(math.log10(span))
    return next(m * p for m in (1.0, 2.0, 5.0, 10.0) if m * p >= span)


def stretches(d: dict[str, Any], sel: np.ndarray) -> list[np.ndarray]:
    """The window cut at each change of the commanded reference (masks over the ticks, in time order): each is
    drawn in its own magnified panel, so the swing after a move does not set the scale of the steady drift."""
    t = d["t_s"]
    cuts = [m["t_s"] for m in d["marks"] if m["kind"] == "reference"]
    edges = [-math.inf, *cuts, math.inf]
    parts = [sel & (t >= lo) & (t < hi) for lo, hi in itertools.pairwise(edges)]
    return [p for p in parts if p.sum() >= 10][-_MAX_ZOOMS:]


def _ground(ax: Any, d: dict[str, Any], sel: np.ndarray) -> None:
    """The path in the ground frame with every commanded circle, the active centre's path and the anchors."""
    src = d["truth"] if d["has_truth"] else d["fused"]
    t, target = d["t_s"], d["target"]
    a = np.linspace(0, 2 * np.pi, 361)
    circles: dict[tuple[float, ...], list[float]] = {}
    for i in range(t.size):
        circles.setdefault(tuple(float(target[k][i]) for k in _REF[:3]), [t[i], t[i]])[1] = t[i]
    for (cx, cy, r), (t0, t1) in circles.items():
        ax.plot(cx + r * np.cos(a), cy + r * np.sin(a), "--", color="tab:red", lw=1.0, zorder=5,
                label=f"commanded circle ({cx:g}, {cy:g}) m, r0 {r:g} m: t = {t0:.0f}-{t1:.0f} s")
    ax.plot(src["x"], src["y"], color="0.8", lw=0.6, label="whole run")
    ax.plot(src["x"][sel], src["y"][sel], color="k", lw=0.6,
            label="truth (evaluation window)" if d["has_truth"] else "fused estimate (evaluation window)")
    ax.plot(d["ref"]["x"], d["ref"]["y"], "-", color="tab:red", lw=2.0, marker="+", ms=12, markevery=[0, -1],
            label="active centre (+: first and last)")
    anchors = np.array(d["anchors_xy_m"], dtype=float).reshape(-1, 2)
    ax.plot(anchors[:, 0], anchors[:, 1], "o", color="tab:blue", mfc="none", ms=9, label="anchor")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set(xlabel="x east (m)", ylabel="y north (m)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=1, frameon=False)
    sense = ", anticlockwise drift" if d["reference"]["beta_ref_rad"] < 0 else ""
    ax.set_title(f"Trajectory, ground frame{sense}", fontsize=10)


def _rings(ax: Any, r0: float, k: float, step_mm: float) -> None:
    """The reference circle (error 0) and dotted rings every ``step_mm`` of radial error, labelled at the top."""
    a = np.linspace(0, 2 * np.pi, 361)
    for j in range(-2, 3):
        r = r0 + k * j * step_mm * 1e-3
        if r <= 0:
            continue
        ax.plot(r * np.cos(a), r * np.sin(a), color="tab:red" if j == 0 else "0.55", lw=1.0 if j == 0 else 0.6,
                ls="--" if j == 0 else ":", zorder=5)
        ax.annotate(f"{j * step_mm:+g} mm" if j else "0 (r0)", (0.0, r), fontsize=7, ha="center", va="center",
                    color="tab:red" if j == 0 else "0.3", zorder=6,
                    bbox={"boxstyle": "square,pad=0.05", "fc": "white", "ec": "none", "alpha": 0.8})


def _magnified(ax: Any, d: dict[str, Any], part: np.ndarray) -> None:
    """Ticks ``part`` around the reference circle of each tick: angle about its centre, radius r0 + k (r - r0)."""
    ref, t = d["ref"], d["t_s"]
    names = [n for n in ("fused", "truth") if d["has_truth"] or n == "fused"]  # truth drawn on top
    radial = {n: tracking(d, n)[0][part] for n in names}
    both = np.concatenate(list(radial.values()))
    r0 = float(np.nanmedian(ref["r"][part]))
    k, step_mm = zoom(both, r0)
    _rings(ax, r0, k, step_mm)
    styles = {"truth": ("k", 0.7, "truth"), "fused": ("tab:blue", 0.5, "fused estimate")}
    for n in names:
        s = d[n]
        ang = np.arctan2(s["y"][part] - ref["y"][part], s["x"][part] - ref["x"][part])
        rad = r0 + k * radial[n]
        colour, lw, label = styles[n]
        ax.plot(rad * np.cos(ang), rad * np.sin(ang), color=colour, lw=lw, alpha=0.8, label=label)
    lim = r0 + 2.4 * k * step_mm * 1e-3  # the outer ring and a margin: a larger excursion runs off the panel
    ax.set(xlim=(-lim, lim), ylim=(-lim, lim), xlabel="about the reference centre of each moment")
    ax.set_aspect("equal", adjustable="box")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.06), ncol=2, frameon=False)
    tt = t[part]
    ax.set_title(f"t = {tt[0]:.1f}-{tt[-1]:.1f} s: radial error x {k:g}\n(1 mm drawn as {k:g} mm; rings every "
                 f"{step_mm:g} mm)", fontsize=9)


def _trajectory(plt: Any, d: dict[str, Any], sel: np.ndarray) -> Any:
    parts = stretches(d, sel)
    fig, axes = plt.subplots(1, 1 + len(parts), figsize=(6.0 + 5.0 * len(parts), 7.0), squeeze=False,
                             gridspec_kw={"width_ratios": [1.2] + [1.0] * len(parts)})
    _ground(axes[0][0], d, sel)
    for ax, part in zip(axes[0][1:], parts, strict=True):
        _magnified(ax, d, part)
    return fig, caption(d, sel)


def _window_limits(values: list[np.ndarray], sel: np.ndarray, pad: float = 0.15) -> tuple[float, float] | None:
    """y limits around the window's values (the approach from rest would span metres)."""
    v = np.concatenate([x[sel] for x in values]) if values else np.zeros(0)
    v = v[np.isfinite(v)]
    if not v.size:
        return None
    lo, hi = float(v.min()), float(v.max())
    margin = max(pad * (hi - lo), 1e-9)
    return lo - margin, hi + margin


def _errors(plt: Any, d: dict[str, Any], sel: np.ndarray) -> Any:
    t = d["t_s"]
    names = [n for n in ("fused", "truth") if d["has_truth"] or n == "fused"]
    err = {n: tracking(d, n) for n in names}
    fig, axes = plt.subplots(2, 1, figsize=(9.0, 6.4), sharex=True)
    styles = {"truth": ("k", 0.9, "truth (tracking)"), "fused": ("tab:blue", 0.6, "fused estimate")}
    for ax, (i, unit, scale, label) in zip(axes, ((0, "mm", 1e3, "radial error r - r0"),
                                                  (1, "mrad", 1e3, "sideslip error beta - beta_ref")), strict=True):
        for n in names:
            v = err[n][i] * scale
            med = np.nanmedian(np.abs(v[sel])) if sel.any() else math.nan
            colour, lw, what = styles[n]
            ax.plot(t, v, color=colour, lw=lw, alpha=0.85, label=f"{what}: median |e| in window {med:.3g} {unit}")
        ax.axhline(0.0, color="tab:red", ls="--", lw=0.8)
        ax.set_ylabel(f"{label}\n({unit})")
        limits = _window_limits([err[n][i] * scale for n in names], sel)
        if limits is not None:
            ax.set_ylim(*limits)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="lower right", framealpha=0.9)
    axes[-1].set_xlabel("time since start (s)")
    axes[0].set_title("Tracking errors against the reference of each moment (r: distance to its centre; "
                      "shaded: evaluation window)", fontsize=9)
    _mark(axes, d, sel, axes[0])
    return fig, caption(d, sel)


def _timeseries(plt: Any, d: dict[str, Any], sel: np.ndarray) -> Any:
    t, ref, target = d["t_s"], d["ref"], d["target"]
    fig, axes = plt.subplots(7, 1, figsize=(9.0, 13.0), sharex=True)
    ax = axes[0]
    for k, colour, what in (("x", "tab:red", "centre x"), ("y", "tab:orange", "centre y"), ("r", "tab:purple", "r0")):
        ax.plot(t, ref[k], color=colour, lw=1.2, label=f"{what} (active)")
        ax.plot(t, target[k], color=colour, lw=0.8, ls="--", label=f"{what} (commanded)")
    ax.set_ylabel("reference (m)")
    ax.margins(y=0.4)  # headroom for the mark labels
    dist = {n: np.hypot(d[n]["x"] - ref["x"], d[n]["y"] - ref["y"]) for n in ("truth", "fused")}
    panels = (("beta", "sideslip beta (rad)", ref["beta"]), (None, "distance to the\nreference centre (m)", ref["r"]),
              ("speed", "speed (m/s)", None), ("yaw_rate", "yaw rate (rad/s)", None))
    for ax, (key, label, reference) in zip(axes[1:5], panels, strict=True):
        for n, colour, lw in (("fused", "tab:blue", 0.6), ("truth", "k", 0.9)):
            if n == "truth" and not d["has_truth"]:
                continue
            ax.plot(t, dist[n] if key is None else d[n][key], color=colour, lw=lw, alpha=0.85,
                    label="fused estimate" if n == "fused" else "truth")
        if reference is not None:
            ax.plot(t, reference, color="tab:red", ls="--", lw=1.0, label="reference (active)")
        ax.set_ylabel(label)
    limits = _window_limits([dist["fused"], ref["r"]], sel)
    if limits is not None:
        axes[2].set_ylim(*limits)
    axes[5].plot(t, d["steering_rad"], color="tab:purple", lw=0.8, label="command")
    axes[5].set_ylabel("steering delta (rad)\n(+ left)")
    axes[6].plot(t, d["wheel_speed_rad_s"], color="tab:brown", lw=0.8, label="command")
    axes[6].set_ylabel("wheel speed\nomega (rad/s)")
    axes[6].set_xlabel("time since start (s)")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=6.5, loc="lower right", ncol=3, framealpha=0.9)
    axes[0].set_title("Time series (green dotted: mode changes; red dash-dot: reference changes; shaded: "
                      "evaluation window)", fontsize=9)
    _mark(axes, d, sel, axes[0])
    return fig, caption(d, sel)


# ------------------------------------------------------------------------------------------------ entry points

def report(path: str | Path, out_dir: str | Path, formats: tuple[str, ...] = ("png",)) -> dict[str, Any]:
    """Write the figures (one file per figure and format) and ``summary.json`` into ``out_dir``; returns the
    summary."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    d = collect(path)
    d["marks"] = marks(d)
    sel, how = window(d)
    summary: dict[str, Any] = {"file": str(path), "seed": d["seed"], "damage": d["damage"],
                               "ticks": int(d["t_s"].size), "window": how, "window_ticks": int(sel.sum()),
                               "reference": d["reference"], "marks": d["marks"], "figures": []}
    figures = {"trajectory": lambda: _trajectory(plt, d, sel)}
    if d["has_truth"]:
        errs = errors(d, sel)
        summary["radius_error_m"] = {n: _stats(v["radius"]) for n, v in errs.items()}
        summary["sideslip_error_rad"] = {n: _stats(v["sideslip"]) for n, v in errs.items()}
        figures["radius_error"] = lambda: _box(plt, d, errs, "radius", "mm", 1e3, "|radius error|", sel)
        figures["sideslip_error"] = lambda: _box(plt, d, errs, "sideslip", "mrad", 1e3, "|sideslip error|", sel)
    else:
        summary["note"] = "no truth in this recording: error box plots skipped"
    figures["errors"] = lambda: _errors(plt, d, sel)
    figures["timeseries"] = lambda: _timeseries(plt, d, sel)
    with plt.rc_context({"svg.fonttype": "none"}):  # SVG text stays text: editable, searchable
        for stem, draw in figures.items():
            fig, text = draw()
            summary["figures"] += _finish(plt, fig, text, out, stem, formats)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    return summary


def formats_arg(text: str) -> tuple[str, ...]:
    """``--format``: a comma-separated list of png, pdf, svg."""
    chosen = tuple(dict.fromkeys(f.strip().lower() for f in text.split(",") if f.strip()))
    bad = [f for f in chosen if f not in FORMATS]
    if bad or not chosen:
        raise argparse.ArgumentTypeError(f"{text!r}: give one or more of {', '.join(FORMATS)}, comma-separated "
                                         "(e.g. --format png,pdf)")
    return chosen


def main(argv: list[str] | None = None) -> int:
    from driftd.cli import plain

    ap = argparse.ArgumentParser(prog="driftd report", description=plain(__doc__.splitlines()[0]))
    ap.add_argument("file", type=Path, help="a flight recording (driftd run --record FILE.mcap)")
    ap.add_argument("--out", type=Path, required=True, metavar="DIR", help="directory for the figures and "
                    "summary.json")
    ap.add_argument("--format", type=formats_arg, default=("png",), metavar="LIST",
                    help=f"figure formats, comma-separated: {', '.join(FORMATS)} (default: png)")
    args = ap.parse_args(argv)
    from driftd import logs

    logs.configure("warning")
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        print("driftd report: needs matplotlib (pip install 'driftd[report]')", file=sys.stderr)
        return 2
    try:
        s = report(args.file, args.out, args.format)
    except (RecordingError, rs.FieldError) as exc:
        print(f"driftd report: {exc}", file=sys.stderr)
        return 2
    print(f"{args.out}: {', '.join(s['figures'])}, summary.json ({s['window_ticks']} ticks: {s['window']})")
    if s["damage"]:
        print(f"note: {s['damage']}", file=sys.stderr)
    return 0


__all__ = ["FIGURES", "FORMATS", "caption", "collect", "errors", "main", "marks", "report", "stretches", "tracking",
           "window", "zoom"]
