"""The estimator's configurable parameters (one frozen dataclass, ``[estimator]`` in the config).

Noise figures are standard deviations (``*_std_*``) or continuous-time spectral densities (``q_*``, per second);
levers are body (right, forward) metres from the car centre; anchors are ground (east, north) metres. The car
(``vehicle``, the levers) and the anchors are filled from the config's ``[vehicle]`` and ``[[anchors]]``
(``filled_from``); the defaults here are those tables' defaults.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from driftd.estimation.floor_map import FloorMapParams
from hal.params import param
from hal.vehicle.model import VehicleParams


@dataclass(frozen=True, slots=True)
class EstimatorParams:
    model: str = param(
        "drift",
        choices=("drift", "paper"),
        doc="'drift': x, y, vx, vy, psi, yaw rate, gyro bias, ZED frame offsets; 'paper': x, y, theta, v",
    )
    use_zed: bool = param(True, doc="fuse ZED poses (False: anchor-only, for comparisons)")
    use_anchor: bool = param(True, doc="fuse anchor fixes after initialisation (False: ZED-only after the first fix)")
    use_heading: bool = param(True, doc="fuse the AHRS heading")
    use_gyro: bool = param(True, doc="fuse the gyro yaw rate")
    use_accel: bool = param(False, doc="fuse the accelerometer's cross-track specific force (drift model: the "
                            "turn-rate error br, the tyres' force error, seen at once)")
    gyro_stuck_samples: int = param(20, ge=0, le=100000, doc="a gyro that repeats the same yaw rate this many times "
                                    "in a row is stuck: its samples are rejected (counted) until the value changes; a "
                                    "live gyro's noise never repeats so (0: no check)")
    anchors_xy_m: tuple[tuple[float, float], ...] = param(
        ((0.0, 0.0),), doc="known anchor positions, ground (east, north) m", filled_from="anchors.xy_m"
    )
    zed_lever_m: tuple[float, float] = param(
        (0.0, -0.10), doc="ZED camera on the car, body (right, forward) m", filled_from="vehicle.zed_lever_m"
    )
    d435_lever_m: tuple[float, float] = param(
        (0.0, 0.15), doc="D435i colour camera on the car, body (right, forward) m", filled_from="vehicle.d435_lever_m"
    )
    zed_pos_std_m: float = param(
        0.01, gt=0.0, le=1.0, doc="ZED position noise per axis (floor over its reported variance)"
    )
    zed_yaw_std_rad: float = param(0.01, gt=0.0, le=1.0, doc="ZED yaw noise")
    zed_fuse_yaw: bool = param(True, doc="fuse the ZED yaw too (observes the ZED frame yaw offset against the AHRS)")
    gyro_std_rad_s: float = param(0.01, gt=0.0, le=1.0, doc="gyro yaw-rate noise")
    accel_in_horizon: bool = param(True, doc="with use_accel: the output predictor also updates with the accelerometer "
                                   "samples still inside the fusion horizon")
    accel_std_m_s2: float = param(0.3, gt=0.0, le=50.0, doc="accelerometer cross-track noise (vibration included)")
    accel_bias_std_m_s2: float = param(0.3, gt=0.0, le=10.0, doc="accelerometer bias per axis at start (mounting "
                                       "tilt included: 1 deg leaks 0.17 m/s^2 of gravity)")
    heading_std_rad: float = param(0.005, gt=0.0, le=1.0, doc="AHRS heading noise")
    anchor_range_std_min_m: float = param(0.005, gt=0.0, le=1.0, doc="floor on the detector's range std")
    anchor_bearing_std_min_rad: float = param(0.002, gt=0.0, le=1.0, doc="floor on the detector's bearing std")
    q_accel_along_m2_s3: float = param(0.5, gt=0.0, doc="drift model: acceleration noise along the velocity")
    q_accel_cross_m2_s3: float = param(
        0.005, gt=0.0, doc="drift model: acceleration noise across the velocity (beta rate)"
    )
    q_accel_bias_m2_s5: float = param(1e-5, ge=0.0, doc="drift model with use_accel: accelerometer bias random walk "
                                      "(temperature, a mount that settles)")
    q_beta_rate_rad2_s3: float = param(
        0.001,
        ge=0.0,
        doc="drift model: sideslip-rate random walk (how fast beta' may change in a transient). Trade-off: 0.001 "
        "keeps steady-drift beta within 0.008 rad; closed-loop drift control needs ~1.0 (beta lag 190 -> 60 ms)",
    )
    q_yaw_accel_rad2_s3: float = param(1.0, gt=0.0, doc="drift model: yaw acceleration noise")
    q_gyro_bias_rad2_s: float = param(1e-6, gt=0.0, doc="drift model: gyro bias random walk")
    vehicle_model: bool = param(
        False,
        doc="drift model: predict with the vehicle model on the actuator feedback (steering, wheel speed); the "
        "q_model_* densities then replace q_accel_* and q_yaw_accel (they stand for the model's error)",
    )
    vehicle: VehicleParams = dataclasses.field(
        default_factory=VehicleParams,
        metadata={"doc": "the car's model for vehicle_model (the nominal car)", "filled_from": "vehicle"},
    )
    q_model_accel_m2_s3: float = param(0.05, gt=0.0, doc="vehicle_model: acceleration noise (model error)")
    q_model_yaw_accel_rad2_s3: float = param(1.0, gt=0.0, doc="vehicle_model: yaw acceleration noise (model error)")
    anchor_range_bias_std_m: float = param(
        0.0,
        ge=0.0,
        le=1.0,
        doc="drift model: prior std of the anchor range bias state (a slowly varying offset of every fix's range, "
        "observed through the ZED's trajectory shape); 0 keeps it at 0",
    )
    q_anchor_range_bias_m2_s: float = param(0.0, ge=0.0, doc="drift model: anchor range bias random walk")
    q_zed_xy_m2_s: float = param(2e-5, ge=0.0, doc="drift model: ZED frame translation random walk")
    q_zed_yaw_rad2_s: float = param(2e-6, ge=0.0, doc="drift model: ZED frame rotation random walk")
    gate_prob_zed: float = param(0.9999, gt=0.5, lt=1.0, doc="NIS gate acceptance probability, ZED")
    gate_prob_anchor: float = param(0.9999, gt=0.5, lt=1.0, doc="NIS gate acceptance probability, anchor fixes")
    gate_prob_heading: float = param(0.9999, gt=0.5, lt=1.0, doc="NIS gate acceptance probability, AHRS heading")
    gate_prob_gyro: float = param(0.9999, gt=0.5, lt=1.0, doc="NIS gate acceptance probability, gyro")
    gate_prob_accel: float = param(0.9999, gt=0.5, lt=1.0, doc="NIS gate acceptance probability, accelerometer")
    init_heading_max_age_s: float = param(0.1, gt=0.0, le=1.0, doc="a heading this old or newer may initialise")
    init_baseline_s: float = param(0.1, gt=0.0, le=1.0, doc="time between the two anchor fixes that initialise")
    init_max_gap_s: float = param(0.5, gt=0.0, le=5.0, doc="two initialising fixes further apart start over")
    init_position_known: bool = param(
        False,
        doc="the car starts near init_position_m: with several anchors, that tells which anchor an unlabelled "
        "first fix is (without it only a single-anchor setup can initialise from unlabelled fixes)",
    )
    init_position_m: tuple[float, float] = param((0.0, 0.0), doc="where the car starts, ground (east, north) m")
    init_position_tol_m: float = param(
        1.0, gt=0.0, le=100.0, doc="an initialising fix must put the car this close to init_position_m"
    )
    max_predict_step_s: float = param(0.02, gt=0.0, le=0.5, doc="longer predictions are split into steps")
    zed_reframe_after_rejections: int = param(50, ge=1, doc="consecutive ZED rejections that re-anchor its frame")
    reinit_after_anchor_rejections: int = param(120, ge=1, doc="consecutive anchor rejections that restart the filter")
    radius_window_s: float = param(1.5, gt=0.0, le=10.0, doc="trajectory memory of the radius estimator")
    radius_rate_hz: float = param(100.0, gt=0.0, le=1000.0, doc="rate at which fused positions feed it")
    radius_lam_m2: float = param(
        0.1, gt=0.0, doc="l1 weight lambda of the resilient circle fit (Huber threshold lam/2)"
    )
    radius_tukey_cut: float = param(
        4.0, ge=0.0, le=100.0, doc="Tukey polish cut-off after the Huber fit, in units of lam/2 (0: paper's Huber only)"
    )
    sideslip_h_rad_s: float = param(5.0, gt=0.0, doc="resilient sideslip: velocity-angle change-rate threshold h")
    beta_source: str = param("resilient", choices=("resilient", "ekf"), doc="what Estimate.beta_rad reports")
    paper_radius_m: float = param(1.0, gt=0.0, doc="paper model: desired radius r in theta' = v / r")
    paper_clockwise: bool = param(False, doc="paper model: the circle is driven clockwise (theta' = -v / r)")
    paper_heading_tau_s: float = param(
        0.0,
        ge=0.0,
        le=10.0,
        doc="paper model: time constant of the held heading's low-pass around the gyro (0: the raw AHRS heading)",
    )
    q_paper_pos_m2_s: float = param(1e-3, gt=0.0, doc="paper model: position random walk")
    q_paper_theta_rad2_s: float = param(0.05, gt=0.0, doc="paper model: velocity-angle random walk")
    q_paper_speed_m2_s3: float = param(0.5, gt=0.0, doc="paper model: speed random walk")
    floor_map: bool = param(False, doc="drift model with vehicle_model and use_accel: learn a floor-fixed map of the "
                            "tyre model's turn-rate error from the accelerometer and predict with it (grip that varies "
                            "around the floor; docs/estimation.md \"A floor map of the force error\"); without "
                            "vehicle_model and use_accel (or with the paper model) it is not built, so a config that "
                            "turns either off keeps working")
    floor_map_cell_m: float = param(0.35, ge=0.02, le=2.0, doc="floor_map: grid spacing of its nodes (bilinear "
                                    "between them)")
    floor_map_max_cells: int = param(20000, ge=4, le=1000000, doc="floor_map: most nodes kept (memory bound; a new "
                                     "node beyond it is not created)")
    floor_map_memory_samples: float = param(1000.0, ge=1.0, le=1e6, doc="floor_map: a node is the running mean of at "
                                            "most this many accelerometer samples (older ones fade)")
    floor_map_stale_s: float = param(60.0, gt=0.0, le=1e5, doc="floor_map: every node's weight decays with this "
                                     "time constant (the map's memory; a place not driven again shrinks to 0)")
    floor_map_mean_tau_s: float = param(20.0, gt=0.0, le=1e4, doc="floor_map: time constant of the samples' slow mean, "
                                        "which is left to br (only the part that varies with the place is mapped)")
    floor_map_shrink_k: float = param(0.5, ge=0.0, le=100.0, doc="floor_map: the error's variance from place to place "
                                      "is taken this many of its standard errors low (the margin that reads a uniform "
                                      "floor as 0)")
    floor_map_clip_rad_s: float = param(0.5, gt=0.0, le=10.0, doc="floor_map: bound on the learnt turn-rate error")
    floor_map_min_speed_m_s: float = param(0.8, gt=0.3, le=20.0, doc="floor_map: learn only above this speed (the "
                                           "sample is a force over the speed)")

    def problems(self) -> list[str]:
        """Cross-field and tuple checks ``hal.params.validate`` cannot express."""
        out: list[str] = []
        for name in ("zed_lever_m", "d435_lever_m"):
            v = getattr(self, name)
            if len(v) != 2 or not all(isinstance(c, int | float) and math.isfinite(c) for c in v):
                out.append(f"{name}: {v!r} must be two finite numbers (right, forward) in metres")
        for i, a in enumerate(self.anchors_xy_m):
            if len(a) != 2 or not all(isinstance(c, int | float) and math.isfinite(c) for c in a):
                out.append(f"anchors_xy_m[{i}]: {a!r} must be two finite numbers (east, north) in metres")
        if not self.anchors_xy_m:
            out.append("anchors_xy_m: at least one anchor is needed (the filter initialises from an anchor fix)")
        if self.init_max_gap_s <= self.init_baseline_s:
            out.append(f"init_max_gap_s: {self.init_max_gap_s} must exceed init_baseline_s {self.init_baseline_s}")
        if round(self.radius_window_s * self.radius_rate_hz) < 3:
            out.append("radius_window_s * radius_rate_hz must give at least 3 points")
        return out

    def floor_map_params(self) -> FloorMapParams:
        """The floor map's settings (the ``floor_map_*`` keys)."""
        return FloorMapParams(cell_m=self.floor_map_cell_m, max_cells=self.floor_map_max_cells,
                              memory_samples=self.floor_map_memory_samples, stale_s=self.floor_map_stale_s,
                              mean_tau_s=self.floor_map_mean_tau_s, shrink_k=self.floor_map_shrink_k,
                              clip_rad_s=self.floor_map_clip_rad_s)
