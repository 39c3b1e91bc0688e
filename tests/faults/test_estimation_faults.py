"""The estimation rows of the fault matrix: ZED tracking loss and jump, D435i distractors, the anchor lost (5 s and
for good), every position source lost; and one known queue bug (strict xfail, see its reason).

Same set-up as tests/faults/test_sensor_faults.py: the shipped sim config, seed 1, drifting from 0.2 s, the fault
from ``START_S``. Each row asserts its reaction and latency (virtual time from the fault's start), that no tick
drove without a fresh estimate, that the run ends safe and that every delivered sample is accounted for.
"""

from __future__ import annotations

import math

from daemon_kit import DaemonRun, driven_without_fresh_estimate, nonfinite_commands, run_daemon, unaccounted
from fault_matrix import Row

from driftd.queue import MeasurementQueue
from hal.samples import AnchorFix

START_S = 3.0
POS_ERR_MAX_M = 0.05
HORIZON_S = 0.08  # the estimator sees a sample once it is this old: its verdict comes at least this late


def _safe_and_complete(r: DaemonRun) -> bool:
    """The checks every row makes; returns nothing_lost (asserted True)."""
    assert driven_without_fresh_estimate(r) == []
    assert nonfinite_commands(r) == []
    assert r.ends_safe()
    lost = unaccounted(r)
    assert lost == []
    return not lost


def _drift_held(r: DaemonRun, start_s: float, end_s: float) -> float:
    assert r.summary["faults"] == [], r.summary["faults"]
    assert r.daemon.cfg.component("queue").horizon_s == HORIZON_S
    assert r.modes_between(0.5, end_s) == {"drift"}
    errs = r.position_errors_m(start_s, end_s)
    assert errs and max(errs) < POS_ERR_MAX_M
    return max(errs)


def test_zed_tracking_lost_for_2_s_drifts_on_the_d435i(fault_row) -> None:
    r = run_daemon(6.5, [{"source": "zed", "kind": "tracking_loss", "start_s": START_S, "duration_s": 2.0}])
    err = _drift_held(r, START_S, 6.5)
    lost = r.outcomes("zed")["ignored.tracking_lost"]
    assert lost == 200 and r.summary["estimator"]["rejected"]["zed"] == lost  # 2 s at 100 Hz, all counted
    t = r.first_outcome("zed", "ignored.tracking_lost", after_s=START_S)
    assert t is not None and t - START_S < HORIZON_S + 0.05
    back = r.first_outcome("zed", "fused", after_s=START_S + 2.0)
    assert back is not None and back - (START_S + 2.0) < 0.2
    fault_row(Row("estimation", "ZED tracking lost 2 s (SEARCHING: pose frozen, tracking_ok false)",
                  f"the {lost} poses ignored as tracking_lost (counted as rejected); drift held on the D435i "
                  f"(position error <= {err * 100:.1f} cm); ZED fused again {back - START_S - 2.0:.2f} s after",
                  f"{t - START_S:.3f} s to the first ignored pose", _safe_and_complete(r), r.ends_safe()))


def test_zed_jump_of_half_a_metre_is_rejected_then_its_frame_reanchored(fault_row) -> None:
    r = run_daemon(6.5, [{"source": "zed", "kind": "jump", "start_s": START_S, "duration_s": 0.0, "magnitude": 0.5}])
    err = _drift_held(r, START_S, 6.5)
    est = r.daemon.pipeline.estimator
    run_len = est.p.zed_reframe_after_rejections
    c = r.outcomes("zed", START_S)
    # exactly one run of rejections (the jump), then the frame re-anchored on the anchor-held position and fused
    assert c["rejected"] == run_len and est.summary()["zed_reframes"] == 1
    first_rej = r.first_outcome("zed", "rejected", after_s=START_S)
    reanchored = r.first_outcome("zed", "fused", after_s=first_rej)
    assert first_rej - START_S < HORIZON_S + 0.05 and reanchored - START_S < 0.8
    fault_row(Row("estimation", "ZED jump 0.5 m (relocalised), for good",
                  f"{c['rejected']} poses rejected by the NIS gate, then the ZED frame re-anchored and fused "
                  f"again; drift held on the D435i (position error <= {err * 100:.1f} cm)",
                  f"{first_rej - START_S:.3f} s to the first rejection, {reanchored - START_S:.2f} s to re-anchored",
                  _safe_and_complete(r), r.ends_safe()))


def test_d435i_distractors_are_dropped_or_gated(fault_row) -> None:
    r = run_daemon(6.5, [{"source": "d435i", "kind": "outliers", "start_s": START_S, "duration_s": 2.0,
                          "magnitude": 0.5}])
    err = _drift_held(r, START_S, 6.5)
    distractors = r.daemon.devices["rgbd"].counters["distractors"]
    assert distractors >= 0.3 * 120  # p = 0.5 over 120 frames
    c = r.outcomes("d435i", START_S, START_S + 2.2)
    # Every fix is accounted for: fused (the anchor), rejected by the gate, or refused by the queue.
    rejected = c["rejected"]
    assert c["queue.duplicate"] == 0  # every fix of a frame reaches the estimator (the anchor and a distractor)
    assert c["fused"] >= 0.9 * 120
    fault_row(Row("estimation", "D435i distractors (a blue blob in view in 50 % of frames), 2 s",
                  f"{distractors} distractors: the detector's shape/size checks drop most, {rejected} fixes rejected "
                  f"by the gate, none refused by the queue (a frame's fixes share its time); drift held (position "
                  f"error <= {err * 100:.1f} cm)", "-", _safe_and_complete(r), r.ends_safe()))


def test_anchor_lost_for_5_s_drifts_on_the_zed_and_takes_the_anchor_back(fault_row) -> None:
    end = START_S + 5.0
    r = run_daemon(end + 1.5, [{"source": "d435i", "kind": "dropout", "start_s": START_S, "duration_s": 5.0}])
    err = _drift_held(r, START_S, end + 1.5)
    assert r.daemon.devices["rgbd"].counters["dropped"] == 300
    std = [math.sqrt(s.estimate.pos_var_m2) for s in r.steps if START_S <= r.t_s(s.t_ns) < end + 0.1]
    back = r.first_outcome("d435i", "fused", after_s=end)
    assert back is not None and back - end < 0.2
    after = r.outcomes("d435i", end, end + 1.5)
    assert set(after) <= {"queued", "fused"}  # the first fixes after 5 s of ZED alone pass the gate
    assert r.daemon.pipeline.estimator.resets == 0
    fault_row(Row("estimation", "anchor lost 5 s (D435i dropout)",
                  f"drift held on the ZED alone (position error <= {err * 100:.1f} cm, the estimate's own position "
                  f"std grew to {max(std) * 100:.0f} cm); the first fixes after it pass the gate (no reset)",
                  f"- (anchor fused again {back - end:.2f} s after)", _safe_and_complete(r), r.ends_safe()))


def test_anchor_lost_for_good_drifts_on_the_zed_until_the_position_is_uncertain(fault_row) -> None:
    # The estimate's position variance grows with the ZED frame's random walk (q_zed_xy_m2_s) once no anchor pins
    # it; position_uncertain stops the car when its std passes position_std_max_m. Shipped 0.3 m is ~70 s of ZED
    # alone; this row sets 0.08 m so the stop comes within seconds (same mechanism).
    std_max = 0.08
    r = run_daemon(12.0, [{"source": "d435i", "kind": "dropout", "start_s": START_S, "duration_s": 0.0}],
                   overrides={"controller": {"supervisor": {"position_std_max_m": std_max}}})
    sup = r.daemon.cfg.component("controller").supervisor
    q = r.daemon.cfg.component("estimator").q_zed_xy_m2_s
    stop = r.first_event("position_uncertain")
    assert stop is not None and str(stop.to_mode) == "stopping"
    t_stop = r.t_s(stop.t_ns)
    # drove on the ZED alone until then, the drift held
    assert r.modes_between(0.5, t_stop - 0.05) == {"drift"}
    errs = r.position_errors_m(START_S, t_stop)
    assert errs and max(errs) < POS_ERR_MAX_M
    # the std crossed the bound where the variance's growth rate says, then the debounce
    var = [(r.t_s(s.t_ns), s.estimate.pos_var_m2) for s in r.steps if START_S + 1.0 <= r.t_s(s.t_ns) < t_stop]
    (t1, v1), (t2, v2) = var[0], var[-1]
    rate = (v2 - v1) / (t2 - t1)
    assert 0.5 * q < rate < 2.0 * q
    crossed = next(t for t, v in var if v > std_max**2)
    assert 0.0 <= t_stop - crossed - sup.position_std_debounce_s <= 0.02
    assert driven_without_fresh_estimate(r) == [] and r.ends_safe()
    fault_row(Row("estimation", "anchor lost for good (D435i dropout)",
                  f"drift goes on on the ZED alone (position error <= {max(errs) * 100:.1f} cm) while the position "
                  f"variance grows {rate * 1000:.1f}e-3 m^2/s; std > position_std_max_m ({std_max} m in this row, "
                  f"0.3 m shipped: ~{0.09 / rate:.0f} s) for {sup.position_std_debounce_s} s -> position_uncertain, "
                  "controlled stop",
                  f"{t_stop - START_S:.2f} s to the stop", _safe_and_complete(r), r.ends_safe()))


def test_every_position_source_lost_stops_the_car(fault_row) -> None:
    r = run_daemon(8.5, [{"source": "d435i", "kind": "dropout", "start_s": START_S, "duration_s": 0.0},
                         {"source": "zed", "kind": "dropout", "start_s": START_S, "duration_s": 0.0}])
    sup = r.daemon.cfg.component("controller").supervisor
    ev = r.first_event("position_lost")
    assert ev is not None and str(ev.to_mode) == "stopping"
    trip = r.t_s(ev.t_ns) - START_S
    assert trip <= sup.position_lost_s + 0.05  # the last fix was true just before the start
    zero = next(r.t_s(s.t_ns) for s in r.steps if r.t_s(s.t_ns) > START_S and s.command.wheel_speed_rad_s == 0.0)
    assert zero - START_S < 1.0  # the ramp: 178 rad/s at 250 rad/s^2
    assert all(s.command.wheel_speed_rad_s == 0.0 for s in r.steps if r.t_s(s.t_ns) >= zero)
    # Without a position fix the estimate cannot see the car stop: the stop ends on its time-out, then latches.
    latched = next(e for e in r.events() if str(e.to_mode) == "fault")
    assert latched.reason == "position_lost"
    assert r.t_s(latched.t_ns) - r.t_s(ev.t_ns) <= sup.stop_timeout_s + 0.05
    assert r.summary["mode_final"] == "fault" and r.summary["faults"] == ["position_lost"]
    fault_row(Row("estimation", "every position source lost (ZED and D435i), for good",
                  "position_lost: controlled stop (wheels ramped to 0, steering centred), then fault (latched) "
                  "when the stop times out (the dead-reckoned speed cannot see the car stop); neutral out",
                  f"{trip:.2f} s to the stop, {zero - START_S:.2f} s to wheels 0, "
                  f"{r.t_s(latched.t_ns) - START_S:.1f} s to fault", _safe_and_complete(r), r.ends_safe()))


def test_every_fix_of_one_frame_reaches_the_estimator() -> None:
    q = MeasurementQueue()
    frame_ns = 1_000_000_000
    a = AnchorFix(frame_ns, frame_ns + 40_000_000, -1, 1.0, 0.10, 1e-4, 1e-5, 300.0, 200.0, 40.0, 60.0)
    b = AnchorFix(frame_ns, frame_ns + 40_000_000, -1, 2.5, -0.30, 1e-4, 1e-5, 120.0, 210.0, 16.0, 24.0)
    assert q.push(a, frame_ns + 40_000_000) is None
    assert q.push(b, frame_ns + 40_000_000) is None
