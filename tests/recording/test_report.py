"""driftd report on a short recording: the four PNGs and a summary with every estimate's errors."""

from __future__ import annotations

import json

import pytest

from driftd.recording import report as rpt

pytest.importorskip("matplotlib")


def test_report_writes_the_figures_and_summary(rec_short, tmp_path, capsys):
    out = tmp_path / "rep"
    assert rpt.main([str(rec_short), "--out", str(out)]) == 0
    for name in rpt.FIGURES:
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000, name
    s = json.loads((out / "summary.json").read_text())
    assert set(s["radius_error_m"]) == {"truth", "zed_only", "d435i_only", "fused"}
    assert "drift start" in s["window"]  # 3 s is shorter than settle_s: the window falls back, and says so
    for name in ("zed_only", "d435i_only", "fused"):
        st = s["sideslip_error_rad"][name]
        assert st["n"] > 100 and 0.0 <= st["median"] < 0.2
    # The fused estimate is what the daemon drove on: its radius error is the recorded estimate's.
    assert s["radius_error_m"]["fused"]["median"] < 0.05


def test_shadow_cores_differ_from_the_fused_estimate(rec_short):
    d = rpt.collect(rec_short)
    sel, _ = rpt.window(d)
    errs = rpt.errors(d, sel)
    assert errs["zed_only"]["radius"].size == errs["fused"]["radius"].size > 100
    assert not (errs["zed_only"]["radius"] == errs["fused"]["radius"]).all()
    assert not (errs["d435i_only"]["sideslip"] == errs["fused"]["sideslip"]).all()
