"""Anchor detector: range and bearing over a sweep of poses, truncation, distractors, bad input, the fix."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from vision_kit import anchor_at, frame_of

from driftd.perception.anchor import AnchorDetector, DetectorParams, search_window, to_anchor_fix
from hal.samples import RgbdFrame
from hal.sim.render import ImageBlob

# The operating band (0.8-1.2 m on the paper's 1 m circle) and beyond; the barrel entirely in view.
SWEEP = [(r, b) for r in (0.8, 1.0, 1.2, 1.6, 2.0) for b in (-0.25, -0.1, 0.0, 0.15, 0.25)]


def test_range_and_bearing_over_a_sweep_noise_off(clean_renderer) -> None:
    det = AnchorDetector()
    fx = det.params.rig.color.fx_px
    for rng, bearing in SWEEP:
        found = det.detect(frame_of(clean_renderer, [anchor_at(rng, bearing)]))
        assert len(found) == 1, (rng, bearing)
        d = found[0]
        assert d.consistent and not d.truncated
        # Width alone: within ~1 px of width; depth: within 5 mm; fused: within 1 cm. Bearing within 2 px.
        assert abs(d.range_width_m - rng) < 1.2 * rng / d.box_w_px + 0.002, (rng, bearing, d)
        assert abs(d.range_depth_m - rng) < 0.005, (rng, bearing, d)
        assert abs(d.range_m - rng) < 0.01, (rng, bearing, d)
        assert abs(d.bearing_rad - bearing) < 2.0 / fx, (rng, bearing, d)
        assert d.range_var_m2 < d.range_width_var_m2  # fusing the depth helps


def test_bearing_is_positive_to_the_right(clean_renderer) -> None:
    det = AnchorDetector()
    right = det.detect(frame_of(clean_renderer, [anchor_at(1.0, 0.2)]))[0]
    assert right.bearing_rad > 0.15 and right.box_u_px > 320


def test_accuracy_with_noise_holes(noisy_renderer) -> None:
    det = AnchorDetector()
    errs, berrs = [], []
    for rng, bearing in SWEEP:
        found = det.detect(frame_of(noisy_renderer, [anchor_at(rng, bearing)]))
        assert found, (rng, bearing)
        errs.append(abs(found[0].range_m - rng))
        berrs.append(abs(found[0].bearing_rad - bearing))
    assert np.median(errs) < 0.01 and max(errs) < 0.03
    assert np.median(berrs) < 0.002 and max(berrs) < 0.005


def test_width_only_when_depth_is_missing(clean_renderer) -> None:
    det = AnchorDetector()
    f = frame_of(clean_renderer, [anchor_at(1.0, 0.0)])
    blind = RgbdFrame(f.t_ns, f.t_recv_ns, f.frame_number, f.color_bgr, np.zeros_like(f.depth_z16))
    d = det.detect(blind)[0]
    assert math.isnan(d.range_depth_m)
    assert d.range_m == d.range_width_m and d.range_var_m2 == d.range_width_var_m2
    assert abs(d.range_m - 1.0) < 0.01


def test_cut_by_the_side_is_rejected_or_flagged(clean_renderer) -> None:
    f = frame_of(clean_renderer, [anchor_at(1.0, 0.42)])  # its right edge is out of the image
    assert AnchorDetector().detect(f) == []
    kept = AnchorDetector(DetectorParams(keep_truncated=True)).detect(f)
    assert len(kept) == 1 and kept[0].truncated


def test_cut_at_the_top_keeps_its_width_and_is_flagged(clean_renderer) -> None:
    d = AnchorDetector().detect(frame_of(clean_renderer, [anchor_at(0.55, 0.0)]))
    assert len(d) == 1 and d[0].truncated
    assert abs(d[0].range_m - 0.55) < 0.01


def test_out_of_view_and_too_far_give_nothing(clean_renderer) -> None:
    det = AnchorDetector()
    assert det.detect(frame_of(clean_renderer, [anchor_at(1.0, math.pi)])) == []
    assert det.detect(frame_of(clean_renderer, [anchor_at(12.0, 0.35)])) == []


WRONG_SHAPES = [ImageBlob(150, 80, 160, 30, depth_m=2.0, ellipse=False),   # flat
                ImageBlob(560, 250, 10, 110, depth_m=1.5, ellipse=False),  # a pole
                ImageBlob(80, 400, 8, 8, depth_m=1.0),                     # a speck
                ImageBlob(520, 60, 90, 40, depth_m=3.0)]                   # a wide ellipse


def test_wrong_shape_distractors_are_rejected(clean_renderer) -> None:
    det = AnchorDetector()
    assert det.detect(frame_of(clean_renderer, [], WRONG_SHAPES)) == []
    found = det.detect(frame_of(clean_renderer, [anchor_at(1.0, 0.0)], WRONG_SHAPES))
    assert len(found) == 1 and abs(found[0].range_m - 1.0) < 0.01


def test_plausible_distractor_of_the_wrong_size_is_flagged_and_ranked_last(clean_renderer) -> None:
    # Barrel-shaped but 50 px wide (a barrel would be ~3.7 m away) at 1.5 m depth: width and depth disagree.
    fake = ImageBlob(120, 300, 50, 75, depth_m=1.5, ellipse=False)
    det = AnchorDetector()
    alone = det.detect(frame_of(clean_renderer, [], [fake]))
    assert len(alone) == 1 and not alone[0].consistent
    both = det.detect(frame_of(clean_renderer, [anchor_at(1.0, 0.15)], [fake]))
    assert len(both) == 2
    assert both[0].consistent and abs(both[0].range_m - 1.0) < 0.01
    assert both[0].score > both[1].score


def test_malformed_frames_are_clear_errors() -> None:
    det = AnchorDetector()
    ok_depth = np.zeros((480, 640), np.uint16)
    with pytest.raises(ValueError, match="color_bgr must be a 480x640x3 uint8"):
        det.detect(RgbdFrame(0, 0, 0, np.zeros((480, 640), np.uint8), ok_depth))
    with pytest.raises(ValueError, match="depth_z16 must be a 480x640 uint16"):
        det.detect(RgbdFrame(0, 0, 0, np.zeros((480, 640, 3), np.uint8), ok_depth.astype(np.float32)))
    for scale in (0.0, -0.001, float("nan")):
        with pytest.raises(ValueError, match="depth_scale_m must be a positive number"):
            det.detect(RgbdFrame(0, 0, 0, np.zeros((480, 640, 3), np.uint8), ok_depth, depth_scale_m=scale))
    with pytest.raises(ValueError, match="aspect_min"):
        AnchorDetector(DetectorParams(aspect_min=3.0, aspect_max=2.0))


def test_to_anchor_fix_carries_times_range_bearing_and_box(clean_renderer) -> None:
    f = frame_of(clean_renderer, [anchor_at(1.0, -0.1)], t_ns=123_000_000)
    d = AnchorDetector().detect(f)[0]
    fix = to_anchor_fix(d, f, anchor_id=0)
    assert (fix.t_ns, fix.t_recv_ns, fix.anchor_id) == (123_000_000, 163_000_000, 0)
    assert (fix.range_m, fix.bearing_rad, fix.range_var_m2) == (d.range_m, d.bearing_rad, d.range_var_m2)
    assert fix.box_w_px == d.box_w_px and fix.bearing_rad < 0


def test_paper_model_with_default_constants_is_close(clean_renderer) -> None:
    det = AnchorDetector(DetectorParams(range_model="paper"))
    for rng in (0.8, 1.0, 1.2):
        d = det.detect(frame_of(clean_renderer, [anchor_at(rng, 0.1)]))[0]
        assert abs(d.range_width_m - rng) < 0.05  # the first-order model, before calibration
        assert abs(d.bearing_rad - 0.1) < 0.01


def test_a_wrong_mount_pitch_shows_as_inconsistent(clean_renderer) -> None:
    p = DetectorParams()
    wrong = dataclasses.replace(p, mount=dataclasses.replace(p.mount, pitch_rad=p.mount.pitch_rad + 0.15))
    d = AnchorDetector(wrong).detect(frame_of(clean_renderer, [anchor_at(1.0, 0.0)]))[0]
    assert abs(d.range_width_m - d.range_depth_m) > 0.03


def test_the_window_search_finds_what_the_whole_frame_finds(noisy_renderer) -> None:
    det = AnchorDetector()
    for rng, bearing in SWEEP:
        f = frame_of(noisy_renderer, [anchor_at(rng, bearing)])
        whole = det.detect(f)
        near = search_window(whole[0], det.params.track_margin_px)
        assert det.detect(f, near) == whole, (rng, bearing)
        # A window a few pixels off the box still holds it; one that cuts it falls back to the whole frame.
        shifted = (near[0] + 20, near[1] + 20, near[2] + 20, near[3] + 20)
        assert det.detect(f, shifted) == whole, (rng, bearing)
        cut = (near[0], near[1], round(whole[0].box_u_px), near[3])
        assert det.detect(f, cut) == whole, (rng, bearing)


def test_the_window_search_misses_a_distractor_outside_it(clean_renderer) -> None:
    det = AnchorDetector()
    alone = det.detect(frame_of(clean_renderer, [anchor_at(1.0, 0.15)]))[0]
    fake = ImageBlob(120, 300, 50, 75, depth_m=1.5, ellipse=False)
    f = frame_of(clean_renderer, [anchor_at(1.0, 0.15)], [fake])
    assert len(det.detect(f)) == 2
    assert det.detect(f, search_window(alone, det.params.track_margin_px)) == [alone]


def test_an_empty_window_falls_back_to_the_whole_frame(clean_renderer) -> None:
    det = AnchorDetector()
    f = frame_of(clean_renderer, [anchor_at(1.0, 0.2)])
    assert det.detect(f, (0, 0, 100, 100)) == det.detect(f)


@pytest.mark.parametrize("anchors", [1, 2])
def test_the_pipeline_starts_the_next_search_at_a_lone_anchors_box(clean_renderer, anchors) -> None:
    from dataclasses import asdict

    from driftd.config import load
    from driftd.pipeline import Pipeline

    first = asdict(load(None).anchors[0])
    cfg = load(None, {"telemetry": {"enabled": False}, "anchors": [dict(first, x_m=9.0 + i) for i in range(anchors)]})
    pipe = Pipeline(cfg, 0)
    seen = []
    detect = pipe.detector.detect
    pipe.detector.detect = lambda frame, near=None: seen.append(near) or detect(frame, near)  # type: ignore[method-assign]
    for n in (1, 2):
        f = frame_of(clean_renderer, [anchor_at(1.0, 0.1 * n)])  # two different frames: neither reads as frozen
        pipe.detect_fixes(RgbdFrame(f.t_ns + n, f.t_recv_ns + n, n, f.color_bgr, f.depth_z16))
    assert seen[0] is None
    assert (seen[1] is not None) == (anchors == 1)
