"""Renderer: exact geometry with noise off, occlusion, clipping, distractors, seeded noise."""

from __future__ import annotations

import math

import numpy as np
import pytest
from vision_kit import anchor_at

from hal.camera import CameraMount, D435iRig, heading_to_camera
from hal.sim.render import BarrelRenderer, Cylinder, ImageBlob, RenderParams


def _blue_mask(color: np.ndarray) -> np.ndarray:
    b, g, r = (color[..., i].astype(int) for i in range(3))
    return (b > 40) & (b > g + 25) & (b > r + 25)


def _projected_edges(rng: float, bearing: float, mount: CameraMount, radius: float = 0.15,
                     heights: tuple[float, float] = (0.30, 0.70)) -> tuple[float, float]:
    """Left/right u of the cylinder by dense sampling of both rims (independent of the renderer's code)."""
    c = D435iRig().color
    phi = np.linspace(0, 2 * np.pi, 20000)
    ar, af = rng * math.sin(bearing), rng * math.cos(bearing)
    us = []
    for h in heights:
        x, _, z = heading_to_camera(ar + radius * np.cos(phi), af + radius * np.sin(phi), h - mount.height_m,
                                    mount.pitch_rad)
        us.append(c.cx_px + c.fx_px * x / z)
    u = np.concatenate(us)
    return float(u.min()), float(u.max())


@pytest.mark.parametrize(("rng", "bearing"), [(0.8, 0.0), (1.0, 0.2), (1.0, -0.25), (1.2, 0.1), (2.0, -0.3)])
def test_barrel_width_and_centre_column_match_the_pinhole_projection(clean_renderer, rng, bearing) -> None:
    color, _ = clean_renderer.render(0.0, 0.0, 0.0, [anchor_at(rng, bearing)])
    cols = np.nonzero(_blue_mask(color).any(axis=0))[0]
    left, right = _projected_edges(rng, bearing, clean_renderer.mount)
    width_px = cols.max() - cols.min() + 1  # covered pixel centres lie inside the silhouette
    assert width_px == pytest.approx(right - left, abs=1.0)
    assert 0.5 * (cols.min() + cols.max()) == pytest.approx(0.5 * (left + right), abs=1.0)
    assert cols.min() == pytest.approx(left + 0.5, abs=1.0)


@pytest.mark.parametrize(("rng", "bearing"), [(0.8, 0.1), (1.0, 0.0), (1.5, -0.2)])
def test_depth_pixels_lie_on_the_cylinder_and_give_the_range(clean_renderer, rng, bearing) -> None:
    rig, mount = clean_renderer.rig, clean_renderer.mount
    _, depth = clean_renderer.render(0.0, 0.0, 0.0, [anchor_at(rng, bearing)])
    d = rig.depth
    vs, us = np.nonzero((depth > 0) & (depth < 3000))
    vs, us = vs[vs < 400], us[vs < 400]  # the floor shows in the bottom rows
    z = depth[vs, us] * 0.001
    from hal.camera import camera_to_heading
    pr, pf, pu = camera_to_heading(z * (us - d.cx_px) / d.fx_px, z * (vs - d.cy_px) / d.fy_px, z, mount.pitch_rad)
    pr = pr + rig.depth_offset_x_m  # depth origin -> colour camera
    ar, af = rng * math.sin(bearing), rng * math.cos(bearing)
    radial = np.hypot(pr - ar, pf - af)
    height = pu + mount.height_m
    on_side = height < 0.695
    # Every depth pixel is on the barrel: the side at one radius (mm rounding), the bottom cap at 0.30 m.
    assert np.all(np.abs(radial[on_side & (height > 0.305)] - 0.15) < 0.003)
    assert np.all(np.abs(height[radial < 0.14] - 0.30) < 0.003)
    assert np.all((height > 0.297) & (height < 0.703))
    # The median horizontal distance of the front surface's middle strip: the range minus one radius, within 2 cm.
    ahead = np.abs(np.arctan2(pr, pf) - bearing) < 0.02
    assert float(np.median(np.hypot(pr, pf)[ahead & on_side])) == pytest.approx(rng - 0.15, abs=0.02)


def test_nearer_barrel_hides_the_farther_one_in_colour_and_depth(clean_renderer) -> None:
    near = anchor_at(1.0, 0.0)
    far = Cylinder(3.0, 0.0, bottom_height_m=0.2, height_m=1.2, diameter_m=0.6, color_bgr=(0, 0, 200))
    color, depth = clean_renderer.render(0.0, 0.0, 0.0, [near, far])
    color2, depth2 = clean_renderer.render(0.0, 0.0, 0.0, [far, near])  # order of the list does not matter
    assert np.array_equal(color, color2) and np.array_equal(depth, depth2)
    # The middle of the near barrel is blue and about 1 m deep; the red one shows beside it.
    assert _blue_mask(color)[300, 320]
    assert 0.8 < depth[260, 320] * 0.001 < 1.1
    red = (color[..., 2] > 100) & (color[..., 0] < 60)
    assert red.any()


def test_out_of_view_and_behind_give_the_background(clean_renderer) -> None:
    bg_color, bg_depth = clean_renderer.render(0.0, 0.0, 0.0, [])
    for a in (Cylinder(-1.0, 0.0), Cylinder(0.0, 2.0), Cylinder(40.0, 0.0)):
        color, depth = clean_renderer.render(0.0, 0.0, 0.0, [a])
        assert np.array_equal(color, bg_color) and np.array_equal(depth, bg_depth)


def test_under_the_barrel_is_clipped_not_crashed() -> None:
    # A wide barrel reaching behind the camera: part of it is behind the near plane and must be clipped.
    r = BarrelRenderer(params=RenderParams(depth_min_m=0.0))
    big = Cylinder(0.15, 0.0, diameter_m=0.6)
    color, depth = r.render(0.0, 0.0, 0.0, [big])
    mask = _blue_mask(color)
    assert mask.sum() > 50_000
    assert mask[0].all()  # it fills the top of the view
    hit = depth[:400] > 0
    assert hit[:100].mean() > 0.9
    assert np.all(depth[:400][hit] <= 1500)


def test_near_barrel_depth_is_a_hole_below_min_z() -> None:
    r = BarrelRenderer(params=RenderParams(depth_min_m=0.5))
    _, depth = r.render(0.0, 0.0, 0.0, [anchor_at(0.45, 0.0)])
    assert not np.any((depth[:400] > 0) & (depth[:400] < 500))


def test_blob_distractor_is_drawn_with_its_depth(clean_renderer) -> None:
    color, depth = clean_renderer.render(0.0, 0.0, 0.0, [], [ImageBlob(100, 120, 60, 20, depth_m=2.0)])
    mask = _blue_mask(color)
    assert mask[120, 100] and not mask[120, 200]
    assert np.any(depth == 2000)


def test_noise_is_seeded_and_of_the_configured_size() -> None:
    params = RenderParams(image_noise_sigma=4.0, depth_subpixel_px=0.08, depth_hole_prob=0.05)
    frames = [BarrelRenderer(params=params, rng=np.random.default_rng(3)).render(0, 0, 0, [anchor_at(1, 0)])
              for _ in range(2)]
    assert np.array_equal(frames[0][0], frames[1][0]) and np.array_equal(frames[0][1], frames[1][1])
    clean = BarrelRenderer().render(0, 0, 0, [anchor_at(1, 0)])
    diff = frames[0][0].astype(int) - clean[0].astype(int)
    assert 3.0 < diff[:100].std() < 5.0  # the background away from saturation
    barrel = (clean[1][:400] > 0) & (clean[1][:400] < 1500)
    noisy = frames[0][1][:400][barrel]
    holes = float(np.mean(noisy == 0))
    assert 0.03 < holes < 0.07
    err_mm = noisy[noisy > 0].astype(int) - clean[1][:400][barrel][noisy > 0].astype(int)
    # Stereo noise at ~1 m: z^2 * 0.08 / (385 * 0.05) ~ 4 mm.
    assert 2.5 < err_mm.std() < 6.5


def test_an_empty_view_never_repeats_a_frame_byte_for_byte():
    """With no barrel in view only the background's noise varies; a repeat would read as a frozen camera."""
    r = BarrelRenderer(params=RenderParams(image_noise_sigma=3.0), rng=np.random.default_rng(0))
    frames = [r.render(0.0, 0.0, 0.0, [])[0] for _ in range(40)]
    # Not only consecutive frames: a reordering fault delivers frame k after k + 3 (seen in the soak run).
    stride = frames[0].reshape(-1)[::97].size  # the pipeline's frozen-frame fingerprint
    prints = {frame.reshape(-1)[::97].tobytes() for frame in frames}
    assert stride > 0 and len(prints) == len(frames)
