"""Calibration: recovers known constants from synthetic records; from rendered frames it fits a usable model."""

from __future__ import annotations

import io
import json
import math

import numpy as np
import pytest
from vision_kit import anchor_at, frame_of

from driftd.perception import calibrate
from driftd.perception.anchor import AnchorDetector, DetectorParams
from driftd.perception.calibrate import depth_blob_centre, fit_calibration, record_from_detection
from hal.camera import D435iRig, color_to_depth_affine


def _synthetic(n: int = 60, noise: float = 0.0, seed: int = 0) -> list[dict]:
    g = np.random.default_rng(seed)
    k1, k0, k2 = 210.0, -0.05, 0.0016
    recs = []
    for _ in range(n):
        rng = g.uniform(0.7, 2.5)
        u = g.uniform(60, 580)
        v = g.uniform(100, 400)
        recs.append({"box_u_px": u, "box_v_px": v, "box_w_px": k1 / (rng - k0) + noise * g.normal(),
                     "range_m": rng, "bearing_rad": k2 * (u - 320.0) + noise * 1e-3 * g.normal(),
                     "depth_u_px": 0.626 * u + 113.0 + noise * g.normal(), "depth_v_px": 0.626 * v + 88.0})
    return recs


def test_recovers_known_constants_exactly() -> None:
    cal = fit_calibration(_synthetic())
    assert cal.k1_prime_m_px == pytest.approx(210.0, rel=1e-9)
    assert cal.k1_offset_m == pytest.approx(-0.05, abs=1e-9)
    assert cal.k2_rad_px == pytest.approx(0.0016, rel=1e-9)
    assert (cal.depth_au, cal.depth_bu_px, cal.depth_av, cal.depth_bv_px) == pytest.approx((0.626, 113.0, 0.626, 88.0))
    assert cal.range_rms_m < 1e-9 and cal.n_records == 60 and cal.n_depth_records == 60


def test_recovers_constants_from_noisy_records() -> None:
    cal = fit_calibration(_synthetic(400, noise=0.5, seed=1))
    assert cal.k1_prime_m_px == pytest.approx(210.0, rel=0.01)
    assert cal.k2_rad_px == pytest.approx(0.0016, rel=0.01)
    assert 0 < cal.range_rms_m < 0.02


def test_bad_records_are_named() -> None:
    recs = _synthetic(5)
    with pytest.raises(ValueError, match="record 3: box_w_px must be a finite number"):
        fit_calibration([*recs[:2], {**recs[2], "box_w_px": math.nan}, *recs[3:]])
    with pytest.raises(ValueError, match="record 1: missing range_m"):
        fit_calibration([{"box_u_px": 1, "box_w_px": 2, "bearing_rad": 0}])
    with pytest.raises(ValueError, match="same box width"):
        fit_calibration([{**r, "box_w_px": 100.0} for r in recs])
    with pytest.raises(ValueError, match="at least 3"):
        fit_calibration(recs[:2])


def test_from_rendered_frames_the_fitted_paper_model_is_accurate(clean_renderer) -> None:
    det = AnchorDetector()
    recs = []
    poses = [(r, b) for r in (0.8, 0.9, 1.0, 1.1, 1.2, 1.4) for b in (-0.2, -0.05, 0.1, 0.2)]
    for rng, bearing in poses:
        f = frame_of(clean_renderer, [anchor_at(rng, bearing)])
        d = det.detect(f)[0]
        uv = depth_blob_centre(f.depth_z16, rng - 0.4, rng + 0.5)
        recs.append(record_from_detection(d, rng, bearing, uv))
    cal = fit_calibration(recs)
    # The depth correspondence comes out close to the nominal one for ~1 m.
    nominal = color_to_depth_affine(D435iRig(), 1.0)
    assert cal.depth_au == pytest.approx(nominal[0], abs=0.02)
    assert cal.depth_av == pytest.approx(nominal[2], abs=0.02)
    # The paper's d = k1'/w ignores that an off-axis barrel looks ~1/cos^2(alpha) wider: ~4 cm rms over +/-0.2 rad.
    assert cal.range_rms_m < 0.05 and cal.bearing_rms_rad < 0.002 and cal.depth_rms_px < 1.5
    paper = AnchorDetector(DetectorParams(range_model="paper", k1_prime_m_px=cal.k1_prime_m_px,
                                          k1_offset_m=cal.k1_offset_m, k2_rad_px=cal.k2_rad_px))
    for rng, bearing in ((0.95, 0.0), (1.05, -0.15), (1.25, 0.15)):
        f = frame_of(clean_renderer, [anchor_at(rng, bearing)])
        d = paper.detect(f)[0]
        assert abs(d.range_width_m - rng) < 0.06
        assert abs(d.bearing_rad - bearing) < 0.01
        geometric = det.detect(f)[0]
        assert abs(geometric.range_width_m - rng) < abs(d.range_width_m - rng) + 0.005


def test_cli_prints_a_toml_snippet_and_fails_cleanly(tmp_path, capsys) -> None:
    path = tmp_path / "rec.jsonl"
    path.write_text("# recorded in the lab\n" + "\n".join(json.dumps(r) for r in _synthetic(10)) + "\n")
    assert calibrate.main([str(path)]) == 0
    out = capsys.readouterr().out
    assert "[detector]" in out and 'range_model = "paper"' in out and "k1_prime_m_px = 210" in out
    import sys
    if sys.version_info >= (3, 11):
        import tomllib
        table = tomllib.loads(out)["detector"]
        assert table["k2_rad_px"] == pytest.approx(0.0016)
        from driftd.config import from_table
        cfg = from_table({"detector": table, "commands": {"allow_unauthenticated": True}})
        assert cfg.component("detector").range_model == "paper"
    bad = tmp_path / "bad.jsonl"
    bad.write_text(json.dumps(_synthetic(1)[0]) + "\n{not json\n")
    assert calibrate.main([str(bad)]) == 2
    assert f"{bad}:2: not JSON" in capsys.readouterr().err
    assert calibrate.main([str(tmp_path / "missing.jsonl")]) == 2
    assert "cannot read" in capsys.readouterr().err


def test_cli_reads_stdin(monkeypatch, capsys) -> None:
    monkeypatch.setattr("sys.stdin", io.StringIO("\n".join(json.dumps(r) for r in _synthetic(6))))
    assert calibrate.main(["-", "--no-offset"]) == 0
    assert "k1_offset_m = 0" in capsys.readouterr().out
