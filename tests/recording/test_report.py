"""driftd report: the figures in every format, the summary with every estimate's errors, each error taken against
the reference of that moment (a scripted mid-run set_reference), the marks, and the seed, window and N on each
figure."""

from __future__ import annotations

import json

import numpy as np
import pytest
from recordings import MOVE_AT_S, MOVE_TO_X_M

from driftd.recording import report as rpt

pytest.importorskip("matplotlib")

MAGIC = {"png": b"\x89PNG\r\n\x1a\n", "pdf": b"%PDF", "svg": b"<?xml"}


def test_report_writes_the_figures_and_summary(rec_short, tmp_path, capsys):
    out = tmp_path / "rep"
    assert rpt.main([str(rec_short), "--out", str(out)]) == 0
    for stem in rpt.FIGURES:
        data = (out / f"{stem}.png").read_bytes()
        assert data.startswith(MAGIC["png"]) and len(data) > 10_000, stem
    s = json.loads((out / "summary.json").read_text())
    assert s["figures"] == [f"{stem}.png" for stem in rpt.FIGURES]
    assert set(s["radius_error_m"]) == {"truth", "zed_only", "d435i_only", "fused"}
    assert "drift start" in s["window"]  # 3 s is shorter than settle_s: the window falls back, and says so
    for name in ("zed_only", "d435i_only", "fused"):
        st = s["sideslip_error_rad"][name]
        assert st["n"] > 100 and 0.0 <= st["median"] < 0.2
    # The fused estimate is what the daemon drove on: its radius error is the recorded estimate's.
    assert s["radius_error_m"]["fused"]["median"] < 0.05


def test_every_format_asked_for_is_written_with_the_seed_window_and_n_on_each_figure(rec_short, tmp_path):
    out = tmp_path / "rep"
    assert rpt.main([str(rec_short), "--out", str(out), "--format", "png,pdf,svg"]) == 0
    for stem in rpt.FIGURES:
        for fmt, magic in MAGIC.items():
            assert (out / f"{stem}.{fmt}").read_bytes().startswith(magic), (stem, fmt)
        svg = (out / f"{stem}.svg").read_text()  # text stays text in the SVG: the footer can be read back
        assert "seed 1" in svg and "window t = 0." in svg and "N = " in svg, stem
    summary = json.loads((out / "summary.json").read_text())
    assert len(summary["figures"]) == 3 * len(rpt.FIGURES)


def test_a_bad_format_is_refused_naming_the_choices(rec_short, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        rpt.main([str(rec_short), "--out", str(tmp_path), "--format", "png,jpg"])
    assert exc.value.code == 2
    assert "give one or more of png, pdf, svg" in capsys.readouterr().err


def test_the_caption_names_the_seed_the_window_and_n(rec_short):
    d = rpt.collect(rec_short)
    sel, _ = rpt.window(d)
    t = d["t_s"][sel]
    text = rpt.caption(d, sel)
    assert f"seed {d['seed']}" in text and f"window t = {t[0]:.1f}-{t[-1]:.1f} s" in text
    assert f"N = {int(sel.sum())} ticks" in text


def test_errors_are_against_the_reference_of_each_moment_after_a_mid_run_move(rec_moved):
    d = rpt.collect(rec_moved)
    sel, _ = rpt.window(d)
    t = d["t_s"]
    before, after = t < MOVE_AT_S, t > MOVE_AT_S + 0.02
    assert (d["target"]["x"][before] == 0.0).all() and (d["target"]["x"][after] == MOVE_TO_X_M).all()
    active_x = d["ref"]["x"]
    assert (active_x[before] == 0.0).all() and 0.05 < active_x[-1] < MOVE_TO_X_M  # at the planner's rate
    x, y = d["truth"]["x"][sel], d["truth"]["y"][sel]
    tracking = rpt.errors(d, sel)["truth"]["radius"]
    assert tracking.size == sel.sum()
    pre = before[sel]  # before the command: against the centre of then, (0, 0), exactly
    assert (tracking[pre] == np.abs(np.hypot(x[pre], y[pre]) - 1.0)).all() and pre.sum() > 200
    # This short run is still settling from its start (a 5 cm swing); the final reference applied to the whole run
    # (the old report) made the same drift a 0.35 m error.
    final = np.abs(np.hypot(x - MOVE_TO_X_M, y) - 1.0)
    assert np.median(tracking) < 0.06 and np.median(final) > 0.25


def test_mode_and_reference_changes_are_marked(rec_moved):
    d = rpt.collect(rec_moved)
    marks = rpt.marks(d)
    assert [m["label"] for m in marks if m["kind"] == "mode"] == ["armed", "drift"]
    [ref] = [m for m in marks if m["kind"] == "reference"]
    assert ref["label"] == f"set_reference: centre (0, 0) -> ({MOVE_TO_X_M:g}, 0) m"
    assert MOVE_AT_S <= ref["t_s"] < MOVE_AT_S + 0.02  # the first tick after the command
    d["marks"] = marks
    sel, _ = rpt.window(d)
    assert len(rpt.stretches(d, sel)) == 2  # one magnified trajectory panel before the move, one after


def test_shadow_cores_differ_from_the_fused_estimate(rec_short):
    d = rpt.collect(rec_short)
    sel, _ = rpt.window(d)
    errs = rpt.errors(d, sel)
    assert errs["zed_only"]["radius"].size == errs["fused"]["radius"].size > 100
    assert not (errs["zed_only"]["radius"] == errs["fused"]["radius"]).all()
    assert not (errs["d435i_only"]["sideslip"] == errs["fused"]["sideslip"]).all()


def test_the_magnified_trajectory_draws_a_millimetre_of_a_steady_drift_large_enough_to_see():
    rng = np.random.default_rng(1)
    err_m = rng.normal(0.0, 0.002, 5000)  # the steady drift's radial error: a few mm
    err_m[:50] = 0.012  # the window's first seconds
    k, step_mm = rpt.zoom(err_m, 1.0)
    assert k * 1e-3 >= 0.02  # 1 mm drawn as 2 cm or more of a 1 m circle
    assert k * np.percentile(np.abs(err_m), 95) <= 0.3  # the 95th percentile stays within 30 % of r0
    assert step_mm in (1.0, 2.0, 5.0)


def test_a_recording_without_truth_gets_the_figures_of_its_estimate(rec_short, tmp_path, monkeypatch):
    read = rpt.read_recording

    def without_truth(path):
        rec = read(path)
        rec.messages.pop("/truth")
        return rec

    monkeypatch.setattr(rpt, "read_recording", without_truth)
    s = rpt.report(rec_short, tmp_path)
    assert s["figures"] == ["trajectory.png", "errors.png", "timeseries.png"]
    assert "radius_error_m" not in s and "no truth" in s["note"]
