"""One description of the car and of the anchors: [vehicle] and [[anchors]] fill every component; [sim.vehicle] and
sim.anchors are the simulated truth over them; the keys they replace still work, each with a deprecation warning."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from driftd.cli import main
from driftd.config import ConfigError, from_table, load
from driftd.estimation.params import EstimatorParams
from driftd.perception.anchor import DetectorParams
from driftd.recording.recorder import config_table
from hal.anchors import AnchorSpec
from hal.camera import CameraMount
from hal.mock.rgbd import MockRgbdParams
from hal.sim.world import SimWorld, WorldParams
from hal.vehicle.description import VehicleDescription
from hal.vehicle.equilibrium import solve_equilibrium
from hal.vehicle.model import VehicleParams

ROOT = Path(__file__).resolve().parents[2]
AUTH_OFF = {"commands": {"allow_unauthenticated": True}}


def as_model(p):
    """The model's parameters of a simulated car (its imperfections dropped)."""
    return VehicleParams(**{f.name: getattr(p, f.name) for f in dataclasses.fields(VehicleParams)})


def cfg_of(table: dict) -> object:
    return from_table({**AUTH_OFF, **table})


def test_the_shared_tables_defaults_are_every_components_own():
    cfg = cfg_of({})
    assert cfg.vehicle == VehicleDescription() and cfg.anchors == (AnchorSpec(),)
    assert cfg.component("estimator") == EstimatorParams()
    assert cfg.component("detector") == DetectorParams()
    assert cfg.component("sim") == WorldParams()
    assert cfg.devices["rgbd"].params == MockRgbdParams()
    assert cfg.warnings == ()


def test_vehicle_and_anchors_reach_the_estimator_the_detector_the_camera_and_the_world():
    mount = {"fwd_m": 0.2, "right_m": 0.01, "pitch_rad": 0.5}
    cfg = cfg_of({"vehicle": {"tyre_d": 0.3, "mass_kg": 5.0, "zed_lever_m": [0.02, -0.12], "d435_mount": mount,
                              "d435_rig": {"depth_offset_x_m": 0.02}},
                  "anchors": [{"x_m": 1.0, "y_m": 2.0, "diameter_m": 0.25}, {"x_m": -1.0, "diameter_m": 0.25}]})
    est, det, world, cam = (cfg.component("estimator"), cfg.component("detector"), cfg.component("sim"),
                            cfg.devices["rgbd"].params)
    assert est.vehicle == cfg.vehicle.physics() == as_model(world.vehicle)  # the true car: the model + no imperfection
    assert (est.vehicle.tyre_d, est.vehicle.mass_kg) == (0.3, 5.0)
    assert est.zed_lever_m == (0.02, -0.12) and est.d435_lever_m == (0.01, 0.2)
    assert det.mount == cam.mount == CameraMount(right_m=0.01, fwd_m=0.2, pitch_rad=0.5)
    assert det.rig == cam.rig == cfg.vehicle.d435_rig and det.rig.depth_offset_x_m == 0.02
    assert est.anchors_xy_m == ((1.0, 2.0), (-1.0, 0.0))
    assert det.anchor_diameter_m == 0.25 and world.anchors == cfg.anchors and len(world.anchors) == 2
    assert cfg.warnings == ()


def test_sim_vehicle_makes_a_car_that_differs_from_the_one_the_daemon_believes():
    # Issue 15's premise: the simulated car's true tyres differ, the estimator keeps the nominal model.
    cfg = cfg_of({"vehicle": {"mass_kg": 5.0}, "sim": {"vehicle": {"tyre_d": 0.25}}})
    true, believed = cfg.component("sim").vehicle, cfg.component("estimator").vehicle
    assert true.tyre_d == 0.25 and believed.tyre_d == cfg.vehicle.tyre_d == 0.20
    assert true.mass_kg == believed.mass_kg == 5.0  # field by field: the rest is still [vehicle]'s
    assert as_model(dataclasses.replace(true, tyre_d=0.20)) == believed
    assert cfg.warnings == ()
    world = SimWorld(cfg.component("sim"))
    nominal = solve_equilibrium(cfg.vehicle.physics())
    assert world.equilibrium.omega_ff_rad_s > nominal.omega_ff_rad_s + 10.0  # more grip: a faster drift


def test_sim_anchors_are_the_true_anchors_over_the_believed_ones():
    cfg = cfg_of({"anchors": [{"x_m": 0.0}], "sim": {"anchors": [{"x_m": 0.05}]}})
    assert cfg.component("sim").anchors == (AnchorSpec(x_m=0.05),)
    assert cfg.component("estimator").anchors_xy_m == ((0.0, 0.0),)


def test_driftd_equilibrium_solves_the_believed_car_not_the_simulated_one(tmp_path, capsys):
    def solve(text: str) -> dict:
        path = tmp_path / "cfg.toml"
        path.write_text('extends = "builtin:sim"\n' + text)
        assert main(["equilibrium", "--json", "--config", str(path)]) == 0
        return json.loads(capsys.readouterr().out)

    base = solve("")
    assert solve("[sim.vehicle]\ntyre_d = 0.3\n") == base
    grippier = solve("[vehicle]\ntyre_d = 0.3\n")
    assert grippier["omega_ff_rad_s"] > base["omega_ff_rad_s"]
    assert grippier["omega_ff_rad_s"] == pytest.approx(solve_equilibrium(VehicleParams(tyre_d=0.3)).omega_ff_rad_s)


MOVED = [  # (table, new key the warning names, what the old key still sets)
    ({"estimator": {"vehicle": {"tyre_d": 0.3}}}, "[vehicle]",
     lambda c: c.component("estimator").vehicle.tyre_d == 0.3),
    ({"estimator": {"anchors_xy_m": [[1.0, 0.0]]}}, "[[anchors]] x_m, y_m",
     lambda c: c.component("estimator").anchors_xy_m == ((1.0, 0.0),)),
    ({"estimator": {"zed_lever_m": [0.0, -0.2]}}, "vehicle.zed_lever_m",
     lambda c: c.component("estimator").zed_lever_m == (0.0, -0.2)),
    ({"estimator": {"d435_lever_m": [0.0, 0.2]}}, "vehicle.d435_mount.right_m, fwd_m",
     lambda c: c.component("estimator").d435_lever_m == (0.0, 0.2)),
    ({"detector": {"mount": {"pitch_rad": 0.5}}}, "vehicle.d435_mount",
     lambda c: c.component("detector").mount.pitch_rad == 0.5),
    ({"detector": {"rig": {"depth_offset_x_m": 0.02}}}, "vehicle.d435_rig",
     lambda c: c.component("detector").rig.depth_offset_x_m == 0.02),
    ({"detector": {"anchor_diameter_m": 0.4}}, "[[anchors]] diameter_m",
     lambda c: c.component("detector").anchor_diameter_m == 0.4),
    ({"detector": {"anchor_bottom_height_m": 0.4}}, "[[anchors]] bottom_height_m",
     lambda c: c.component("detector").anchor_bottom_height_m == 0.4),
    ({"detector": {"anchor_height_m": 0.5}}, "[[anchors]] height_m",
     lambda c: c.component("detector").anchor_height_m == 0.5),
    ({"devices": {"rgbd": {"driver": "mock", "options": {"rig": {"depth_offset_x_m": 0.02}}}}}, "vehicle.d435_rig",
     lambda c: c.devices["rgbd"].params.rig.depth_offset_x_m == 0.02),
    ({"devices": {"rgbd": {"driver": "mock", "options": {"mount": {"fwd_m": 0.2}}}}}, "vehicle.d435_mount",
     lambda c: c.devices["rgbd"].params.mount.fwd_m == 0.2),
]


@pytest.mark.parametrize("table, new_key, still_applied", MOVED, ids=lambda v: json.dumps(v) if isinstance(v, dict)
                         else None)
def test_a_moved_key_still_applies_to_its_component_only_with_one_warning_naming_the_new_key(
        table, new_key, still_applied):
    cfg = cfg_of(table)
    assert still_applied(cfg)
    assert len(cfg.warnings) == 1 and "deprecated" in cfg.warnings[0] and f"set {new_key} instead" in cfg.warnings[0]
    assert cfg.vehicle == VehicleDescription() and cfg.anchors == (AnchorSpec(),)  # the shared tables are untouched
    assert cfg.component("sim") == WorldParams()


def test_check_config_prints_the_deprecation_warning_and_still_passes(tmp_path, capsys):
    path = tmp_path / "old.toml"
    path.write_text('extends = "builtin:sim"\n[estimator]\nanchors_xy_m = [[0.0, 0.0]]\n[detector.mount]\n'
                    'pitch_rad = 0.45\n')
    assert main(["check-config", str(path)]) == 0
    err = capsys.readouterr().err.splitlines()
    assert any("warning" in line and "estimator.anchors_xy_m: deprecated, set [[anchors]] x_m, y_m" in line
               for line in err), err
    assert any("detector.mount: deprecated, set vehicle.d435_mount instead" in line for line in err), err


@pytest.mark.parametrize("name", ["sim.toml", "sim-vesc.toml", "car.toml"])
def test_the_shipped_configs_use_the_new_layout(name):
    assert load(ROOT / "config" / name).warnings == ()


def test_a_shared_value_outside_a_components_bounds_names_both_keys():
    with pytest.raises(ConfigError) as exc:
        cfg_of({"anchors": [{"diameter_m": 6.0}]})
    assert any("detector.anchor_diameter_m (from [[anchors]] diameter_m): 6.0 is > 5.0" in p
               for p in exc.value.problems), exc.value.problems


def test_anchors_of_two_sizes_and_a_colour_the_detector_cannot_see_are_refused():
    with pytest.raises(ConfigError) as exc:
        cfg_of({"anchors": [{"x_m": 0.0}, {"x_m": 2.0, "height_m": 0.5}]})
    assert any("anchors[1].height_m: 0.5 differs from anchors[0]'s 0.4" in p for p in exc.value.problems)
    with pytest.raises(ConfigError) as exc:
        cfg_of({"anchors": [{"x_m": 0.0}, {"x_m": 2.0, "color_bgr": [0, 0, 200]}]})
    assert any("anchors[1].color_bgr: (0, 0, 200) is hue 0" in p and "hue_lo..hue_hi 95..130" in p
               for p in exc.value.problems), exc.value.problems
    with pytest.raises(ConfigError) as exc:
        cfg_of({"anchors": []})
    assert exc.value.problems == ["<table>: anchors: at least one [[anchors]] entry is needed (the estimator "
                                  "initialises from an anchor fix)"]  # once, not again as estimator.anchors_xy_m


def test_a_recorded_config_loads_back_to_the_same_car_and_anchors():
    cfg = cfg_of({"vehicle": {"tyre_d": 0.3}, "anchors": [{"x_m": 1.0}], "sim": {"vehicle": {"tyre_d": 0.25}}})
    back = from_table(json.loads(json.dumps(config_table(cfg))))
    assert (back.vehicle, back.anchors) == (cfg.vehicle, cfg.anchors)
    assert back.components == cfg.components
