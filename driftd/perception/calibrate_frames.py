"""``driftd calibrate --frames DIR``: from captured D435i frames and a tape measure to the ``[detector]`` constants.

``DIR`` holds colour images as the RealSense driver's ``files:`` source reads them (PNG or JPG; an optional 16-bit
depth PNG beside each, ``color`` -> ``depth`` in the name: ``color_0001.png`` + ``depth_0001.png``) and
``measurements.csv``, one row per image::

    file,range_m,bearing_rad
    color_0001.png,1.20,-0.10

``range_m``/``bearing_rad``: the tape-measured horizontal range from the colour camera to the barrel's axis and its
bearing, positive right. The configured detector runs on each image; a frame with exactly one detection becomes a
record of :mod:`driftd.perception.calibrate` (written to ``detections.jsonl``, fitted by the same
:func:`~driftd.perception.calibrate.fit_calibration`); frames with none or several are named and skipped (the tape
measure cannot say which box is the barrel). The barrel's own pixels (the detector's mask inside each box) give the
suggested HSV thresholds: their hue between the 1st and 99th percentiles, saturation and value above the 1st, each
widened by a margin, so the thresholds fit the barrel under this light, not a colour chosen by eye; their median
is the anchors' ``color_bgr`` (which check-config requires inside the thresholds). The pixels are those the
configured thresholds admit: they re-centre and tighten them; a barrel they miss entirely is not detected at all
(widen them first).
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from driftd.perception.anchor import AnchorDetector, Detection
from driftd.perception.calibrate import Calibration, depth_blob_centre, fit_calibration, record_from_detection
from hal.samples import RgbdFrame

MEASUREMENTS = "measurements.csv"
RECORDS = "detections.jsonl"
COLUMNS = ("file", "range_m", "bearing_rad")
HUE_MARGIN = 5  # OpenCV hue units (0-180): the light's colour drifts over a session
SAT_MARGIN = 25  # saturation and value levels (0-255): shade and exposure vary more than hue
VAL_MARGIN = 20
PERCENTILE = 1.0  # the outermost pixels are edge blends and noise, not the barrel
DEPTH_BAND_M = (0.4, 0.5)  # the barrel's depth blob lies this much nearer / farther than its measured range


@dataclass(frozen=True, slots=True)
class Measurement:
    """One row of ``measurements.csv``: an image and the tape-measured position of the barrel in it."""

    path: Path
    range_m: float
    bearing_rad: float


@dataclass(frozen=True, slots=True)
class HsvSuggestion:
    """Thresholds (OpenCV scales: hue 0-180, the rest 0-255) admitting the barrel's pixels, from ``n_pixels``."""

    hue_lo: int
    hue_hi: int
    sat_min: int
    val_min: int
    n_pixels: int

    def to_toml(self) -> str:
        """The threshold lines of the ``[detector]`` table."""
        return (f"# HSV from {self.n_pixels} barrel pixels (percentiles {PERCENTILE:g}-{100 - PERCENTILE:g}, margins "
                f"hue {HUE_MARGIN}, sat {SAT_MARGIN}, val {VAL_MARGIN})\n"
                f"hue_lo = {self.hue_lo}\nhue_hi = {self.hue_hi}\nsat_min = {self.sat_min}\nval_min = {self.val_min}\n")


@dataclass(frozen=True, slots=True)
class FramesResult:
    """What the frames gave: the records (calibrate's format), the fit, the HSV suggestion, the skipped frames."""

    records: list[dict[str, float]]
    calibration: Calibration
    hsv: HsvSuggestion
    median_bgr: tuple[int, int, int]
    no_detection: list[str]
    several_detections: list[str]

    def to_toml(self) -> str:
        """One ``[detector]`` snippet: the fitted constants, then the suggested thresholds and, as a comment (it is
        set per anchor), the barrel's median colour for ``[[anchors]] color_bgr``."""
        b, g, r = self.median_bgr
        return (self.calibration.to_toml() + self.hsv.to_toml()
                + f"# the barrel's median colour, for each [[anchors]]: color_bgr = [{b}, {g}, {r}]\n")


def read_measurements(frames_dir: Path) -> list[Measurement]:
    """The rows of ``DIR/measurements.csv``; ValueError names the file, line and what is wrong."""
    path = frames_dir / MEASUREMENTS
    try:
        text = path.read_text(encoding="utf-8-sig")  # a spreadsheet's export may start with a byte-order mark
    except OSError as exc:
        raise ValueError(f"{path}: cannot read: {exc.strerror or exc} (one row per image: "
                         f"{','.join(COLUMNS)})") from exc
    reader = csv.DictReader(text.splitlines())
    reader.fieldnames = [name.strip() for name in reader.fieldnames or ()]
    missing = [c for c in COLUMNS if c not in reader.fieldnames]
    if missing:
        raise ValueError(f"{path}: the header must name {','.join(COLUMNS)} (missing {', '.join(missing)})")
    out = []
    for row in reader:
        where = f"{path}:{reader.line_num}"
        name = (row.get("file") or "").strip()
        if not name:
            raise ValueError(f"{where}: no file: give the image's name in the file column")
        out.append(Measurement(frames_dir / name, _csv_number(row, "range_m", where),
                               _csv_number(row, "bearing_rad", where)))
    if not out:
        raise ValueError(f"{path}: no rows (one per image: {','.join(COLUMNS)})")
    return out


def _csv_number(row: dict[str, Any], key: str, where: str) -> float:
    text = (row.get(key) or "").strip()
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise ValueError(f"{where}: {key} must be a finite number, got {text!r}")
    return value


def load_frame(m: Measurement, detector: AnchorDetector) -> RgbdFrame:
    """The image of ``m`` (and its depth PNG when there is one; else no depth) as the detector's frame."""
    if not m.path.is_file():
        raise ValueError(f"{m.path}: no such image (listed in {MEASUREMENTS})")
    color = cv2.imread(str(m.path), cv2.IMREAD_COLOR)
    if color is None:
        raise ValueError(f"{m.path}: cannot read it as an image (PNG or JPG)")
    rig = detector.params.rig
    if color.shape[:2] != (rig.color.height_px, rig.color.width_px):
        raise ValueError(f"{m.path}: {color.shape[1]}x{color.shape[0]} image, the configured colour camera is "
                         f"{rig.color.width_px}x{rig.color.height_px} (vehicle.d435_rig)")
    from drivers.realsense.shim.captures import depth_path_for  # the files source's pairing rule: one place

    depth = cv2.imread(str(depth_path_for(str(m.path))), cv2.IMREAD_UNCHANGED)
    if depth is None or depth.dtype != np.uint16 or depth.shape != (rig.depth.height_px, rig.depth.width_px):
        depth = np.zeros((rig.depth.height_px, rig.depth.width_px), np.uint16)  # no depth: no d2, no depth pixels
    return RgbdFrame(t_ns=0, t_recv_ns=0, frame_number=0, color_bgr=color, depth_z16=depth)


def barrel_pixels_bgr(color_bgr: np.ndarray, det: Detection, detector: AnchorDetector) -> np.ndarray:
    """The BGR pixels (N x 3) of the barrel's blob: the detector's mask inside the detection's box."""
    u0 = max(round(det.box_u_px - 0.5 * det.box_w_px + 0.5), 0)
    v0 = max(round(det.box_v_px - 0.5 * (det.box_h_px - 1)), 0)
    box = color_bgr[v0:v0 + round(det.box_h_px), u0:u0 + round(det.box_w_px)]
    mask = detector._mask(box)  # the detector's own threshold and opening: exactly the pixels it boxed
    return box[mask > 0]


def to_hsv(pixels_bgr: np.ndarray) -> np.ndarray:
    """N x 3 BGR pixels as N x 3 OpenCV HSV."""
    return cv2.cvtColor(pixels_bgr.reshape(-1, 1, 3), cv2.COLOR_BGR2HSV).reshape(-1, 3)


def suggest_hsv(pixels_hsv: np.ndarray) -> HsvSuggestion:
    """Thresholds admitting the pixels' hue between its percentiles and saturation/value above theirs, plus margins."""
    hue, sat, val = (pixels_hsv[:, i].astype(np.float64) for i in range(3))
    return HsvSuggestion(hue_lo=max(math.floor(np.percentile(hue, PERCENTILE)) - HUE_MARGIN, 0),
                         hue_hi=min(math.ceil(np.percentile(hue, 100 - PERCENTILE)) + HUE_MARGIN, 180),
                         sat_min=max(math.floor(np.percentile(sat, PERCENTILE)) - SAT_MARGIN, 0),
                         val_min=max(math.floor(np.percentile(val, PERCENTILE)) - VAL_MARGIN, 0),
                         n_pixels=int(pixels_hsv.shape[0]))


def calibrate_frames(frames_dir: Path, detector: AnchorDetector, cx_px: float | None = None,
                     fit_offset: bool = True) -> FramesResult:
    """Detect, record, fit and suggest (see the module doc); ValueError names the file or the missing detections.

    ``cx_px``: the principal point column of the fit (default: the detector's colour intrinsics)."""
    records: list[dict[str, float]] = []
    pixels: list[np.ndarray] = []
    none: list[str] = []
    several: list[str] = []
    near_m, far_m = DEPTH_BAND_M
    for m in read_measurements(frames_dir):
        frame = load_frame(m, detector)
        dets = detector.detect(frame)
        if len(dets) != 1:
            (none if not dets else several).append(m.path.name)
            continue
        uv = depth_blob_centre(frame.depth_z16, m.range_m - near_m, m.range_m + far_m, frame.depth_scale_m)
        records.append(record_from_detection(dets[0], m.range_m, m.bearing_rad, uv))
        pixels.append(barrel_pixels_bgr(frame.color_bgr, dets[0], detector))
    if not records:
        raise ValueError(f"{frames_dir}: no frame has exactly one detection ({len(none)} none, {len(several)} "
                         "several): check the barrel is in view and its colour inside hue_lo..hue_hi, sat_min, "
                         "val_min of [detector]")
    if cx_px is None:
        cx_px = detector.params.rig.color.cx_px
    cal = fit_calibration(records, cx_px=cx_px, fit_offset=fit_offset)
    bgr = np.concatenate(pixels)
    median = tuple(int(c) for c in np.median(bgr, axis=0).round())
    return FramesResult(records, cal, suggest_hsv(to_hsv(bgr)), (median[0], median[1], median[2]), none, several)


def write_records(records: Sequence[dict[str, float]], path: Path) -> None:
    """``driftd calibrate FILE``'s input: one JSON object a line."""
    path.write_text("".join(json.dumps(r) + "\n" for r in records), encoding="utf-8")
