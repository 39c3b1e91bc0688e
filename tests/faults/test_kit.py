"""The kit's judge on a clean run: it drives, it never drives blind, it ends safe, and its ledger balances."""

from __future__ import annotations

from daemon_kit import driven_without_fresh_estimate, nonfinite_commands, run_daemon, unaccounted


def test_a_clean_run_drives_never_blind_and_ends_safe():
    r = run_daemon(6.0, seed=1)
    assert any(s.mode == "drift" for s in r.steps)
    assert driven_without_fresh_estimate(r) == []
    assert r.ends_safe() and r.summary["faults"] == []
    assert nonfinite_commands(r) == []
    # The ledger: every delivered sample accounted for, and the trace agrees with the counters.
    assert unaccounted(r) == []
    assert len(r.truth) == len(r.steps)
    assert r.first_outcome("zed", "fused") is not None and r.first_outcome("zed", "queue.") is None
    assert r.outcomes("gyro")["fused"] == r.summary["estimator"]["fused"]["gyro"]
    errs = r.position_errors_m(1.0)
    assert errs and max(errs) < 0.05
    # A sample the counters lose is reported: pretend the ZED driver delivered one more than reached the queue.
    r.daemon.devices["pose"].counters["samples"] += 1
    assert any(p.startswith("zed: device delivered") for p in unaccounted(r))
