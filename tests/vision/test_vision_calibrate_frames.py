"""``driftd calibrate --frames DIR``: frames rendered by the simulator's D435i renderer at known ranges and bearings,
saved as the RealSense ``files:`` source reads them, give the fit ``driftd calibrate`` makes of their detections,
and HSV thresholds that admit the barrel and that check-config accepts."""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from vision_kit import anchor_at

from driftd import cli
from driftd.config import ConfigError, default_config_path, load
from driftd.perception import calibrate
from driftd.perception.anchor import AnchorDetector
from driftd.perception.calibrate import depth_blob_centre, fit_calibration, record_from_detection
from driftd.perception.calibrate_frames import DEPTH_BAND_M, calibrate_frames, suggest_hsv
from hal.samples import RgbdFrame
from hal.sim.render import BarrelRenderer, ImageBlob, RenderParams

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - CI's 3.10
    import tomli as tomllib

POSES = [(r, b) for r in (0.8, 1.0, 1.25, 1.6) for b in (-0.2, 0.0, 0.15)]
ANCHOR_BGR = (200, 80, 0)  # the config's default anchor colour, what the renderer draws


def _renderer() -> BarrelRenderer:
    return BarrelRenderer(params=RenderParams(image_noise_sigma=4.0, depth_subpixel_px=0.08, depth_hole_prob=0.02),
                          rng=np.random.default_rng(11))


def _capture(root: Path) -> list[tuple[np.ndarray, np.ndarray, float, float]]:
    """Frames at POSES plus one empty and one with a blue distractor, saved as color_/depth_NNNN.png with the CSV.
    Returns the barrel frames (colour, depth, range, bearing) as rendered."""
    ren = _renderer()
    shots = [(ren.render(0.0, 0.0, 0.0, [anchor_at(r, b)]), r, b) for r, b in POSES]
    empty = (ren.render(0.0, 0.0, 0.0, []), 1.0, 0.0)
    two = (ren.render(0.0, 0.0, 0.0, [anchor_at(1.0, 0.1)], [ImageBlob(120.0, 240.0, 60.0, 90.0)]), 1.0, 0.1)
    rows = ["file,range_m,bearing_rad"]
    for n, ((color, depth), r, b) in enumerate([*shots, empty, two], 1):
        assert cv2.imwrite(str(root / f"color_{n:04d}.png"), color)
        assert cv2.imwrite(str(root / f"depth_{n:04d}.png"), depth)
        rows.append(f"color_{n:04d}.png,{r},{b}")
    # As a spreadsheet exports it: a byte-order mark, spaces after the commas.
    (root / "measurements.csv").write_text("\ufeff" + "\n".join(rows).replace(",", ", ") + "\n", encoding="utf-8")
    return [(c, d, r, b) for (c, d), r, b in shots]


def test_the_frames_give_the_fit_of_their_detections(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    shots = _capture(tmp_path)
    assert calibrate.main(["--frames", str(tmp_path)]) == 0
    out, err = capsys.readouterr()
    assert "1 frame(s) with no detection, skipped: color_0013.png" in err
    assert "1 frame(s) with more than one detection, skipped: color_0014.png" in err
    # The records are those of the detector on the frames as rendered (PNG is lossless), depth pixels included.
    det = AnchorDetector()
    expected = []
    for color, depth, r, b in shots:
        frame = RgbdFrame(t_ns=0, t_recv_ns=0, frame_number=0, color_bgr=color, depth_z16=depth)
        (d,) = det.detect(frame)
        uv = depth_blob_centre(depth, r - DEPTH_BAND_M[0], r + DEPTH_BAND_M[1])
        expected.append(record_from_detection(d, r, b, uv))
    records_path = tmp_path / "detections.jsonl"
    written = [json.loads(line) for line in records_path.read_text().splitlines()]
    assert written == expected
    assert fit_calibration(expected) == calibrate_frames(tmp_path, det).calibration
    # ... and `driftd calibrate FILE` on the written records prints the same constants.
    assert calibrate.main([str(records_path)]) == 0
    assert out.startswith(capsys.readouterr().out)
    table = tomllib.loads(out)["detector"]
    assert table["range_model"] == "paper" and 200 < table["k1_prime_m_px"] < 230
    assert table["depth_au"] == pytest.approx(0.626, abs=0.02)


def test_the_suggested_hsv_admits_the_anchor_and_check_config_accepts_it(tmp_path: Path,
                                                                          capsys: pytest.CaptureFixture[str]) -> None:
    _capture(tmp_path)
    assert calibrate.main(["--frames", str(tmp_path)]) == 0
    snippet = capsys.readouterr().out
    hsv = {k: tomllib.loads(snippet)["detector"][k] for k in ("hue_lo", "hue_hi", "sat_min", "val_min")}
    anchor_hsv = cv2.cvtColor(np.uint8([[ANCHOR_BGR]]), cv2.COLOR_BGR2HSV)[0, 0]
    assert hsv["hue_lo"] <= anchor_hsv[0] <= hsv["hue_hi"]
    assert anchor_hsv[1] >= hsv["sat_min"] and anchor_hsv[2] >= hsv["val_min"]
    # Fitted to the barrel under this light: no wider than the defaults chosen by eye.
    assert hsv["hue_hi"] - hsv["hue_lo"] < 130 - 95 and hsv["sat_min"] >= 100
    # The barrel's median colour (printed for [[anchors]] color_bgr) is inside them too.
    median = re.search(r"color_bgr = \[(\d+), (\d+), (\d+)\]", snippet)
    assert median is not None
    median_hsv = cv2.cvtColor(np.uint8([[[int(c) for c in median.groups()]]]), cv2.COLOR_BGR2HSV)[0, 0]
    assert hsv["hue_lo"] <= median_hsv[0] <= hsv["hue_hi"] and median_hsv[1] >= hsv["sat_min"]
    car = tmp_path / "car.toml"
    car.write_text(f'extends = "{default_config_path()}"\n{snippet}')
    assert cli.main(["check-config", str(car)]) == 0
    # The check could fail: thresholds that miss the anchor's hue are refused.
    with pytest.raises(ConfigError, match="would never be detected"):
        load(car, {"detector": {"hue_lo": int(anchor_hsv[0]) + 1}})
    # With the suggested thresholds, the detector still finds the barrel in every frame it found it in.
    det = AnchorDetector(load(car).component("detector"))
    assert len(calibrate_frames(tmp_path, det).records) == len(POSES)


def test_suggest_hsv_takes_percentiles_and_margins() -> None:
    barrel = np.tile(np.uint8([[108, 200, 150]]), (990, 1))
    outliers = np.uint8([[20, 0, 0]] * 5 + [[170, 255, 255]] * 5)  # 1 %: edge blends, not the barrel
    s = suggest_hsv(np.concatenate([barrel, outliers]))
    assert (s.hue_lo, s.hue_hi, s.sat_min, s.val_min, s.n_pixels) == (103, 113, 175, 130, 1000)
    edge = suggest_hsv(np.array([[2, 10, 5], [178, 20, 9]], np.uint8))
    assert (edge.hue_lo, edge.hue_hi, edge.sat_min, edge.val_min) == (0, 180, 0, 0)


def _one_frame(root: Path, csv_rows: str, barrel: bool = True) -> None:
    color, _ = _renderer().render(0.0, 0.0, 0.0, [anchor_at(1.0, 0.0)] if barrel else [])
    cv2.imwrite(str(root / "color_0001.png"), color)
    (root / "measurements.csv").write_text("file,range_m,bearing_rad\n" + csv_rows)


@pytest.mark.parametrize(("setup", "match"), [
    (lambda d: None, "measurements.csv: cannot read"),
    (lambda d: _one_frame(d, "color_0002.png,1.0,0.0\n"), "color_0002.png: no such image"),
    (lambda d: _one_frame(d, ",1.0,0.0\n"), "measurements.csv:2: no file"),
    (lambda d: _one_frame(d, "color_0001.png,one,0.0\n"), "range_m must be a finite number, got 'one'"),
    (lambda d: (d / "measurements.csv").write_text("file,range\n"), "missing range_m, bearing_rad"),
    (lambda d: (_one_frame(d, "junk.png,1.0,0.0\n"), (d / "junk.png").write_bytes(b"not a png")),
     "junk.png: cannot read it as an image"),
    (lambda d: (_one_frame(d, "small.png,1.0,0.0\n"), cv2.imwrite(str(d / "small.png"), np.zeros((48, 64, 3),
                                                                                               np.uint8))),
     "64x48 image, the configured colour camera is 640x480"),
    (lambda d: _one_frame(d, "color_0001.png,1.0,0.0\n", barrel=False), "no frame has exactly one detection (1 none"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str], setup,
                                          match: str) -> None:
    setup(tmp_path)
    assert calibrate.main(["--frames", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("driftd calibrate: error: ") and err.count("\n") == 1
    assert match in err
    assert not (tmp_path / "detections.jsonl").exists()


def test_config_applies_to_frames_only(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert calibrate.main([str(tmp_path / "rec.jsonl"), "--config", str(default_config_path())]) == 2
    assert "--config applies to --frames only" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        calibrate.main(["rec.jsonl", "--frames", str(tmp_path)])
