"""Measurement and transition Jacobians against finite differences; the ZED frame round trip."""

from __future__ import annotations

import math

import numpy as np
import pytest

from driftd.estimation.core import MODELS
from driftd.estimation.estimate import Estimate
from driftd.estimation.models import DriftModel, EkfModel, SensorMemory
from driftd.estimation.paper_model import PaperModel, anchor_to_car
from driftd.estimation.params import EstimatorParams
from driftd.estimation.zed_frame import ZedFrame
from hal.samples import AnchorFix, PoseSample
from hal.units import wrap_angle

X0 = np.array([0.8, 0.4, -0.3, 1.3, 2.9, 1.38, 0.004, 0.02, -0.03, 0.01, 0.05, 0.002])  # sideslip rate, range bias
POSE = PoseSample(0, 0, 0.3, -0.2, 0.0, 0.7, True)
FIX = AnchorFix(0, 0, 0, 0.9, -0.1, 1e-4, 1e-5)


def numeric_jacobian(f, x, eps=1e-7):
    y0 = np.asarray(f(x))
    J = np.zeros((y0.size, x.size))
    for i in range(x.size):
        d = np.zeros_like(x)
        d[i] = eps
        J[:, i] = (np.asarray(f(x + d)) - np.asarray(f(x - d))) / (2 * eps)
    return J


def test_drift_model_transition_jacobian():
    m = DriftModel(EstimatorParams())
    F = np.eye(m.n)
    m.transition(X0, 0.01, F)
    J = numeric_jacobian(lambda x: m.transition(x, 0.01, np.eye(m.n)), X0)
    np.testing.assert_allclose(F, J, atol=1e-6)


@pytest.mark.parametrize("fuse_yaw", [True, False])
def test_zed_measurement_jacobian(fuse_yaw):
    m = DriftModel(EstimatorParams(zed_fuse_yaw=fuse_yaw))
    mem = SensorMemory(zed_frame=ZedFrame(0.2, -0.1, 0.4))
    _, H, _ = m.zed(X0, POSE, mem)
    J = numeric_jacobian(lambda x: -m.zed(x, POSE, mem)[0], X0)  # y = z - h(x): dy/dx = -H
    np.testing.assert_allclose(H, J, atol=1e-6)


def test_anchor_measurement_jacobian():
    m = DriftModel(EstimatorParams())
    _, H, _ = m.anchor(X0, FIX, (0.0, 0.0), SensorMemory())
    J = numeric_jacobian(lambda x: -m.anchor(x, FIX, (0.0, 0.0), SensorMemory())[0], X0)
    np.testing.assert_allclose(H, J, atol=1e-6)


def test_anchor_fix_converts_back_to_the_predicted_range_and_bearing():
    m = DriftModel(EstimatorParams())
    (cx, cy), J = anchor_to_car(FIX.range_m, FIX.bearing_rad, X0[4], m.cam_lever, (0.5, 0.2))
    x = X0.copy()
    x[0], x[1] = cx, cy
    x[11] = 0.0  # no range bias
    y, _, _ = m.anchor(x, FIX, (0.5, 0.2), SensorMemory())
    np.testing.assert_allclose(y, 0.0, atol=1e-12)
    Jn = numeric_jacobian(
        lambda v: anchor_to_car(v[0], v[1], v[2], m.cam_lever, (0.5, 0.2))[0],
        np.array([FIX.range_m, FIX.bearing_rad, X0[4]]),
    )
    np.testing.assert_allclose(J, Jn, atol=1e-6)


def test_paper_transition_jacobian():
    m = PaperModel(EstimatorParams(model="paper"))
    x0 = np.array([0.5, 0.2, 1.0, 1.38])
    F = np.eye(4)
    m.transition(x0, 0.01, F)
    np.testing.assert_allclose(F, numeric_jacobian(lambda x: m.transition(x, 0.01, np.eye(4)), x0), atol=1e-6)


def test_zed_frame_round_trip_and_heading():
    lever = (0.0, -0.10)
    frame = ZedFrame.from_pose(POSE, 1.2, -0.4, 2.0, lever)
    assert frame.car_position(POSE, 2.0, lever) == pytest.approx((1.2, -0.4), abs=1e-12)
    zx, zy, zyaw = frame.predict_pose(1.2, -0.4, 2.0, lever)
    assert (zx, zy, zyaw) == pytest.approx((POSE.x_m, POSE.y_m, POSE.yaw_rad), abs=1e-12)
    # the ZED's Y axis at start points along psi0: a car moving forward from the start moves along +Y_zed
    f0 = ZedFrame.from_pose(PoseSample(0, 0, 0.0, 0.0, 0.0, 0.0, True), 0.0, 0.0, 0.3, lever)
    px, py = f0.predict_pose(math.cos(0.3), math.sin(0.3), 0.3, lever)[:2]
    assert (px, py) == pytest.approx((0.0, 1.0), abs=1e-12)
    assert wrap_angle(f0.psi0_rad - 0.3) == pytest.approx(0.0)


@pytest.mark.parametrize("name", sorted(MODELS))
def test_every_model_has_the_protocol_members_and_outputs_an_estimate(name):
    m = MODELS[name](EstimatorParams(model=name))
    missing = [k for k in EkfModel.__annotations__ if not hasattr(m, k)]
    missing += [k for k, v in vars(EkfModel).items() if callable(v) and not k.startswith("_") and not hasattr(m, k)]
    assert not missing, missing
    x = X0[: m.n]
    o = m.outputs(x, np.eye(m.n) * 1e-4, SensorMemory(heading_rad=2.9), 123)
    assert type(o) is Estimate and o.t_ns == 123 and o.x_m == x[0] and o.y_m == x[1]
    assert math.isnan(o.radius_m) and not o.radius_ready  # the core's to fill
