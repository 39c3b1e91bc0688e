"""Anchor localisation from one D435i frame (paper sec. "Position Online Calibration by Visual Anchor").

:meth:`AnchorDetector.detect` is pure and synchronous: colour + depth in, candidate barrels out, best first.

1. Search on a 2x-downsampled colour image: HSV threshold of the anchor colour, a 3x3 opening, connected components.
   Given ``near`` (where the anchor is expected: :func:`search_window` of the previous frame's detection), search
   that window of the downsampled image first, and the whole image only when nothing is found there; a window's
   result is kept only when no blob comes within 3 pixels of its inner edges, so that the blobs it finds are
   exactly the whole image's (a 3x3 opening reaches 2 pixels), only fewer of them.
2. Refine each candidate in its region of interest at full resolution (same threshold and opening): the box.
3. Filter on size, height/width ratio and fill (mask area over box area); boxes cut by the left, right or bottom
   image border are *truncated* (width and centre are biased) and dropped unless ``keep_truncated``; a box cut only
   at the top keeps its width (the widest part of a barrel seen from below is its bottom rim) and is flagged.
4. Range and bearing from the box (``range_model``):
   - ``"geometric"`` (default): the range and bearing whose projected barrel (known diameter and hanging height,
     mount pitch, intrinsics) has the measured left and right edges; exact in simulation;
   - ``"paper"``: ``d1 = k1'/w + k1_offset`` and ``alpha = k2 (u - c_x)``, with constants from ``driftd calibrate``.
   Bearings are **positive to the right**; ranges are horizontal, camera centre to the barrel's axis.
5. Range from depth ``d2``: the box's middle is mapped into the depth image by the fixed affine correspondence
   ``u_d = a_u u + b_u``, ``v_d = a_v v + b_v`` (no alignment: too slow, the paper's reason); its valid pixels become
   surface points, each gives the axis range that puts it on the barrel's side, and the median is ``d2``.
6. ``d1`` and ``d2`` are fused by their variances. When they disagree beyond ``consistency_gate`` sigmas (a blue
   thing of the barrel's shape but another size, or a depth window off the barrel) the detection is flagged
   ``consistent=False``, its score drops and its variance covers the disagreement.

Cost (``bench/bench_vision.py``, one x86 core): ~0.9 ms per 640x480 frame searched whole, a third of that in a
window around the previous frame's box.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field

import cv2
import numpy as np

from hal.camera import CameraMount, D435iRig, camera_to_heading, color_to_depth_affine
from hal.params import param
from hal.samples import AnchorFix, RgbdFrame

_DEFAULT_AFFINE = color_to_depth_affine(D435iRig())
_KERNEL = np.ones((3, 3), np.uint8)
_RING_PX = 3  # a window's blob this close to an inner edge may differ from the whole image's (opening: 2 px)


@dataclass(frozen=True, slots=True)
class DetectorParams:
    """The ``[detector]`` config section. The camera and the barrel's geometry are filled from the config's
    ``[vehicle]`` and ``[[anchors]]`` (``filled_from``); the defaults here are those tables' defaults."""

    rig: D435iRig = field(default_factory=D435iRig, metadata={"doc": "colour and depth intrinsics, depth origin",
                                                              "filled_from": "vehicle.d435_rig"})
    mount: CameraMount = field(default_factory=CameraMount,
                                metadata={"doc": "colour camera pose on the car", "filled_from": "vehicle.d435_mount"})
    anchor_diameter_m: float = param(0.30, gt=0.0, le=5.0, doc="barrel diameter", filled_from="anchors.diameter_m")
    anchor_bottom_height_m: float = param(0.30, ge=0.0, le=5.0, doc="barrel bottom above the floor",
                                          filled_from="anchors.bottom_height_m")
    anchor_height_m: float = param(0.40, gt=0.0, le=5.0, doc="barrel height", filled_from="anchors.height_m")
    hue_lo: int = param(95, ge=0, le=180, doc="HSV threshold, OpenCV hue (0-180) lower bound (blue ~ 120)")
    hue_hi: int = param(130, ge=0, le=180, doc="HSV threshold, hue upper bound")
    sat_min: int = param(100, ge=0, le=255, doc="HSV threshold, minimum saturation")
    val_min: int = param(30, ge=0, le=255, doc="HSV threshold, minimum value (the shaded bottom is dark)")
    min_width_px: float = param(14.0, ge=2.0, le=640.0, doc="narrower boxes are ignored (~4.5 m for 0.3 m)")
    aspect_min: float = param(0.9, gt=0.0, le=20.0, doc="box height / width, lowest accepted")
    aspect_max: float = param(2.8, gt=0.0, le=20.0, doc="box height / width, highest accepted")
    fill_min: float = param(0.65, ge=0.0, le=1.0, doc="mask pixels / box pixels, lowest accepted")
    border_px: int = param(1, ge=0, le=50, doc="a box this close to an image edge is cut by it")
    keep_truncated: bool = param(False, doc="also return boxes cut by the left/right/bottom edge (flagged)")
    max_candidates: int = param(4, ge=1, le=50, doc="candidates refined at full resolution per frame")
    search_downsample: int = param(2, choices=(1, 2), doc="search at 1/2 resolution (1: full frame, the baseline)")
    range_model: str = param("geometric", choices=("geometric", "paper"), doc="how the box gives range and bearing")
    k1_prime_m_px: float = param(0.0, ge=0.0, le=1e5, doc="paper model d1 = k1'/w + k1_offset (0: from intrinsics)")
    k1_offset_m: float = param(0.0, ge=-10.0, le=10.0, doc="paper model range offset (used when k1' > 0)")
    k2_rad_px: float = param(0.0, ge=0.0, le=1.0, doc="paper model alpha = k2 (u - cx) (0: 1/fx)")
    depth_au: float = param(_DEFAULT_AFFINE[0], gt=0.0, le=10.0, doc="colour->depth column scale")
    depth_bu_px: float = param(_DEFAULT_AFFINE[1], ge=-2000.0, le=2000.0, doc="colour->depth column offset")
    depth_av: float = param(_DEFAULT_AFFINE[2], gt=0.0, le=10.0, doc="colour->depth row scale")
    depth_bv_px: float = param(_DEFAULT_AFFINE[3], ge=-2000.0, le=2000.0, doc="colour->depth row offset")
    width_sigma_px: float = param(1.0, gt=0.0, le=50.0, doc="box edge uncertainty (both edges together)")
    bearing_sigma_px: float = param(0.7, gt=0.0, le=50.0, doc="box centre uncertainty")
    depth_sigma_m: float = param(0.01, gt=0.0, le=1.0, doc="systematic depth error floor (range from depth)")
    depth_subpixel_px: float = param(0.08, ge=0.0, le=2.0, doc="stereo disparity noise, for the depth variance")
    min_depth_pixels: int = param(20, ge=1, le=100000, doc="fewer valid depth pixels in the window: no d2")
    consistency_gate: float = param(4.0, gt=0.0, le=100.0, doc="|d1 - d2| beyond this many sigmas: inconsistent")
    min_range_m: float = param(0.25, ge=0.0, le=10.0, doc="closer detections are dropped")
    max_range_m: float = param(5.0, gt=0.0, le=50.0, doc="farther detections are dropped")
    track_margin_px: int = param(32, ge=0, le=640, doc="search first this far around the previous frame's box (a "
                                 "lone anchor; the whole frame when it is not found there; 0: always the whole frame)")


@dataclass(frozen=True, slots=True)
class Detection:
    """One candidate barrel. Box in colour pixels (centre ``u``/``v``, full ``w``/``h``). Ranges horizontal, m,
    camera centre to the barrel's axis; bearing positive right of the camera's forward axis. ``range_depth_m`` is
    NaN when the depth window had too few valid pixels. ``score`` in [0, 1], higher is better."""

    range_m: float
    bearing_rad: float
    range_var_m2: float
    bearing_var_rad2: float
    range_width_m: float
    range_width_var_m2: float
    range_depth_m: float
    range_depth_var_m2: float
    box_u_px: float
    box_v_px: float
    box_w_px: float
    box_h_px: float
    score: float
    truncated: bool = False
    consistent: bool = True


class AnchorDetector:
    """Not thread-safe only in the trivial sense of sharing ``params``; ``detect`` keeps no state between frames."""

    Params = DetectorParams

    def __init__(self, params: DetectorParams | None = None) -> None:
        p = self.params = params or DetectorParams()
        if p.aspect_min >= p.aspect_max:
            raise ValueError(f"detector: aspect_min {p.aspect_min} must be below aspect_max {p.aspect_max}")
        if p.hue_lo > p.hue_hi:
            raise ValueError(f"detector: hue_lo {p.hue_lo} must not exceed hue_hi {p.hue_hi}")
        if p.min_range_m >= p.max_range_m:
            raise ValueError(f"detector: min_range_m {p.min_range_m} must be below max_range_m {p.max_range_m}")
        self._lo = np.array([p.hue_lo, p.sat_min, p.val_min], np.uint8)
        self._hi = np.array([p.hue_hi, 255, 255], np.uint8)
        self._radius = 0.5 * p.anchor_diameter_m
        self._z0 = p.anchor_bottom_height_m - p.mount.height_m  # barrel bottom / top above the camera
        self._z1 = self._z0 + p.anchor_height_m
        c = p.rig.color
        self._k1 = p.k1_prime_m_px or c.fx_px * p.anchor_diameter_m / math.cos(p.mount.pitch_rad)
        self._k1_off = p.k1_offset_m if p.k1_prime_m_px else -self._z0 * math.tan(p.mount.pitch_rad)
        self._k2 = p.k2_rad_px or 1.0 / c.fx_px
        # edges_px's constants (its inner loop runs ~16 times a frame).
        self._cos_pitch = math.cos(p.mount.pitch_rad)
        self._radius_cos_pitch = self._radius * self._cos_pitch
        self._rims_sin_pitch = (self._z0 * math.sin(p.mount.pitch_rad), self._z1 * math.sin(p.mount.pitch_rad))
        ox, oy, oz = p.rig.depth_offset_x_m, p.rig.depth_offset_y_m, p.rig.depth_offset_z_m
        self._depth_off = camera_to_heading(ox, oy, oz, p.mount.pitch_rad)
        # Depth pixel (u, v) at depth z is z * (col_r[u], row_f[v], row_u[v]) in the heading frame (camera_to_heading
        # of z * ((u - cx) / fx, (v - cy) / fy, 1)), relative to the depth camera.
        d = p.rig.depth
        cp, sp = math.cos(p.mount.pitch_rad), math.sin(p.mount.pitch_rad)
        yr = (np.arange(d.height_px, dtype=np.float64) - d.cy_px) / d.fy_px
        self._col_r = (np.arange(d.width_px, dtype=np.float64) - d.cx_px) / d.fx_px
        self._row_f = (yr * sp + cp)[:, None]
        self._row_u = (-yr * cp + sp)[:, None]

    # ---------------------------------------------------------------------------------------------- pipeline

    def detect(self, frame: RgbdFrame, near: tuple[int, int, int, int] | None = None) -> list[Detection]:
        """Candidate barrels in ``frame``, best first (possibly none). Raises ValueError for malformed images.

        ``near``: a colour-pixel window (u0, v0, u1, v1) searched first (:func:`search_window`); the whole frame
        is searched when the window gives no detection (or the search is not downsampled)."""
        color, depth = frame.color_bgr, frame.depth_z16
        c = self.params.rig.color
        if not (isinstance(color, np.ndarray) and color.dtype == np.uint8 and color.shape == (c.height_px,
                                                                                              c.width_px, 3)):
            raise ValueError(f"detector: color_bgr must be a {c.height_px}x{c.width_px}x3 uint8 array, got "
                             f"{getattr(color, 'shape', None)} {getattr(color, 'dtype', type(color).__name__)}")
        d = self.params.rig.depth
        if not (isinstance(depth, np.ndarray) and depth.dtype == np.uint16 and depth.shape == (d.height_px,
                                                                                               d.width_px)):
            raise ValueError(f"detector: depth_z16 must be a {d.height_px}x{d.width_px} uint16 array, got "
                             f"{getattr(depth, 'shape', None)} {getattr(depth, 'dtype', type(depth).__name__)}")
        if not (isinstance(frame.depth_scale_m, numbers.Real) and 0.0 < frame.depth_scale_m < math.inf):
            raise ValueError(f"detector: depth_scale_m must be a positive number of metres per depth count (D435i "
                             f"0.001), got {frame.depth_scale_m!r}")
        ds = self.params.search_downsample
        if near is not None and ds == 2:
            coarse = self._search_near(color, near)
            if coarse:
                out = self._measure(color, None, depth, frame.depth_scale_m, coarse, ds)
                if out:
                    return out
        full = None
        if ds == 2:
            # INTER_NEAREST at exactly half picks the even rows and columns: the window search's color[::2, ::2].
            small = cv2.resize(color, (c.width_px // 2, c.height_px // 2), interpolation=cv2.INTER_NEAREST)
            search = self._mask(small)
        else:
            search = full = self._mask(color)
        return self._measure(color, full, depth, frame.depth_scale_m, _boxes(search), ds)

    def _search_near(self, color: np.ndarray, near: tuple[int, int, int, int]) -> list[tuple[int, int, int, int]]:
        """The downsampled search's blob boxes (downsampled pixels) inside ``near``, or [] when a blob comes within
        ``_RING_PX`` of an edge of the window that is not the image's (it may be cut, or joined outside)."""
        hs, ws = color.shape[0] // 2, color.shape[1] // 2
        x0, y0 = max(near[0] // 2, 0), max(near[1] // 2, 0)
        x1, y1 = min(-(-near[2] // 2), ws), min(-(-near[3] // 2), hs)
        if x1 - x0 <= 2 * _RING_PX or y1 - y0 <= 2 * _RING_PX:
            return []
        # The crop starts on an even pixel: halving it picks the whole image's even rows and columns (the whole
        # search's pixels); cv2.resize gathers them 10x faster than a strided numpy copy.
        win = cv2.resize(color[2 * y0:2 * y1, 2 * x0:2 * x1], (x1 - x0, y1 - y0), interpolation=cv2.INTER_NEAREST)
        lo_u, lo_v = (_RING_PX if x0 > 0 else -1), (_RING_PX if y0 > 0 else -1)
        hi_u, hi_v = (x1 - x0 - _RING_PX if x1 < ws else ws + 1), (y1 - y0 - _RING_PX if y1 < hs else hs + 1)
        boxes = []
        for x, y, w, h in _boxes(self._mask(win)):
            if x < lo_u or y < lo_v or x + w > hi_u or y + h > hi_v:
                return []
            boxes.append((x + x0, y + y0, w, h))
        return boxes

    def _measure(self, color: np.ndarray, full_mask: np.ndarray | None, depth: np.ndarray, scale_m: float,
                 coarse: list[tuple[int, int, int, int]], ds: int) -> list[Detection]:
        """The detections of the search's blob boxes ``coarse`` (search pixels, ``ds`` x coarser), best first."""
        coarse = [b for b in coarse if b[2] * ds >= self.params.min_width_px - 2]
        coarse.sort(key=lambda b: -b[2] * b[3])
        out = []
        for x, y, w, h in coarse[: self.params.max_candidates]:
            det = self._refine(color, full_mask, depth, scale_m, ds * x, ds * y, ds * w, ds * h)
            if det is not None:
                out.append(det)
        out.sort(key=lambda det: -det.score)
        return out

    def _mask(self, bgr: np.ndarray) -> np.ndarray:
        mask = cv2.inRange(cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV), self._lo, self._hi)
        return cv2.morphologyEx(mask, cv2.MORPH_OPEN, _KERNEL)

    def _refine(self, color: np.ndarray, full_mask: np.ndarray | None, depth: np.ndarray, scale_m: float, x: int,
                y: int, w: int, h: int) -> Detection | None:
        """Measure the candidate found at (x, y, w, h) (full-resolution pixels) in its ROI at full resolution."""
        p = self.params
        c = p.rig.color
        x0, y0 = max(x - 3, 0), max(y - 3, 0)
        x1, y1 = min(x + w + 3, c.width_px), min(y + h + 3, c.height_px)
        mask = self._mask(color[y0:y1, x0:x1]) if full_mask is None else full_mask[y0:y1, x0:x1]
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        if not contours:
            return None
        bx, by, bw, bh = cv2.boundingRect(max(contours, key=cv2.contourArea))
        area = cv2.countNonZero(mask[by:by + bh, bx:bx + bw])
        bx += x0
        by += y0
        if bw < p.min_width_px:
            return None
        b = p.border_px
        cut_top = by <= b
        cut_side = bx <= b or bx + bw >= c.width_px - b or by + bh >= c.height_px - b
        if cut_side and not p.keep_truncated:
            return None
        aspect = bh / bw
        fill = area / (bw * bh)
        if fill < p.fill_min or aspect > p.aspect_max or (aspect < p.aspect_min and not cut_top):
            return None
        # Pixel centres are at integers: the edges lie half a pixel outside the outermost covered centres.
        u_left, u_right = bx - 0.5, bx + bw - 0.5
        width = float(bw)
        u_mid = 0.5 * (u_left + u_right)
        rng1, bearing = self._from_box(u_left, u_right, width, u_mid)
        if not (p.min_range_m <= rng1 <= p.max_range_m):
            return None
        var1 = (rng1 * p.width_sigma_px / width) ** 2
        var_b = (p.bearing_sigma_px / c.fx_px) ** 2 + 1e-6  # plus ~1 mrad for the mount's yaw alignment
        rng2, var2 = self._from_depth(depth, scale_m, bx, by, bw, bh, bearing)
        consistent = True
        if math.isfinite(rng2):
            w1, w2 = 1.0 / var1, 1.0 / var2
            rng = (w1 * rng1 + w2 * rng2) / (w1 + w2)
            var = 1.0 / (w1 + w2)
            gap = rng1 - rng2
            if gap * gap > p.consistency_gate ** 2 * (var1 + var2):
                consistent = False
                var = max(var, 0.25 * gap * gap)
        else:
            rng, var = rng1, var1
        aspect_mid = 0.5 * (p.aspect_min + p.aspect_max)
        score = fill * (1.0 - 0.5 * min(abs(aspect - aspect_mid) / (aspect_mid - p.aspect_min), 1.0))
        if not consistent:
            score *= 0.3
        if cut_top or cut_side:
            score *= 0.6
        return Detection(range_m=rng, bearing_rad=bearing, range_var_m2=var, bearing_var_rad2=var_b,
                         range_width_m=rng1, range_width_var_m2=var1, range_depth_m=rng2, range_depth_var_m2=var2,
                         box_u_px=u_mid, box_v_px=by + 0.5 * (bh - 1), box_w_px=width, box_h_px=float(bh),
                         score=score, truncated=cut_top or cut_side, consistent=consistent)

    # ---------------------------------------------------------------------------------------- range, bearing

    def _from_box(self, u_left: float, u_right: float, width: float, u_mid: float) -> tuple[float, float]:
        """(horizontal range, bearing) from the box's edges."""
        c = self.params.rig.color
        if self.params.range_model == "paper":
            return self._k1 / width + self._k1_off, self._k2 * (u_mid - c.cx_px)
        rng = max(self._k1 / width + self._k1_off, 0.5 * self.params.anchor_diameter_m + 0.02)
        bearing = math.atan((u_mid - c.cx_px) / c.fx_px)
        # Fixed-point iteration on the exact projection: range scales with the width ratio, bearing with the
        # centre offset; the Jacobian is nearly diagonal, so a few steps reach a hundredth of a pixel.
        for _ in range(8):
            left, right = self.edges_px(rng, bearing)
            w_pred = right - left
            if not (w_pred > 0 and math.isfinite(w_pred)):
                break
            d_rng = rng * (w_pred / width - 1.0)
            d_bearing = (u_mid - 0.5 * (left + right)) / c.fx_px * math.cos(bearing) ** 2
            rng = max(rng + d_rng, 0.5 * self.params.anchor_diameter_m + 0.02)
            bearing += d_bearing
            if abs(d_rng) < 1e-5 * rng and abs(d_bearing) < 1e-6:
                break
        return rng, bearing

    def edges_px(self, range_m: float, bearing_rad: float) -> tuple[float, float]:
        """Left and right image edges (continuous u) of the barrel at this horizontal range and bearing.

        Closed form: a rim point at angle phi has camera x = a_r + R cos(phi) and z = b0 + R cos(pitch) sin(phi),
        with b0 = a_f cos(pitch) + up sin(pitch); d(x/z)/dphi = 0 reduces to
        ``b0 sin(phi) + a_r cos(pitch) cos(phi) = -R cos(pitch)``. The extremes over both rims are the edges.
        """
        c = self.params.rig.color
        cp, rad, rad_cp = self._cos_pitch, self._radius, self._radius_cos_pitch
        ar, af = range_m * math.sin(bearing_rad), range_m * math.cos(bearing_rad)
        ar_cp = ar * cp
        lo, hi = math.inf, -math.inf
        for up_sp in self._rims_sin_pitch:
            b0 = af * cp + up_sp
            if b0 <= rad_cp + 1e-3:  # part of this rim is behind the camera
                continue
            k = -rad_cp / math.hypot(b0, ar_cp)
            if abs(k) > 1.0:
                continue
            phi0 = math.atan2(b0, ar_cp)
            half = math.acos(k)
            for phi in (phi0 + half, phi0 - half):
                u = (ar + rad * math.cos(phi)) / (b0 + rad_cp * math.sin(phi))
                if u < lo:
                    lo = u
                if u > hi:
                    hi = u
        return c.cx_px + c.fx_px * lo, c.cx_px + c.fx_px * hi

    def _from_depth(self, depth: np.ndarray, scale_m: float, bx: int, by: int, bw: int, bh: int,
                    bearing: float) -> tuple[float, float]:
        """(range from depth, its variance), or (nan, inf) when the window has too few valid pixels."""
        p = self.params
        d = p.rig.depth
        # The middle of the box: centre 40 % of the width, 20-60 % of the height (side wall, not the bottom cap).
        u0c, u1c = bx + 0.3 * bw, bx + 0.7 * bw
        v0c, v1c = by + 0.2 * bh, by + 0.6 * bh
        u0 = max(round(p.depth_au * u0c + p.depth_bu_px), 0)
        u1 = min(round(p.depth_au * u1c + p.depth_bu_px) + 1, d.width_px)
        v0 = max(round(p.depth_av * v0c + p.depth_bv_px), 0)
        v1 = min(round(p.depth_av * v1c + p.depth_bv_px) + 1, d.height_px)
        if u0 >= u1 or v0 >= v1:
            return math.nan, math.inf
        # On the window as a whole (a few passes over ~5k pixels), selecting points only at the end: the heading-frame
        # point of pixel (u, v) at depth z is z * (col_r[u], row_f[v], row_u[v]) + the depth origin, separable.
        # The depths are integers: their medians come from one histogram instead of two float partitions.
        win = depth[v0:v1, u0:u1]
        hist = np.bincount(win.ravel())
        if win.size - int(hist[0]) < p.min_depth_pixels:
            return math.nan, math.inf
        zmed = _hist_median_m(hist, 1, hist.size, scale_m)
        # Other things in the window (background, a distractor) are farther from the median: the kept pixels are a
        # range of raw values, so the same histogram gives their count and median.
        v_lo, v_hi = _near_median_range(zmed, scale_m, hist.size - 1)
        n_keep = int(hist[v_lo:v_hi].sum())
        if n_keep < p.min_depth_pixels:
            return math.nan, math.inf
        keep = win >= v_lo
        keep &= win < v_hi
        z = win.astype(np.float64)
        z *= scale_m
        pu = z * self._row_u[v0:v1]
        side = pu > self._z0 - self._depth_off[2]
        side &= pu < self._z1 - self._depth_off[2]
        side &= keep
        if int(np.count_nonzero(side)) < p.min_depth_pixels:
            return math.nan, math.inf
        pr = z * self._col_r[u0:u1]
        pr += self._depth_off[0]
        pf = z * self._row_f[v0:v1]
        pf += self._depth_off[1]
        pr, pf = pr[side], pf[side]
        # Each surface point puts the axis (on the bearing's line) at the range that makes it one radius away.
        er, ef = math.sin(bearing), math.cos(bearing)
        along = pr * er + pf * ef
        lateral = pr * ef - pf * er
        lateral *= lateral
        np.subtract(self._radius ** 2, lateral, out=lateral)
        np.maximum(lateral, 0.0, out=lateral)
        np.sqrt(lateral, out=lateral)
        along += lateral
        rng = _median(along)
        zm = _hist_median_m(hist, v_lo, v_hi, scale_m)
        sigma_px = zm * zm * p.depth_subpixel_px / (d.fx_px * 0.050)
        var = p.depth_sigma_m ** 2 + sigma_px ** 2 * (math.pi / 2) / n_keep
        return rng, var


def _boxes(mask: np.ndarray) -> list[tuple[int, int, int, int]]:
    """Bounding boxes (x, y, w, h) of the mask's blobs. Contours, not connected components: on a sparse mask
    findContours is ~20x faster."""
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    return [cv2.boundingRect(cnt) for cnt in contours]


def search_window(det: Detection, margin_px: int) -> tuple[int, int, int, int]:
    """The colour-pixel window (u0, v0, u1, v1) where the barrel of ``det`` is looked for in the next frame: its
    box grown by ``margin_px`` on every side (frame to frame, a drifting car moves it by ~15 px at 60 Hz)."""
    half_w, half_h = 0.5 * det.box_w_px + margin_px, 0.5 * det.box_h_px + margin_px
    return (math.floor(det.box_u_px - half_w), math.floor(det.box_v_px - half_h),
            math.ceil(det.box_u_px + half_w) + 1, math.ceil(det.box_v_px + half_h) + 1)


def _median(a: np.ndarray) -> float:
    """np.median of a non-empty 1-D float array, by one partition (np.median's own overhead was a third of the
    depth step's cost; a partition on two indices costs three times one)."""
    n = a.size
    part = np.partition(a, n // 2)
    if n % 2:
        return float(part[n // 2])
    return 0.5 * (float(np.maximum.reduce(part[:n // 2])) + float(part[n // 2]))


def _near_median_range(zmed_m: float, scale_m: float, v_max: int) -> tuple[int, int]:
    """[v_lo, v_hi): the raw depth values v in [1, v_max] with ``|v * scale_m - zmed_m| < 0.1 + 0.05 zmed_m``, the
    pixels near the median (empty: v_lo == v_hi). The test is monotone on each side of the median, so the range is
    found by stepping from just outside its estimated ends, with the test itself deciding every value."""
    tol_m = 0.1 + 0.05 * zmed_m

    def near(v: int) -> bool:
        return abs(float(v) * scale_m - zmed_m) < tol_m

    mid = min(max(round(zmed_m / scale_m), 1), v_max)
    if not near(mid):
        return 1, 1  # the nearest value is out of tolerance (a scale coarser than 0.1 m a count): none is kept
    lo = min(max(math.floor((zmed_m - tol_m) / scale_m) - 1, 1), mid)
    while not near(lo):
        lo += 1
    hi = max(min(math.ceil((zmed_m + tol_m) / scale_m) + 1, v_max), mid)
    while not near(hi):
        hi -= 1
    return lo, hi + 1


def _hist_median_m(hist: np.ndarray, v_lo: int, v_hi: int, scale_m: float) -> float:
    """The median, in metres, of the raw depth values in [v_lo, v_hi) counted by ``hist`` (non-empty): exactly
    :func:`_median` of those pixels' ``value * scale_m`` (scaling is monotone, so the middle values are the same)."""
    cum = np.cumsum(hist[v_lo:v_hi])
    n = int(cum[-1])
    mid = v_lo + int(np.searchsorted(cum, n // 2, side="right"))  # the value of sorted element n // 2
    if n % 2:
        return float(mid) * scale_m
    below = v_lo + int(np.searchsorted(cum, n // 2 - 1, side="right"))
    return 0.5 * (float(below) * scale_m + float(mid) * scale_m)


def to_anchor_fix(det: Detection, frame: RgbdFrame, anchor_id: int = -1) -> AnchorFix:
    """The detection as the measurement the estimator fuses, stamped with the frame's times."""
    return AnchorFix(t_ns=frame.t_ns, t_recv_ns=frame.t_recv_ns, anchor_id=anchor_id, range_m=det.range_m,
                     bearing_rad=det.bearing_rad, range_var_m2=det.range_var_m2,
                     bearing_var_rad2=det.bearing_var_rad2, box_u_px=det.box_u_px, box_v_px=det.box_v_px,
                     box_w_px=det.box_w_px, box_h_px=det.box_h_px)
