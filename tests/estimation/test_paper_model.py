"""The paper's model (paper_model.py): its exact constant turn, the smoothed held heading, steady-drift sideslip,
and the shipped settings (config/sim-paper.toml)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from estim_synth import T0_NS, SynthConfig, generate

from driftd.estimation.core import EstimatorCore, EstimatorParams
from driftd.estimation.models import SensorMemory
from driftd.estimation.paper_model import HeldHeading, PaperModel, held_heading
from hal.units import NS_PER_S, wrap_angle

SIM_PAPER = Path(__file__).resolve().parents[2] / "config" / "sim-paper.toml"


def test_the_constant_turn_stays_on_its_circle_at_any_step():
    """theta' = v / r integrated over a 50 ms step lands on the arc: Euler would step 3.5 mm outwards and lag."""
    m = PaperModel(EstimatorParams(model="paper", paper_radius_m=1.0))
    v, dt = 1.382, 0.05
    x = np.array([1.0, 0.0, math.pi / 2, v])  # on the unit circle, moving anticlockwise
    for _ in range(20):
        x = m.transition(x, dt, np.eye(4))
    turned = 20 * v * dt
    assert (x[0], x[1]) == pytest.approx((math.cos(turned), math.sin(turned)), abs=1e-12)
    assert wrap_angle(x[2] - (math.pi / 2 + turned)) == pytest.approx(0.0, abs=1e-12)


def test_clockwise_turn_stays_on_its_circle():
    m = PaperModel(EstimatorParams(model="paper", paper_radius_m=0.8, paper_clockwise=True))
    x = np.array([0.8, 0.0, -math.pi / 2, 1.0])
    for _ in range(10):
        x = m.transition(x, 0.04, np.eye(4))
    assert math.hypot(x[0], x[1]) == pytest.approx(0.8, abs=1e-12)
    assert wrap_angle(x[2] - (-math.pi / 2 - 0.4 / 0.8)) == pytest.approx(0.0, abs=1e-12)


def _heading_errors(tau_s: float, seed: int = 4) -> np.ndarray:
    """psi error of the held heading on a car turning at 1.38 rad/s: AHRS at 100 Hz with 0.005 rad white noise,
    gyro at 200 Hz with a 0.005 rad/s bias, updated and queried at 60 Hz (the anchor fixes' times)."""
    rng = np.random.default_rng(seed)
    rate = 1.38
    held, mem, errs = HeldHeading(tau_s), SensorMemory(), []
    samples = [(t, "g") for t in range(0, 5 * NS_PER_S, NS_PER_S // 200)]
    samples += [(t, "h") for t in range(0, 5 * NS_PER_S, NS_PER_S // 100)]
    samples += [(t, "q") for t in range(NS_PER_S // 2, 5 * NS_PER_S, NS_PER_S // 60)]
    for t, kind in sorted(samples):
        if kind == "g":
            mem.gyro_rad_s, mem.gyro_t_ns = rate + 0.005 + 0.01 * rng.normal(), t
        elif kind == "h":
            mem.heading_rad, mem.heading_t_ns = wrap_angle(rate * t / NS_PER_S + 0.005 * rng.normal()), t
        else:  # a fix: the model advances the low-pass, then converts with it
            held.update(mem)
            errs.append(wrap_angle(held.at(mem, t) - rate * t / NS_PER_S))
    return np.array(errs)


def test_the_smoothed_held_heading_has_a_fraction_of_the_ahrs_noise():
    raw, smooth = _heading_errors(0.0), _heading_errors(0.1)
    assert np.std(raw) > 0.004  # the AHRS's own noise, held as it is
    assert np.std(smooth) < 0.4 * np.std(raw)
    assert abs(np.mean(smooth)) < 0.002  # the gyro bias costs bias * tau = 0.0005 rad


def test_querying_the_held_heading_changes_nothing():
    """Only a fix advances the low-pass: the output predictor's queries (EstimatorCore.estimate) leave it alone."""
    held, mem = HeldHeading(0.1), SensorMemory(heading_rad=0.3, heading_t_ns=0, gyro_rad_s=1.0, gyro_t_ns=0)
    held.update(mem)
    mem.heading_rad, mem.heading_t_ns = 0.4, 10_000_000
    first = held.at(mem, 20_000_000)
    assert held.psi_rad == 0.3 and held.t_ns == 0
    assert held.at(mem, 20_000_000) == first
    held.update(mem)
    assert held.at(mem, 20_000_000) == first  # the same low-pass step, now stored
    assert 0.3 + 0.02 < first < 0.4 + 0.01  # between the gyro's carry and the new sample, pulled towards it


def test_tau_zero_is_the_raw_held_heading():
    mem = SensorMemory(heading_rad=0.3, heading_t_ns=0, gyro_rad_s=1.0, gyro_t_ns=0)
    assert HeldHeading(0.0).at(mem, 10_000_000) == held_heading(mem, 10_000_000) == pytest.approx(0.31)


def _signed_beta_errors(core: EstimatorCore, cfg: SynthConfig) -> np.ndarray:
    run = generate(cfg)
    errs, next_eval = [], T0_NS + 3 * NS_PER_S
    for m in run.measurements:
        while m.t_ns > next_eval:
            est = core.estimate(next_eval)
            if est.valid:
                errs.append(wrap_angle(est.beta_rad - run.truth(next_eval).beta))
            next_eval += 10_000_000
        core.fuse(m)
    return np.array(errs)


def test_steady_drift_sideslip_has_no_discretisation_bias():
    """Anchor-only steps are 1/60 s: the old Euler step put theta (and beta) 0.0115 rad ahead of the truth."""
    p = EstimatorParams(model="paper", use_zed=False)
    e = _signed_beta_errors(EstimatorCore(p), SynthConfig(duration_s=12.0, seed=5))
    assert len(e) > 800
    assert abs(np.mean(e)) < 0.003  # Euler: +0.0104 rad
    assert np.median(np.abs(e)) < 0.03  # the synthetic fixes are noisier than the sim's (bearing 0.005 rad)


def test_the_shipped_settings_track_a_steady_drift():
    from driftd.config import load

    p = load(SIM_PAPER).component("estimator")
    assert p.model == "paper" and not p.vehicle_model and p.paper_heading_tau_s > 0.0
    cfg = SynthConfig(duration_s=12.0, seed=6)
    shipped = _signed_beta_errors(EstimatorCore(dataclasses.replace(p, anchors_xy_m=((0.0, 0.0),))), cfg)
    defaults = _signed_beta_errors(EstimatorCore(EstimatorParams(model="paper")), cfg)
    # measured: 0.0135 against the library defaults' 0.019 rad (raw held heading, q_theta 0.05)
    assert np.median(np.abs(shipped)) < 0.8 * np.median(np.abs(defaults))
    assert abs(np.mean(shipped)) < 0.003


def test_the_shipped_settings_drive_the_daemon():
    """8 s of the closed loop on the paper's estimator (the full figures: docs/estimation.md, seeds 1-5 x 60 s)."""
    from driftd.config import load
    from driftd.runtime import Daemon
    from hal.clock import VirtualClock, run

    cfg = load(SIM_PAPER, {"telemetry": {"enabled": False}, "run": {"settle_s": 3.0}})
    daemon = Daemon(cfg, VirtualClock(), seed=2, duration_s=8.0)
    s = run(daemon.run(), daemon.clock)
    assert s["faults"] == [] and s["mode_final"] == "drift"
    rejected = daemon.pipeline.estimator.counters
    assert rejected["d435i"]["rejected"] <= 5 and rejected["zed"]["rejected"] <= 5
    assert s["estimate"]["sideslip_error_median_rad"] <= 0.008
    assert s["truth"]["sideslip_error_median_rad"] <= 0.0102
