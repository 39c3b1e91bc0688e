"""bench/robust.py's pure parts: the cars it draws, the statistics, the --set parser (the runs are the bench's)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from driftd.config import load

BENCH = Path(__file__).resolve().parents[2] / "bench"


@pytest.fixture(scope="module")
def robust():
    sys.path.insert(0, str(BENCH))
    try:
        import robust as module
        yield module
    finally:
        sys.path.remove(str(BENCH))


def test_cars_are_drawn_deterministically_within_the_ranges(robust) -> None:
    cars = [robust.draw_car(1, i) for i in range(40)]
    assert cars == [robust.draw_car(1, i) for i in range(40)]
    assert robust.draw_car(2, 0) != cars[0]
    assert [c.start for c in cars[:4]] == ["drift", "rest", "drift", "rest"]
    assert [c.patches for c in cars[:4]] == [False, False, True, True]
    for c in cars:
        assert 0.7 <= c.grip <= 1.3 and 0.85 <= c.mass <= 1.15 and 0.8 <= c.yaw_inertia <= 1.2
        assert 0.95 <= c.lf <= 1.05 and 0.85 <= c.tyre_b <= 1.15 and 0.85 <= c.tyre_c <= 1.15
        assert 0.03 <= c.servo_tau_s <= 0.10 and 0.03 <= c.esc_tau_s <= 0.10
        assert abs(c.trim_rad) <= 0.03 and abs(c.esc_gain_error) <= 0.10


def test_a_car_is_a_valid_config_with_the_wheelbase_kept(robust) -> None:
    car = robust.draw_car(1, 3)  # from rest, with patches
    sim = load(None, car.overrides()).component("sim")
    assert sim.start == "rest" and sim.floor_patch_amplitude == 0.15
    assert sim.vehicle.lf_m + sim.vehicle.lr_m == pytest.approx(0.19 + 0.1275)
    assert sim.vehicle.steering_trim_rad == car.trim_rad
    nominal = load(None, robust.nominal_cars(1)[0].overrides()).component("sim")
    assert nominal == load(None).component("sim")  # the nominal car is the shipped one


def test_statistics_and_set(robust) -> None:
    assert robust.nearest_rank([3.0, 1.0, None, 2.0], 0.5) == 2.0
    assert robust.nearest_rank([float(i) for i in range(1, 21)], 0.9) == 18.0
    assert robust.nearest_rank([None], 0.9) is None
    assert robust.parse_set(["controller.steering.ki=0.5", "sim.start=\"rest\"", "run.auto_start=true"]) == {
        "controller": {"steering": {"ki": 0.5}}, "sim": {"start": "rest"}, "run": {"auto_start": True}}
    with pytest.raises(SystemExit, match="KEY=VALUE"):
        robust.parse_set(["controller.steering.ki"])
