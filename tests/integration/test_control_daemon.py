"""The controller inside the real daemon, on the ONBOARD estimate, in virtual time (issue 5's quick checks).

The figures (5 seeds, longer runs) are bench/eval_control.py's and docs/control.md's; these tests only show, in a
few seconds each, what can be shown quickly: an operator's ``set_reference`` through ``Pipeline.command`` moves the
circle the car drives; an entry from rest initialises the filter on the barrel and reaches closed-loop drift; from
the tangent pose 1 m from the barrel the filter cannot initialise (the camera does not see the barrel), so nothing
arms; the entry ignores the sideslip estimate of a car at rest.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from driftd.config import load
from driftd.control.entry import EntryManeuver, EntryParams
from driftd.control.planner import PlannerParams
from driftd.observers import TickHook
from driftd.runtime import Daemon
from hal.clock import VirtualClock, run
from hal.units import NS_PER_S


def _daemon(overrides: dict[str, Any], duration_s: float, seed: int = 1) -> Daemon:
    cfg = load(None, {"telemetry": {"enabled": False}, **overrides})
    return Daemon(cfg, VirtualClock(), seed=seed, duration_s=duration_s)


def _run(daemon: Daemon, hook: Callable[[Any], None]) -> dict[str, Any]:
    daemon.observers.append(TickHook(hook))
    return run(daemon.run(), daemon.clock)


def test_set_reference_through_the_pipeline_moves_the_circle() -> None:
    d = _daemon({}, 15.5)
    seen: dict[str, Any] = {"before": [], "after": []}

    def hook(step: Any) -> None:
        t = (step.t_ns - d.t_start_ns) / NS_PER_S
        assert d.pipeline is not None and d.world is not None
        if "ok" not in seen and t >= 5.0:
            assert step.mode == "drift"
            seen["refused"] = d.pipeline.command("set_reference", step.t_ns, {"direction": "cw"})
            seen["ok"] = d.pipeline.command("set_reference", step.t_ns, {"centre_x_m": 0.3})
            seen["target"] = d.pipeline.reference()
        x = d.world.truth_at(step.t_ns).x_m
        if 0.0 <= t < 4.6:  # about one circle at 0.22 circles/s
            seen["before"].append(x)
        elif t >= 15.5 - 4.6:
            seen["after"].append(x)
            seen["active_x"] = d.pipeline.controller.planner.active.centre_x_m

    s = _run(d, hook)
    assert seen["ok"].ok, seen["ok"].reason
    assert not seen["refused"].ok and "direction" in seen["refused"].reason
    assert seen["target"][:3] == (0.3, 0.0, 1.0)
    # the active centre follows at the planner's 0.03 m/s: 0.3 m reached 10 s after the command
    assert abs(seen["active_x"] - 0.3) < 1e-6
    mean_before = sum(seen["before"]) / len(seen["before"])
    mean_after = sum(seen["after"]) / len(seen["after"])
    assert abs(mean_before) < 0.1
    # the driven circle moved towards +x behind the active centre: measured 0.143 m of the 0.3 m after 10 s with
    # sim.toml's gamma 0.9 (0.048 m with the paper's 0.3; docs/control.md: the 0.5 m move settles in 14-16 s)
    assert mean_after - mean_before > 0.1, (mean_before, mean_after)
    assert s["faults"] == [] and s["mode_final"] == "drift"


def _entry_overrides(x: float, y: float, psi: float, cx: float, cy: float) -> dict[str, Any]:
    return {"sim": {"start": "rest", "start_x_m": x, "start_y_m": y, "start_psi_rad": psi},
            "controller": {"planner": {"centre_x_m": cx, "centre_y_m": cy}}}


def test_shipped_config_carries_the_onboard_entry_and_planner_settings() -> None:
    # The entry from rest and the centre move hold on the onboard estimate only with sim.toml's [controller.entry]
    # and [controller.planner] (docs/control.md): the component defaults are the truth-tuned ones.
    c = load(None, {"telemetry": {"enabled": False}}).components["controller"]
    e = c.entry
    assert (e.steer_kp, e.steer_ki, e.steer_kd, e.steer_tau_s) == (1.0, 0.0, 0.3, 0.1)
    # held 2 s: longer than the radius fit's 1.5 s window (docs/control.md "State feedback")
    assert (e.handover_beta_rad, e.handover_hold_s) == (0.3, 2.0)
    assert e != EntryParams()
    assert c.law == "state_feedback"
    assert c.planner.gamma_m_per_rad == 0.9 != PlannerParams().gamma_m_per_rad


def test_entry_from_rest_with_the_barrel_in_view_reaches_drift() -> None:
    # 1 m from the circle centre (-0.2, -2.4), on its tangent; the barrel (0, 0) is 19.6 deg left of the camera axis.
    d = _daemon(_entry_overrides(0.8, -2.4, math.pi / 2, -0.2, -2.4), 6.0)
    marks: dict[str, float] = {}

    def hook(step: Any) -> None:
        t = (step.t_ns - d.t_start_ns) / NS_PER_S
        if step.estimate is not None and step.estimate.valid:
            marks.setdefault("valid", t)
        marks.setdefault(step.mode, t)

    s = _run(d, hook)
    assert marks["valid"] <= 0.5  # initialised on the anchor from the start pose
    assert marks["entry"] <= 0.6
    assert "drift" in marks and marks["drift"] <= 5.5, marks  # handed over to the closed loop
    assert s["faults"] == [], s["faults"]


def test_entry_pose_tangent_to_the_barrel_cannot_initialise() -> None:
    # 1 m from the barrel on the tangent: the barrel is 90 deg left, outside the +-27.5 deg field of view.
    d = _daemon(_entry_overrides(1.0, 0.0, math.pi / 2, 0.0, 0.0), 2.0)
    modes: set[str] = set()
    valid: list[bool] = []

    def hook(step: Any) -> None:
        modes.add(step.mode)
        valid.append(step.estimate is not None and step.estimate.valid)

    s = _run(d, hook)
    assert not any(valid)
    assert modes == {"disarmed"}
    assert s["estimator"]["fused"].get("d435i", 0) == 0


def test_entry_ignores_the_sideslip_estimate_at_rest() -> None:
    e = EntryManeuver(EntryParams(), 0.46, 100.0, 350.0)
    e.start(0)
    # at rest the estimate's beta is noise: here -1.6 rad, i.e. "past the reference"; the kick must still steer left
    step = e.step(10_000_000, 0.01, 0.05, -0.2, 0.0895, 178.4, False, math.nan, 1.0, -1.4)
    assert step.phase == "kick" and step.steering_rad > 0.4
    assert e.trusted_e_beta(-0.2, 0.05, -1.4) == 1.4
    assert e.trusted_e_beta(-0.2, math.nan, -1.4) == 1.4
    assert e.trusted_e_beta(-0.2, 1.0, -1.4) == -0.2
