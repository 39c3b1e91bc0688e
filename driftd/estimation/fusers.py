"""The estimator's per-source fusers, after PX4 ekf2's aid sources: one small unit per measurement source.

:class:`~driftd.estimation.core.EstimatorCore` looks a sample's fuser up by its ``SOURCE`` (hal.samples) and hands
it the sample, already checked for time order. A fuser checks the sample, predicts the filter to its time, forms the
model's measurement, gates and updates through the core, and ends every sample as exactly one ``core.count`` or
``core.ignore`` under its source name. What belongs to one source only (the ZED frame and its re-anchoring, the
anchor association and the initialisation from two anchor fixes, the rejection runs) lives in its fuser; ``reset``
forgets it when the filter restarts (cumulative counters, in ``stats``, are kept).

A new sensor: a sample type with its ``SOURCE``, a fuser here, one entry in :func:`make_fusers`.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from driftd.estimation.ekf import chi2_quantile
from driftd.estimation.models import InitFix, Meas
from driftd.estimation.paper_model import anchor_to_car
from driftd.estimation.zed_frame import ZedFrame
from hal.samples import AccelSample, ActuatorFeedback, AnchorFix, GyroSample, HeadingSample, PoseSample

if TYPE_CHECKING:
    from driftd.estimation.core import EstimatorCore


def finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


class Fuser(Protocol):
    """One measurement source's fusion. ``fuse`` returns "fused", "rejected" or "ignored"."""

    source: str

    def fuse(self, m: Any) -> str: ...

    def reset(self) -> None: ...

    def stats(self) -> dict[str, Any]: ...


class _ImuFuser:
    """Gyro and heading alike: remembered for the model (SensorMemory), fused when the model ``fuses_imu``."""

    source = ""

    def __init__(self, core: EstimatorCore, enabled: bool, gate_prob: float) -> None:
        self.core, self.enabled, self.gate = core, enabled, chi2_quantile(gate_prob, 1)

    def reset(self) -> None:
        """Nothing of its own: the memory is the core's."""

    def stats(self) -> dict[str, Any]:
        return {}

    def _fuse(self, t_ns: int, value: float) -> str:
        core = self.core
        if not finite(value):
            return core.ignore(self.source, "non_finite")
        if not self.enabled:
            return core.ignore(self.source, "disabled")
        self._remember(t_ns, value)
        if not core.initialised:
            return core.ignore(self.source, "not_initialised")
        if not core.model.fuses_imu:  # the paper model holds it (SensorMemory) instead
            return core.count(self.source, True)
        core.predict_to(t_ns)
        meas = self._measurement(value)
        if meas is None:  # a model that fuses the IMU always forms it
            return core.ignore(self.source, "no_prediction")
        ok = core.update(meas, self.gate)
        core.after(t_ns)
        return core.count(self.source, ok)

    def _remember(self, t_ns: int, value: float) -> None:
        raise NotImplementedError

    def _measurement(self, value: float) -> Meas | None:
        raise NotImplementedError


class GyroFuser(_ImuFuser):
    """The gyro, with a stuck check: in a steady circle a frozen yaw rate is almost right, so the gate lets it in,
    and a controller damping the car's motion on it then acts on a motion the estimate no longer sees (measured: a
    2 s frozen gyro drove the car 0.36 m off its estimate). A live gyro's noise never repeats a value
    ``gyro_stuck_samples`` times in a row."""

    source = GyroSample.SOURCE

    def __init__(self, core: EstimatorCore) -> None:
        super().__init__(core, core.p.use_gyro, core.p.gate_prob_gyro)
        # The sensor's, not the filter's: kept across filter resets (a stuck gyro stays stuck).
        self._last = math.nan
        self._repeats = 0
        self.stuck_rejected = 0

    def stats(self) -> dict[str, Any]:
        return {"gyro_stuck_rejected": self.stuck_rejected}

    def fuse(self, m: GyroSample) -> str:
        value = m.yaw_rate_rad_s
        self._repeats = self._repeats + 1 if value == self._last else 0
        self._last = value
        limit = self.core.p.gyro_stuck_samples
        if limit and self._repeats >= limit:
            self.stuck_rejected += 1
            return self.core.ignore(self.source, "stuck")
        return self._fuse(m.t_ns, value)

    def _remember(self, t_ns: int, value: float) -> None:
        self.core.mem.gyro_rad_s, self.core.mem.gyro_t_ns = value, t_ns

    def _measurement(self, value: float) -> Meas | None:
        return self.core.model.gyro(self.core.ekf.x, value)


class HeadingFuser(_ImuFuser):
    source = HeadingSample.SOURCE

    def __init__(self, core: EstimatorCore) -> None:
        super().__init__(core, core.p.use_heading, core.p.gate_prob_heading)

    def fuse(self, m: HeadingSample) -> str:
        return self._fuse(m.t_ns, m.heading_rad)

    def _remember(self, t_ns: int, value: float) -> None:
        self.core.mem.heading_rad, self.core.mem.heading_t_ns = value, t_ns

    def _measurement(self, value: float) -> Meas | None:
        return self.core.model.heading(self.core.ekf.x, value)


class AccelFuser:
    """The accelerometer's cross-track specific force (:meth:`DriftModel.accel`); ignored by a model that does not
    form it (the paper's) and off unless ``use_accel``."""

    source = AccelSample.SOURCE

    def __init__(self, core: EstimatorCore) -> None:
        self.core = core
        self.gate = chi2_quantile(core.p.gate_prob_accel, 1)

    def reset(self) -> None:
        """Nothing of its own."""

    def stats(self) -> dict[str, Any]:
        return {}

    def fuse(self, m: AccelSample) -> str:
        core, S = self.core, self.source
        if not finite(m.fwd_m_s2, m.left_m_s2):
            return core.ignore(S, "non_finite")
        if not core.p.use_accel:
            return core.ignore(S, "disabled")
        if not core.initialised:
            return core.ignore(S, "not_initialised")
        core.predict_to(m.t_ns)
        meas = core.model.accel(core.ekf.x, m.fwd_m_s2, m.left_m_s2)
        if meas is None:
            return core.ignore(S, "no_prediction")
        learnt = core.floor_sample(float(meas[0][0]))  # at the predicted state, before the update
        ok = core.update(meas, self.gate)
        if ok and learnt is not None and core.floor is not None:  # a gated sample is an outlier: not learnt either
            core.floor.learn(m.t_ns, *learnt)
        core.after(m.t_ns)
        return core.count(S, ok)


class WheelFuser:
    """Steering command and wheel speed: the vehicle model's input from this time on (``vehicle_model``).

    Without it the sample is ignored (``not_modelled``): in a drift the wheels spin ~7x faster than the car
    moves, so the wheel speed alone says nothing about v; only the tyre model makes use of it."""

    source = ActuatorFeedback.SOURCE

    def __init__(self, core: EstimatorCore) -> None:
        self.core = core

    def reset(self) -> None:
        """Nothing of its own: the actuator input is the core's (its prediction reads it)."""

    def stats(self) -> dict[str, Any]:
        return {}

    def fuse(self, m: ActuatorFeedback) -> str:
        core, S = self.core, self.source
        if core.actuator is None:
            return core.ignore(S, "not_modelled")
        if not finite(m.wheel_speed_rad_s, m.steering_rad):
            return core.ignore(S, "non_finite")
        if core.initialised:
            core.predict_to(m.t_ns)  # the previous input holds up to this sample's time
        core.actuator.set(m.steering_rad, m.wheel_speed_rad_s)
        if not core.initialised:
            return core.ignore(S, "not_initialised")
        core.after(m.t_ns)
        return core.count(S, True)


class ZedFuser:
    """ZED poses, in the ZED's own frame: fixed by the first tracked pose after initialisation, re-anchored after
    ``zed_reframe_after_rejections`` rejections in a row (the ZED relocalised after a tracking loss)."""

    source = PoseSample.SOURCE

    def __init__(self, core: EstimatorCore) -> None:
        p = core.p
        self.core = core
        self.gate = {2: chi2_quantile(p.gate_prob_zed, 2), 3: chi2_quantile(p.gate_prob_zed, 3)}  # by rows of y
        self.reject_run = 0
        self.reframes = 0

    def reset(self) -> None:
        self.reject_run = 0
        self.core.mem.zed_frame = None

    def stats(self) -> dict[str, Any]:
        return {"zed_reframes": self.reframes}

    def fuse(self, m: PoseSample) -> str:
        core, S = self.core, self.source
        if not finite(m.x_m, m.y_m, m.yaw_rad):
            return core.ignore(S, "non_finite")
        if not m.tracking_ok:
            return core.ignore(S, "tracking_lost")
        if not core.p.use_zed:
            return core.ignore(S, "disabled")
        if not core.initialised:
            return core.ignore(S, "not_initialised")
        core.predict_to(m.t_ns)
        if core.mem.zed_frame is None:
            self._set_frame(m)
            return core.ignore(S, "frame_init")
        meas = core.model.zed(core.ekf.x, m, core.mem)
        if meas is None:
            return core.ignore(S, "no_heading")
        ok = core.update(meas, self.gate[meas[0].shape[0]])
        if ok:
            self.reject_run = 0
            core.last_fix_ns = m.t_ns
        else:
            self.reject_run += 1
            if self.reject_run >= core.p.zed_reframe_after_rejections:
                # A run of rejections means the ZED jumped (relocalised after a tracking loss): re-anchor its frame.
                self.reframes += 1
                core.log.warning("zed_frame_reanchored", rejections=self.reject_run, reframes=self.reframes)
                self._set_frame(m)
        core.after(m.t_ns)
        return core.count(S, ok)

    def _set_frame(self, m: PoseSample) -> None:
        """The nominal ZED frame from this pose and the current estimate; the model restarts its drift offsets."""
        core = self.core
        o = core.model.outputs(core.ekf.x, core.ekf.P, core.mem, m.t_ns)
        core.mem.zed_frame = ZedFrame.from_pose(m, o.x_m, o.y_m, o.psi_rad, core.model.zed_lever)
        core.model.on_zed_frame(core.ekf.x, core.ekf.P)
        self.reject_run = 0


class AnchorFuser:
    """The D435i's anchor fixes: they initialise the filter (two fixes ``init_baseline_s`` apart and a recent
    heading), are associated with the configured anchor of smallest NIS when ``anchor_id == -1``, and restart the
    filter after ``reinit_after_anchor_rejections`` rejections in a row."""

    source = AnchorFix.SOURCE

    def __init__(self, core: EstimatorCore) -> None:
        self.core = core
        self.gate = chi2_quantile(core.p.gate_prob_anchor, 2)
        self.reject_run = 0
        self.first_fix: tuple[int, float, float] | None = None
        self.fused_by_id = [0] * len(core.anchors)

    def reset(self) -> None:
        self.reject_run = 0
        self.first_fix = None

    def stats(self) -> dict[str, Any]:
        return {"anchor_fused_by_id": list(self.fused_by_id)}

    def fuse(self, m: AnchorFix) -> str:
        core, S = self.core, self.source
        if (
            not finite(m.range_m, m.bearing_rad, m.range_var_m2, m.bearing_var_rad2)
            or m.range_m <= 0.0
            or m.range_var_m2 < 0.0
            or m.bearing_var_rad2 < 0.0
        ):
            return core.ignore(S, "non_finite")
        if m.anchor_id >= len(core.anchors) or m.anchor_id < -1:
            return core.ignore(S, "unknown_anchor")
        if not core.initialised:
            return self._try_initialise(m)
        if not core.p.use_anchor:
            return core.ignore(S, "disabled")
        core.predict_to(m.t_ns)
        if m.anchor_id >= 0:
            aid = m.anchor_id
            meas = core.model.anchor(core.ekf.x, m, core.anchors[aid], core.mem)
        else:
            aid, meas = self._associate(m)
        if meas is None:
            return core.ignore(S, "no_prediction")
        ok = core.update(meas, self.gate)
        if ok:
            self.fused_by_id[aid] += 1
            self.reject_run = 0
            core.last_fix_ns = m.t_ns
        else:
            self.reject_run += 1
        if self.reject_run >= core.p.reinit_after_anchor_rejections:
            outcome = core.count(S, False)
            core.reset("anchor_rejections")
            return outcome
        core.after(m.t_ns)
        return core.count(S, ok)

    def _associate(self, m: AnchorFix) -> tuple[int, Meas | None]:
        """The configured anchor this fix most likely is: smallest NIS (Mahalanobis distance)."""
        core = self.core
        best_i, best, best_nis = -1, None, math.inf
        for i, a in enumerate(core.anchors):
            meas = core.model.anchor(core.ekf.x, m, a, core.mem)
            if meas is None:
                continue
            y, H, R = meas
            nis = core.ekf.nis(y, H, R)
            if nis < best_nis:
                best_i, best_nis = i, nis
                best = (y.copy(), H.copy(), R.copy())  # the model reuses its H/R arrays
        return best_i, best

    def _try_initialise(self, m: AnchorFix) -> str:
        core, S = self.core, self.source
        p, mem = core.p, core.mem
        if not (math.isfinite(mem.heading_rad) and 0 <= m.t_ns - mem.heading_t_ns <= p.init_heading_max_age_s * 1e9):
            return core.ignore(S, "no_heading_for_init")
        rate = mem.gyro_rad_s if math.isfinite(mem.gyro_rad_s) else 0.0
        psi = mem.heading_rad + rate * (m.t_ns - mem.heading_t_ns) * 1e-9
        if m.anchor_id == -1 and len(core.anchors) > 1:
            aid = self._anchor_near_start(m, psi)
            if aid < 0:
                return core.ignore(S, "ambiguous_before_init")
        else:
            aid = max(m.anchor_id, 0)
        (cx, cy), J = anchor_to_car(m.range_m, m.bearing_rad, psi, core.model.cam_lever, core.anchors[aid])
        if self.first_fix is None or m.t_ns - self.first_fix[0] > p.init_max_gap_s * 1e9:
            self.first_fix = (m.t_ns, cx, cy)
            return core.ignore(S, "initialising")
        t0, x0, y0 = self.first_fix
        dt = (m.t_ns - t0) * 1e-9
        if dt < p.init_baseline_s:
            return core.ignore(S, "initialising")
        var = np.diag(
            [
                max(m.range_var_m2, p.anchor_range_std_min_m**2),
                max(m.bearing_var_rad2, p.anchor_bearing_std_min_rad**2),
                p.heading_std_rad**2,
            ]
        )
        C = J @ var @ J.T
        # the chord's direction is the velocity's half-way through the baseline: rotate it on by rate * dt / 2
        vx, vy = (cx - x0) / dt, (cy - y0) / dt
        c, s = math.cos(0.5 * rate * dt), math.sin(0.5 * rate * dt)
        vx, vy = c * vx - s * vy, s * vx + c * vy
        vel_var = 2.0 * float(C[0, 0] + C[1, 1]) / dt**2 + (0.5 * rate * dt) ** 2 * (vx * vx + vy * vy) + 0.05
        fix = InitFix(m.t_ns, cx, cy, (float(C[0, 0]), float(C[0, 1]), float(C[1, 1])), psi, rate, vx, vy, vel_var)
        core.start(m.t_ns, *core.model.initial(fix))
        self.first_fix = None
        self.fused_by_id[aid] += 1
        core.log.info(
            "estimator_initialised",
            model=core.model.name,
            x_m=round(cx, 3),
            y_m=round(cy, 3),
            psi_rad=round(psi, 3),
            speed_m_s=round(math.hypot(vx, vy), 3),
        )
        return core.count(S, True)

    def _anchor_near_start(self, m: AnchorFix, psi: float) -> int:
        """With several anchors and no filter yet: the one anchor that puts the car within
        ``init_position_tol_m`` of ``init_position_m``, or -1 (start position unknown, none, or several fit)."""
        core = self.core
        p = core.p
        if not p.init_position_known:
            return -1
        x0, y0 = p.init_position_m
        near = []
        for i, a in enumerate(core.anchors):
            (cx, cy), _ = anchor_to_car(m.range_m, m.bearing_rad, psi, core.model.cam_lever, a)
            if math.hypot(cx - x0, cy - y0) <= p.init_position_tol_m:
                near.append(i)
        return near[0] if len(near) == 1 else -1


def make_fusers(core: EstimatorCore) -> dict[str, Fuser]:
    """The fuser of every measurement source, by source name (the order of hal.samples.SOURCES)."""
    fusers: tuple[Fuser, ...] = (ZedFuser(core), AnchorFuser(core), GyroFuser(core), HeadingFuser(core),
                                 AccelFuser(core), WheelFuser(core))
    return {f.source: f for f in fusers}
