"""The kit's judge on a clean run: it drives, it never drives blind, it ends safe."""

from __future__ import annotations

from daemon_kit import driven_without_fresh_estimate, run_daemon


def test_a_clean_run_drives_never_blind_and_ends_safe():
    r = run_daemon(6.0, seed=1)
    assert any(s.mode == "drift" for s in r.steps)
    assert driven_without_fresh_estimate(r) == []
    assert r.ends_safe() and r.summary["faults"] == []
