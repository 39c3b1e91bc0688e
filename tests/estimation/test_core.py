"""EstimatorCore on synthetic steady-drift data: accuracy, source comparison, drift, outliers, bad data."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from estim_synth import T0_NS, SynthConfig, generate, run_core

from driftd.estimation.core import EstimatorCore, EstimatorParams
from hal.samples import ActuatorFeedback, AnchorFix, GyroSample, PoseSample
from hal.units import NS_PER_S


@pytest.fixture(scope="module")
def scaled_run():
    # a 2 % visual-odometry scale error: the shape error the anchor exists to correct (frame drift alone does not
    # change a circle's radius, so without it ZED-only fits the radius as well as the fusion)
    return generate(SynthConfig(duration_s=20.0, seed=1, zed_scale=1.02))


@pytest.fixture(scope="module")
def errors(scaled_run):
    out = {}
    for name, p in (
        ("fused", EstimatorParams()),
        ("zed", EstimatorParams(use_anchor=False)),
        ("anchor", EstimatorParams(use_zed=False)),
        ("paper", EstimatorParams(model="paper")),
    ):
        core = EstimatorCore(p)
        out[name] = (run_core(scaled_run, core), core)
    return out


def med(a):
    return float(np.nanmedian(a))


def test_fused_meets_the_accuracy_targets(errors):
    e, core = errors["fused"]
    assert len(e.pos) > 1500
    assert med(e.pos) <= 0.03
    assert med(e.radius) <= 0.05
    assert med(e.beta) <= 0.008
    assert core.counters["zed"]["rejected"] <= 5 and core.counters["d435i"]["rejected"] <= 5


def test_fused_beats_each_source_alone(errors):
    fused, zed, anchor = errors["fused"][0], errors["zed"][0], errors["anchor"][0]
    assert med(fused.radius) < med(zed.radius) and med(fused.radius) < med(anchor.radius)
    assert med(fused.pos) < med(zed.pos)
    assert med(fused.beta) <= med(anchor.beta)


def test_paper_model_runs_and_tracks(errors):
    e, core = errors["paper"]
    assert core.model.name == "paper" and core.initialised
    assert med(e.pos) <= 0.05 and med(e.radius) <= 0.05 and med(e.beta) <= 0.05


def test_zed_drift_is_absorbed_by_the_frame_offsets():
    run = generate(SynthConfig(duration_s=125.0, seed=2, zed_drift_m_per_min=0.05, zed_drift_deg_per_min=1.0))
    e = run_core(run, EstimatorCore(), eval_period_ns=100_000_000)
    first = med(e.pos[(e.t_s >= 3) & (e.t_s < 63)])
    last = med(e.pos[e.t_s >= 65])
    assert last <= 1.5 * first
    assert last <= 0.03


def test_outliers_are_rejected_about_as_often_as_injected():
    run = generate(SynthConfig(duration_s=20.0, seed=3, zed_outlier_frac=0.05, anchor_outlier_frac=0.05))
    core = EstimatorCore()
    e = run_core(run, core)
    for source, key in (("zed", "zed_outliers"), ("d435i", "anchor_outliers")):
        injected, rejected = run.injected[key], core.counters[source]["rejected"]
        assert injected > 30
        assert 0.85 * injected <= rejected <= 1.1 * injected + 3, (source, injected, rejected)
    assert med(e.pos) <= 0.03 and med(e.beta) <= 0.008


def test_bad_samples_are_ignored_and_counted_never_raised():
    run = generate(SynthConfig(duration_s=8.0, seed=4, nonfinite_frac=0.02, tracking_lost_frac=0.03))
    core = EstimatorCore()
    outcomes = [core.fuse(m) for m in run.measurements]
    assert set(outcomes) <= {"fused", "rejected", "ignored"}
    reasons = core.ignore_reasons
    for source, n in run.injected["nonfinite"].items():
        assert reasons.get(f"{source}.non_finite", 0) == n
    assert reasons["zed.tracking_lost"] == run.injected["tracking_lost"] > 0
    total = sum(sum(c.values()) for c in core.counters.values())
    assert total == len(run.measurements)
    t = run.measurements[-1].t_ns
    assert core.fuse(GyroSample(t - NS_PER_S, t, 0.1)) == "ignored" and reasons["gyro.out_of_order"] == 1
    assert core.fuse(AnchorFix(t + 1, t + 1, 7, 1.0, 0.0, 1e-4, 1e-5)) == "ignored"
    assert core.fuse(AnchorFix(t + 2, t + 2, 0, -1.0, 0.0, 1e-4, 1e-5)) == "ignored"
    assert core.fuse(ActuatorFeedback(t + 3, t + 3, 100.0, 0.1)) == "ignored"
    assert core.estimate(t + 3).valid
    with pytest.raises(TypeError, match="not a measurement"):
        core.fuse("pose")


def test_estimate_before_initialisation_is_invalid():
    core = EstimatorCore()
    assert not core.estimate(T0_NS).valid
    assert core.fuse(PoseSample(T0_NS, T0_NS, 0.0, 0.0, 0.0, 0.0, True)) == "ignored"
    assert core.ignore_reasons == {"zed.not_initialised": 1}


def test_unlabelled_fixes_are_associated_to_the_right_anchor():
    anchors = ((0.0, 0.0), (2.5, 0.4))
    run = generate(SynthConfig(duration_s=12.0, seed=5, anchors=anchors, report_anchor_id=False, fov_half_rad=0.8))
    truth_ids = generate(SynthConfig(duration_s=12.0, seed=5, anchors=anchors, fov_half_rad=0.8))
    assert all(m.anchor_id == -1 for m in run.measurements if isinstance(m, AnchorFix))
    expected = np.bincount([m.anchor_id for m in truth_ids.measurements if isinstance(m, AnchorFix)], minlength=2)
    assert expected[1] > 50  # the second anchor is seen often enough to matter
    # several anchors and no id: the first fixes cannot initialise; give it one labelled start
    head = [m for m in truth_ids.measurements if m.t_ns < T0_NS + NS_PER_S // 2]
    tail = [m for m in run.measurements if m.t_ns >= T0_NS + NS_PER_S // 2]
    run.measurements = head + tail
    core = EstimatorCore(EstimatorParams(anchors_xy_m=anchors))
    e = run_core(run, core)
    fused = core.summary()["anchor_fused_by_id"]
    assert fused[1] >= 0.9 * expected[1] * (11.5 / 12.0)
    assert core.counters["d435i"]["rejected"] <= 0.02 * sum(expected)
    assert med(e.pos) <= 0.03


def test_several_anchors_initialise_from_unlabelled_fixes_given_the_start_position():
    anchors = ((0.0, 0.0), (2.5, 0.4))
    run = generate(SynthConfig(duration_s=12.0, seed=5, anchors=anchors, report_anchor_id=False, fov_half_rad=0.8))
    blind = EstimatorCore(EstimatorParams(anchors_xy_m=anchors))
    run_core(run, blind)
    assert not blind.initialised and blind.ignore_reasons["d435i.ambiguous_before_init"] > 100
    start = run.truth(run.measurements[0].t_ns)
    told = EstimatorCore(EstimatorParams(anchors_xy_m=anchors, init_position_known=True,
                                         init_position_m=(start.x + 0.3, start.y - 0.3)))
    e = run_core(run, told)
    assert told.initialised and med(e.pos) <= 0.03


def test_output_predictor_carries_the_state_forward_without_touching_it():
    run = generate(SynthConfig(duration_s=6.0, seed=6))
    core = EstimatorCore()
    for m in run.measurements:
        core.fuse(m)
    x, P, t = core.ekf.x.copy(), core.ekf.P.copy(), core.t_ns
    ahead = t + 75_000_000
    est = core.estimate(ahead)
    assert np.array_equal(core.ekf.x, x) and np.array_equal(core.ekf.P, P) and core.t_ns == t
    tr = run.truth(ahead)
    assert est.t_ns == ahead
    assert math.hypot(est.x_m - tr.x, est.y_m - tr.y) <= 0.03
    assert abs(est.psi_rad - tr.psi) <= 0.02
    stale = core.estimate(t)
    assert stale.pos_var_m2 < est.pos_var_m2  # predicting forward grows the uncertainty
    assert est.radius_ready and abs(est.radius_m - 1.0) <= 0.05 and est.last_fix_ns <= t


def test_invalid_parameters_name_the_field():
    with pytest.raises(ValueError, match="zed_lever_m"):
        EstimatorCore(EstimatorParams(zed_lever_m=(0.0,)))
    with pytest.raises(ValueError, match="model"):
        EstimatorCore(EstimatorParams(model="ukf"))
    with pytest.raises(ValueError, match="anchors_xy_m"):
        EstimatorCore(EstimatorParams(anchors_xy_m=()))
    assert dataclasses.is_dataclass(EstimatorParams)


def test_anchor_range_bias_is_estimated_against_the_zed_and_left_alone_without_it():
    # 1 cm of range bias on every fix: the ZED's trajectory shape (no scale error) says how far the car really is
    run = generate(SynthConfig(duration_s=20.0, seed=3, range_bias_m=0.01))
    on = EstimatorCore(EstimatorParams(anchor_range_bias_std_m=0.02))
    e_on = run_core(run, on)
    e_off = run_core(run, EstimatorCore())
    bias = on.ekf.x[11]
    assert abs(bias - 0.01) < 0.003, bias
    assert med(e_on.pos) < 0.8 * med(e_off.pos)
    no_zed = EstimatorCore(EstimatorParams(anchor_range_bias_std_m=0.02, use_zed=False))
    run_core(run, no_zed)
    assert no_zed.ekf.x[11] == 0.0  # not observable without the ZED: kept at 0
