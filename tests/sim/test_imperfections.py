"""The simulated car's imperfections (hal.sim.imperfections) through SimWorld: each shows as a real car's would."""

from __future__ import annotations

import math

import numpy as np
import pytest

from driftd.config import ConfigError, load
from hal.sim.imperfections import Actuators, GripField, SimVehicleParams, as_sim_vehicle
from hal.sim.world import SimWorld, WorldParams
from hal.vehicle.model import VehicleParams

MS = 1_000_000
S = 1_000_000_000


def _rest_world(**vehicle: float) -> SimWorld:
    return SimWorld(WorldParams(start="rest", vehicle=SimVehicleParams(**vehicle)))


def _hold(w: SimWorld, steering_rad: float, wheel_rad_s: float, until_s: float) -> None:
    """Send the same command every 0.1 s (inside the ESC time-out) up to ``until_s`` after t0."""
    for k in range(round(until_s * 10) + 1):
        w.apply_command(w.t0_ns + k * 100 * MS, steering_rad, wheel_rad_s)


def test_steering_trim_is_a_steady_offset_of_the_servo() -> None:
    trimmed, straight = _rest_world(steering_trim_rad=0.025), _rest_world()
    for w in (trimmed, straight):
        _hold(w, 0.10, 50.0, 1.0)
    t = trimmed.t0_ns + S
    assert trimmed.truth_at(t).steering_rad == pytest.approx(0.125, abs=1e-6)  # 20 servo lags: settled
    assert straight.truth_at(t).steering_rad == pytest.approx(0.100, abs=1e-6)


def test_steering_trim_shifts_the_equilibrium_command_not_the_drift() -> None:
    """An equilibrium start holds the true car's drift: the servo at delta_ff, commanded delta_ff - trim."""
    w = SimWorld(WorldParams(vehicle=SimVehicleParams(steering_trim_rad=0.03, esc_gain_error=0.08)))
    eq = w.equilibrium
    assert eq is not None
    tr = w.truth_at(w.t0_ns + 900 * MS)  # before the ESC time-out (1 s) releases the held commands
    assert tr.steering_rad == pytest.approx(eq.delta_ff_rad, abs=1e-9)
    assert tr.wheel_speed_rad_s == pytest.approx(eq.omega_ff_rad_s, abs=1e-6)
    assert math.hypot(tr.x_m, tr.y_m) == pytest.approx(1.0, abs=1e-3)
    assert tr.beta_rad == pytest.approx(-1.4, abs=1e-3)


def test_esc_gain_error_scales_the_wheel_speed_reached() -> None:
    for gain in (-0.1, 0.0, 0.07):
        w = _rest_world(esc_gain_error=gain)
        _hold(w, 0.0, 100.0, 0.9)
        assert w.truth_at(w.t0_ns + 900 * MS).wheel_speed_rad_s == pytest.approx(100.0 * (1.0 + gain), rel=1e-6)


def test_servo_deadband_is_play_between_command_and_servo() -> None:
    a = Actuators(SimVehicleParams(servo_deadband_rad=0.01), t0_ns=0)
    assert a.command_steering(0.1) == pytest.approx(0.095)  # up from 0: short by half the band
    assert a.command_steering(0.092) == pytest.approx(0.095)  # back inside the play: the servo does not move
    assert a.command_steering(0.0) == pytest.approx(0.005)  # down: short by half the band on the other side
    none = Actuators(SimVehicleParams(), t0_ns=0)
    assert none.command_steering(0.1) == 0.1 and none.command_steering(0.0999) == 0.0999


def test_servo_deadband_in_the_world() -> None:
    w = _rest_world(servo_deadband_rad=0.02)
    _hold(w, 0.2, 50.0, 1.0)
    assert w.truth_at(w.t0_ns + S).steering_rad == pytest.approx(0.19, abs=1e-6)


def test_battery_sag_lowers_the_top_speed_over_minutes() -> None:
    w = _rest_world(wheel_speed_max_rad_s=100.0, battery_sag_per_min=0.2)
    w.apply_command(w.t0_ns, 0.0, 100.0)
    assert w.truth_at(w.t0_ns + 900 * MS).wheel_speed_rad_s == pytest.approx(99.8, abs=0.1)  # 0.3 % sag at 0.9 s
    _hold(w, 0.0, 100.0, 30.0)
    assert w.truth_at(w.t0_ns + 30 * S).wheel_speed_rad_s == pytest.approx(90.0, abs=0.05)  # -10 % at 30 s
    a = Actuators(SimVehicleParams(battery_sag_per_min=0.01), t0_ns=5 * S)
    assert a.top_speed_rad_s(5 * S) == 350.0 and a.top_speed_rad_s(65 * S) == pytest.approx(346.5)
    assert a.wheel_target_rad_s(-400.0, 65 * S) == pytest.approx(-346.5)
    assert a.wheel_target_rad_s(None, 65 * S) is None


def _grid(field: GripField, half_m: float = 4.0, step_m: float = 0.05) -> np.ndarray:
    axis = np.arange(-half_m, half_m + 1e-9, step_m)
    return np.array([[field.scale_at(x, y) for x in axis] for y in axis])


def test_grip_patches_vary_d_within_the_amplitude_smoothly() -> None:
    g = _grid(GripField(0.15, 0.75, seed=3))
    assert 0.85 <= g.min() < 0.88 and 1.12 < g.max() <= 1.15  # spans most of +/-15 % over the floor
    assert np.max(np.abs(np.diff(g, axis=1))) < 0.03  # smooth: < 3 % per 5 cm
    assert np.std(g) > 0.04  # patches, not a constant
    # Patches of ~0.75 m: the grip 10 cm away is nearly the same, 0.75 m away (half a wavelength) it is not.
    assert np.corrcoef(g[:, :-2].ravel(), g[:, 2:].ravel())[0, 1] > 0.9
    assert np.corrcoef(g[:, :-15].ravel(), g[:, 15:].ravel())[0, 1] < 0.5


def test_grip_patches_are_deterministic_for_a_seed() -> None:
    assert np.array_equal(_grid(GripField(0.15, 0.75, 7)), _grid(GripField(0.15, 0.75, 7)))
    assert not np.allclose(_grid(GripField(0.15, 0.75, 7)), _grid(GripField(0.15, 0.75, 8)))


def test_grip_patches_move_the_car_and_stay_deterministic() -> None:
    def run(amplitude: float, seed: int = 0) -> tuple[float, float]:
        w = SimWorld(WorldParams(floor_patch_amplitude=amplitude, floor_patch_seed=seed))
        eq = w.equilibrium
        assert eq is not None
        for k in range(1, 301):
            w.apply_command(w.t0_ns + k * 10 * MS, eq.delta_ff_rad, eq.omega_ff_rad_s)
        tr = w.truth_at(w.t0_ns + 3 * S)
        return tr.x_m, tr.y_m

    assert run(0.15) == run(0.15)
    assert math.dist(run(0.15), run(0.0)) > 0.01  # the same commands, another floor: another place
    assert math.dist(run(0.15, seed=1), run(0.15, seed=0)) > 0.01


def test_imperfections_off_are_the_model() -> None:
    """Default knobs change nothing: a plain VehicleParams world and a SimVehicleParams world are identical."""
    plain = SimWorld(WorldParams(start="rest", vehicle=VehicleParams(tyre_d=0.25)))
    sim = SimWorld(WorldParams(start="rest", vehicle=SimVehicleParams(tyre_d=0.25)))
    for w in (plain, sim):
        _hold(w, 0.3, 120.0, 2.0)
    assert plain.state_at(plain.t0_ns + 2 * S) == sim.state_at(sim.t0_ns + 2 * S)
    assert as_sim_vehicle(VehicleParams(mass_kg=3.0)) == SimVehicleParams(mass_kg=3.0)


def test_config_keys_and_bounds() -> None:
    cfg = load(None, {"sim": {"vehicle": {"steering_trim_rad": -0.02, "esc_gain_error": 0.1},
                              "floor_patch_amplitude": 0.15, "floor_patch_seed": 4}})
    sim = cfg.component("sim")
    assert sim.vehicle.steering_trim_rad == -0.02 and sim.vehicle.esc_gain_error == 0.1
    assert sim.floor_patch_amplitude == 0.15 and sim.floor_patch_seed == 4
    assert load(None).component("sim").vehicle == SimVehicleParams()
    with pytest.raises(ConfigError, match=r"sim\.vehicle\.servo_deadband_rad"):
        load(None, {"sim": {"vehicle": {"servo_deadband_rad": -0.01}}})
    with pytest.raises(ConfigError, match=r"estimator\.vehicle\.steering_trim_rad: unknown key"):
        load(None, {"estimator": {"vehicle": {"steering_trim_rad": 0.01}}})
