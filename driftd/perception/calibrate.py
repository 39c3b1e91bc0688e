"""``driftd calibrate FILE | --frames DIR``: fit the anchor detector's paper-model constants from recorded detections.

Input: JSON lines, one record per detection of the barrel at a known position (motion capture, a tape measure, or
the simulator's truth)::

    {"box_u_px": 331.5, "box_w_px": 187.0, "range_m": 1.0, "bearing_rad": 0.012,
     "box_v_px": 268.0, "depth_u_px": 214.2, "depth_v_px": 250.9}

``box_*``: the detector's colour box (centre column, width; ``box_v_px`` its centre row). ``range_m``/``bearing_rad``:
the true horizontal range from the colour camera to the barrel's axis and the bearing, positive right. Optional
``depth_u_px``/``depth_v_px``: where the same point (the box centre) is in the depth image (e.g. the centroid of the
barrel's depth blob, :func:`depth_blob_centre`); records with them fit the colour->depth correspondence.

Fit (linear least squares, the paper's forms): ``range = k1' / w + k1_offset``, ``bearing = k2 (u - c_x)``,
``u_d = a_u u + b_u``, ``v_d = a_v v + b_v``. Output: a ``[detector]`` TOML snippet (with ``range_model =
"paper"``) and the residuals as comments.

``--frames DIR`` makes these records from captured images and a tape measure, and suggests the HSV thresholds too
(:mod:`driftd.perception.calibrate_frames`).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from driftd.perception.anchor import Detection

REQUIRED = ("box_u_px", "box_w_px", "range_m", "bearing_rad")


@dataclass(frozen=True, slots=True)
class Calibration:
    """Fitted constants (``depth_*`` NaN when no record had depth pixels) and RMS residuals of each fit."""

    k1_prime_m_px: float
    k1_offset_m: float
    k2_rad_px: float
    depth_au: float
    depth_bu_px: float
    depth_av: float
    depth_bv_px: float
    range_rms_m: float
    bearing_rms_rad: float
    depth_rms_px: float
    n_records: int
    n_depth_records: int

    def to_toml(self) -> str:
        """A ``[detector]`` snippet to paste into the config, residuals as comments."""
        lines = [f"# driftd calibrate: {self.n_records} records ({self.n_depth_records} with depth pixels)",
                 f"# residuals (rms): range {self.range_rms_m:.4f} m, bearing {self.bearing_rms_rad:.5f} rad"
                 + (f", depth pixel {self.depth_rms_px:.2f} px" if math.isfinite(self.depth_rms_px) else ""),
                 "[detector]",
                 'range_model = "paper"',
                 f"k1_prime_m_px = {self.k1_prime_m_px:.6g}",
                 f"k1_offset_m = {self.k1_offset_m:.6g}",
                 f"k2_rad_px = {self.k2_rad_px:.6g}"]
        if math.isfinite(self.depth_au):
            lines += [f"depth_au = {self.depth_au:.6g}", f"depth_bu_px = {self.depth_bu_px:.6g}",
                      f"depth_av = {self.depth_av:.6g}", f"depth_bv_px = {self.depth_bv_px:.6g}"]
        return "\n".join(lines) + "\n"


def record_from_detection(det: Detection, range_m: float, bearing_rad: float,
                          depth_uv_px: tuple[float, float] | None = None) -> dict[str, float]:
    """A calibration record from a detection and the truth (and where the box centre is in the depth image)."""
    rec = {"box_u_px": det.box_u_px, "box_v_px": det.box_v_px, "box_w_px": det.box_w_px, "range_m": range_m,
           "bearing_rad": bearing_rad}
    if depth_uv_px is not None:
        rec["depth_u_px"], rec["depth_v_px"] = float(depth_uv_px[0]), float(depth_uv_px[1])
    return rec


def depth_blob_centre(depth_z16: np.ndarray, near_m: float, far_m: float,
                      scale_m: float = 0.001) -> tuple[float, float] | None:
    """Centre (u, v) of the barrel's blob in the depth image: the largest connected region between ``near_m`` and
    ``far_m`` (the barrel's depth band, from the known range) that is not the floor (which touches the bottom edge
    or spans the width).
    None when there is none."""
    lo, hi = int(near_m / scale_m), math.ceil(far_m / scale_m)
    band = ((depth_z16 >= lo) & (depth_z16 <= hi)).astype(np.uint8)
    n, _, stats, _ = cv2.connectedComponentsWithStats(band, connectivity=8)
    best = None
    for x, y, w, h, area in stats[1:n]:
        if y + h >= depth_z16.shape[0] or w >= 0.9 * depth_z16.shape[1] or area < 10:
            continue
        if best is None or area > best[4]:
            best = (x, y, w, h, area)
    if best is None:
        return None
    x, y, w, h, _ = best
    # The box centre is the middle of the extent (as the detector's box), not the centroid.
    return x + 0.5 * (w - 1), y + 0.5 * (h - 1)


def _number(rec: Mapping[str, Any], key: str, where: str) -> float:
    v = rec.get(key)
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise ValueError(f"{where}: {key} must be a finite number, got {v!r}")
    return float(v)


def fit_calibration(records: Iterable[Mapping[str, Any]], cx_px: float = 320.0,
                    fit_offset: bool = True) -> Calibration:
    """Least-squares fit of the paper model; raises ValueError naming the record or the degenerate data."""
    w, u, rng, brg, uc, vc, ud, vd = ([] for _ in range(8))
    n = 0
    for i, rec in enumerate(records):
        where = f"record {i + 1}"
        if not isinstance(rec, Mapping):
            raise ValueError(f"{where}: expected an object, got {type(rec).__name__}")
        missing = [k for k in REQUIRED if k not in rec]
        if missing:
            raise ValueError(f"{where}: missing {', '.join(missing)}")
        width = _number(rec, "box_w_px", where)
        if width <= 0:
            raise ValueError(f"{where}: box_w_px must be > 0, got {width}")
        w.append(width)
        u.append(_number(rec, "box_u_px", where))
        rng.append(_number(rec, "range_m", where))
        brg.append(_number(rec, "bearing_rad", where))
        if "depth_u_px" in rec or "depth_v_px" in rec:
            uc.append(u[-1])
            vc.append(_number(rec, "box_v_px", where))
            ud.append(_number(rec, "depth_u_px", where))
            vd.append(_number(rec, "depth_v_px", where))
        n += 1
    if n < 3:
        raise ValueError(f"need at least 3 records, got {n}")
    inv_w = 1.0 / np.asarray(w)
    r = np.asarray(rng)
    if np.ptp(inv_w) < 1e-9 * np.mean(inv_w):
        raise ValueError("all records have the same box width: record the barrel at several ranges")
    if fit_offset:
        (k1, k0), res_r = _lstsq(np.column_stack([inv_w, np.ones(n)]), r)
    else:
        (k1,), res_r = _lstsq(inv_w[:, None], r)
        k0 = 0.0
    x = np.asarray(u) - cx_px
    if not np.any(np.abs(x) > 1.0):
        raise ValueError("every box is centred: record the barrel at several bearings to fit k2")
    (k2,), res_b = _lstsq(x[:, None], np.asarray(brg))
    nd = len(ud)
    au = bu = av = bv = res_d = math.nan
    if nd:
        if nd < 3 or np.ptp(uc) < 1.0 or np.ptp(vc) < 1.0:
            raise ValueError(f"{nd} records with depth pixels: need at least 3, spread over columns and rows")
        (au, bu), res_u = _lstsq(np.column_stack([uc, np.ones(nd)]), np.asarray(ud))
        (av, bv), res_v = _lstsq(np.column_stack([vc, np.ones(nd)]), np.asarray(vd))
        res_d = math.sqrt(0.5 * (res_u ** 2 + res_v ** 2))
    return Calibration(k1_prime_m_px=k1, k1_offset_m=k0, k2_rad_px=k2, depth_au=au, depth_bu_px=bu, depth_av=av,
                       depth_bv_px=bv, range_rms_m=res_r, bearing_rms_rad=res_b, depth_rms_px=res_d, n_records=n,
                       n_depth_records=nd)


def _lstsq(a: np.ndarray, b: np.ndarray) -> tuple[list[float], float]:
    coef, *_ = np.linalg.lstsq(a, b, rcond=None)
    rms = float(np.sqrt(np.mean((a @ coef - b) ** 2)))
    return [float(c) for c in coef], rms


def read_records(lines: Iterable[str], source: str = "<input>") -> list[dict[str, Any]]:
    """JSON-lines records (blank lines and ``#`` comments skipped); ValueError names the file and line."""
    out = []
    for no, line in enumerate(lines, 1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        try:
            rec = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{source}:{no}: not JSON: {exc.msg}") from exc
        if not isinstance(rec, dict):
            raise ValueError(f"{source}:{no}: expected a JSON object, got {type(rec).__name__}")
        out.append(rec)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """``driftd calibrate FILE | --frames DIR [--config F] [--cx-px C] [--no-offset]``: TOML on stdout; exit 2 with
    a message on bad input (``--frames``: see :mod:`driftd.perception.calibrate_frames`)."""
    from driftd.cli import plain

    ap = argparse.ArgumentParser(prog="driftd calibrate", description=plain(__doc__.split("\n\n")[0]))
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("file", nargs="?", help="JSON lines of records ('-' for stdin)")
    src.add_argument("--frames", type=Path, metavar="DIR",
                     help="captured colour images (+ depth PNGs) and measurements.csv (file,range_m,bearing_rad): "
                          "detect, write DIR/detections.jsonl, fit, and suggest the HSV thresholds")
    ap.add_argument("--config", type=Path, help="--frames: the config whose [detector] runs (default: sim.toml)")
    ap.add_argument("--cx-px", type=float, default=None,
                    help="colour principal point column (default 320; --frames: the config's colour camera)")
    ap.add_argument("--no-offset", action="store_true", help="fit range = k1'/w only (the paper's exact form)")
    args = ap.parse_args(argv)
    try:
        if args.frames is not None:
            return _main_frames(args)
        if args.config is not None:
            raise ValueError("--config applies to --frames only (FILE holds detections already)")
        cal = fit_calibration(_read_file(args.file), cx_px=320.0 if args.cx_px is None else args.cx_px,
                              fit_offset=not args.no_offset)
    except ValueError as exc:
        print(f"driftd calibrate: error: {exc}", file=sys.stderr)
        return 2
    sys.stdout.write(cal.to_toml())
    return 0


def _read_file(name: str) -> list[dict[str, Any]]:
    if name == "-":
        return read_records(sys.stdin, "<stdin>")
    try:
        with open(name, encoding="utf-8") as fh:
            return read_records(fh, name)
    except OSError as exc:
        raise ValueError(f"{name}: cannot read: {exc.strerror or exc}") from exc


def _main_frames(args: argparse.Namespace) -> int:
    """``--frames DIR``: the snippet on stdout, the skipped frames on stderr; ValueError for bad input."""
    from driftd.config import ConfigError, load
    from driftd.perception.anchor import AnchorDetector
    from driftd.perception.calibrate_frames import RECORDS, calibrate_frames, write_records

    try:
        detector = AnchorDetector(load(args.config).component("detector"))
    except ConfigError as exc:
        raise ValueError("; ".join(exc.problems)) from exc
    result = calibrate_frames(args.frames, detector, cx_px=args.cx_px, fit_offset=not args.no_offset)
    records_path = args.frames / RECORDS
    write_records(result.records, records_path)
    for what, names in (("no detection", result.no_detection), ("more than one detection",
                                                                 result.several_detections)):
        if names:
            print(f"driftd calibrate: {len(names)} frame(s) with {what}, skipped: {', '.join(names)}",
                  file=sys.stderr)
    cx_px = detector.params.rig.color.cx_px if args.cx_px is None else args.cx_px
    print(f"driftd calibrate: {len(result.records)} records in {records_path} (the same fit: driftd calibrate "
          f"{records_path} --cx-px {cx_px:g}{' --no-offset' if args.no_offset else ''})", file=sys.stderr)
    sys.stdout.write(result.to_toml())
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
