"""Camera model: mount geometry, frames, the colour->depth correspondence, the default pitch."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hal.camera import (
    CameraMount,
    D435iRig,
    camera_to_heading,
    color_to_depth_affine,
    ground_to_heading,
    heading_to_camera,
)


def test_mount_lever_arm_in_ground_frame() -> None:
    m = CameraMount(right_m=0.05, fwd_m=0.15)
    # Facing north (psi = pi/2): forward is +Y, right is +X.
    x, y, heading = m.camera_xy_heading(1.0, 2.0, math.pi / 2)
    assert (x, y) == pytest.approx((1.05, 2.15))
    assert heading == pytest.approx(math.pi / 2)


def test_heading_frame_round_trip_and_axes() -> None:
    pitch = 0.4
    # The optical axis (0, 0, 1) points forward and up by the pitch.
    r, f, u = camera_to_heading(0.0, 0.0, 1.0, pitch)
    assert (r, f, u) == pytest.approx((0.0, math.cos(pitch), math.sin(pitch)))
    pts = np.random.default_rng(0).normal(size=(3, 20))
    back = heading_to_camera(*camera_to_heading(*pts, pitch), pitch)
    assert np.allclose(np.array(back), pts)
    # Ground: a point north of a camera facing east is on its left (negative R).
    assert ground_to_heading(0.0, 1.0, 0.0) == pytest.approx((-1.0, 0.0))


def test_color_to_depth_affine_is_exact_at_its_depth() -> None:
    rig = D435iRig()
    a_u, b_u, a_v, b_v = color_to_depth_affine(rig, 1.2)
    for x, y in ((0.1, -0.2), (-0.3, 0.05)):
        z = 1.2
        u_c = rig.color.cx_px + rig.color.fx_px * x / z
        v_c = rig.color.cy_px + rig.color.fy_px * y / z
        u_d = rig.depth.cx_px + rig.depth.fx_px * (x - rig.depth_offset_x_m) / z
        v_d = rig.depth.cy_px + rig.depth.fy_px * y / z
        assert a_u * u_c + b_u == pytest.approx(u_d, abs=1e-9)
        assert a_v * v_c + b_v == pytest.approx(v_d, abs=1e-9)
    # The colour and depth pixels of one point differ (different imagers): why a correspondence is needed.
    assert abs(b_u) > 50


def test_default_pitch_keeps_the_hanging_barrel_in_view() -> None:
    m, c = CameraMount(), D435iRig().color
    half_fov = math.atan(c.cy_px / c.fy_px)
    for rng in (0.8, 1.2):
        for fwd, up in ((rng - 0.15, 0.70), (rng + 0.15, 0.30)):  # near top rim, far bottom rim
            elev = math.atan2(up - m.height_m, fwd)
            assert abs(elev - m.pitch_rad) < half_fov - math.radians(2), (rng, fwd, up)
