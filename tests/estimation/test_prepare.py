"""EstimatorCore.prepare: the output predictor's work across the horizon's samples ahead of the tick changes no
estimate, bit for bit, whatever part of it was prepared, and is dropped when anything was fused since."""

from __future__ import annotations

import dataclasses
import math

import pytest
from estim_synth import T0_NS, SynthConfig, generate

from driftd.config import load
from driftd.estimation.core import EstimatorCore
from hal.samples import AccelSample, ActuatorFeedback
from hal.vehicle.equilibrium import solve_equilibrium

MS = 1_000_000
HORIZON_NS = 80 * MS


def same(a, b) -> bool:
    """Field by field, bit for bit, NaN equal to NaN."""
    return all(x == y or (isinstance(x, float) and math.isnan(x) and math.isnan(y))
               for x, y in zip(dataclasses.astuple(a), dataclasses.astuple(b), strict=True))


@pytest.fixture(scope="module")
def drift():
    """The daemon's [estimator] (vehicle model, accelerometer in the horizon) on 6 s of synthetic drift, with the
    actuator feedback at the equilibrium and a 100 Hz accelerometer reading the centripetal force."""
    params = load(None, {"telemetry": {"enabled": False}}).component("estimator")
    eq = solve_equilibrium(params.vehicle, 1.0, -1.4, 1)
    run = generate(SynthConfig(duration_s=6.0, seed=4, speed_m_s=eq.speed_m_s))
    a = eq.speed_m_s**2  # m/s^2 towards the centre: body (fwd, left) = a (-sin beta, cos beta)
    beta = run.cfg.beta_rad
    acc = [AccelSample(t, t, -a * math.sin(beta), a * math.cos(beta)) for t in range(T0_NS, T0_NS + 6000 * MS, 10 * MS)]
    fb = [ActuatorFeedback(t, t, eq.omega_ff_rad_s, eq.delta_ff_rad) for t in range(T0_NS, T0_NS + 6000 * MS, 20 * MS)]
    return params, sorted([*run.measurements, *acc, *fb], key=lambda m: m.t_ns)


def ticks(params, samples, prepare):
    """The estimates of a 100 Hz tick over the run, the queue's horizon in front of the filter: ``prepare(core,
    now_ns, fresh)`` runs before each tick."""
    core = EstimatorCore(params)
    out, i = [], 0
    for now in range(T0_NS + 1000 * MS, T0_NS + 5000 * MS, 10 * MS):
        while i < len(samples) and samples[i].t_ns <= now - HORIZON_NS:
            core.fuse(samples[i])
            i += 1
        fresh = [m for m in samples[i:] if isinstance(m, AccelSample) and m.t_ns <= now]
        prepare(core, now, fresh)
        out.append(core.estimate(now, fresh))
    return out


def test_prepared_estimates_are_the_unprepared_ones_bit_for_bit(drift):
    params, samples = drift
    plain = ticks(params, samples, lambda core, now, fresh: None)
    assert sum(e.valid for e in plain) > 350

    def all_but_the_newest(core, now, fresh):  # the tick's list has one more sample than the prepared one
        assert core.prepare(now - MS, fresh[:-1]) is True

    def in_pieces(core, now, fresh):  # two samples a call, as the runtime does, stopping one short
        while not core.prepare(now - 2 * MS, fresh[:-1], max_samples=2):
            pass

    def part_way(core, now, fresh):  # three samples only: the tick takes the rest
        assert core.prepare(now, fresh, max_samples=3) is (len(fresh) <= 3)

    for how in (all_but_the_newest, in_pieces, part_way):
        got = ticks(params, samples, how)
        assert all(same(a, b) for a, b in zip(plain, got, strict=True)), how.__name__
    without = ticks(params, samples, lambda core, now, fresh: fresh.clear())
    assert sum(not same(a, b) for a, b in zip(plain, without, strict=True)) > 300  # the samples matter


def test_a_fuse_or_other_samples_drop_the_prepared_point(drift):
    params, samples = drift
    k = next(i for i, m in enumerate(samples) if m.t_ns > T0_NS + 2000 * MS)
    now = samples[k].t_ns + HORIZON_NS
    fresh = [m for m in samples[k + 1:] if isinstance(m, AccelSample) and m.t_ns <= now]
    a, b = EstimatorCore(params), EstimatorCore(params)
    for m in samples[:k]:
        a.fuse(m)
        b.fuse(m)
    b.prepare(now, fresh)
    a.fuse(samples[k])
    b.fuse(samples[k])  # the fused state moved on: the prepared point is of the one before
    assert same(a.estimate(now, fresh), b.estimate(now, fresh))
    b.prepare(now, fresh)
    moved = [dataclasses.replace(m, t_ns=m.t_ns + 1) if j == 2 else m for j, m in enumerate(fresh)]
    assert same(a.estimate(now, moved), b.estimate(now, moved))  # a taken sample changed: start again
    late = [*fresh[:3], dataclasses.replace(fresh[2], left_m_s2=0.0), *fresh[3:]]  # one more at the last taken's time
    b.prepare(now, fresh[:3])
    assert same(a.estimate(now, late), b.estimate(now, late))
