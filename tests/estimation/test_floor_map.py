"""The floor map of the tyre model's turn-rate error (``[estimator] floor_map``): learnt on a floor with a known
error, nothing on a uniform one, bounded, stale values fade, memory capped; wired into the drift model's prediction
and the accelerometer's measurement."""

from __future__ import annotations

import math

import numpy as np
import pytest

from driftd.estimation.core import EstimatorCore
from driftd.estimation.floor_map import FloorMap, FloorMapParams
from driftd.estimation.models import AF, AL, BR, VX, VY, DriftModel, X, Y
from driftd.estimation.params import EstimatorParams
from driftd.estimation.vehicle_input import ActuatorInput
from hal.samples import AccelSample

V_M_S, R_M, RATE_HZ = 1.382, 1.0, 100.0


def _patches(x_m: float, y_m: float) -> float:
    """A known turn-rate error over the floor (rad/s): two plane waves, ~0.75 m patches, std ~0.05 on the circle."""
    return 0.05 * math.cos(2.1 * x_m + 1.3 * y_m + 0.4) + 0.04 * math.cos(-1.2 * x_m + 2.6 * y_m + 2.0)


def _drift(laps: float, error, seed: int = 1, offset_rad_s: float = 0.0, noise_rad_s: float = 0.22):
    """Samples (t_ns, x, y, sample) of a 1 m circle at drift speed, the accelerometer's noise over the speed (the
    simulated car's 0.3 m/s^2 / 1.38 m/s), plus a constant error ``offset`` (a car with other grip: br's)."""
    rng = np.random.default_rng(seed)
    n = int(laps * 2 * math.pi * R_M / V_M_S * RATE_HZ)
    out = []
    for k in range(n):
        t_s = k / RATE_HZ
        phi = V_M_S / R_M * t_s
        x, y = R_M * math.cos(phi), R_M * math.sin(phi)
        out.append((int(t_s * 1e9), x, y, error(x, y) + offset_rad_s + noise_rad_s * float(rng.normal())))
    return out


def _learnt(samples, **params) -> FloorMap:
    floor = FloorMap(FloorMapParams(**params))
    for t_ns, x, y, s in samples:
        floor.learn(t_ns, x, y, s)
    return floor


def _on_circle(floor: FloorMap, error) -> tuple[np.ndarray, np.ndarray]:
    phis = np.linspace(0.0, 2 * math.pi, 360, endpoint=False)
    pts = [(R_M * math.cos(p), R_M * math.sin(p)) for p in phis]
    truth = np.array([error(x, y) for x, y in pts])
    return truth - truth.mean(), np.array([floor.at(x, y) for x, y in pts])


def test_a_known_error_around_the_floor_is_learnt_pass_after_pass():
    floor = _learnt(_drift(12, _patches, offset_rad_s=-0.3))
    truth, read = _on_circle(floor, _patches)
    assert truth.std() > 0.03
    assert np.corrcoef(truth, read)[0, 1] > 0.9
    assert np.std(truth - read) < 0.5 * truth.std()  # most of the place-to-place error is taken out of br
    assert abs(floor.mean_rad_s + 0.3) < 0.02  # the constant part is left to br
    few = _learnt(_drift(2, _patches))  # fewer passes: shrunk harder (a smaller read), never a worse guess than 0
    _, read_few = _on_circle(few, _patches)
    assert np.std(read_few) < np.std(read)
    assert np.std(truth - read_few) < truth.std()


@pytest.mark.parametrize("offset", [0.0, -0.3, 0.25])
def test_nothing_is_learnt_on_a_uniform_floor(offset):
    floor = _learnt(_drift(12, lambda x, y: 0.0, offset_rad_s=offset))
    assert floor.signal_var == 0.0
    _, read = _on_circle(floor, _patches)
    assert np.all(read == 0.0)
    assert floor.noise_var == pytest.approx(0.22**2, rel=0.15)


def test_the_map_is_bounded():
    big = _learnt(_drift(6, lambda x, y: 20.0 * _patches(x, y), noise_rad_s=0.05), clip_rad_s=0.4)
    _, read = _on_circle(big, _patches)
    assert np.max(np.abs(read)) <= 0.4
    assert np.max(np.abs(read)) > 0.3  # the bound is what holds it
    assert all(abs(c[0]) <= 0.4 for c in big.cells.values())


def test_a_stale_place_fades_to_zero():
    floor = _learnt(_drift(12, _patches), stale_s=20.0)
    _, read = _on_circle(floor, _patches)
    k = int(np.argmax(np.abs(read)))  # the place with the most learnt
    x, y = R_M * math.cos(2 * math.pi * k / 360), R_M * math.sin(2 * math.pi * k / 360)
    before = floor.at(x, y)
    assert abs(before) > 0.03
    # the car drives another circle far away for 60 s: the first one's nodes are not learnt again
    t_end = floor.t_ns
    for t_ns, px, py, s in _drift(13, _patches, seed=2):
        floor.learn(t_end + t_ns + 1, px + 10.0, py, s)
    assert abs(floor.at(x, y)) < 0.25 * abs(before)


def test_memory_is_capped_and_counted():
    floor = _learnt(_drift(3, _patches), max_cells=20)
    assert len(floor.cells) == 20
    assert floor.full > 0


def test_the_same_samples_give_the_same_map_bit_for_bit():
    a, b = _learnt(_drift(4, _patches)), _learnt(_drift(4, _patches))
    assert a.cells == b.cells and a.signal_var == b.signal_var and a.at(0.3, 0.9) == b.at(0.3, 0.9)
    a.reset()
    assert not a.cells and a.at(1.0, 0.0) == 0.0 and a.t_ns is None


def _vehicle_params(**over) -> EstimatorParams:
    return EstimatorParams(vehicle_model=True, use_accel=True, **over)


def test_the_map_is_built_only_with_the_vehicle_model_and_the_accelerometer():
    """A config extending one with the map on may turn either off (tests, sim-paper.toml): the map is then not built."""
    assert EstimatorCore(EstimatorParams(floor_map=True, vehicle_model=True)).floor is None
    assert EstimatorCore(EstimatorParams(floor_map=True, use_accel=True)).floor is None
    paper = EstimatorParams(model="paper", floor_map=True, vehicle_model=True, use_accel=True)
    assert EstimatorCore(paper).floor is None
    assert EstimatorCore(_vehicle_params()).floor is None
    core = EstimatorCore(_vehicle_params(floor_map=True))
    assert core.floor is not None and core.model.floor is core.floor


class _Const:
    """A stand-in map reading ``value`` everywhere."""

    def __init__(self, value: float) -> None:
        self.value = value

    def at(self, x_m: float, y_m: float) -> float:
        return self.value


def _state(model: DriftModel) -> tuple[np.ndarray, ActuatorInput]:
    x = np.zeros(model.n)
    x[X], x[VY] = 1.0, V_M_S
    x[4] = math.pi / 2 + 1.4  # psi: beta -1.4
    x[5] = V_M_S / R_M
    u = ActuatorInput(0.05)
    u.set(0.3, 40.0)
    return x, u


def test_the_prediction_turns_the_velocity_by_br_plus_the_map():
    p = _vehicle_params(floor_map=True)
    plain, mapped = DriftModel(p), DriftModel(p)
    x, u = _state(plain)
    plain.u = mapped.u = u
    mapped.floor = _Const(0.2)  # type: ignore[assignment]
    x_br = x.copy()
    x_br[BR] += 0.2
    F = np.eye(plain.n)
    a, b = mapped.transition(x, 0.01, F), plain.transition(x_br, 0.01, np.eye(plain.n))
    b[BR] -= 0.2  # the state br itself is the filter's: the map is an input beside it
    assert np.allclose(a, b, rtol=0, atol=1e-15)
    assert not np.allclose(a, plain.transition(x, 0.01, np.eye(plain.n)), rtol=0, atol=1e-6)
    # the accelerometer expects the same turn, and its whole turn-rate error counts the map's part
    y_plain = plain.accel(x_br, 0.0, 1.0)[0][0]
    y_mapped = mapped.accel(x, 0.0, 1.0)[0][0]
    assert y_mapped == pytest.approx(y_plain, abs=1e-12)
    v = math.hypot(x[VX], x[VY])
    assert mapped.turn_rate_error(x, y_mapped) == pytest.approx(y_mapped / v + 0.2, abs=1e-12)


def test_the_accelerometer_fuser_feeds_the_map():
    core = EstimatorCore(_vehicle_params(floor_map=True))
    x, _u = _state(core.model)  # type: ignore[arg-type]
    P = np.eye(core.model.n) * 1e-4
    core.start(0, x, P)
    core.actuator.set(0.3, 40.0)  # type: ignore[union-attr]
    for k in range(1, 6):
        y, H, _ = core.model.accel(core.ekf.x, 0.0, 0.0)  # type: ignore[misc]
        h = 0.1 - float(y[0])  # the model's cross-track force, 0.1 m/s^2 more
        t = k * 10_000_000
        assert core.fuse(AccelSample(t, t, h * float(H[0, AF]), h * float(H[0, AL]))) == "fused"
    assert core.floor is not None and core.floor.samples == 5 and core.floor.cells
    assert core.summary()["floor_map_cells"] == len(core.floor.cells)
    core.reset("test")
    assert not core.floor.cells
    assert math.isfinite(float(core.ekf.x[Y]))
