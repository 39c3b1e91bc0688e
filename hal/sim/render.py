"""Cheap rendering of the D435i's colour and z16 depth images of hanging barrels (vertical cylinders).

Contract: :meth:`BarrelRenderer.render` returns a fresh ``(color_bgr, depth_z16)`` pair, 640x480 by default: colour
H x W x 3 uint8 BGR from the colour camera, depth H' x W' uint16 from the depth camera (``depth_scale_m`` 0.001:
millimetres **along the depth camera's optical axis**, 0 = no data), both from one camera pose in the ground frame.
With every noise option off the geometry is exact: the colour silhouette is the projection of a 64-sided prism
(within 0.1 px of the cylinder at 1 m) and every depth pixel is the ray-cast distance to the cylinder (side or cap).

Why it is cheap (~0.8 ms a pair on a loaded 2-core VM, ``bench/bench_vision.py``):

- the background (floor below the horizon, a plain room above) and its depth depend only on the camera's height and
  pitch, not on its position or yaw: they are computed once and copied per frame;
- a barrel's colour is drawn as its front-facing prism faces with ``cv2.fillConvexPoly`` (faces of a convex body
  seen from outside do not overlap, so no z-buffer is needed), shaded per face;
- its depth is ray-cast only inside its bounding box, from per-pixel ray directions precomputed for the pitch
  (a slab intersection: side and caps at once);
- noise comes from precomputed pools read at a random offset (drawing 900 k normals per frame would cost 10 ms),
  and colour noise is added only where something was drawn, on one of a few precomputed noisy backgrounds.

Distractors are image-space blobs (:class:`ImageBlob`): blue things that are not the anchor, with a depth.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from hal.camera import CameraMount, D435iRig, color_to_depth_affine, ground_to_heading
from hal.params import param

_SIDES = 64
_BANDS = (0.55, 0.85)  # shading bands: where the side faces the camera by more than these cosines
_SHIFT = 4  # fillConvexPoly sub-pixel bits: vertices to 1/16 px
_NEAR_M = 0.05
_BG_VARIANTS = 8  # noisy backgrounds (colour, floor depth) to pick from per frame
_FRESH_ROWS = 4  # rows of fresh colour noise in a frame with nothing drawn
_IR_BASELINE_M = 0.050  # D435i left-right imager baseline: sets the stereo depth noise
_K = np.arange(_SIDES)
# Edges of the prism (bottom ring vertices 0..N-1, top ring N..2N-1): bottom ring, top ring, verticals.
_EDGE_A = np.concatenate([_K, _K + _SIDES, _K])
_EDGE_B = np.concatenate([(_K + 1) % _SIDES, (_K + 1) % _SIDES + _SIDES, _K + _SIDES])
_QUARTER_TURN = np.array([-1j, 1j])  # indexed by "counter-clockwise": the inward quarter turn of an edge


@dataclass(frozen=True, slots=True)
class Cylinder:
    """A vertical cylinder in the ground frame (the shape of hal.anchors.AnchorSpec, which works as well)."""

    x_m: float
    y_m: float
    bottom_height_m: float = 0.30
    height_m: float = 0.40
    diameter_m: float = 0.30
    color_bgr: tuple[int, int, int] = (200, 80, 0)


@dataclass(frozen=True, slots=True)
class ImageBlob:
    """A distractor drawn straight into the colour image (centre, full size in colour pixels) at ``depth_m``."""

    u_px: float
    v_px: float
    w_px: float
    h_px: float
    color_bgr: tuple[int, int, int] = (200, 40, 0)
    depth_m: float = 2.0
    ellipse: bool = True


@dataclass(frozen=True, slots=True)
class RenderParams:
    image_noise_sigma: float = param(0.0, ge=0.0, le=50.0, doc="colour noise, standard deviation in 8-bit levels")
    depth_subpixel_px: float = param(0.0, ge=0.0, le=2.0,
                                     doc="stereo disparity noise (D435i ~0.08): depth sigma = z^2 s / (fx B)")
    depth_hole_prob: float = param(0.0, ge=0.0, le=1.0, doc="probability that a barrel depth pixel has no data")
    depth_min_m: float = param(0.28, ge=0.0, le=5.0, doc="nearer than this: no depth (the D435i's min-Z at 640x480)")
    depth_max_m: float = param(6.0, gt=0.0, le=65.0, doc="farther than this: no depth (unmodelled room beyond)")


class BarrelRenderer:
    """Renders from one fixed camera height and pitch (``mount``); position and yaw change per call.

    ``rng`` seeds the noise (a seeded ``np.random.Generator``; only used when a noise option is on).
    """

    def __init__(self, mount: CameraMount | None = None, rig: D435iRig | None = None,
                 params: RenderParams | None = None, rng: np.random.Generator | None = None) -> None:
        self.mount = mount or CameraMount()
        self.rig = rig or D435iRig()
        self.params = params or RenderParams()
        self.rng = rng if rng is not None else np.random.default_rng(0)
        pitch = self.mount.pitch_rad
        self._cos_p, self._sin_p = math.cos(pitch), math.sin(pitch)
        c, d = self.rig.color, self.rig.depth
        # Depth camera origin in the colour camera's heading frame (R, F, U).
        ox, oy, oz = self.rig.depth_offset_x_m, self.rig.depth_offset_y_m, self.rig.depth_offset_z_m
        self._depth_off = (ox, oy * self._sin_p + oz * self._cos_p, -oy * self._cos_p + oz * self._sin_p)
        self._affine = color_to_depth_affine(self.rig)
        # Per-pixel depth rays in the heading frame: d = (x, y sin + cos, -y cos + sin) for (x, y, 1).
        xs, ys = d.pixel_grid()
        self._ray_r = np.ascontiguousarray(xs, dtype=np.float32)
        self._ray_f = (ys * self._sin_p + self._cos_p).astype(np.float32)
        self._ray_u = (-ys * self._cos_p + self._sin_p).astype(np.float32)
        # The cast works in horizontal distance h along each ray: unit horizontal direction (hr, hf), h -> height
        # h * tan(elevation), h -> depth (mm) h * 1000 / |horizontal part of (x, y, 1)|.
        s = np.hypot(xs.astype(np.float64), ys * self._sin_p + self._cos_p)
        up = -ys.astype(np.float64) * self._cos_p + self._sin_p
        self._ray_hr = (xs / s).astype(np.float32)
        self._ray_hf = ((ys * self._sin_p + self._cos_p) / s).astype(np.float32)
        self._ray_mm = (1000.0 / s).astype(np.float32)
        with np.errstate(divide="ignore"):
            self._ray_cot = (s / up).astype(np.float32)  # inf on the horizon row
        # Whether each depth row looks up (+1), down (-1) or along the horizon (0): orders the cap planes' h.
        self._row_up = np.sign(up[:, 0]).astype(np.int8)
        self._bg_color = self._background_color()
        self._bg_depth = self._background_depth()
        ang = 2.0 * np.pi * (np.arange(_SIDES) + 0.5) / _SIDES
        # Vertices at the radius that makes the prism's mean width equal to the cylinder's.
        self._ring_scale = 2.0 / (1.0 + math.cos(math.pi / _SIDES))
        self._ring_cos, self._ring_sin = np.cos(ang), np.sin(ang)
        mid = 2.0 * np.pi * (np.arange(_SIDES) + 1.0) / _SIDES
        self._face_cos, self._face_sin = np.cos(mid), np.sin(mid)
        self._pools_ready = False
        self._last_variant = 0
        self._h, self._w = c.height_px, c.width_px
        # The depth cast's temporaries, reused frame to frame (cache-warm, no allocation): see _scratch.
        self._scratch_bufs = [np.empty(d.height_px * d.width_px, np.float32) for _ in range(4)]

    # ------------------------------------------------------------------------------------------ precomputation

    def _background_color(self) -> np.ndarray:
        """A grey floor below the horizon (darker far away), a plain light room above."""
        c = self.rig.color
        xs, ys = c.pixel_grid()
        up = -ys * self._cos_p + self._sin_p
        horiz = np.hypot(xs, ys * self._sin_p + self._cos_p)
        elev = np.arctan2(up, horiz)
        img = np.empty((c.height_px, c.width_px, 3), np.float32)
        floor = up < 0
        dist = np.where(floor, self.mount.height_m / np.maximum(-up, 1e-6) * horiz, 0.0)
        floor_level = 60.0 + 50.0 * np.exp(-dist / 2.0)
        room_level = 150.0 + 60.0 * np.clip(elev / (np.pi / 2), 0, 1)
        level = np.where(floor, floor_level, room_level)
        for ch, tint in enumerate((0.92, 1.0, 1.05)):  # warm grey, not blue
            img[..., ch] = level * tint
        return np.clip(img, 0, 255).astype(np.uint8)

    def _background_depth(self) -> np.ndarray:
        """Depth of the floor where the depth camera sees it, 0 elsewhere (nothing within range)."""
        h = self.mount.height_m + self._depth_off[2]
        with np.errstate(divide="ignore"):
            t = np.where(self._ray_u < 0, h / np.maximum(-self._ray_u, 1e-9), 0.0)
        return self._to_z16(t)

    def _to_z16(self, t: np.ndarray) -> np.ndarray:
        p = self.params
        ok = (t >= p.depth_min_m) & (t <= p.depth_max_m)
        return np.where(ok, np.rint(t * 1000.0), 0).astype(np.uint16)

    def _make_pools(self) -> None:
        p, rng = self.params, self.rng
        hw = self._h * self._w
        if p.image_noise_sigma > 0:
            noise = rng.normal(0.0, p.image_noise_sigma, hw * 3 + 65536)
            self._pool_pos = np.clip(noise, 0, 255).astype(np.uint8)
            self._pool_neg = np.clip(-noise, 0, 255).astype(np.uint8)
            # A few noisy versions of the background: per frame only the drawn region gets fresh noise.
            self._bg_color_variants = [self._noisy_color(self._bg_color.copy()) for _ in range(_BG_VARIANTS)]
        # Stereo noise pre-scaled for depth in mm (t_mm += t_mm^2 k / 1000 g) and the hole mask, as pools.
        k = p.depth_subpixel_px / (self.rig.depth.fx_px * _IR_BASELINE_M)
        self._pool_gauss = rng.standard_normal(hw + 65536).astype(np.float32)
        self._pool_gk = (self._pool_gauss * np.float32(k / 1000.0)).astype(np.float32)
        self._pool_gk_max = float(np.abs(self._pool_gk).max())
        self._pool_unif = rng.random(hw + 65536).astype(np.float32)
        self._pool_keep = self._pool_unif >= np.float32(p.depth_hole_prob)
        # A few noisy versions of the floor's depth: the detector never looks at it, so variety is enough.
        self._bg_depth_variants = [self._bg_depth]
        if p.depth_subpixel_px > 0 or p.depth_hole_prob > 0:
            t = self._bg_depth.astype(np.float32) * 0.001
            self._bg_depth_variants = [
                self._noisy_depth(t, self._bg_depth > 0) for _ in range(_BG_VARIANTS)]
        self._pools_ready = True

    def _pool_slice(self, pool: np.ndarray, size: int) -> np.ndarray:
        off = int(self.rng.integers(0, pool.size - size))
        return pool[off:off + size]

    def _pool_block(self, pool: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
        return self._pool_slice(pool, math.prod(shape)).reshape(shape)

    def _noisy_color(self, img: np.ndarray) -> np.ndarray:
        """``img`` (uint8, any shape, may be a view) with colour noise added in place, saturating."""
        cv2.add(img, self._pool_block(self._pool_pos, img.shape), dst=img)
        cv2.subtract(img, self._pool_block(self._pool_neg, img.shape), dst=img)
        return img

    def _noisy_depth(self, t: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """``t`` (m, float32) with stereo noise and holes where ``valid``, as z16."""
        p = self.params
        if p.depth_subpixel_px > 0:
            k = p.depth_subpixel_px / (self.rig.depth.fx_px * _IR_BASELINE_M)
            t = t + (t * t) * (k * self._pool_slice(self._pool_gauss, t.size).reshape(t.shape))
        z = np.where(valid, self._to_z16(t), 0).astype(np.uint16)
        if p.depth_hole_prob > 0:
            z[self._pool_slice(self._pool_unif, t.size).reshape(t.shape) < p.depth_hole_prob] = 0
        return z

    # ---------------------------------------------------------------------------------------------- rendering

    def render_car(self, x_m: float, y_m: float, psi_rad: float, anchors: Iterable[Any],
                   blobs: Sequence[ImageBlob] = ()) -> tuple[np.ndarray, np.ndarray]:
        """Render from the camera on a car at ground pose (x, y, psi)."""
        cx, cy, heading = self.mount.camera_xy_heading(x_m, y_m, psi_rad)
        return self.render(cx, cy, heading, anchors, blobs)

    def render(self, cam_x_m: float, cam_y_m: float, heading_rad: float, anchors: Iterable[Any],
               blobs: Sequence[ImageBlob] = ()) -> tuple[np.ndarray, np.ndarray]:
        """Render from a colour camera centre at ground (x, y) and the mount's height, looking along ``heading``."""
        p = self.params
        noisy = p.image_noise_sigma > 0 or p.depth_subpixel_px > 0 or p.depth_hole_prob > 0
        if noisy and not self._pools_ready:
            self._make_pools()
        items = []
        for a in anchors:
            r, f = ground_to_heading(a.x_m - cam_x_m, a.y_m - cam_y_m, heading_rad)
            z0 = a.bottom_height_m - self.mount.height_m
            items.append((math.hypot(r, f), r, f, z0, z0 + a.height_m, 0.5 * a.diameter_m, a))
        items.sort(key=lambda it: -it[0])  # far first: painter's order
        if p.image_noise_sigma > 0:
            # Never the previous frame's variant: with nothing drawn, a repeat would be a byte-identical frame,
            # which the pipeline rightly reads as a frozen camera (a real sensor's noise never repeats).
            variants = self._bg_color_variants
            self._last_variant = (self._last_variant + 1 + int(self.rng.integers(len(variants) - 1))) % len(variants)
            color = variants[self._last_variant].copy()
            # The region drawn into is reset to the clean background, drawn, then given its own noise.
            box = self._color_region([self._bbox(self.rig.color, r, f, z0, z1, rad, 0)
                                      for _, r, f, z0, z1, rad, _ in items], blobs)
            if box is not None:
                win = (slice(box[2], box[3]), slice(box[0], box[1]))
                color[win] = self._bg_color[win]
            else:
                # Nothing drawn: a band of fresh noise, so that no two frames are byte-identical even when
                # delivered out of order (a real sensor's noise never repeats; a repeat reads as a frozen camera).
                r0 = int(self.rng.integers(self._h - _FRESH_ROWS + 1))
                band = slice(r0, r0 + _FRESH_ROWS)
                color[band] = self._noisy_color(self._bg_color[band].copy())
        else:
            color, box = self._bg_color.copy(), None
        if noisy:
            variants = self._bg_depth_variants
            depth = variants[int(self.rng.integers(len(variants)))].copy()
        else:
            depth = self._bg_depth.copy()
        for i, (_, r, f, z0, z1, rad, a) in enumerate(items):
            self._draw_cylinder(color, r, f, z0, z1, rad, a.color_bgr)
            self._cast_cylinder(depth, r, f, z0, z1, rad, noisy, zbuffer=i > 0)
        for b in blobs:
            self._draw_blob(color, depth, b)
        if box is not None:
            self._noisy_color(color[win])
        return color, depth

    def _color_region(self, boxes: list[tuple[int, int, int, int] | None],
                      blobs: Sequence[ImageBlob]) -> tuple[int, int, int, int] | None:
        """One colour-image box [u0, u1) x [v0, v1) around everything drawn (None: nothing)."""
        boxes = [b for b in boxes if b is not None]
        for b in blobs:
            boxes.append((math.floor(b.u_px - b.w_px / 2) - 2, math.ceil(b.u_px + b.w_px / 2) + 3,
                          math.floor(b.v_px - b.h_px / 2) - 2, math.ceil(b.v_px + b.h_px / 2) + 3))
        if not boxes:
            return None
        u0, v0 = max(min(b[0] for b in boxes), 0), max(min(b[2] for b in boxes), 0)
        u1, v1 = min(max(b[1] for b in boxes), self._w), min(max(b[3] for b in boxes), self._h)
        return (u0, u1, v0, v1) if u0 < u1 and v0 < v1 else None

    def _draw_cylinder(self, img: np.ndarray, r: float, f: float, z0: float, z1: float, radius: float,
                       color_bgr: Sequence[int]) -> None:
        rv = radius * self._ring_scale
        ring_r = r + rv * self._ring_cos
        ring_f = f + rv * self._ring_sin
        # Both rims in the camera frame, (2, N) = [bottom/top, k] (heading_to_camera, inlined for two rims at once).
        up = np.array([[z0], [z1]])
        vy = ring_f * self._sin_p - up * self._cos_p
        vz = ring_f * self._cos_p + up * self._sin_p
        zmin, zmax = float(np.minimum.reduce(vz, axis=None)), float(np.maximum.reduce(vz, axis=None))
        if zmax < _NEAR_M:
            return
        clip = zmin < _NEAR_M
        # Side face k spans vertices k and k+1; it faces the camera when its outward normal points at the camera.
        face_r = r + radius * self._face_cos
        face_f = f + radius * self._face_sin
        facing = self._face_cos * face_r + self._face_sin * face_f
        front = facing < 0
        cosang = -facing / np.maximum(np.hypot(face_r, face_f), 1e-9)
        np.maximum(cosang, 0.0, out=cosang)
        np.minimum(cosang, 1.0, out=cosang)
        cap = 0 if z0 > 0 else (1 if z1 < 0 else None)  # the bottom cap shows from below, the top from above
        cap_color = None if cap is None else _shade(color_bgr, 0.4 if cap == 0 else 0.8)
        if clip:
            # Rare (the car under the barrel): each front face clipped at the near plane, filled on its own.
            verts = np.stack([np.broadcast_to(ring_r, vz.shape), vy, vz], axis=-1)
            for k in np.nonzero(front)[0]:
                k1 = (k + 1) % _SIDES
                color = _shade(color_bgr, 0.45 + 0.55 * float(cosang[k]))
                self._fill_clipped(img, verts[[0, 0, 1, 1], [k, k1, k1, k]], color)
            if cap_color is not None:
                self._fill_clipped(img, verts[cap], cap_color)
            return
        c = self.rig.color
        uv = np.empty((2, _SIDES, 2))  # (bottom/top, k, u/v)
        uv[..., 0] = c.cx_px + c.fx_px * ring_r / vz
        uv[..., 1] = c.cy_px + c.fy_px * vy / vz
        polys, fills = [], []  # drawn in this order, inset together (one _fixed_many call)
        if np.count_nonzero(front):
            # The silhouette in the edge shade, then nested brighter bands where the side faces the camera more
            # (head-light Lambert shading in three fills instead of one per face).
            polys.append(cv2.convexHull(uv.reshape(-1, 2).astype(np.float32))[:, 0, :].astype(np.float64))
            fills.append((True, _shade(color_bgr, 0.5)))
            for level in _BANDS:
                run = cosang > level
                n_run = int(np.count_nonzero(run))
                if n_run == 0 or n_run == _SIDES:
                    continue
                k0 = int(np.argmax(run & ~np.concatenate((run[-1:], run[:-1]))))  # first face (np.roll: 5x slower)
                ks = (k0 + np.arange(n_run + 1)) % _SIDES  # vertices bounding faces k0..k0+n-1
                polys.append(np.concatenate([uv[0, ks], uv[1, ks[::-1]]]))
                fills.append((False, _shade(color_bgr, 0.45 + 0.55 * level + 0.1)))
        if cap_color is not None:
            polys.append(uv[cap])
            fills.append((True, cap_color))
        for pts, (convex, color) in zip(_fixed_many(polys), fills, strict=True):
            if convex:
                cv2.fillConvexPoly(img, pts, color, cv2.LINE_8, _SHIFT)
            else:
                cv2.fillPoly(img, [pts], color, cv2.LINE_8, _SHIFT)

    def _project(self, pts: np.ndarray) -> np.ndarray:
        """Colour-camera pixel coordinates (float) of camera-frame points (z > 0)."""
        c = self.rig.color
        out = np.empty((len(pts), 2))
        out[:, 0] = c.cx_px + c.fx_px * pts[:, 0] / pts[:, 2]
        out[:, 1] = c.cy_px + c.fy_px * pts[:, 1] / pts[:, 2]
        return out

    def _fill_clipped(self, img: np.ndarray, poly: np.ndarray, color: tuple[float, ...]) -> None:
        poly = _clip_near(poly)
        if len(poly) >= 3:
            cv2.fillPoly(img, [_fixed(self._project(poly))], color, cv2.LINE_8, _SHIFT)

    def _bbox(self, cam: Any, r: float, f: float, z0: float, z1: float, radius: float,
              margin: int = 1) -> tuple[int, int, int, int] | None:
        """Columns/rows [u0, u1) x [v0, v1) of ``cam``'s image that can see the cylinder (None: none), for a cylinder
        given relative to that camera's centre in the heading frame; ``margin`` pixels of slack on each side."""
        cp, sp = self._cos_p, self._sin_p
        rr = r + radius * self._ring_cos  # the true rims (the prism's vertices are slightly outside: margin)
        ff = f + radius * self._ring_sin
        up = np.array([[z0], [z1]])
        y = ff * sp - up * cp  # (2, N): bottom and top rim, camera optical frame
        z = ff * cp + up * sp
        x = rr  # broadcast against the (2, N) rims
        zmin, zmax = float(z.min()), float(z.max())
        if zmax < _NEAR_M:
            return None
        if zmin < _NEAR_M:
            # The hull's vertices in front plus where its edges cross the near plane bound what can be seen.
            pts = np.stack([np.broadcast_to(x, z.shape).ravel(), y.ravel(), z.ravel()], axis=1)
            zz = pts[:, 2]
            za, zb = zz[_EDGE_A] - _NEAR_M, zz[_EDGE_B] - _NEAR_M
            cross = za * zb < 0
            s = (za[cross] / (za[cross] - zb[cross]))[:, None]
            extra = pts[_EDGE_A[cross]] + s * (pts[_EDGE_B[cross]] - pts[_EDGE_A[cross]])
            pts = np.concatenate([pts[zz >= _NEAR_M], extra])
            x, y, z = pts[:, 0], pts[:, 1], pts[:, 2]
        u = x / z
        v = y / z
        u0 = max(math.floor(cam.cx_px + cam.fx_px * float(u.min())) - margin, 0)
        u1 = min(math.ceil(cam.cx_px + cam.fx_px * float(u.max())) + margin + 1, cam.width_px)
        v0 = max(math.floor(cam.cy_px + cam.fy_px * float(v.min())) - margin, 0)
        v1 = min(math.ceil(cam.cy_px + cam.fy_px * float(v.max())) + margin + 1, cam.height_px)
        if u0 >= u1 or v0 >= v1:
            return None
        return u0, u1, v0, v1

    def _scratch(self, i: int, shape: tuple[int, int]) -> np.ndarray:
        """Temporary float32 buffer ``i`` (0-3) of the depth cast as a ``shape`` array (at most the depth image)."""
        return self._scratch_bufs[i][:shape[0] * shape[1]].reshape(shape)

    def _cast_cylinder(self, depth: np.ndarray, r: float, f: float, z0: float, z1: float, radius: float,
                       noisy: bool, zbuffer: bool) -> None:
        """Ray-cast one closed cylinder into ``depth`` (z16), inside its bounding box only.

        Slab method in horizontal distance h along each ray: the ray is inside the infinite cylinder for
        h in [b - q, b + q] (b = the axis's projection on the ray's horizontal direction, q^2 = b^2 - (r^2 + f^2 -
        radius^2)) and between the cap planes for h in [z0 cot(el), z1 cot(el)]; the first hit is the larger lower
        bound when it does not exceed the smaller upper bound. A side and either cap in ~15 array passes.
        """
        # Everything relative to the depth camera's origin.
        r -= self._depth_off[0]
        f -= self._depth_off[1]
        z0 -= self._depth_off[2]
        z1 -= self._depth_off[2]
        box = self._bbox(self.rig.depth, r, f, z0, z1, radius)
        if box is None:
            return
        u0, u1, v0, v1 = box
        win = (slice(v0, v1), slice(u0, u1))
        cot = self._ray_cot[win]
        shape = (v1 - v0, u1 - u0)
        b = cv2.addWeighted(self._ray_hr[win], r, self._ray_hf[win], f, 0.0, dst=self._scratch(0, shape))
        q = cv2.multiply(b, b, dst=self._scratch(1, shape))
        q -= np.float32(r * r + f * f - radius * radius)
        rows = self._row_up[v0:v1]
        # nan marks a miss and fails every comparison below: a ray that passes the cylinder (q^2 < 0), or one along
        # the horizon row when a cap plane is at the camera's height (inf * 0).
        with np.errstate(invalid="ignore"):
            np.sqrt(q, out=q)
            h_out = np.add(b, q, out=self._scratch(2, shape))
            h = b
            h -= q
            if rows.min() > 0:
                lo = np.multiply(cot, np.float32(z0), out=self._scratch(1, shape))
                hi = np.multiply(cot, np.float32(z1), out=self._scratch(3, shape))
            elif rows.max() < 0:
                lo = np.multiply(cot, np.float32(z1), out=self._scratch(1, shape))
                hi = np.multiply(cot, np.float32(z0), out=self._scratch(3, shape))
            else:
                a0, a1 = cot * np.float32(z0), cot * np.float32(z1)
                lo, hi = np.minimum(a0, a1), np.maximum(a0, a1)
            np.minimum(h_out, hi, out=h_out)
            if r * r + f * f < radius * radius and z0 < 0 < z1:
                h = h_out  # the camera inside the barrel (never in a real run): its inside, where each ray leaves
                hit = h > 0
            else:
                np.maximum(h, lo, out=h)
                hit = h <= h_out
                # In front of the camera: implied when both cap planes bound h from below by a positive amount (the
                # usual case, a barrel hanging above a camera that looks up), a pass otherwise.
                if not ((rows.min() > 0 and z0 > 1e-6) or (rows.max() < 0 and z1 < -1e-6)):
                    hit &= h > 0
        if not hit.any():
            return
        t = h
        t *= self._ray_mm[win]  # mm along the depth camera's axis
        p = self.params
        noise = noisy and p.depth_subpixel_px > 0
        if noise:
            tmp = cv2.multiply(t, t, dst=self._scratch(1, shape))
            tmp *= self._pool_block(self._pool_gk, t.shape)
            t += tmp
        # Every point of the cylinder has an axis depth in [(f - R) cos + min(z) sin, (f + R) cos + max(z) sin]; the
        # noise moves it by at most t^2 max|g k|. Inside the camera's range as a whole: no per-pixel check needed.
        zc0, zc1 = sorted((z0 * self._sin_p, z1 * self._sin_p))
        t_lo = 1000.0 * ((f - radius) * self._cos_p + zc0)
        t_hi = 1000.0 * ((f + radius) * self._cos_p + zc1)
        slack = t_hi * self._pool_gk_max if noise else 0.0
        holes = noisy and p.depth_hole_prob > 0
        if t_lo * (1.0 - slack) > p.depth_min_m * 1000.0 + 1.0 and t_hi * (1.0 + slack) < p.depth_max_m * 1000.0 - 1.0:
            ok = hit & self._pool_block(self._pool_keep, t.shape) if holes else hit
        else:
            ok = t >= np.float32(p.depth_min_m * 1000.0)
            ok &= t <= np.float32(p.depth_max_m * 1000.0)
            ok &= hit
            if holes:
                ok &= self._pool_block(self._pool_keep, t.shape)
        roi = depth[win]
        if zbuffer:
            # Against another anchor already drawn (0 = nothing there); the barrel is always in front of the floor.
            hit &= (roi == 0) | (t < roi)
            ok &= hit
        # A hit is 0 (no data) unless in range and not a hole; OpenCV's masked saturating cast rounds to nearest like
        # np.rint and, unlike numpy, ignores the nan/inf of the pixels it does not write.
        np.copyto(roi, 0, where=hit)
        cv2.add(t, 0.0, dst=roi, mask=ok.view(np.uint8), dtype=cv2.CV_16U)

    def _draw_blob(self, color: np.ndarray, depth: np.ndarray, b: ImageBlob) -> None:
        col = tuple(float(ch) for ch in b.color_bgr)
        center = (round(b.u_px), round(b.v_px))
        axes = (max(round(b.w_px / 2), 1), max(round(b.h_px / 2), 1))
        if b.ellipse:
            cv2.ellipse(color, center, axes, 0.0, 0.0, 360.0, col, -1)
        else:
            cv2.rectangle(color, (center[0] - axes[0], center[1] - axes[1]),
                          (center[0] + axes[0], center[1] + axes[1]), col, -1)
        a_u, b_u, a_v, b_v = color_to_depth_affine(self.rig, b.depth_m)
        d = self.rig.depth
        ud0 = int(max(a_u * (b.u_px - b.w_px / 2) + b_u, 0))
        ud1 = int(min(a_u * (b.u_px + b.w_px / 2) + b_u + 1, d.width_px))
        vd0 = int(max(a_v * (b.v_px - b.h_px / 2) + b_v, 0))
        vd1 = int(min(a_v * (b.v_px + b.h_px / 2) + b_v + 1, d.height_px))
        if ud0 < ud1 and vd0 < vd1:
            roi = depth[vd0:vd1, ud0:ud1]
            mm = round(b.depth_m * 1000)
            roi[(roi == 0) | (roi > mm)] = mm


def _shade(color_bgr: Sequence[int], k: float) -> tuple[float, float, float]:
    """``color_bgr`` scaled by ``k``, as OpenCV's fill colour (numpy on three numbers costs more than this)."""
    b, g, r = color_bgr
    return float(b) * k, float(g) * k, float(r) * k


def _clip_near(poly: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman clip of a convex camera-frame polygon (N x 3) to z >= the near plane."""
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        a_in, b_in = a[2] >= _NEAR_M, b[2] >= _NEAR_M
        if a_in:
            out.append(a)
        if a_in != b_in:
            s = (_NEAR_M - a[2]) / (b[2] - a[2])
            out.append(a + s * (b - a))
    return np.asarray(out).reshape(-1, 3)


def _fixed(uv: np.ndarray) -> np.ndarray:
    """A float pixel polygon as OpenCV fixed-point vertices, inset so that the fill covers exactly the pixels whose
    centres are inside it (a camera pixel more than half covered).

    OpenCV's fill covers every pixel within half a pixel of the polygon (column ``round(x)`` for an edge at ``x``):
    drawn as is, a barrel would come out a pixel too wide. Each vertex moves inward by the half-pixel square's
    support along its normal, ``0.5 (|n_x| + |n_y|)``, divided by the cosine of half the corner's turn.
    """
    return _fixed_many([uv])[0]


def _fixed_many(polys: Sequence[np.ndarray]) -> list[np.ndarray]:
    """:func:`_fixed` of several polygons (N_i x 2 float arrays) in one pass: the numpy calls, not the vertices,
    are what a frame's few polygons cost."""
    if not polys:
        return []
    sizes_list = [len(p) for p in polys]
    bounds = [0, *itertools.accumulate(sizes_list)]
    sizes = np.array(sizes_list)
    starts = np.array(bounds[:-1])
    uv = np.concatenate(polys).astype(np.float64, copy=False)
    z = uv[:, 0] + 1j * uv[:, 1]
    first = np.repeat(starts, sizes)
    n_of = np.repeat(sizes, sizes)
    local = np.arange(len(z)) - first
    nxt = first + (local + 1) % n_of
    prv = first + (local - 1) % n_of
    e = z[nxt] - z  # edge k: vertex k -> k + 1
    area2 = np.add.reduceat((np.conj(z) * z[nxt]).imag, starts)
    sign = _QUARTER_TURN[(np.repeat(area2, sizes) > 0).view(np.uint8)]  # a quarter turn towards the inside
    n_next = sign * e / np.maximum(np.abs(e), 1e-12)  # inward unit normal of the edge after each vertex
    n_prev = n_next[prv]
    nv = n_prev + n_next
    nv /= np.maximum(np.abs(nv), 1e-12)
    cos_half = np.maximum((nv * np.conj(n_next)).real, 0.5)
    shift = nv * (0.5 * (np.abs(nv.real) + np.abs(nv.imag)) / cos_half)
    if min(sizes_list) < 3:
        shift[np.repeat(sizes < 3, sizes)] = 0.0  # a point or a segment: nothing to inset
    z = z + shift
    out = np.empty((len(z), 2))
    out[:, 0], out[:, 1] = z.real, z.imag
    out *= 1 << _SHIFT
    np.rint(out, out=out)
    np.maximum(out, -2**28, out=out)
    np.minimum(out, 2**28, out=out)
    fixed = out.astype(np.int32)
    return [fixed[a:b] for a, b in itertools.pairwise(bounds)]  # np.split: 5x slower for a few parts
